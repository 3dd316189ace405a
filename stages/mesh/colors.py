"""Vertex colours from the nearest Gaussians, and reading posed Gaussians (centres, colours, opacity)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class GaussianPoints:
    """What to-mesh and evaluate need from a Gaussians PLY: means (N,3), rgb (N,3) in [0,1], opacity (N,) in [0,1]."""

    means: np.ndarray
    rgb: np.ndarray
    opacity: np.ndarray


def read_gaussian_points(path: Path) -> GaussianPoints:
    """Read a standard 3DGS PLY through ``stages.core.ply.read_ply``.  Raises ValueError naming the file."""
    from stages.core.ply import read_ply

    try:
        g = read_ply(Path(path))
    except ValueError:
        raise
    except Exception as e:  # a truncated or foreign PLY
        raise ValueError(f"{path}: cannot read Gaussians PLY ({type(e).__name__}: {e})") from None
    g = g[0] if isinstance(g, tuple) else g
    means = g.means.detach().cpu().double().numpy()
    if len(means) == 0:
        raise ValueError(f"{path}: the PLY holds no Gaussians")
    rgb = np.clip(g.rgb.detach().cpu().double().numpy(), 0.0, 1.0)
    opacity = 1.0 / (1.0 + np.exp(-g.opacity_logits.detach().cpu().double().numpy()))
    return GaussianPoints(means, rgb, opacity)


def colors_from_gaussians(vertices: np.ndarray, g: GaussianPoints, k: int = 4) -> np.ndarray:
    """(V, 3) colours in [0,1]: opacity- and inverse-distance-weighted mean of the k nearest Gaussians."""
    from scipy.spatial import cKDTree

    k = min(k, len(g.means))
    d, idx = cKDTree(g.means).query(np.asarray(vertices, np.float64), k=k)
    if k == 1:
        d, idx = d[:, None], idx[:, None]
    w = g.opacity[idx] / np.maximum(d, 1e-4)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    return np.clip((w[..., None] * g.rgb[idx]).sum(axis=1), 0.0, 1.0)
