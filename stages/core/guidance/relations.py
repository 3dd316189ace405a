"""L_relation: differentiable geometric terms for the interaction relations parsed from P_holistic.

Pure functions of tensors (no body model, no renderer), so the optimizer only has to gather the
points.  Frames: any right-handed world frame in metres (the input camera frame in tehor); ``up``
is the gravity-up unit vector in that frame (OpenCV camera, upright: ``(0, -1, 0)``).

The body frame (:func:`body_frame`) is camera-independent: rows ``left, up, forward`` of the
person (``forward = left x up``), origin at the pelvis.  The object is an oriented box
(:class:`ObjectBox`: centre (3,), half extents (3,), rotation (3,3) whose columns are the box axes
in world) — :func:`object_box` builds it from the canonical mesh bounds and the pose (R, t, s).

Every term returns a scalar tensor >= 0, 0 when the relation holds; direction terms are
``relu(cos(tol) - cos)`` in [0, 2) with a dead zone of ``ANGLE_TOL_DEG`` (a pointing arm within 10
degrees of the object satisfies the text: fingers bend, and a satisfied relation must not keep pushing;
a gaze: ``LOOK_TOL_DEG``, 15, as the eyes turn in the head), distance terms in m^2.
:func:`relation_loss` dispatches a parsed relation (a caption.json ``relations`` entry) to its term;
:func:`total_relation_loss` sums ``weight * confidence * term``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
import torch.nn.functional as F

from stages.core.body.vocabulary import PARTS

Tensor = torch.Tensor
EPS = 1e-8


# ----------------------------------------------------------------------------- geometry helpers
@dataclass
class ObjectBox:
    """Oriented box: ``center`` (3,), ``half`` (3,) half extents, ``rotation`` (3,3) (columns = box axes)."""

    center: Tensor
    half: Tensor
    rotation: Tensor = field(default_factory=lambda: torch.eye(3))

    def top_height(self, up: Tensor) -> Tensor:
        """Height of the box's highest point along ``up`` (3,) -> scalar."""
        reach = (self.rotation.T @ up).abs() @ self.half  # support function of the box along up
        return self.center @ up + reach

    def bottom_height(self, up: Tensor) -> Tensor:
        reach = (self.rotation.T @ up).abs() @ self.half
        return self.center @ up - reach

    def footprint_radius(self, up: Tensor) -> Tensor:
        """Radius of the box's horizontal cross-section's inscribed circle (the smaller extent across ``up``)."""
        axes_up = (self.rotation.T @ up).abs()  # (3,) how vertical each box axis is
        horizontal = self.half * (1.0 - axes_up).clamp(min=0.0)
        top2 = torch.topk(horizontal, 2).values
        return top2.min()


def object_box(canon_min: Tensor, canon_max: Tensor, R: Tensor, t: Tensor, s: Tensor | float) -> ObjectBox:
    """World box of a canonical mesh with bounds ``canon_min/max`` (3,) under ``x = s R x_c + t``."""
    c0 = 0.5 * (canon_min + canon_max)
    return ObjectBox(center=s * (R @ c0) + t, half=0.5 * s * (canon_max - canon_min), rotation=R)


def safe_norm(x: Tensor, dim: int = -1) -> Tensor:
    """Euclidean norm with a finite gradient at 0 (``sqrt(|x|^2 + eps^2) - eps``)."""
    return torch.sqrt((x * x).sum(dim) + EPS**2) - EPS


def box_sdf(points: Tensor, box: ObjectBox) -> Tensor:
    """Signed distance (N,) of ``points`` (N,3) to the box: < 0 inside (exact box SDF).

    ``|max(q, 0)| + min(max_i q_i, 0)`` with ``q = |local| - half``; reference: the mesh signed
    distance of trimesh in tests/test_relations.py.
    """
    local = (points - box.center) @ box.rotation  # (N,3) coordinates along the box axes
    q = local.abs() - box.half
    return safe_norm(q.clamp(min=0.0)) + q.max(dim=-1).values.clamp(max=0.0)


