"""Put the object next to the posed body: touching a part without penetrating, or at a clearance.

Everything here is in the body frame of a body posed with zero global orientation and zero
translation (x = the person's left, y = down, front = -z; the floor is the plane y = floor_y,
the lowest body point).  The object mesh comes in its object frame (``stages.synth.meshes``:
z up, front -y); :data:`OBJECT_TO_BODY` turns that into the body frame.

The signed distance of body vertices to the object (positive outside) is
``point_cloud_utils.signed_distance_to_mesh``; each placement mode solves a 1-D problem for it by
bisection (how far along a direction, how wide, how big), so the result touches within ``gap``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from stages.synth.posing import rotvec_to_matrix
from stages.synth.recipes import Placement

# object frame (z up, front -y) -> body frame (y down, front -z)
OBJECT_TO_BODY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class PlacementFailed(RuntimeError):
    """No placement satisfies the recipe (e.g. the object cannot avoid the body)."""


@dataclass
class PlacedObject:
    """The object in the body frame: ``mesh`` (trimesh) plus the rigid map from the object frame,
    ``x_body = R @ x_obj + t`` (scale 1: the object frame is already in metres)."""

    mesh: trimesh.Trimesh
    R: np.ndarray
    t: np.ndarray
    min_distance: float  # min signed distance of the body vertices to the object (m)


def signed_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """(N,) signed distance of points (N, 3) to a mesh whose parts are closed (negative inside)."""
    import point_cloud_utils as pcu

    d, _, _ = pcu.signed_distance_to_mesh(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        np.ascontiguousarray(mesh.faces, dtype=np.int64),
    )
    return np.asarray(d)


def _posed(obj_mesh: trimesh.Trimesh, R: np.ndarray, t: np.ndarray) -> trimesh.Trimesh:
    m = obj_mesh.copy()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    m.apply_transform(T)
    return m


def _bisect(f, lo: float, hi: float, target: float, iters: int = 40) -> float:
    """Smallest x in [lo, hi] with f(x) >= target, for f non-decreasing; f(hi) must reach target."""
    if f(hi) < target:
        raise PlacementFailed(f"cannot reach a clearance of {target:.3f} m (got {f(hi):.3f})")
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if f(mid) >= target:
            hi = mid
        else:
            lo = mid
    return hi


def place_object(
    obj_mesh: trimesh.Trimesh,
    body_vertices: np.ndarray,
    part_vertices: dict[str, np.ndarray],
    placement: Placement,
) -> tuple[PlacedObject, trimesh.Trimesh]:
    """Place ``obj_mesh`` (object frame) next to the body.

    body_vertices (V, 3) body frame; part_vertices maps part names to (V_p,) vertex ids.
    Returns (the placement, the object mesh actually used in the object frame — ``between_hands``,
    ``seat`` and ``under`` resize it to fit the body).
    """
    bv = np.asarray(body_vertices, dtype=np.float64)
    floor_y = float(bv[:, 1].max())
    R = OBJECT_TO_BODY @ rotvec_to_matrix(np.radians(placement.tilt_deg))
    mode = placement.mode
    pts = [bv[np.asarray(part_vertices[p])] for p in placement.parts] if placement.parts else [bv]
    anchor = np.concatenate(pts).mean(axis=0)

    def centred(mesh):  # object-frame offset of the bbox centre
        lo, hi = mesh.bounds
        return (lo + hi) / 2

    def dist_at(mesh, t):
        return float(signed_distance(bv, _posed(mesh, R, t)).min())

    if mode == "touch":
        d = np.asarray(placement.direction, dtype=np.float64)
        d /= np.linalg.norm(d)
        c0 = centred(obj_mesh)

        def f(lam):
            return dist_at(obj_mesh, anchor + lam * d - R @ c0)

        lam = _bisect(f, 0.0, 1.5, placement.gap)
        t = anchor + lam * d - R @ c0
        mesh = obj_mesh
    elif mode == "between_hands":
        left, right = pts[0].mean(axis=0), pts[1].mean(axis=0)
        mid = (left + right) / 2
        across = left - right
        across[1] = 0.0  # keep the box level
        across /= np.linalg.norm(across)
        # box rotated so that its x axis runs from the right palm to the left one
        yaw = np.arctan2(-across[2], across[0])
        R = rotvec_to_matrix([0.0, yaw, 0.0]) @ OBJECT_TO_BODY
        base = obj_mesh.extents

        def box(width):
            m = trimesh.creation.box(extents=[width, base[1], base[2]])
            m.apply_translation([0, 0, base[2] / 2])
            return m

        def f(shrink):  # shrink the box from the palm distance until it clears both hands
            m = box(max(float(np.linalg.norm(left - right)) - shrink, 0.02))
            return dist_at(m, mid - R @ centred(m))

        shrink = _bisect(f, 0.0, float(np.linalg.norm(left - right)), placement.gap)
        mesh = box(max(float(np.linalg.norm(left - right)) - shrink, 0.02))
        t = mid - R @ centred(mesh)
    elif mode == "seat":
        hips = pts[0]
        butt_y = float(hips[:, 1].max())  # lowest hips point (y down)
        seat_ratio = 0.47
        w, dpt, _ = obj_mesh.extents
        from stages.synth.meshes import chair

        def chair_for(seat_top_y):
            return chair((w, dpt, (floor_y - seat_top_y) / seat_ratio))

        # seat under the buttocks, backrest behind them (object +y -> body +z)
        xz = np.array([anchor[0], 0.0, float(hips[:, 2].mean()) + 0.05])

        def place(drop):
            m = chair_for(butt_y + drop)
            return m, xz + np.array([0.0, floor_y, 0.0])  # object origin (floor) at the floor

        def f(drop):
            m, t_ = place(drop)
            return dist_at(m, t_)

        drop = _bisect(f, -0.05, 0.3, placement.gap)
        mesh, t = place(drop)
    elif mode == "under":
        foot = pts[0]
        sole_y = float(foot[:, 1].max())
        cx, cz = float(foot[:, 0].mean()), float(foot[:, 2].mean())

        def ball(r):
            m = trimesh.creation.icosphere(subdivisions=3, radius=r)
            m.apply_translation([0, 0, r])
            return m

        def f(shrink):
            r = max((floor_y - sole_y) / 2 - shrink, 0.03)
            return dist_at(ball(r), np.array([cx, floor_y, cz]))

        shrink = _bisect(f, -0.02, (floor_y - sole_y) / 2, placement.gap)
        r = max((floor_y - sole_y) / 2 - shrink, 0.03)
        mesh, t = ball(r), np.array([cx, floor_y, cz])
    elif mode == "free":
        c0 = centred(obj_mesh)
        target = anchor + np.asarray(placement.offset, dtype=np.float64)
        t = target - R @ c0
        if placement.on_floor:
            lowest = float((obj_mesh.vertices @ R.T)[:, 1].max())
            t[1] = floor_y - lowest
        away = t + R @ c0 - anchor
        away[1] = 0.0 if placement.on_floor else away[1]
        if np.linalg.norm(away) < 1e-6:  # no offset given: move it out to the person's left
            away = np.array([1.0, 0.0, 0.0])
        away /= np.linalg.norm(away)
        lam = _bisect(lambda s: dist_at(obj_mesh, t + s * away), 0.0, 2.0, placement.clearance)
        t = t + lam * away
        mesh = obj_mesh
    else:
        raise ValueError(f"unknown placement mode {mode!r}")
    return PlacedObject(mesh=_posed(mesh, R, t), R=R, t=t, min_distance=dist_at(mesh, t)), mesh
