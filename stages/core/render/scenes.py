"""Seeded synthetic Gaussian scenes and comparison helpers (tests, bench/render.py)."""

from __future__ import annotations

import math

import torch

from stages.core.gaussians import Gaussians


def random_scene(n: int, seed: int = 0, dtype=torch.float64, log_scale: float = math.log(0.05), spread: float = 0.6,
                 depth: float = 2.5, opacity: float | None = None) -> Gaussians:
    """n Gaussians in a cube of side ``spread`` centred ``depth`` m in front of the identity camera."""
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=gen, dtype=dtype)  # noqa: E731
    means = (r(n, 3) - 0.5) * spread
    means[:, 2] += depth
    quats = torch.randn(n, 4, generator=gen, dtype=dtype)
    log_scales = log_scale + 0.5 * torch.randn(n, 3, generator=gen, dtype=dtype)
    if opacity is None:
        logits = 2.0 * torch.randn(n, generator=gen, dtype=dtype)
    else:
        logits = torch.full((n,), math.log(opacity / (1 - opacity)), dtype=dtype)
    rgb = r(n, 3)
    return Gaussians(means, quats, log_scales, logits, rgb)


def intrinsics(width: int, height: int, fov_deg: float = 40.0, dtype=torch.float64) -> torch.Tensor:
    f = 0.5 * max(width, height) / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]], dtype=dtype)


def requires_grad(g: Gaussians) -> Gaussians:
    g = g.map(lambda t: t.detach().clone())
    for t in g.tensors().values():
        t.requires_grad_(True)
    return g


def grads(g: Gaussians) -> dict[str, torch.Tensor]:
    return {k: (v.grad if v.grad is not None else torch.zeros_like(v)) for k, v in g.tensors().items()}


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))
