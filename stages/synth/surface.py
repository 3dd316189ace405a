"""Triangle meshes -> flat surface Gaussians (dense area-weighted samples), for rendering GT images.

Each sample becomes a disc-like Gaussian lying in its triangle's plane: two in-plane scales of
``spacing * scale_factor`` and a thin normal scale, where ``spacing = sqrt(area / n)`` is the mean
distance between samples, so the surface renders closed at any resolution coarser than the spacing.
"""

from __future__ import annotations

import numpy as np
import torch

from stages.core.gaussians import Gaussians
from stages.core.geometry.sampling import face_areas, sample_surface
from stages.core.rotations import matrix_to_quat


def surface_gaussians(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    colors: np.ndarray | None = None,
    color_fn=None,
    color_points: np.ndarray | None = None,
    seed: int = 0,
    scale_factor: float = 0.9,
    opacity: float = 0.98,
) -> Gaussians:
    """``n`` Gaussians on the mesh (vertices (V, 3), faces (F, 3)).

    Colour: per-vertex ``colors`` (V, 3) interpolated barycentrically, or ``color_fn`` evaluated at the
    samples' positions on ``color_points`` (V, 3) (the same mesh in the frame the texture is attached
    to, e.g. the object frame), default the vertices themselves.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    pts, fi = sample_surface((v, f), n=n, seed=seed)
    tri = v[f[fi]]
    # barycentrics of the samples (solve in the triangle plane)
    e1, e2, ep = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], pts - tri[:, 0]
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    dp1, dp2 = (ep * e1).sum(1), (ep * e2).sum(1)
    den = np.where(np.abs(d11 * d22 - d12**2) > 1e-20, d11 * d22 - d12**2, 1.0)
    b1 = (d22 * dp1 - d12 * dp2) / den
    b2 = (d11 * dp2 - d12 * dp1) / den
    bary = np.stack([1 - b1 - b2, b1, b2], 1)
    if colors is not None:
        rgb = (np.asarray(colors, dtype=np.float64)[f[fi]] * bary[:, :, None]).sum(1)
    elif color_fn is not None:
        base = v if color_points is None else np.asarray(color_points, dtype=np.float64)
        rgb = color_fn((base[f[fi]] * bary[:, :, None]).sum(1))
    else:
        rgb = np.full((n, 3), 0.6)
    normal = np.cross(e1, e2)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-20)
    t1 = e1 / np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-20)
    t2 = np.cross(normal, t1)
    R = np.stack([t1, t2, normal], axis=2)  # columns: local x, y, z (normal)
    spacing = float(np.sqrt(face_areas(v, f).sum() / n))
    s = spacing * scale_factor
    log_scales = np.log(np.array([s, s, s * 0.08]))[None].repeat(n, 0)
    return Gaussians(
        means=torch.as_tensor(pts, dtype=torch.float32),
        quats=matrix_to_quat(torch.as_tensor(R, dtype=torch.float32)),
        log_scales=torch.as_tensor(log_scales, dtype=torch.float32),
        opacity_logits=torch.full((n,), float(np.log(opacity / (1 - opacity)))),
        rgb=torch.as_tensor(np.clip(rgb, 0, 1), dtype=torch.float32),
    )