def body_frame(pelvis: Tensor, left_hip: Tensor, right_hip: Tensor, neck: Tensor) -> tuple[Tensor, Tensor]:
    """(origin (3,), R (3,3) with rows left, up, forward) of the person; ``forward = left x up``."""
    up = F.normalize(neck - pelvis, dim=0, eps=EPS)
    left = left_hip - right_hip
    left = F.normalize(left - (left @ up) * up, dim=0, eps=EPS)
    forward = torch.linalg.cross(left, up)
    return pelvis, torch.stack([left, up, forward])


def _band(d: Tensor, lo: float, hi: float) -> Tensor:
    """Squared distance of ``d`` to the interval [lo, hi] (0 inside)."""
    return F.relu(lo - d) ** 2 + F.relu(d - hi) ** 2


ALL_SPREAD = 0.1  # "all": weight of the other parts' excess over the best one


def _reduce(values: Tensor, mode: str) -> Tensor:
    """"any": the best subject part counts; "all": the best part plus ``ALL_SPREAD`` times the mean
    excess of the others, ``min + ALL_SPREAD (mean - min)``: 0 only when every part satisfies the
    relation, but when the parts disagree (one hand at the ball, the other 40 cm off) a mis-fitted
    limb is likelier than a misplaced object, and the far part's pull is damped."""
    if values.numel() == 1:
        return values.reshape(())
    best = values.min()
    if mode == "any":
        return best
    return best + ALL_SPREAD * (values.mean() - best)


ANGLE_TOL_DEG = 10.0  # direction terms are 0 within this angle
# the gaze's dead zone is wider: the eyes turn ~15 deg in the head without the head following, and the head's
# forward axis is fitted from 5 face keypoints (on the benchmark 5-7 deg off the GT's in the median, 10-13 deg
# on the look-at scene): at 10 deg that scene's ball was pushed 4-18 cm along its ray depending on which side of
# the cone a body fit happened to land (docs/departures.md "Relation prior: the gaze's tolerance")
LOOK_TOL_DEG = 15.0


def _direction_loss(origin: Tensor, axis: Tensor, target: Tensor, tol_deg: float = ANGLE_TOL_DEG) -> Tensor:
    """``relu(cos(tol) - cos(axis, target - origin))`` (in [0, 2)); 0 within ``tol_deg`` of the target."""
    cos = F.cosine_similarity(axis, target - origin, dim=-1, eps=EPS)
    return F.relu(math.cos(math.radians(tol_deg)) - cos)


# ----------------------------------------------------------------------------- per-relation terms
def looking_at_loss(head: Tensor, head_forward: Tensor, target: Tensor, tol_deg: float = LOOK_TOL_DEG) -> Tensor:
    """Head forward axis (3,) toward the object centre: 0 within ``tol_deg``, ~1 at 90 degrees, ~2 facing away."""
    return _direction_loss(head, head_forward, target, tol_deg)


def pointing_at_loss(shoulders: Tensor, fingertips: Tensor, target: Tensor, mode: str = "any") -> Tensor:
    """Shoulder -> index-tip direction toward the object: ``shoulders``/``fingertips`` (S,3), 1 - cos per side."""
    per_side = _direction_loss(shoulders, fingertips - shoulders, target.expand_as(shoulders))
    return _reduce(per_side, mode)


ROBUST_M = 0.15  # band violations of a body part much beyond this are more likely a mis-fitted limb than a wrong object


def robust(sq: Tensor, scale: float = ROBUST_M) -> Tensor:
    """Geman-McClure of a squared violation ``sq`` = v^2 (m^2): ``v^2 / (1 + v^2 / scale^2)``, ~v^2 for
    small v, at most ``scale^2``; its pull fades for v >> scale.  A keypoint fit can flip a limb's depth
    (the image cannot tell toward from away), leaving a hand decimetres from where the text puts it;
    a squared term would then drag the object after the wrong hand."""
    return sq / (1.0 + sq / scale**2)


