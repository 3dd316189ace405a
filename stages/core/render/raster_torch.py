"""Pure-PyTorch splat compositing: the readable reference backend (any device, float64-capable).

Every (splat, pixel) pair inside the splat's footprint box is enumerated, pairs whose alpha is
below 1/255 are dropped, the rest are sorted by (pixel, depth) and composited front to back with
a segmented exclusive product of ``1 - alpha`` (computed as a float64 cumulative sum of logs).
Autograd provides the backward pass.  Semantics are exactly those of the tiled CUDA/C++
rasterizers: alpha = min(0.99, o * exp(-q/2)), skipped when < 1/255, and a pixel stops at the
first splat that would bring its transmittance below 1e-4 (that splat is not composited).
"""

from __future__ import annotations

import torch

from stages.core.render.project import ALPHA_MAX, ALPHA_MIN, T_MIN, Splats, pixel_ranges


def _pairs(splats: Splats, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """All (splat index (P,), pixel id (P,)) pairs inside the footprint boxes."""
    dev = splats.means2d.device
    lo, hi = pixel_ranges(splats, width, height)
    nx = (hi[:, 0] - lo[:, 0] + 1).clamp_min(0)
    ny = (hi[:, 1] - lo[:, 1] + 1).clamp_min(0)
    counts = nx * ny
    sid = torch.repeat_interleave(torch.arange(len(splats), device=dev), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(sid.shape[0], device=dev) - start[sid]
    px = lo[sid, 0] + local % nx[sid]
    py = lo[sid, 1] + local // nx[sid]
    return sid, py * width + px


def _alpha(splats: Splats, sid: torch.Tensor, pix: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pair alpha (P,) (clamped to 0.99) and whether the pair passes the 1/255 test (P,) bool."""
    dtype = splats.means2d.dtype
    px = (pix % width).to(dtype) + 0.5
    py = torch.div(pix, width, rounding_mode="floor").to(dtype) + 0.5
    d = splats.means2d[sid] - torch.stack([px, py], -1)
    con = splats.conics[sid]
    power = -0.5 * (con[:, 0] * d[:, 0] ** 2 + con[:, 2] * d[:, 1] ** 2) - con[:, 1] * d[:, 0] * d[:, 1]
    alpha = torch.clamp(splats.opacities[sid] * torch.exp(power), max=ALPHA_MAX)
    return alpha, (power <= 0) & (alpha >= ALPHA_MIN)


def _segment_exclusive_logsum(logs: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """For logs (P,) sorted into segments whose first element index is ``first`` (P,), the sum of
    the logs strictly before each element within its segment."""
    excl = torch.cumsum(logs, 0) - logs
    return excl - excl[first]


def _segment_firsts(pix: torch.Tensor) -> torch.Tensor:
    """For sorted segment ids (P,), the index of the first element of each element's segment (P,)."""
    new_seg = torch.ones_like(pix, dtype=torch.bool)
    new_seg[1:] = pix[1:] != pix[:-1]
    pos = torch.arange(pix.shape[0], device=pix.device)
    return torch.cummax(torch.where(new_seg, pos, 0), 0).values


def composite_torch(splats: Splats, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite splats front to back.

    Returns ``feat`` (H, W, C) = sum_i f_i alpha_i T_i and ``T`` (H, W) the final transmittance.
    """
    dtype, dev = splats.means2d.dtype, splats.means2d.device
    C = splats.features.shape[1]
    n_pix = width * height
    with torch.no_grad():
        sid, pix = _pairs(splats, width, height)
        a, valid = _alpha(splats, sid, pix, width)
        sid, pix, a = sid[valid], pix[valid], a[valid]
        # sort by (pixel, depth); a stable depth order breaks ties by input order
        rank = torch.empty(len(splats), dtype=torch.long, device=dev)
        rank[torch.argsort(splats.depths, stable=True)] = torch.arange(len(splats), device=dev)
        order = torch.argsort(pix * max(len(splats), 1) + rank[sid])
        sid, pix, a = sid[order], pix[order], a[order]
        # early stop: a pair contributes while the inclusive transmittance stays >= T_MIN
        logs = torch.log1p(-a.double())
        t_incl = torch.exp(_segment_exclusive_logsum(logs, _segment_firsts(pix)) + logs)
        keep = t_incl >= T_MIN
        sid, pix = sid[keep], pix[keep]
        first_keep = _segment_firsts(pix)

    alpha, _ = _alpha(splats, sid, pix, width)
    logs = torch.log1p(-alpha.double())
    T_before = torch.exp(_segment_exclusive_logsum(logs, first_keep)).to(dtype)
    w = alpha * T_before
    feat = torch.zeros(n_pix, C, dtype=dtype, device=dev).index_add(0, pix, w[:, None] * splats.features[sid])
    log_T = torch.zeros(n_pix, dtype=torch.float64, device=dev).index_add(0, pix, logs)
    T = torch.exp(log_T).to(dtype)
    return feat.reshape(height, width, C), T.reshape(height, width)
