"""The 3D Gaussian container shared by every stage (PLY I/O lives in ``stages.core.ply``).

Conventions: metres, world = input camera frame (OpenCV: x right, y down, z forward),
quaternions wxyz, scales stored as log, opacity stored as logit, colour as SH degree 0 expressed
in RGB space (``rgb = 0.5 + C0 * f_dc``; the renderer clamps the final colour to >= 0).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

SH_C0 = 0.28209479177387814


@dataclass
class Gaussians:
    """N Gaussians.

    means (N, 3), quats (N, 4) wxyz (normalized by the renderer), log_scales (N, 3),
    opacity_logits (N,), rgb (N, 3), sh_rest (N, K, 3) or None (higher SH bands, optional).
    """

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    rgb: torch.Tensor
    sh_rest: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def map(self, fn) -> "Gaussians":
        """Apply ``fn`` to every tensor field (e.g. ``lambda t: t.detach()``)."""
        return replace(self, **{k: fn(v) for k, v in self.tensors().items()})

    def to(self, device=None, dtype=None) -> "Gaussians":
        return self.map(lambda t: t.to(device=device, dtype=dtype))

    def detach(self) -> "Gaussians":
        return self.map(lambda t: t.detach())

    def index(self, idx) -> "Gaussians":
        return self.map(lambda t: t[idx])

    @staticmethod
    def cat(parts: list["Gaussians"]) -> "Gaussians":
        """Concatenate; ``sh_rest`` is kept only when every part has the same number of bands."""
        rest = [p.sh_rest for p in parts]
        keep_rest = all(r is not None for r in rest) and len({r.shape[1] for r in rest}) == 1
        return Gaussians(
            means=torch.cat([p.means for p in parts]),
            quats=torch.cat([p.quats for p in parts]),
            log_scales=torch.cat([p.log_scales for p in parts]),
            opacity_logits=torch.cat([p.opacity_logits for p in parts]),
            rgb=torch.cat([p.rgb for p in parts]),
            sh_rest=torch.cat(rest) if keep_rest else None,
        )

    @staticmethod
    def empty(dtype=torch.float32, device="cpu") -> "Gaussians":
        z = lambda *s: torch.zeros(*s, dtype=dtype, device=device)  # noqa: E731
        q = z(0, 4)
        return Gaussians(means=z(0, 3), quats=q, log_scales=z(0, 3), opacity_logits=z(0), rgb=z(0, 3))

    def validate(self) -> None:
        """Raise ValueError on wrong shapes or non-finite values (called by the renderer)."""
        n = len(self)
        shapes = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,), "rgb": (n, 3)}
        for name, shape in shapes.items():
            t = getattr(self, name)
            if tuple(t.shape) != shape:
                raise ValueError(f"Gaussians.{name} has shape {tuple(t.shape)}, expected {shape}")
            if not torch.isfinite(t).all():
                raise ValueError(f"Gaussians.{name} contains NaN or Inf")


def similarity_transform(g: Gaussians, R: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> Gaussians:
    """Gaussians under x -> s R x + t: means s R x + t, quats q_R q, log_scales + log s.

    R (3, 3), t (3,), s scalar tensor; differentiable in all three and in ``g``'s tensors.
    """
    from stages.core.rotations import matrix_to_quat, quat_multiply

    q = g.quats / g.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return Gaussians(
        means=s * g.means @ R.T + t,
        quats=quat_multiply(matrix_to_quat(R).expand_as(q), q),
        log_scales=g.log_scales + torch.log(s),
        opacity_logits=g.opacity_logits,
        rgb=g.rgb,
        sh_rest=g.sh_rest,
    )
