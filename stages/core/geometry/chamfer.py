"""Chamfer distance between surfaces, the paper's CD_human / CD_object (section 4.2).

Convention (named in every report): CD = mean_{a in A} min_{b in B} |a - b| + mean_{b in B}
min_{a in A} |b - a| — the SUM of the two directed MEAN nearest-neighbour Euclidean distances
(not squared, not halved), in centimetres.  A mesh is represented by ``n`` (default 10,000)
area-uniform surface samples drawn with numpy ``default_rng(seed)``; both meshes use the same
seed.  ``mode="points"`` (default) measures sample-to-sample distances; ``mode="surface"``
measures each side's samples to the other side's exact triangle surface.  A point cloud (e.g.
Gaussian centres, the paper's dagger rows) is used as given, all points.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from stages.core.geometry.nearest import closest_on_mesh, nearest_index
from stages.core.geometry.sampling import as_vf, is_mesh_like, sample_surface

CD_DEFINITION = (
    "CD = mean_a min_b |a-b| + mean_b min_a |b-a| (sum of the two directed mean Euclidean "
    "nearest-neighbour distances, not squared), in cm"
)


def directed_mean_distance(a: np.ndarray, b: Any, method: str = "kdtree") -> float:
    """mean over points of ``a`` (N, 3) of the distance to the nearest point of ``b``.

    ``b``: (M, 3) points, or a mesh-like (exact point-to-triangle distance).
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    if len(a) == 0:
        raise ValueError("directed_mean_distance: empty point set")
    if is_mesh_like(b):
        return float(closest_on_mesh(a, b, method=method).distance.mean())
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    idx = nearest_index(a, b, method=method)
    return float(np.linalg.norm(a - b[idx], axis=1).mean())


def _samples(x: Any, n: int, seed: int) -> np.ndarray:
    if is_mesh_like(x):
        return sample_surface(x, n=n, seed=seed)[0]
    pts = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    return pts.reshape(-1, 3)


def chamfer_report(a: Any, b: Any, n: int = 10000, seed: int = 0, mode: str = "points", method: str = "kdtree") -> dict:
    """Chamfer distance between ``a`` and ``b`` (mesh-likes or (N,3) point clouds) with its parts, in cm.

    Returns ``{"cd_cm", "a_to_b_cm", "b_to_a_cm", "n_a", "n_b", "mode", "seed", "definition"}``.
    ``mode="surface"`` needs meshes on the target side of each direction (point clouds fall back
    to points for that direction).
    """
    if mode not in ("points", "surface"):
        raise ValueError(f"chamfer: unknown mode {mode!r} (points | surface)")
    pa, pb = _samples(a, n, seed), _samples(b, n, seed)
    if mode == "surface":
        ab = directed_mean_distance(pa, as_vf(b) if is_mesh_like(b) else pb, method)
        ba = directed_mean_distance(pb, as_vf(a) if is_mesh_like(a) else pa, method)
    else:
        ab = directed_mean_distance(pa, pb, method)
        ba = directed_mean_distance(pb, pa, method)
    return {
        "cd_cm": 100.0 * (ab + ba),
        "a_to_b_cm": 100.0 * ab,
        "b_to_a_cm": 100.0 * ba,
        "n_a": int(len(pa)),
        "n_b": int(len(pb)),
        "mode": mode,
        "seed": seed,
        "definition": CD_DEFINITION,
    }


def chamfer_cm(a_mesh: Any, b_mesh: Any, n: int = 10000, seed: int = 0, mode: str = "points") -> float:
    """Chamfer distance in cm between two surfaces (see module doc for the exact convention)."""
    return chamfer_report(a_mesh, b_mesh, n=n, seed=seed, mode=mode)["cd_cm"]
