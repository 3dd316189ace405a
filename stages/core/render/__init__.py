"""Differentiable Gaussian-splat renderer (paper §3.1: 3DGS with Mip-Splatting anti-aliasing).

::

    from stages.core.render import render
    out = render(gaussians, viewmat, K, width, height, background=None, groups=None, n_groups=0,
                 backend="auto", filter_3d=None, mip_2d=True, near=0.01)
    out.rgb (H, W, 3), out.alpha (H, W), out.depth (H, W), out.group_alpha (G, H, W)

Backends: ``torch`` (pure PyTorch reference, any device, float64-capable), ``cpu`` (C++/OpenMP
tiled rasterizer with a hand-written backward, compiled on first use), ``gsplat`` (CUDA, needs the
gsplat package).  ``auto`` = gsplat for CUDA tensors when importable, else cpu for CPU float32
tensors when the extension builds, else torch.
"""

from __future__ import annotations

from stages.core.render.filters import compute_filter_3d
from stages.core.render.render import BACKENDS, RenderOutput, render, resolve_backend

__all__ = ["render", "RenderOutput", "compute_filter_3d", "resolve_backend", "BACKENDS"]
