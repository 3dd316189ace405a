"""The contact-consistency shift of paper section 3.4, as a smooth mesh deformation.

1. Contact regions: human Gaussians within ``thresh`` (5 cm) of an object Gaussian, and object
   Gaussians within ``thresh`` of a human Gaussian.
2. Their mesh vertices ("handles"): for each contact Gaussian its nearest mesh vertex, plus every
   vertex whose nearest Gaussian is a contact Gaussian.
3. Object handles move to their closest point on the human surface (gap -> 0, or rather to
   ``gap`` = 1 mm outside it along the face normal, so that a touching vertex is not a
   coin-flip "inside" for the winding-number collision test); the displacement
   is spread over the object by a harmonic (Laplace) interpolation on the welded vertex graph,
   multiplied by a Gaussian falloff ``exp(-(g / radius)^2)`` of the graph (geodesic-ish)
   distance ``g`` to the nearest handle.  Both factors are continuous on the mesh, so the
   object bends locally and never tears (seam duplicates are welded and move together).
4. Human handles then move (fraction ``human_shift``) to their closest point on the shifted
   object surface, spread the same way on the human mesh with ``human_radius``.

How far a handle moves (``target``): ``"zero"`` (the paper's words) moves it onto the other surface;
``"gaussians"`` (default) closes only the part of the mesh gap the Gaussians do not have: a handle
whose mesh gap is ``d`` and whose nearest Gaussian lies ``g`` from the other side's Gaussians moves
``max(0, 1 - g / d)`` of the way; a handle *inside* the other mesh (behind its closest face, and
winding number > 0.5) always moves all the way out — a penetration is closed whatever the Gaussians
say.  Where the Gaussians touch (``g = 0``) both agree; where Gaussians and meshes are equally far
apart (4 cm between a hand and a box is not contact) "zero" would glue them and drag the
neighbourhood along, which on the synthetic benchmark tripled the predicted contact area
(docs/departures.md, "Contact shift").

Handles whose required move exceeds ``max_shift`` are left out (the Gaussians disagree with the
mesh there; forcing them would distort the mesh); the others move at most ``thresh`` (the contact
distance): the harmonic field is bounded by its handle values and the falloff by 1, so no vertex
moves farther than ``thresh``.  Low-poly meshes should be refined first
(``stages.mesh.subdivide.subdivide_to_edge``) so that the handles are local surface points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.core.geometry.nearest import closest_on_mesh


@dataclass
class ShiftParams:
    thresh: float = 0.05  # Gaussian contact distance (m), the paper's 5 cm
    object_radius: float = 0.05  # falloff radius of the object displacement (m of graph distance)
    human_radius: float = 0.05  # falloff radius of the human displacement (m)
    human_shift: float = 1.0  # fraction of the remaining gap the human closes (0 = object only)
    max_shift: float = 0.15  # handles needing a larger move are ignored (m)
    gap: float = 0.001  # handles stop this far outside the other surface (along its face normal), so that
    # touching vertices are not counted as penetrating by a winding-number test (exactly-on-surface = w 0.5)
    target: str = "gaussians"  # "gaussians": close the mesh gap down to the Gaussians' gap; "zero": to ``gap``


@dataclass
class ShiftResult:
    """Shifted vertices (same order as the inputs) and what happened."""

    human_vertices: np.ndarray
    object_vertices: np.ndarray
    human_handles: np.ndarray  # (Hh,) vertex ids
    object_handles: np.ndarray  # (Ho,) vertex ids
    info: dict = field(default_factory=dict)


def _weld(vertices: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge coincident vertices.  -> (unique positions (U, 3), inverse (V,) into them)."""
    key = np.round(vertices / max(tol, 1e-12)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return vertices[first], inverse.reshape(-1)


def _graph(vertices: np.ndarray, faces: np.ndarray):
    """Symmetric sparse graph of mesh edges weighted by length (U, U) over welded vertices."""
    import scipy.sparse as sp

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = e[e[:, 0] != e[:, 1]]
    e = np.unique(np.sort(e, axis=1), axis=0)
    length = np.maximum(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1), 1e-9)
    n = len(vertices)
    A = sp.coo_matrix((np.r_[length, length], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    return A.tocsr()


def spread_displacement(vertices: np.ndarray, faces: np.ndarray, handles: np.ndarray, disp: np.ndarray,
                        radius: float) -> np.ndarray:
    """A smooth displacement field (V, 3) equal to ``disp`` (H, 3) at ``handles`` (H,), fading to 0.

    Harmonic interpolation (edge weights 1/length) of the handle displacements on the welded
    graph, times exp(-(g/radius)^2) with g the shortest-path distance to the nearest handle.
    Vertices in components without a handle do not move.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components, dijkstra
    from scipy.sparse.linalg import spsolve

    V = len(vertices)
    out = np.zeros((V, 3))
    if len(handles) == 0:
        return out
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0))) or 1.0
    uv, inv = _weld(vertices, 1e-7 * diag)
    U = len(uv)
    h_u = inv[handles]
    # average the displacement of handles that weld to the same vertex
    acc = np.zeros((U, 3))
    cnt = np.zeros(U)
    np.add.at(acc, h_u, disp)
    np.add.at(cnt, h_u, 1.0)
    is_h = cnt > 0
    d_h = acc[is_h] / cnt[is_h, None]
    A = _graph(uv, inv[faces])
    g = dijkstra(A, directed=False, indices=np.nonzero(is_h)[0], min_only=True)
    _, comp = connected_components(A, directed=False)
    reachable = np.isin(comp, np.unique(comp[is_h]))
    free = reachable & ~is_h
    field_u = np.zeros((U, 3))
    field_u[is_h] = d_h
    if free.any():
        W = A.copy()
        W.data = 1.0 / W.data
        L = sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W  # graph Laplacian
        L = L.tocsr()
        fi, hi = np.nonzero(free)[0], np.nonzero(is_h)[0]
        L_ff = L[fi][:, fi].tocsc()
        rhs = -(L[fi][:, hi] @ d_h)
        sol = spsolve(L_ff, rhs)
        field_u[fi] = sol.reshape(-1, 3)
    fall = np.where(np.isfinite(g), np.exp(-((g / max(radius, 1e-9)) ** 2)), 0.0)
    return (field_u * fall[:, None])[inv]


def _handles(verts: np.ndarray, gauss_tree, contact: np.ndarray, radius: float) -> np.ndarray:
    """Vertex ids corresponding to contact Gaussians (see module doc, step 2); the vertices owned
    through "nearest Gaussian" must also lie within ``radius`` of it.  ``gauss_tree``: cKDTree of the
    side's Gaussian centres."""
    from scipy.spatial import cKDTree

    if not contact.any():
        return np.zeros(0, np.int64)
    nearest_vertex = cKDTree(verts).query(gauss_tree.data[contact])[1]
    d, nearest_gauss = gauss_tree.query(verts)
    own = np.nonzero(contact[nearest_gauss] & (d < radius))[0]
    return np.unique(np.r_[nearest_vertex, own]).astype(np.int64)


def _targets(points: np.ndarray, verts: np.ndarray, faces: np.ndarray, gap: float, max_distance: float):
    """Closest surface points, pushed ``gap`` out along the face normal.  -> (targets (N,3), distances (N,),
    inside (N,) bool: inside the other mesh by winding number, as the collision metric counts it); distances
    above ``max_distance`` are only known to be above it."""
    from stages.core.geometry.winding import inside_mask

    hit = closest_on_mesh(points, (verts, faces), max_distance=max_distance)
    tri = verts[faces[hit.face]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    # behind the closest face: a cheap test, exact for closed meshes away from concave edges; confirmed by the
    # winding number (open surfaces have no inside), which is only paid for those few points
    inside = np.einsum("ij,ij->i", points - hit.point, n) < 0.0
    if inside.any():
        inside[inside] = inside_mask(points[inside], (verts, faces))
    return hit.point + gap * n, hit.distance, inside


def _cap(disp: np.ndarray, limit: float) -> np.ndarray:
    """Displacements (H,3) scaled down so that none is longer than ``limit``."""
    norm = np.linalg.norm(disp, axis=1, keepdims=True)
    return disp * np.minimum(1.0, limit / np.maximum(norm, 1e-30))


def gaussian_gap_fraction(vertices: np.ndarray, mesh_gap: np.ndarray, own_tree, own_gaps: np.ndarray) -> np.ndarray:
    """(H,) share of each handle's mesh gap to close: ``clip(1 - g / d, 0, 1)`` with ``d`` = ``mesh_gap``
    (H,) and ``g`` the gap (``own_gaps`` (N,), from :func:`gaussian_gaps`) of the handle's nearest own
    Gaussian (``own_tree``: cKDTree of the side's Gaussian centres)."""
    g = own_gaps[own_tree.query(vertices)[1]]
    return np.clip(1.0 - g / np.maximum(mesh_gap, 1e-9), 0.0, 1.0)


def _share(p: ShiftParams, vertices: np.ndarray, dist: np.ndarray, inside: np.ndarray, own_tree,
           own_gaps: np.ndarray) -> np.ndarray:
    """(H,) share of each handle's move to make: 1 for ``target="zero"`` and for handles inside the other mesh
    (a penetration is closed whatever the Gaussians say), else :func:`gaussian_gap_fraction`."""
    if p.target != "gaussians":
        return np.ones(len(vertices))
    return np.where(inside, 1.0, gaussian_gap_fraction(vertices, dist, own_tree, own_gaps))


def gaussian_gaps(human_means: np.ndarray, object_means: np.ndarray):
    """Each Gaussian's distance to the nearest Gaussian of the other side: (gaps_h (Nh,), gaps_o (No,),
    tree_h, tree_o) with the cKDTrees of both sides' centres (reused for the handles)."""
    from scipy.spatial import cKDTree

    tree_h, tree_o = cKDTree(human_means), cKDTree(object_means)
    return tree_o.query(human_means)[0], tree_h.query(object_means)[0], tree_h, tree_o


def contact_consistent_shift(human_v: np.ndarray, human_f: np.ndarray, object_v: np.ndarray, object_f: np.ndarray,
                             human_means: np.ndarray, object_means: np.ndarray,
                             p: ShiftParams | None = None) -> ShiftResult:
    """Apply the shift.  human_v (Vh,3), human_f (Fh,3), object_v (Vo,3), object_f (Fo,3) world metres;
    human_means (Nh,3), object_means (No,3): posed Gaussian centres (or any surface points)."""
    p = p or ShiftParams()
    if p.target not in ("gaussians", "zero"):
        raise ValueError(f"ShiftParams.target must be 'gaussians' or 'zero' (got {p.target!r})")
    human_means = np.asarray(human_means, np.float64)
    object_means = np.asarray(object_means, np.float64)
    human_v = np.asarray(human_v, np.float64)
    object_v = np.asarray(object_v, np.float64)
    gaps_h, gaps_o, tree_h, tree_o = gaussian_gaps(human_means, object_means)
    ch, co = gaps_h < p.thresh, gaps_o < p.thresh  # contact Gaussians (step 1)
    hh = _handles(human_v, tree_h, ch, p.thresh)
    oh = _handles(object_v, tree_o, co, p.thresh)
    info: dict = {"contact_gaussians_human": int(ch.sum()), "contact_gaussians_object": int(co.sum())}

    new_o = object_v.copy()
    if len(oh):
        target, dist, inside = _targets(object_v[oh], human_v, human_f, p.gap, p.max_shift)
        ok = dist <= p.max_shift
        info["object_handles_skipped"] = int((~ok).sum())
        oh = oh[ok]
        share = _share(p, object_v[oh], dist[ok], inside[ok], tree_o, gaps_o)
        disp = _cap(share[:, None] * (target[ok] - object_v[oh]), p.thresh)
        new_o = object_v + spread_displacement(object_v, object_f, oh, disp, p.object_radius)
        info["object_gap_before_m"] = float(dist[ok].mean()) if ok.any() else 0.0
    new_h = human_v.copy()
    if len(hh) and p.human_shift > 0:
        target, dist, inside = _targets(human_v[hh], new_o, object_f, p.gap, p.max_shift)
        ok = dist <= p.max_shift
        info["human_handles_skipped"] = int((~ok).sum())
        hh = hh[ok]
        share = _share(p, human_v[hh], dist[ok], inside[ok], tree_h, gaps_h)
        disp = _cap(p.human_shift * share[:, None] * (target[ok] - human_v[hh]), p.thresh)
        new_h = human_v + spread_displacement(human_v, human_f, hh, disp, p.human_radius)
        info["human_gap_before_m"] = float(dist[ok].mean()) if ok.any() else 0.0
    else:
        hh = hh[:0] if p.human_shift <= 0 else hh
    # residual gaps at the handles (= gap, up to the second pass moving the human under the object handles)
    if len(oh):
        info["object_handle_gap_after_m"] = float(closest_on_mesh(new_o[oh], (new_h, human_f)).distance.max())
    if len(hh):
        info["human_handle_gap_after_m"] = float(closest_on_mesh(new_h[hh], (new_o, object_f)).distance.max())
    info["object_handles"] = int(len(oh))
    info["human_handles"] = int(len(hh))
    info["object_max_move_m"] = float(np.linalg.norm(new_o - object_v, axis=1).max()) if len(object_v) else 0.0
    info["human_max_move_m"] = float(np.linalg.norm(new_h - human_v, axis=1).max()) if len(human_v) else 0.0
    return ShiftResult(new_h, new_o, hh, oh, info)
