"""Mip-Splatting's 3D smoothing filter (paper §3.1, Yu et al. 2024 §5.1).

Each Gaussian gets an isotropic 3D low-pass of variance ``s * (d / f)^2`` where ``f / d`` is the
highest sampling rate (pixels per metre) at which any training view sees its centre: ``d`` the
camera-space depth, ``f`` the focal length in pixels, ``s = 0.2`` (Mip-Splatting's constant).
The renderer adds it to the 3D covariance (``render(..., filter_3d=...)``) with opacity
compensation.  Gaussians no training view sees get the largest filter among those seen.
"""

from __future__ import annotations

from typing import Sequence

import torch

from stages.core.camera import Camera

FILTER_3D_SCALE = 0.2  # Mip-Splatting: filter_3D = d / f * sqrt(0.2), used as a std-dev


def compute_filter_3d(
    means: torch.Tensor, cameras: Sequence[Camera], near: float = 0.01, screen_margin: float = 0.15
) -> torch.Tensor:
    """(N, 3) world means and the training cameras -> (N,) 3D filter variance in m^2 (no grad).

    A camera samples a Gaussian when its centre is in front (z > ``near``) and projects within the
    image enlarged by ``screen_margin`` on each side (Mip-Splatting uses 15 %).  Returns zeros when
    no camera sees any Gaussian.
    """
    if len(cameras) == 0:
        raise ValueError("compute_filter_3d needs at least one camera")
    with torch.no_grad():
        m = means.detach()
        best = torch.full((m.shape[0],), float("inf"), dtype=m.dtype, device=m.device)  # min d / f
        for cam in cameras:
            V = cam.world_to_cam().to(dtype=m.dtype, device=m.device)
            p = m @ V[:3, :3].T + V[:3, 3]
            z = p[:, 2]
            zs = z.clamp_min(near)
            u = p[:, 0] / zs * cam.fx + cam.cx
            v = p[:, 1] / zs * cam.fy + cam.cy
            mw, mh = screen_margin * cam.width, screen_margin * cam.height
            seen = (z > near) & (u >= -mw) & (u <= cam.width + mw) & (v >= -mh) & (v <= cam.height + mh)
            ratio = z / max(cam.fx, cam.fy)
            best = torch.where(seen, torch.minimum(best, ratio), best)
        seen_any = torch.isfinite(best)
        if not seen_any.any():
            return torch.zeros_like(best)
        best = torch.where(seen_any, best, best[seen_any].max())
        return FILTER_3D_SCALE * best * best
