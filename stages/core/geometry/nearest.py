"""Nearest-surface queries: points to a point cloud or to a triangle mesh.

Two ways to find the nearest element, compared in tests:

- ``method="brute"`` (reference): chunked all-pairs in torch, exact, O(P * F).
- ``method="kdtree"`` (fast, CPU default): scipy cKDTree candidates with a certified bound
  (a triangle whose centroid is farther than ``best + r_max`` cannot be closer, ``r_max`` being
  the largest centroid-to-corner radius), so the result is exact too.

The search runs without autograd; the distance is then recomputed differentiably from the
chosen element (nearest point, or the exact closest point on the chosen triangle), which gives
the same value and the correct (sub)gradient w.r.t. the query points and the surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stages.core.geometry.sampling import as_vf, is_mesh_like

# all-pairs budget per chunk for the brute-force searches (pairs, not bytes)
_BRUTE_PAIRS = 2_000_000


def _safe_div(num: torch.Tensor, den: torch.Tensor, eps: float = 1e-30) -> torch.Tensor:
    ok = den.abs() > eps
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def closest_point_on_triangles(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Exact closest point on triangle (a, b, c) to p, elementwise (Ericson, Real-Time Collision Detection 5.1.5).

    p, a, b, c: (..., 3) broadcastable.  Returns (..., 3).  Differentiable (no NaN gradients on
    degenerate triangles: divisions are guarded).
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    denom = va + vb + vc
    v_in, w_in = _safe_div(vb, denom), _safe_div(vc, denom)
    result = a + ab * v_in[..., None] + ac * w_in[..., None]  # interior (face region)

    shape = torch.broadcast_shapes(p.shape, a.shape, b.shape, c.shape)
    expand = lambda t: t.expand(shape)  # noqa: E731
    # Edge and vertex regions, applied from lowest to highest priority (Ericson's test order reversed).
    w_bc = _safe_div(d4 - d3, (d4 - d3) + (d5 - d6))
    in_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    result = torch.where(in_bc[..., None], b + (c - b) * w_bc[..., None], result)
    w_ac = _safe_div(d2, d2 - d6)
    in_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    result = torch.where(in_ac[..., None], a + ac * w_ac[..., None], result)
    in_c = (d6 >= 0) & (d5 <= d6)
    result = torch.where(in_c[..., None], expand(c), result)
    v_ab = _safe_div(d1, d1 - d3)
    in_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    result = torch.where(in_ab[..., None], a + ab * v_ab[..., None], result)
    in_b = (d3 >= 0) & (d4 <= d3)
    result = torch.where(in_b[..., None], expand(b), result)
    in_a = (d1 <= 0) & (d2 <= 0)
    result = torch.where(in_a[..., None], expand(a), result)
    return result


def closest_point_on_triangles_np(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Numpy twin of :func:`closest_point_on_triangles` for the no-grad search (same regions and
    order, component-wise arithmetic: several times faster on CPU).  (N, 3) each -> (N, 3)."""

    def dot(x, y):
        return x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1] + x[:, 2] * y[:, 2]

    def div(num, den):
        ok = np.abs(den) > 1e-30
        return np.where(ok, num / np.where(ok, den, 1.0), 0.0)

    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    out = a + ab * div(vb, denom)[:, None] + ac * div(vc, denom)[:, None]
    m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    out[m] = (b + (c - b) * div(d4 - d3, (d4 - d3) + (d5 - d6))[:, None])[m]
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    out[m] = (a + ac * div(d2, d2 - d6)[:, None])[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    out[m] = (a + ab * div(d1, d1 - d3)[:, None])[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    return out


@dataclass
class ClosestOnMesh:
    """Result of :func:`closest_on_mesh`: distance (P,), face index (P,), closest point (P, 3) (numpy float64)."""

    distance: np.ndarray
    face: np.ndarray
    point: np.ndarray


def _closest_on_faces(points: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of each points[i] on tris[i] (pairs, float64).  points (N,3), tris (N,3,3) -> (N,), (N,3)."""
    q = closest_point_on_triangles_np(points, tris[:, 0], tris[:, 1], tris[:, 2])
    return np.linalg.norm(points - q, axis=1), q


def _closest_brute(points: np.ndarray, v: np.ndarray, f: np.ndarray, device: str | torch.device = "cpu") -> np.ndarray:
    """Reference (and the CUDA path): index of the closest face for each point, all pairs, chunked.  -> (P,) int64."""
    tris = torch.from_numpy(v[f]).to(device)  # (F, 3, 3)
    best = np.empty(len(points), dtype=np.int64)
    step = max(1, _BRUTE_PAIRS // max(1, len(f)))
    with torch.no_grad():
        for s in range(0, len(points), step):
            p = torch.from_numpy(points[s : s + step]).to(device)[:, None, :]  # (c, 1, 3)
            q = closest_point_on_triangles(p, tris[None, :, 0], tris[None, :, 1], tris[None, :, 2])
            best[s : s + step] = ((p - q) ** 2).sum(-1).argmin(dim=1).cpu().numpy()
    return best


def _closest_kdtree(points: np.ndarray, v: np.ndarray, f: np.ndarray, k: int = 16,
                    max_distance: float | None = None) -> np.ndarray:
    """Fast exact search: k nearest centroids, then a certified ball query for uncertain points.  -> (P,) int64.

    With ``max_distance`` the result is exact only where the true distance is <= max_distance
    (elsewhere: some face farther than max_distance); far points then cost no ball query."""
    from scipy.spatial import cKDTree

    tris = v[f]  # (F, 3, 3)
    centroids = tris.mean(axis=1)
    radius = np.linalg.norm(tris - centroids[:, None], axis=2).max(axis=1) if len(f) else np.zeros(0)
    r_max = float(radius.max()) if len(f) else 0.0
    tree = cKDTree(centroids)
    k = min(k, len(f))
    dist_k, idx_k = tree.query(points, k=k)
    if k == 1:
        dist_k, idx_k = dist_k[:, None], idx_k[:, None]
    P = len(points)
    d, _ = _closest_on_faces(np.repeat(points, k, axis=0), tris[idx_k.reshape(-1)])
    d = d.reshape(P, k)
    arg = d.argmin(axis=1)
    best_face = idx_k[np.arange(P), arg]
    best_d = d[np.arange(P), arg]
    if k == len(f):
        return best_face
    reach = best_d if max_distance is None else np.minimum(best_d, max_distance)
    uncertain = np.nonzero(dist_k[:, -1] <= reach + r_max)[0]
    if len(uncertain) == 0:
        return best_face
    cand = tree.query_ball_point(points[uncertain], r=reach[uncertain] + r_max + 1e-12, return_sorted=False)
    counts = np.array([len(c) for c in cand], dtype=np.int64)
    flat = np.fromiter((j for c in cand for j in c), dtype=np.int64, count=int(counts.sum()))
    owner = np.repeat(np.arange(len(uncertain)), counts)
    # a face can only beat best_d if |p - centroid| - its own radius < best_d (the ball used the largest radius)
    keep = np.empty(len(flat), dtype=bool)
    for s in range(0, len(flat), _BRUTE_PAIRS):
        sl = slice(s, s + _BRUTE_PAIRS)
        who = uncertain[owner[sl]]
        keep[sl] = np.linalg.norm(points[who] - centroids[flat[sl]], axis=1) - radius[flat[sl]] <= best_d[who]
    flat, owner = flat[keep], owner[keep]
    counts = np.bincount(owner, minlength=len(uncertain)).astype(np.int64)
    dd = np.empty(len(flat))
    step = _BRUTE_PAIRS
    for s in range(0, len(flat), step):
        sl = slice(s, s + step)
        dd[sl], _ = _closest_on_faces(points[uncertain[owner[sl]]], tris[flat[sl]])
    order = np.lexsort((dd, owner))  # by owner, then by distance
    first = np.r_[0, np.cumsum(counts)[:-1]]
    has = np.nonzero(counts > 0)[0]
    ball_face, ball_d = flat[order[first[has]]], dd[order[first[has]]]
    better = ball_d < best_d[uncertain[has]]  # (always true without max_distance, up to ties)
    best_face[uncertain[has[better]]] = ball_face[better]
    return best_face


def closest_on_mesh(points: Any, mesh: Any, method: str = "kdtree", device: str | torch.device = "cpu",
                    max_distance: float | None = None) -> ClosestOnMesh:
    """Exact closest point on a triangle mesh for each query point (no gradients; numpy float64).

    points (P, 3); mesh: mesh-like.  ``method``: "kdtree" (fast on CPU) or "brute" (reference;
    runs its all-pairs search on ``device``, so it is the fast path on CUDA).  ``max_distance``
    (kdtree only): distances above it are only guaranteed to be above it (much faster for
    points far from a finely tessellated surface, e.g. for contact tests).
    """
    v, f = as_vf(mesh)
    pts = np.asarray(points.detach().cpu().numpy() if hasattr(points, "detach") else points, dtype=np.float64)
    pts = pts.reshape(-1, 3)
    if len(f) == 0:
        raise ValueError("closest_on_mesh: the mesh has no faces")
    if len(pts) == 0:
        return ClosestOnMesh(np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)))
    if method == "brute":
        face = _closest_brute(pts, v, f, device)
    elif method == "kdtree":
        face = _closest_kdtree(pts, v, f, max_distance=max_distance)
    else:
        raise ValueError(f"closest_on_mesh: unknown method {method!r} (kdtree | brute)")
    d, q = _closest_on_faces(pts, v[f[face]])
    return ClosestOnMesh(distance=d, face=face, point=q)


def nearest_index(points: np.ndarray, targets: np.ndarray, method: str = "kdtree",
                  device: str | torch.device = "cpu") -> np.ndarray:
    """Index of the nearest target point for each query point.  points (P,3), targets (Q,3) -> (P,) int64.

    ``method="brute"`` runs chunked ``torch.cdist`` on ``device`` (the CUDA path)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    if len(targets) == 0:
        raise ValueError("nearest_index: no target points")
    if method == "kdtree":
        from scipy.spatial import cKDTree

        return cKDTree(targets).query(points, k=1, workers=-1)[1].astype(np.int64)
    if method == "brute":
        t = torch.from_numpy(targets).to(device)
        out = np.empty(len(points), dtype=np.int64)
        step = max(1, _BRUTE_PAIRS // len(targets))
        with torch.no_grad():
            for s in range(0, len(points), step):
                chunk = torch.from_numpy(points[s : s + step]).to(device)
                out[s : s + step] = torch.cdist(chunk, t).argmin(dim=1).cpu().numpy()
        return out
    raise ValueError(f"nearest_index: unknown method {method!r} (kdtree | brute)")


def nearest_distance(points: torch.Tensor, surface: Any, method: str = "auto") -> torch.Tensor:
    """Distance from each point to the nearest surface point (exact; chunked; differentiable).

    points: (P, 3) tensor (any float dtype/device).  surface: a (Q, 3) tensor/array point cloud,
    or a mesh-like (Trimesh, or (vertices (V,3), faces (F,3)) with torch or numpy arrays) for the
    exact point-to-triangle distance.  Returns (P,) in points' dtype/device; gradients flow to
    ``points`` and to the surface tensors when they require grad.  ``method``: "auto" (kdtree on
    CPU, brute on CUDA), "kdtree" or "brute" (reference).  Memory stays bounded (chunks of ~2M
    pairs), so 40k x 10k fits anywhere.
    """
    if not isinstance(points, torch.Tensor):
        points = torch.as_tensor(np.asarray(points), dtype=torch.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"nearest_distance: points must be (P, 3), got {tuple(points.shape)}")
    if method == "auto":
        method = "brute" if points.device.type == "cuda" else "kdtree"
    query = points.detach().cpu().double().numpy()
    if is_mesh_like(surface) and not isinstance(surface, torch.Tensor):
        verts_t = surface[0] if isinstance(surface, (tuple, list)) else None
        hit = closest_on_mesh(query, surface, method=method, device=points.device)
        _, faces = as_vf(surface)
        if isinstance(verts_t, torch.Tensor) and verts_t.requires_grad:
            tri_idx = torch.as_tensor(faces[hit.face], device=verts_t.device)
            tri = verts_t[tri_idx].to(points.dtype).to(points.device)  # (P, 3, 3)
            q = closest_point_on_triangles(points, tri[:, 0], tri[:, 1], tri[:, 2])
        else:
            # the closest point's position is fixed; d|p - q|/dp is the same as for the moving closest point
            q = torch.as_tensor(hit.point, dtype=points.dtype, device=points.device)
        return (points - q).norm(dim=-1)
    targets = surface if isinstance(surface, torch.Tensor) else torch.as_tensor(np.asarray(surface))
    if targets.ndim != 2 or targets.shape[1] != 3:
        raise ValueError(f"nearest_distance: surface points must be (Q, 3), got {tuple(targets.shape)}")
    idx = nearest_index(query, targets.detach().cpu().double().numpy(), method=method, device=points.device)
    q = targets[torch.as_tensor(idx, device=targets.device)].to(device=points.device, dtype=points.dtype)
    return (points - q).norm(dim=-1)
