"""Object meshes of the synthetic scenes: primitives and simple composites, built with trimesh.

Every mesh is built in an *object frame*: metres, +z up, the object standing on z = 0 (its lowest
point), centred on the z axis; "front" is -y.  Composite shapes (chair, table, bottle) are
concatenations of closed parts, so each part is watertight and the generalized winding number of
the whole (the sum over parts) tells inside from outside, as the evaluation's collision metric needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

KINDS = ("box", "cylinder", "sphere", "chair", "table", "bottle")


@dataclass(frozen=True)
class ObjectSpec:
    """What object to build: ``kind`` in :data:`KINDS`, overall ``size`` (x, y, z) in metres."""

    kind: str
    size: tuple[float, float, float]


def _box(extents, center) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    return m


def _cylinder(radius: float, height: float, z0: float, sections: int = 32) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_translation([0.0, 0.0, z0 + height / 2])
    return m


def chair(size) -> trimesh.Trimesh:
    """Seat, four legs and a backrest (at +y, i.e. behind someone sitting facing -y)."""
    w, d, h = size
    seat_h = 0.47 * h
    t = 0.05 * h  # seat thickness
    leg = 0.08 * min(w, d)
    parts = [_box([w, d, t], [0, 0, seat_h - t / 2])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (w - leg) / 2, sy * (d - leg) / 2
            parts.append(_box([leg, leg, seat_h - t], [cx, cy, (seat_h - t) / 2]))
    back_h = h - seat_h
    parts.append(_box([w, 0.1 * d, back_h], [0, (d - 0.1 * d) / 2, seat_h + back_h / 2]))
    return trimesh.util.concatenate(parts)


def table(size) -> trimesh.Trimesh:
    """A top and four legs."""
    w, d, h = size
    t = 0.06 * h
    leg = 0.07 * min(w, d)
    parts = [_box([w, d, t], [0, 0, h - t / 2])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box([leg, leg, h - t], [sx * (w - leg) / 2, sy * (d - leg) / 2, (h - t) / 2]))
    return trimesh.util.concatenate(parts)


def bottle(size) -> trimesh.Trimesh:
    """A closed surface of revolution: body, shoulder, neck, cap (radius from the x size)."""
    r = size[0] / 2
    h = size[2]
    rn = 0.38 * r  # neck radius
    profile = np.array(
        [
            [0.0, 0.0], [r * 0.92, 0.0], [r, 0.04 * h], [r, 0.58 * h], [r * 0.8, 0.68 * h],
            [rn, 0.76 * h], [rn, 0.9 * h], [rn * 1.15, 0.91 * h], [rn * 1.15, h], [0.0, h],
        ]
    )
    m = trimesh.creation.revolve(profile, sections=32)
    m.merge_vertices()
    m.fix_normals()
    return m


def build(spec: ObjectSpec) -> trimesh.Trimesh:
    """The object mesh in its object frame (see module docstring)."""
    sx, sy, sz = (float(v) for v in spec.size)
    if spec.kind == "box":
        m = _box([sx, sy, sz], [0, 0, sz / 2])
    elif spec.kind == "cylinder":
        m = _cylinder(radius=sx / 2, height=sz, z0=0.0)
    elif spec.kind == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=sx / 2)
        m.apply_translation([0, 0, sx / 2])
    elif spec.kind == "chair":
        m = chair((sx, sy, sz))
    elif spec.kind == "table":
        m = table((sx, sy, sz))
    elif spec.kind == "bottle":
        m = bottle((sx, sy, sz))
    else:
        raise ValueError(f"unknown object kind {spec.kind!r}; choose one of {', '.join(KINDS)}")
    return m


def canonicalize(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, np.ndarray, float]:
    """Centre at the bounding-box centre and scale to unit bounding-box diagonal.

    Returns (canonical mesh, centre (3,), scale s) with ``x = s * x_canon + centre``.
    """
    lo, hi = mesh.bounds
    center = (lo + hi) / 2
    s = float(np.linalg.norm(hi - lo))
    canon = mesh.copy()
    canon.apply_translation(-center)
    canon.apply_scale(1.0 / s)
    return canon, center, s


def is_closed_parts(mesh: trimesh.Trimesh) -> bool:
    """True when every connected part is watertight (what winding-number inside tests need)."""
    return all(p.is_watertight for p in mesh.split(only_watertight=False))