def distance_band_loss(points: Tensor, box: ObjectBox, lo: float, hi: float, mode: str = "any") -> Tensor:
    """Surface distance of ``points`` (S,3) to the object kept in [lo, hi] metres (:func:`robust`
    squared violation per part, then ``mode``)."""
    return _reduce(robust(_band(box_sdf(points, box), lo, hi)), mode)


REACH_BAND = (0.0, 0.25)  # hand within 25 cm of the surface: reaching toward it (the synthetic scenes: 10-20 cm)
HOLD_BAND = (0.0, 0.03)  # touching
CATCH_BAND = (0.02, 0.30)  # about to catch: close but not necessarily touching
THROW_BAND = (0.0, 0.45)
KICK_BAND = (0.0, 0.05)
LEAN_BAND = (0.0, 0.04)


def reaching_loss(hands: Tensor, box: ObjectBox, mode: str = "any") -> Tensor:
    return distance_band_loss(hands, box, *REACH_BAND, mode=mode)


def holding_loss(hands: Tensor, box: ObjectBox, mode: str = "any") -> Tensor:
    return distance_band_loss(hands, box, *HOLD_BAND, mode=mode)


def carrying_loss(hands: Tensor, box: ObjectBox, pelvis: Tensor, up: Tensor, mode: str = "all") -> Tensor:
    """Holding, and the object off the ground: its centre no lower than 40 cm under the pelvis."""
    low = F.relu((pelvis @ up - 0.4) - box.center @ up) ** 2
    return holding_loss(hands, box, mode) + low


def catching_loss(hands: Tensor, box: ObjectBox, frame_R: Tensor, origin: Tensor, mode: str = "all") -> Tensor:
    """Hands near (not necessarily on) the object, and the object in front of the body."""
    ahead = frame_R[2] @ (box.center - origin)
    return distance_band_loss(hands, box, *CATCH_BAND, mode=mode) + F.relu(0.1 - ahead) ** 2


def throwing_loss(hands: Tensor, box: ObjectBox, frame_R: Tensor, origin: Tensor, mode: str = "any") -> Tensor:
    ahead = frame_R[2] @ (box.center - origin)
    return distance_band_loss(hands, box, *THROW_BAND, mode=mode) + F.relu(0.0 - ahead) ** 2


def kicking_loss(feet: Tensor, box: ObjectBox, mode: str = "any") -> Tensor:
    return distance_band_loss(feet, box, *KICK_BAND, mode=mode)


def _over_top(points: Tensor, box: ObjectBox, up: Tensor, lo: float, hi: float) -> Tensor:
    """Points (S,3) at height [lo, hi] above the box top and within its footprint (per point)."""
    h = points @ up - box.top_height(up)
    horizontal = (points - box.center) - ((points - box.center) @ up)[:, None] * up
    spread = safe_norm(horizontal)
    return _band(h, lo, hi) + F.relu(spread - box.footprint_radius(up)) ** 2


SEAT_RADIUS = 0.15  # object points this close (horizontally) to the pelvis make up the seat under it
SEAT_RELATIONS = ("sitting on", "riding")  # the relations that read RelationGeometry.object_points


def seat_height(pelvis: Tensor, points: Tensor, up: Tensor, radius: float = SEAT_RADIUS) -> Tensor | None:
    """Height (along ``up``) of the highest object point (P,3) within ``radius`` horizontally of the
    pelvis (3,), or None when no point is that close: the surface the hips rest on, which for a
    chair is the seat, not its bounding box's top (the backrest)."""
    rel = points - pelvis
    h = rel @ up
    horizontal = safe_norm(rel - h[:, None] * up)
    near = horizontal < radius
    if not bool(near.any()):
        return None
    return (points[near] @ up).max()


