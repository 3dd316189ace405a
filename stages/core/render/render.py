"""The public ``render`` function: validation, projection, backend dispatch, final composite."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from stages.base import BackendUnavailable
from stages.core.gaussians import Gaussians
from stages.core.render.project import Splats, project

BACKENDS = ("auto", "torch", "cpu", "gsplat")
_DEPTH_EPS = 1e-8


@dataclass
class RenderOutput:
    """rgb (H, W, 3) composited over the background; alpha (H, W) = 1 - final transmittance;
    depth (H, W) alpha-weighted expected camera z divided by alpha (0 where alpha ~ 0);
    group_alpha (G, H, W) per-group accumulated alpha (sums to ``alpha`` over groups);
    backend: the backend that actually rendered; n_visible: splats that reached the rasterizer."""

    rgb: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
    group_alpha: torch.Tensor
    backend: str
    n_visible: int


def _all_finite(t: torch.Tensor) -> bool:
    """Cheap test first (a NaN/Inf anywhere makes the sum non-finite), exact test only if it fails."""
    return bool(torch.isfinite(t.detach().sum())) or bool(torch.isfinite(t.detach()).all())


def _validate_gaussians(g: Gaussians) -> None:
    """Same checks and messages as ``Gaussians.validate`` at a fraction of the cost for large N."""
    n = len(g)
    shapes = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,), "rgb": (n, 3)}
    for name, shape in shapes.items():
        t = getattr(g, name)
        if tuple(t.shape) != shape:
            raise ValueError(f"Gaussians.{name} has shape {tuple(t.shape)}, expected {shape}")
        if not _all_finite(t):
            raise ValueError(f"Gaussians.{name} contains NaN or Inf")


def _check_inputs(g, viewmat, K, width, height, background, groups, n_groups, filter_3d, near) -> None:
    if not isinstance(g, Gaussians):
        raise TypeError(f"render() expects a Gaussians, got {type(g).__name__}")
    _validate_gaussians(g)
    if g.sh_rest is not None and (g.sh_rest.ndim != 3 or g.sh_rest.shape[0] != len(g) or g.sh_rest.shape[2] != 3):
        raise ValueError(f"Gaussians.sh_rest has shape {tuple(g.sh_rest.shape)}, expected ({len(g)}, K, 3)")
    if g.sh_rest is not None and not _all_finite(g.sh_rest):
        raise ValueError("Gaussians.sh_rest contains NaN or Inf")
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise ValueError(f"render(): width and height must be positive integers, got {width}x{height}")
    if tuple(viewmat.shape) != (4, 4) or not torch.isfinite(viewmat).all():
        raise ValueError(f"render(): viewmat must be a finite (4, 4) world-to-camera matrix, got shape {tuple(viewmat.shape)}")
    if tuple(K.shape) != (3, 3) or not torch.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("render(): K must be a finite (3, 3) intrinsics matrix with positive fx, fy")
    if background is not None:
        if tuple(background.shape) not in ((3,), (height, width, 3)):
            raise ValueError(f"render(): background must be (3,) or ({height}, {width}, 3), got {tuple(background.shape)}")
        if not torch.isfinite(background).all():
            raise ValueError("render(): background contains NaN or Inf")
    if not near > 0:
        raise ValueError(f"render(): near must be > 0, got {near}")
    if n_groups < 0:
        raise ValueError(f"render(): n_groups must be >= 0, got {n_groups}")
    if n_groups > 0:
        if groups is None or tuple(groups.shape) != (len(g),) or groups.dtype not in (torch.int64, torch.int32):
            raise ValueError(f"render(): groups must be an integer tensor of shape ({len(g)},) when n_groups > 0")
        if len(g) and (groups.min() < 0 or groups.max() >= n_groups):
            raise ValueError(f"render(): groups must lie in [0, {n_groups})")
    if filter_3d is not None:
        if tuple(filter_3d.shape) != (len(g),) or not torch.isfinite(filter_3d).all() or (filter_3d < 0).any():
            raise ValueError(f"render(): filter_3d must be a finite non-negative ({len(g)},) tensor")


def resolve_backend(backend: str, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> str:
    """Turn ``auto`` into a concrete backend for tensors on ``device``; validate explicit names."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown render backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    device = torch.device(device)
    if backend == "auto":
        if device.type == "cuda":
            try:
                from stages.core.render.gsplat_backend import gsplat_available
            except ImportError:
                return "torch"
            return "gsplat" if gsplat_available() else "torch"
        if device.type == "cpu" and dtype == torch.float32:
            try:
                from stages.core.render.raster_cpu import cpu_extension_available
            except ImportError:  # compiled backend not part of this checkout
                return "torch"
            return "cpu" if cpu_extension_available(warn=True) else "torch"
        return "torch"
    return backend


