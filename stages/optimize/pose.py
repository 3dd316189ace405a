"""Object pose parameters: continuous 6D rotation (Zhou et al. 2019), translation, log-scale, and a
log depth-scale ``log_depth`` (0 at the start): the world pose is ``t_w = e^log_depth t``,
``s_w = e^(log_s + log_depth)``.  Scaling ``t`` and ``s`` together about the camera centre leaves the
object's image unchanged, so ``log_depth`` is the one direction the image terms cannot see; the text
relation prior acts on the object through it alone (stages/optimize/stage.py, ``relation_term``).

``rotation_6d`` holds the first two *columns* of R; Gram–Schmidt recovers R, so every 6-vector
(away from degenerate ones) maps to a proper rotation and the map is smooth.
World convention (object/pose.json): ``x_world = s R x_canon + t``.
"""

from __future__ import annotations

import numpy as np
import torch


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
    """Leaf tensors ``rot6d`` (6,), ``t`` (3,), ``log_s`` (), ``log_depth`` () the optimizer updates."""

    MAX_LOG_DEPTH = 0.4  # |log_depth| bound (a factor 1.5 along the viewing rays), see project_constraints

    def __init__(self, R, t, s):
        R = torch.as_tensor(np.asarray(R, dtype=np.float32))
        self.rot6d = matrix_to_rotation_6d(R).clone()
        self.t = torch.as_tensor(np.asarray(t, dtype=np.float32)).reshape(3).clone()
        self.log_s = torch.tensor(float(np.log(float(s))), dtype=torch.float32)
        self.log_depth = torch.tensor(0.0, dtype=torch.float32)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"rot6d": self.rot6d, "t": self.t, "log_s": self.log_s, "log_depth": self.log_depth}

    def requires_grad_(self, flag: bool = True) -> "ObjectPose":
        for k, v in self.tensors().items():
            setattr(self, k, v.detach().clone().requires_grad_(flag))
        return self

    def R(self) -> torch.Tensor:
        return rotation_6d_to_matrix(self.rot6d)

    def base_t(self) -> torch.Tensor:
        """Translation (3,) before the depth scale: ``t`` with its z held (no gradient reaches ``t[2]``).

        The image sees the object's direction and apparent size, ``t_xy / t_z`` and ``s / t_z``: with t_z
        free as well, moving t_z and compensating with s is a second channel along the viewing rays that
        the image barely sees, and Adam (scale-free per coordinate) can turn its small gradients into
        full-rate steps (docs/departures.md, session 12).  With t_z held, (t_x, t_y, log_s, rot6d) reach
        every image and ``log_depth`` alone moves the depth."""
        return torch.cat([self.t[:2], self.t[2:].detach()])

    def world_t(self) -> torch.Tensor:
        """Translation (3,) of the world pose: ``e^log_depth base_t``."""
        return self.base_t() * self.log_depth.exp()

    def s(self) -> torch.Tensor:
        """Scale of the world pose: ``e^(log_s + log_depth)``."""
        return (self.log_s + self.log_depth).exp()

    @torch.no_grad()
    def clamp_(self) -> None:
        self.log_depth.clamp_(-self.MAX_LOG_DEPTH, self.MAX_LOG_DEPTH)

    def numpy(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(R (3, 3), t (3,), s) float64 for pose.json."""
        with torch.no_grad():
            return (self.R().double().numpy(), self.world_t().double().numpy(), float(self.s()))


def depth_gate(log_depth: torch.Tensor) -> torch.Tensor:
    """``e^(log_depth - sg(log_depth))``: value 1, derivative 1 w.r.t. ``log_depth``.  Multiplying
    log_depth-detached world points by it hands their depth-scale gradient to log_depth alone."""
    return (log_depth - log_depth.detach()).exp()


def pose_points(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Canonical points (P, 3) -> world (P, 3)."""
    return s * points @ R.T + t