def sitting_on_loss(pelvis: Tensor, box: ObjectBox, up: Tensor, points: Tensor | None = None) -> Tensor:
    """Pelvis joint 0-20 cm above the surface under it and over the object (hips on it).

    With object ``points`` (P,3) the surface is :func:`seat_height`'s (a pelvis beside the object is
    pulled over it by its horizontal distance beyond ``SEAT_RADIUS``); without, the box's top."""
    if points is not None and len(points):
        seat = seat_height(pelvis, points, up)
        if seat is not None:
            return _band(pelvis @ up - seat, 0.0, 0.20)
        rel = points - pelvis
        horizontal = safe_norm(rel - (rel @ up)[:, None] * up)
        return (horizontal.min() - SEAT_RADIUS) ** 2 + _band(pelvis @ up - (points @ up).max(), 0.0, 0.20)
    return _over_top(pelvis[None], box, up, 0.0, 0.20).sum()


def standing_on_loss(feet: Tensor, box: ObjectBox, up: Tensor, mode: str = "all") -> Tensor:
    """Feet (S,3) 0-10 cm above the top surface and over the footprint."""
    return _reduce(_over_top(feet, box, up, 0.0, 0.10), mode)


def lying_on_loss(pelvis: Tensor, neck: Tensor, box: ObjectBox, up: Tensor) -> Tensor:
    """Torso horizontal (pelvis->neck perpendicular to up) with pelvis and chest 0-25 cm above the top."""
    torso = F.normalize(neck - pelvis, dim=0, eps=EPS)
    chest = 0.5 * (pelvis + neck)
    return (torso @ up) ** 2 + _over_top(torch.stack([pelvis, chest]), box, up, 0.0, 0.25).mean()


def leaning_on_loss(points: Tensor, box: ObjectBox, mode: str = "any") -> Tensor:
    """The leaning part(s) (S,3) touching the object."""
    return distance_band_loss(points, box, *LEAN_BAND, mode=mode)


def riding_loss(pelvis: Tensor, knees: Tensor, box: ObjectBox, up: Tensor, points: Tensor | None = None) -> Tensor:
    """Sitting on it, knees (2,3) within 20 cm of its surface (astride)."""
    return sitting_on_loss(pelvis, box, up, points) + distance_band_loss(knees, box, 0.0, 0.20, mode="all")


def spatial_loss(relation: str, origin: Tensor, frame_R: Tensor, box: ObjectBox, inverse: bool = False,
                 margin: float = 0.1, near: float = 1.0) -> Tensor:
    """Person ``relation`` object in the body frame (``inverse``: object ``relation`` person).

    next to: the object mostly sideways (|lateral| >= |forward|) and within ``near`` metres;
    in front of / behind: the object behind / in front of the body by ``margin`` plus its extent;
    above / below: the body's pelvis above / under the object's top / bottom.
    """
    offset = frame_R @ (box.center - origin)  # (3,) object centre in (left, up, forward)
    size = torch.linalg.vector_norm(box.half)
    if relation == "next to":
        horizontal = safe_norm(offset[[0, 2]])
        return F.relu(offset[2].abs() - offset[0].abs()) ** 2 + F.relu(horizontal - near - size) ** 2
    if relation in ("in front of", "behind"):
        person_in_front = (relation == "in front of") != inverse  # object is behind the person
        ahead = offset[2]
        return F.relu(ahead + margin) ** 2 if person_in_front else F.relu(margin - ahead) ** 2
    if relation in ("above", "below"):
        up = frame_R[1]
        person_above = (relation == "above") != inverse
        if person_above:
            return F.relu(box.top_height(up) + margin - origin @ up) ** 2
        return F.relu(origin @ up - box.bottom_height(up) + margin) ** 2
    raise ValueError(f"not a spatial relation: {relation!r}")