def _composite(splats: Splats, width: int, height: int, backend: str) -> tuple[torch.Tensor, torch.Tensor]:
    if backend == "torch":
        from stages.core.render.raster_torch import composite_torch

        return composite_torch(splats, width, height)
    if backend == "cpu":
        from stages.core.render.raster_cpu import composite_cpu

        return composite_cpu(splats, width, height)
    raise AssertionError(backend)


def render(
    gaussians: Gaussians,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    background: torch.Tensor | None = None,
    groups: torch.Tensor | None = None,
    n_groups: int = 0,
    backend: str = "auto",
    filter_3d: torch.Tensor | None = None,
    mip_2d: bool = True,
    near: float = 0.01,
) -> RenderOutput:
    """Render N Gaussians with a pinhole camera; differentiable w.r.t. every Gaussian tensor.

    gaussians: means (N, 3), quats (N, 4) wxyz, log_scales (N, 3), opacity_logits (N,), rgb (N, 3)
    [, sh_rest (N, K, 3)].  viewmat (4, 4) OpenCV world-to-camera; K (3, 3) pixels, pixel centres at
    (j + 0.5, i + 0.5).  background None (black) | (3,) | (H, W, 3).  groups (N,) long in
    [0, n_groups) for per-group alpha.  filter_3d (N,) Mip-Splatting 3D smoothing variance (m^2,
    from :func:`compute_filter_3d`) or None; mip_2d toggles the 2D Mip filter (else 3DGS's 0.3 px^2
    dilation).  Gaussians whose centre has camera z <= ``near`` are culled.  Gradients also reach
    ``viewmat`` when it requires grad (the cpu backend then projects in torch); ``K`` gets none.

    Raises ValueError on NaN/Inf or mis-shaped inputs.
    """
    _check_inputs(gaussians, viewmat, K, width, height, background, groups, n_groups, filter_3d, near)
    width, height = int(width), int(height)
    dtype, dev = gaussians.dtype, gaussians.device
    backend = resolve_backend(backend, dev, dtype)
    if backend == "gsplat":
        from stages.core.render.gsplat_backend import gsplat_available, render_gsplat

        if not gsplat_available() or dev.type != "cuda":
            raise BackendUnavailable(
                f"render backend 'gsplat' needs the gsplat package and CUDA tensors (got tensors on {dev})",
                hint="pip install 'gsplat>=1.4' on a CUDA machine (extra 'gpu'), or use backend='auto'",
            )

        return render_gsplat(gaussians, viewmat, K, width, height, background, groups, n_groups, filter_3d, mip_2d, near)
    if backend == "cpu" and (dev.type != "cpu" or dtype != torch.float32):
        raise ValueError(f"render backend 'cpu' needs float32 CPU tensors, got {dtype} on {dev}; use backend='torch'")

    if backend == "cpu" and not viewmat.requires_grad:  # the fused C++ projection has no viewmat gradient
        from stages.core.render.raster_cpu import project_cpu

        splats = project_cpu(gaussians, viewmat, K, width, height, groups, n_groups, filter_3d, mip_2d, near)
    else:
        splats = project(gaussians, viewmat, K, width, height, groups, n_groups, filter_3d, mip_2d, near)
    feat, T = _composite(splats, width, height, backend)
    return finish(feat, T, background, n_groups, backend, splats.n_visible)


def finish(feat, T, background, n_groups, backend, n_visible) -> RenderOutput:
    """Composite channels (H, W, 4 + G) and transmittance (H, W) into a :class:`RenderOutput`."""
    rgb = feat[..., :3]
    if background is not None:
        rgb = rgb + T[..., None] * background.to(rgb.dtype)
    alpha = 1 - T
    depth = torch.where(alpha > _DEPTH_EPS, feat[..., 3] / alpha.clamp_min(_DEPTH_EPS), torch.zeros_like(alpha))
    group_alpha = feat[..., 4 : 4 + n_groups].permute(2, 0, 1)
    return RenderOutput(rgb=rgb, alpha=alpha, depth=depth, group_alpha=group_alpha, backend=backend, n_visible=n_visible)
