"""Object pose parameters: continuous 6D rotation (Zhou et al. 2019), translation, log-scale.

``rotation_6d`` holds the first two *columns* of R; Gram–Schmidt recovers R, so every 6-vector
(away from degenerate ones) maps to a proper rotation and the map is smooth.
World convention (object/pose.json): ``x_world = s R x_canon + t``.
"""

from __future__ import annotations

import numpy as np
import torch

from stages.core.gaussians import Gaussians


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3): columns b1 = a1/|a1|, b2 = orthonormalized a2, b3 = b1 × b2."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


class ObjectPose:
    """Leaf tensors ``rot6d`` (6,), ``t`` (3,), ``log_s`` () the optimizer updates."""

    def __init__(self, R, t, s):
        R = torch.as_tensor(np.asarray(R, dtype=np.float32))
        self.rot6d = matrix_to_rotation_6d(R).clone()
        self.t = torch.as_tensor(np.asarray(t, dtype=np.float32)).reshape(3).clone()
        self.log_s = torch.tensor(float(np.log(float(s))), dtype=torch.float32)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"rot6d": self.rot6d, "t": self.t, "log_s": self.log_s}

    def requires_grad_(self, flag: bool = True) -> "ObjectPose":
        for k, v in self.tensors().items():
            setattr(self, k, v.detach().clone().requires_grad_(flag))
        return self

    def R(self) -> torch.Tensor:
        return rotation_6d_to_matrix(self.rot6d)

    def s(self) -> torch.Tensor:
        return self.log_s.exp()

    def numpy(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(R (3, 3), t (3,), s) float64 for pose.json."""
        with torch.no_grad():
            return (self.R().double().numpy(), self.t.double().numpy(), float(self.s()))


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(3, 3) rotation -> (4,) wxyz, differentiable (Shepperd's method, branch by the largest term)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    cands = torch.stack([tr, m[0, 0], m[1, 1], m[2, 2]])
    k = int(torch.argmax(cands.detach()))
    if k == 0:
        w = (1.0 + tr).clamp_min(1e-12).sqrt() * 0.5
        q = torch.stack([w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)])
    elif k == 1:
        x = (1.0 + m[0, 0] - m[1, 1] - m[2, 2]).clamp_min(1e-12).sqrt() * 0.5
        q = torch.stack([(m[2, 1] - m[1, 2]) / (4 * x), x, (m[0, 1] + m[1, 0]) / (4 * x), (m[0, 2] + m[2, 0]) / (4 * x)])
    elif k == 2:
        y = (1.0 - m[0, 0] + m[1, 1] - m[2, 2]).clamp_min(1e-12).sqrt() * 0.5
        q = torch.stack([(m[0, 2] - m[2, 0]) / (4 * y), (m[0, 1] + m[1, 0]) / (4 * y), y, (m[1, 2] + m[2, 1]) / (4 * y)])
    else:
        z = (1.0 - m[0, 0] - m[1, 1] + m[2, 2]).clamp_min(1e-12).sqrt() * 0.5
        q = torch.stack([(m[1, 0] - m[0, 1]) / (4 * z), (m[0, 2] + m[2, 0]) / (4 * z), (m[1, 2] + m[2, 1]) / (4 * z), z])
    return q


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of wxyz quaternions (..., 4)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def pose_gaussians(canonical: Gaussians, R: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> Gaussians:
    """Canonical object Gaussians -> world: means s R x + t, quats q_R q, log_scales + log s."""
    q = canonical.quats / canonical.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return Gaussians(means=s * canonical.means @ R.T + t, quats=quat_multiply(matrix_to_quat(R).expand_as(q), q),
                     log_scales=canonical.log_scales + torch.log(s), opacity_logits=canonical.opacity_logits,
                     rgb=canonical.rgb, sh_rest=canonical.sh_rest)


def pose_points(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Canonical points (P, 3) -> world (P, 3)."""
    return s * points @ R.T + t