# ----------------------------------------------------------------------------- dispatch
@dataclass
class RelationGeometry:
    """What the terms need, gathered by the optimizer (world frame, metres).

    ``joints``: name -> (3,) for head, neck, pelvis, left_hip, right_hip, left_shoulder,
    right_shoulder, left_hand, right_hand, left_index_tip, right_index_tip, left_foot, right_foot,
    left_knee, right_knee.  ``head_forward`` (3,) the head's facing direction.  ``up`` (3,) gravity
    up.  ``part_points``: optional vocabulary part -> (P,3) surface points (mean used) for subjects
    that have no joint (back, chest, forearms); ``part_source``: or a function giving them on demand.
    """

    joints: dict[str, Tensor]
    head_forward: Tensor
    box: ObjectBox
    up: Tensor
    part_points: dict[str, Tensor] = field(default_factory=dict)
    part_source: Callable[[str], Tensor] | None = None  # vocabulary part -> (P,3), called on demand
    object_points: Tensor | None = None

    def frame(self) -> tuple[Tensor, Tensor]:
        j = self.joints
        return body_frame(j["pelvis"], j["left_hip"], j["right_hip"], j["neck"])

    def part(self, name: str) -> Tensor:
        """A (3,) point for a vocabulary part name ("right hand", "back", ...)."""
        if name not in self.part_points and self.part_source is not None and name in SURFACE_PARTS:
            self.part_points[name] = self.part_source(name)
        if name in self.part_points:
            return self.part_points[name].reshape(-1, 3).mean(0)
        key = name.replace(" ", "_")
        if key in self.joints:
            return self.joints[key]
        fallback = {"hips": "pelvis", "back": "neck", "chest": "neck"}
        if name in fallback:
            j = self.joints
            return 0.5 * (j["pelvis"] + j["neck"]) if name in ("back", "chest") else j["pelvis"]
        side = name.split(" ")[0]
        if name.endswith(("forearm", "upper arm")) and f"{side}_hand" in self.joints:
            return 0.5 * (self.joints[f"{side}_hand"] + self.joints[f"{side}_shoulder"])
        if name.endswith(("thigh", "lower leg")) and f"{side}_knee" in self.joints:
            return self.joints[f"{side}_knee"]
        raise KeyError(f"relation geometry has no point for {name!r}")

    def parts(self, names: list[str]) -> Tensor:
        return torch.stack([self.part(n) for n in names])

    def touch_points(self, names: list[str], box: ObjectBox) -> Tensor:
        """(S,3): per part, its surface point nearest the object when surface points are known
        (a shoulder carrying a box touches it with its skin, not its joint), else :meth:`part`."""
        out = []
        for n in names:
            pts = self.part_points.get(n)
            if pts is None and self.part_source is not None and n in SURFACE_PARTS:
                pts = self.part_points[n] = self.part_source(n)
            if pts is None or n.endswith(("hand", "foot")):
                out.append(self.part(n))
            else:
                pts = pts.reshape(-1, 3)
                out.append(pts[box_sdf(pts, box).argmin()])
        return torch.stack(out)


def relation_loss(relation: dict, geom: RelationGeometry) -> Tensor:
    """The term for one parsed relation (a caption.json ``relations`` entry: relation, subject, mode, inverse)."""
    name = relation["relation"]
    subject = list(relation.get("subject") or [])
    mode = relation.get("mode", "all")
    j, box, up = geom.joints, geom.box, geom.up
    if name == "looking at":
        return looking_at_loss(j["head"], geom.head_forward, box.center)
    if name == "pointing at":
        sides = [s.split(" ")[0] for s in subject if s.endswith("hand")] or ["left", "right"]
        shoulders = torch.stack([j[f"{s}_shoulder"] for s in sides])
        tips = torch.stack([j.get(f"{s}_index_tip", j[f"{s}_hand"]) for s in sides])
        return pointing_at_loss(shoulders, tips, box.center, mode)
    if name in ("reaching toward", "holding", "kicking", "leaning on", "standing on"):
        pts = geom.touch_points(subject, box) if name in ("holding", "leaning on", "kicking") else geom.parts(subject)
        if name == "reaching toward":
            return reaching_loss(pts, box, mode)
        if name == "holding":
            return holding_loss(pts, box, mode)
        if name == "kicking":
            return kicking_loss(pts, box, mode)
        if name == "leaning on":
            return leaning_on_loss(pts, box, mode)
        return standing_on_loss(pts, box, up, mode)
    if name in ("carrying", "catching", "throwing"):
        pts = geom.touch_points(subject, box) if name == "carrying" else geom.parts(subject)
        if name == "carrying":
            return carrying_loss(pts, box, j["pelvis"], up, mode)
        origin, R = geom.frame()
        if name == "catching":
            return catching_loss(pts, box, R, origin, mode)
        return throwing_loss(pts, box, R, origin, mode)
    if name == "sitting on":
        return sitting_on_loss(j["pelvis"], box, up, geom.object_points)
    if name == "lying on":
        return lying_on_loss(j["pelvis"], j["neck"], box, up)
    if name == "riding":
        return riding_loss(j["pelvis"], torch.stack([j["left_knee"], j["right_knee"]]), box, up, geom.object_points)
    if name in ("next to", "in front of", "behind", "above", "below"):
        origin, R = geom.frame()
        return spatial_loss(name, origin, R, box, inverse=bool(relation.get("inverse", False)))
    raise ValueError(f"unknown relation {name!r}")


