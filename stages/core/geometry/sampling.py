"""Triangle meshes as plain arrays, loading, and seeded area-weighted surface sampling.

Every geometry function accepts a "mesh-like": a ``trimesh.Trimesh``, a ``(vertices, faces)``
pair (numpy or torch), or anything with ``.vertices`` and ``.faces``.  :func:`as_vf` turns it
into ``vertices (V, 3) float64`` and ``faces (F, 3) int64`` numpy arrays.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _to_numpy(a: Any) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a)


def is_mesh_like(obj: Any) -> bool:
    """True for a Trimesh / object with vertices+faces / (vertices, faces) pair."""
    if hasattr(obj, "vertices") and hasattr(obj, "faces"):
        return True
    return isinstance(obj, (tuple, list)) and len(obj) == 2 and np.ndim(_to_numpy(obj[1])) == 2


def as_vf(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (V, 3) float64, faces (F, 3) int64)`` of a mesh-like; raises ValueError on bad shapes."""
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        v, f = mesh.vertices, mesh.faces
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        v, f = mesh
    else:
        raise ValueError(f"expected a mesh (Trimesh or (vertices, faces)), got {type(mesh).__name__}")
    v = _to_numpy(v).astype(np.float64)
    f = _to_numpy(f).astype(np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"mesh vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"mesh faces must be (F, 3) triangles, got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("mesh faces index vertices out of range")
    return v, f


def load_mesh(path: Path | str):
    """Load any format trimesh reads as one ``trimesh.Trimesh`` (scenes are concatenated in world space).

    Raises ValueError (with the path) when the file is missing, unreadable or holds no triangles.
    Vertices are not merged or reordered, so per-vertex labels stay aligned with the file.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such mesh file")
    try:
        loaded = trimesh.load(path, process=False, maintain_order=True)
    except Exception as e:  # trimesh raises many types for bad files
        raise ValueError(f"{path}: could not read mesh ({type(e).__name__}: {e})") from e
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
        if not geoms:
            raise ValueError(f"{path}: the file holds no triangle mesh")
        loaded = trimesh.util.concatenate(geoms) if len(geoms) > 1 else geoms[0]
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"{path}: the file holds no triangle mesh (point clouds are not meshes)")
    return loaded


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(mesh: Any, n: int = 10000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly on the surface (area-weighted faces, uniform barycentrics), seeded.

    Returns ``points (n, 3) float64`` and ``face_index (n,) int64``.  The same mesh, ``n`` and
    ``seed`` always give the same points (numpy ``default_rng(seed)``).
    """
    v, f = as_vf(mesh)
    if len(f) == 0:
        raise ValueError("cannot sample a mesh with no faces")
    areas = face_areas(v, f)
    total = areas.sum()
    if not np.isfinite(total) or total <= 0:
        raise ValueError("cannot sample a mesh with zero surface area")
    rng = np.random.default_rng(seed)
    face_index = rng.choice(len(f), size=n, p=areas / total)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1.0 - s, s * (1.0 - r2), s * r2
    tri = v[f[face_index]]  # (n, 3, 3)
    points = w0[:, None] * tri[:, 0] + w1[:, None] * tri[:, 1] + w2[:, None] * tri[:, 2]
    return points, face_index.astype(np.int64)
