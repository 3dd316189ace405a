"""Generalized winding number (Jacobson et al. 2013): inside tests that also work on open meshes.

w(p) = (1 / 4 pi) * sum over triangles of the signed solid angle, with the Van Oosterom &
Strackee formula tan(Omega / 2) = a . (b x c) / (|a||b||c| + (a.b)|c| + (b.c)|a| + (c.a)|b|),
a, b, c being the corners relative to p.  w is 1 inside a closed outward-oriented mesh, 0
outside, and varies smoothly across holes, so ``w > 0.5`` is a robust "inside".

- :func:`winding_number` (torch, chunked, differentiable w.r.t. points) with an exact AABB
  prefilter (the fast path): a point outside the mesh's bounding box is separated from every
  triangle by a plane, so the surface subtends at most a hemisphere and |w| <= 0.5 — it cannot
  be inside, and is reported as 0 without evaluating the sum.
- :func:`winding_number_numpy` (numpy twin, component-wise, optional prefilter; the no-grad CPU
  path of :func:`inside_mask`).  Tests compare the two with and without the prefilter.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from stages.core.geometry.sampling import as_vf

_PAIRS = 2_000_000  # point-triangle pairs per chunk


def _solid_angles(p: torch.Tensor, tris: torch.Tensor) -> torch.Tensor:
    """Sum over tris of the signed solid angle at each point.  p (C, 3), tris (F, 3, 3) -> (C,)."""
    a = tris[None, :, 0] - p[:, None]
    b = tris[None, :, 1] - p[:, None]
    c = tris[None, :, 2] - p[:, None]
    la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
    det = (a * torch.linalg.cross(b, c, dim=-1)).sum(-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return (2.0 * torch.atan2(det, den)).sum(dim=1)


def winding_number(points: Any, mesh: Any, prefilter: bool = True) -> torch.Tensor:
    """Generalized winding number of each point w.r.t. a triangle mesh.

    points (P, 3) tensor or array; mesh: mesh-like (vertices may be a torch tensor).
    Returns (P,) in points' dtype (float64 for numpy input).  With ``prefilter`` points outside
    the mesh's AABB get 0 (they are certainly not inside, see module doc; their true |w| <= 0.5).
    """
    pts = points if isinstance(points, torch.Tensor) else torch.as_tensor(np.asarray(points, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"winding_number: points must be (P, 3), got {tuple(pts.shape)}")
    v_np, f = as_vf(mesh)
    verts = mesh[0] if isinstance(mesh, (tuple, list)) and isinstance(mesh[0], torch.Tensor) else torch.from_numpy(v_np)
    tris = verts.to(dtype=pts.dtype, device=pts.device)[torch.as_tensor(f, device=pts.device)]  # (F, 3, 3)
    out = torch.zeros(len(pts), dtype=pts.dtype, device=pts.device)
    if len(f) == 0 or len(pts) == 0:
        return out
    if prefilter:
        lo, hi = tris.detach().reshape(-1, 3).min(0).values, tris.detach().reshape(-1, 3).max(0).values
        inside_box = ((pts.detach() >= lo) & (pts.detach() <= hi)).all(dim=1)
        idx = torch.nonzero(inside_box).squeeze(1)
    else:
        idx = torch.arange(len(pts), device=pts.device)
    if len(idx) == 0:
        return out
    p_step = max(1, _PAIRS // len(f))
    parts = []
    for s in range(0, len(idx), p_step):
        parts.append(_solid_angles(pts[idx[s : s + p_step]], tris))
    w = torch.cat(parts) / (4.0 * math.pi)
    return out.index_put((idx,), w)


def winding_number_numpy(points: np.ndarray, mesh: Any, prefilter: bool = False) -> np.ndarray:
    """Numpy twin of :func:`winding_number` (component-wise arithmetic, ~2x faster than torch on
    CPU; no gradients).  (P, 3) -> (P,) float64.  ``prefilter`` as in :func:`winding_number`."""
    v, f = as_vf(mesh)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(p))
    if len(f) == 0 or len(p) == 0:
        return out
    idx = np.arange(len(p))
    if prefilter:
        lo, hi = v[f].reshape(-1, 3).min(0), v[f].reshape(-1, 3).max(0)
        idx = np.nonzero(np.all((p >= lo) & (p <= hi), axis=1))[0]
    tri = v[f]
    A, B, C = tri[:, 0], tri[:, 1], tri[:, 2]
    step = max(1, _PAIRS // len(f))
    for s in range(0, len(idx), step):
        q = p[idx[s : s + step]]
        ax, ay, az = (A[None, :, i] - q[:, None, i] for i in range(3))
        bx, by, bz = (B[None, :, i] - q[:, None, i] for i in range(3))
        cx, cy, cz = (C[None, :, i] - q[:, None, i] for i in range(3))
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (bx * cx + by * cy + bz * cz) * la
               + (cx * ax + cy * ay + cz * az) * lb)
        out[idx[s : s + step]] = np.arctan2(det, den).sum(axis=1) / (2.0 * math.pi)
    return out


def inside_mask(points: Any, mesh: Any, threshold: float = 0.5) -> np.ndarray:
    """(P,) bool: winding number above ``threshold`` (default 0.5); CUDA tensors use the torch path."""
    if isinstance(points, torch.Tensor) and points.device.type == "cuda":
        with torch.no_grad():
            return (winding_number(points, mesh) > threshold).cpu().numpy()
    pts = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else points
    return winding_number_numpy(pts, mesh, prefilter=True) > threshold


def inside_fraction(points: Any, mesh: Any, threshold: float = 0.5) -> float:
    """Fraction in [0, 1] of points inside ``mesh`` by generalized winding number (> ``threshold``)."""
    m = inside_mask(points, mesh, threshold)
    return float(m.mean()) if len(m) else 0.0