def total_relation_loss(relations: list[dict], geom: RelationGeometry) -> tuple[Tensor, dict[str, Tensor]]:
    """``sum_r weight_r * confidence_r * L_r`` and the unweighted term per relation name (for logging)."""
    total = geom.up.new_zeros(())
    terms: dict[str, Tensor] = {}
    for rel in relations:
        term = relation_loss(rel, geom)
        terms[rel["relation"]] = term
        total = total + float(rel.get("weight", 1.0)) * float(rel.get("confidence", 1.0)) * term
    return total, terms


# ----------------------------------------------------------------------------- from a posed body
JOINT_SOURCES = {  # RelationGeometry joint -> generic body joint name (hands/feet use part centroids)
    "head": "head", "neck": "neck", "pelvis": "pelvis", "left_hip": "left_hip", "right_hip": "right_hip",
    "left_shoulder": "left_shoulder", "right_shoulder": "right_shoulder", "left_knee": "left_knee",
    "right_knee": "right_knee", "left_index_tip": "left_index_fingertip", "right_index_tip": "right_index_fingertip",
}
CENTROID_PARTS = {"left_hand": "left hand", "right_hand": "right hand", "left_foot": "left foot",
                  "right_foot": "right foot"}
SURFACE_PARTS = tuple(p for p in PARTS if not p.endswith(("hand", "foot")))  # touched with their skin
BODY_FRONT = (0.0, 0.0, -1.0)  # the person's front in the canonical body frame (docs/CONTRACTS.md, Body)


def relation_geometry(body, out, box: ObjectBox, up: Tensor | None = None,
                      object_points: Tensor | None = None) -> RelationGeometry:
    """Gather a :class:`RelationGeometry` from a posed body (``stages.core.body`` model and its
    ``BodyOutput``), differentiable w.r.t. the body params through ``out``.

    Hands and feet are the centroids of their vocabulary parts (palm/sole centre, what touches);
    the head's forward axis is the head bone's rotation applied to the body-frame front (-z);
    ``up`` defaults to the upright OpenCV camera's (0, -1, 0).
    """
    joints = {k: out.joints[body.joint_index(src)] for k, src in JOINT_SOURCES.items()}
    for k, part in CENTROID_PARTS.items():
        joints[k] = out.vertices[body.part_vertices(part)].mean(0)
    head_R = out.bone_transforms[body.joint_index("head"), :3, :3]
    front = torch.tensor(BODY_FRONT, dtype=head_R.dtype, device=head_R.device)
    if up is None:
        up = torch.tensor((0.0, -1.0, 0.0), dtype=head_R.dtype, device=head_R.device)
    return RelationGeometry(joints=joints, head_forward=head_R @ front, box=box, up=up,
                            part_source=lambda part: out.vertices[body.part_vertices(part)],
                            object_points=object_points)
