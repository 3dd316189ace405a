"""L_relation terms on synthetic poses: each relation's loss is lower when the pose satisfies it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stages.caption.relation_parser import RELATIONS, SPEC_BY_NAME
from stages.core.guidance.relations import (
    ANGLE_TOL_DEG,
    LOOK_TOL_DEG,
    ObjectBox,
    RelationGeometry,
    body_frame,
    box_sdf,
    catching_loss,
    holding_loss,
    kicking_loss,
    leaning_on_loss,
    looking_at_loss,
    lying_on_loss,
    object_box,
    pointing_at_loss,
    reaching_loss,
    relation_loss,
    riding_loss,
    sitting_on_loss,
    spatial_loss,
    standing_on_loss,
    total_relation_loss,
)

UP = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)  # OpenCV camera, upright


def T(*v):
    return torch.tensor(v, dtype=torch.float64)


def standing_joints(yaw_deg: float = 0.0, at=(0.0, 0.0, 3.0)) -> dict[str, torch.Tensor]:
    """A person standing at ``at`` (pelvis), facing the camera (-z) turned by ``yaw_deg`` about up."""
    local = {  # x: the person's left, y: down, z: backward (facing -z)
        "pelvis": (0, 0, 0), "neck": (0, -0.5, 0), "head": (0, -0.65, 0),
        "left_hip": (0.1, 0, 0), "right_hip": (-0.1, 0, 0),
        "left_shoulder": (0.2, -0.45, 0), "right_shoulder": (-0.2, -0.45, 0),
        "left_hand": (0.25, 0.05, 0), "right_hand": (-0.25, 0.05, 0),
        "left_index_tip": (0.25, 0.12, 0), "right_index_tip": (-0.25, 0.12, 0),
        "left_knee": (0.1, 0.45, 0), "right_knee": (-0.1, 0.45, 0),
        "left_foot": (0.1, 0.9, 0), "right_foot": (-0.1, 0.9, 0),
    }
    a = math.radians(yaw_deg)
    rot = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64)
    return {k: rot @ T(*v) + T(*at) for k, v in local.items()}


def head_forward(yaw_deg: float) -> torch.Tensor:
    a = math.radians(yaw_deg)
    return torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]],
                        dtype=torch.float64) @ T(0, 0, -1)


def box(center, half=(0.2, 0.2, 0.2), rotation=None) -> ObjectBox:
    return ObjectBox(T(*center), T(*half), torch.eye(3, dtype=torch.float64) if rotation is None else rotation)


def test_body_frame_axes():
    j = standing_joints()
    origin, R = body_frame(j["pelvis"], j["left_hip"], j["right_hip"], j["neck"])
    assert torch.allclose(R[0], T(1, 0, 0)) and torch.allclose(R[1], UP) and torch.allclose(R[2], T(0, 0, -1))
    _, R90 = body_frame(*(standing_joints(90)[k] for k in ("pelvis", "left_hip", "right_hip", "neck")))
    assert torch.allclose(R90[2], head_forward(90), atol=1e-9)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-9)


def _box_sdf_reference(pts: np.ndarray, center, half, rot) -> np.ndarray:
    """Slow reference: per point, the nearest point on each of the six face rectangles (clamped
    projection), the minimum distance, negative when the point is inside."""
    out = np.empty(len(pts))
    for n, p in enumerate(pts):
        local = rot.T @ (p - center)
        best = np.inf
        for axis in range(3):
            for sign in (-1.0, 1.0):
                q = np.clip(local, -half, half)
                q[axis] = sign * half[axis]
                best = min(best, float(np.linalg.norm(local - q)))
        out[n] = -best if np.all(np.abs(local) < half) else best
    return out


def test_box_sdf_matches_reference_and_has_gradients():
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    center, half = np.array([0.3, -0.2, 2.0]), np.array([0.4, 0.15, 0.25])
    rng = np.random.default_rng(0)
    pts = center + rng.normal(scale=0.5, size=(300, 3))
    reference = _box_sdf_reference(pts, center, half, rot)
    assert (reference < 0).sum() > 10 and (reference > 0).sum() > 10
    b = ObjectBox(torch.tensor(center), torch.tensor(half), torch.tensor(rot))
    ours = box_sdf(torch.tensor(pts), b).numpy()
    np.testing.assert_allclose(ours, reference, atol=1e-7)
    # gradients: analytic vs finite differences, w.r.t. the points and the box centre
    p = torch.tensor(pts[:20], requires_grad=True)
    c = b.center.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, c: box_sdf(p, ObjectBox(c, b.half, b.rotation)), (p, c))


def test_object_box_from_pose():
    R = torch.tensor([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    b = object_box(T(-1, -1, -1), T(1, 1, 3), R, T(0, 0, 5), 0.5)
    assert torch.allclose(b.center, T(0, 0, 5.5)) and torch.allclose(b.half, T(0.5, 0.5, 1.0))
    assert torch.allclose(b.top_height(T(0, 0, 1)), T(6.5)[0])


def test_looking_at_head_turned_away_costs_more():
    j = standing_joints()
    target = T(0, -0.65, 2.0)  # in front of the face
    facing = looking_at_loss(j["head"], head_forward(0), target)
    turned = looking_at_loss(j["head"], head_forward(90), target)
    away = looking_at_loss(j["head"], head_forward(180), target)
    c = math.cos(math.radians(LOOK_TOL_DEG))
    assert facing < 1e-9 and abs(turned - c) < 1e-6 and abs(away - (1 + c)) < 1e-6
    # the dead zone: a gaze within the tolerance is satisfied, just outside it is not
    assert looking_at_loss(j["head"], head_forward(LOOK_TOL_DEG - 1), target) == 0
    assert looking_at_loss(j["head"], head_forward(LOOK_TOL_DEG + 3), target) > 1e-3
    assert LOOK_TOL_DEG > ANGLE_TOL_DEG  # the eyes turn in the head: a gaze's cone is wider than a pointing arm's


def test_pointing_at():
    j = standing_joints()
    target = T(-1.5, -0.45, 3.0)  # to the person's right, at shoulder height
    shoulders = torch.stack([j["left_shoulder"], j["right_shoulder"]])
    arm_down = torch.stack([j["left_index_tip"], j["right_index_tip"]])
    right_arm_out = torch.stack([j["left_index_tip"], j["right_shoulder"] + T(-0.6, 0, 0)])
    assert pointing_at_loss(shoulders, right_arm_out, target) < 1e-9
    assert pointing_at_loss(shoulders, arm_down, target) > 0.5
    assert pointing_at_loss(shoulders, right_arm_out, target, mode="all") > 0.02  # the left arm still hangs (damped)


def test_hand_distance_bands():
    j = standing_joints()
    near = box((-0.25, 0.05, 2.75), half=(0.1, 0.1, 0.1))  # right hand 15 cm in front of the person
    far = box((-0.25, 0.05, 1.5), half=(0.1, 0.1, 0.1))
    hands = torch.stack([j["left_hand"], j["right_hand"]])
    touching = torch.stack([j["left_hand"], near.center + T(0, 0, 0.1)])  # right hand on the front face
    assert holding_loss(touching, near) < 1e-9 < holding_loss(hands, near)
    assert reaching_loss(hands, near) < 1e-9 < reaching_loss(hands, far)
    assert holding_loss(touching, near, mode="all") > 0  # the left hand is 50 cm away
    origin, R = body_frame(j["pelvis"], j["left_hip"], j["right_hip"], j["neck"])
    both_near = box((0.0, 0.05, 2.6), half=(0.15, 0.1, 0.1))  # between the hands, ~10 cm from each
    assert catching_loss(hands, both_near, R, origin) < catching_loss(hands, far, R, origin)
    behind = box((0.0, 0.05, 3.4), half=(0.15, 0.1, 0.1))
    assert catching_loss(hands, behind, R, origin) > catching_loss(hands, both_near, R, origin)


def test_kicking_and_leaning():
    j = standing_joints()
    ball = box((-0.1, 0.9, 2.85), half=(0.11, 0.11, 0.11))  # 4 cm in front of the right foot
    feet = torch.stack([j["left_foot"], j["right_foot"]])
    far_ball = box((-0.1, 0.9, 1.8), half=(0.11, 0.11, 0.11))
    assert kicking_loss(feet, ball) < 1e-9 < kicking_loss(feet, far_ball)
    wall = box((0, -0.3, 3.2), half=(1.0, 1.0, 0.1))  # behind the back, 10 cm thick
    back = (0.5 * (j["pelvis"] + j["neck"]) + T(0, 0, 0.1))[None]
    assert leaning_on_loss(back, wall) < 1e-9 < leaning_on_loss(back - T(0, 0, 0.5), wall)


def test_sitting_on_top_surface_and_footprint():
    seat = box((0, 0.15, 3.0), half=(0.25, 0.1, 0.25))  # top at height -0.05 -> 0.05 below the pelvis
    assert sitting_on_loss(T(0, 0, 3.0), seat, UP) < 1e-9
    assert sitting_on_loss(T(0, -0.5, 3.0), seat, UP) > 0.05  # hovering half a metre above
    assert sitting_on_loss(T(0.8, 0.0, 3.0), seat, UP) > 0.1  # beside the seat
    assert sitting_on_loss(T(0, 0.3, 3.0), seat, UP) > 0.01  # sunk into it


def test_sitting_on_a_chair_uses_the_seat_not_the_backrest():
    """A chair's bounding box top is its backrest; with surface points the seat under the hips counts."""
    g = torch.linspace(-0.22, 0.22, 12, dtype=torch.float64)
    gx, gz = torch.meshgrid(g, g, indexing="ij")
    seat = torch.stack([gx.flatten(), torch.full_like(gx.flatten(), 0.05), 3.0 + gz.flatten()], 1)  # y down: 5 cm under
    gy = torch.linspace(-0.6, 0.05, 12, dtype=torch.float64)
    bx, by = torch.meshgrid(g, gy, indexing="ij")
    back = torch.stack([bx.flatten(), by.flatten(), torch.full_like(bx.flatten(), 3.22)], 1)  # backrest up to 60 cm
    points = torch.cat([seat, back])
    lo, hi = points.min(0).values, points.max(0).values
    chair = ObjectBox(0.5 * (lo + hi), 0.5 * (hi - lo), torch.eye(3, dtype=torch.float64))
    pelvis = T(0, 0, 3.0)
    assert sitting_on_loss(pelvis, chair, UP) > 0.1  # the box reading: the pelvis is 60 cm under the top
    assert sitting_on_loss(pelvis, chair, UP, points) < 1e-9
    assert sitting_on_loss(T(0, -0.5, 3.0), chair, UP, points) > 0.05  # hovering
    assert sitting_on_loss(T(0.8, 0.0, 3.0), chair, UP, points) > 0.1  # beside it
    x = T(0.8, 0.0, 3.0).requires_grad_(True)
    sitting_on_loss(x, chair, UP, points).backward()
    assert x.grad[0] > 0  # pulled back over the seat


def test_standing_lying_riding():
    j = standing_joints(at=(0, -0.3, 3.0))  # feet at y = 0.6
    crate = box((0, 0.8, 3.0), half=(0.3, 0.2, 0.3))  # top at y = 0.6
    feet = torch.stack([j["left_foot"], j["right_foot"]])
    assert standing_on_loss(feet, crate, UP) < 1e-9 < standing_on_loss(feet + T(0.9, 0, 0), crate, UP)
    bed = box((0, 0.3, 3.0), half=(1.0, 0.2, 0.5))  # top at y = 0.1
    lying_pelvis, lying_neck = T(0.3, 0.0, 3.0), T(-0.2, 0.0, 3.0)  # horizontal torso 10 cm above
    assert lying_on_loss(lying_pelvis, lying_neck, bed, UP) < 1e-9
    assert lying_on_loss(T(0, 0, 3), T(0, -0.5, 3), bed, UP) > 0.5  # upright
    bike = box((0, 0.3, 3.0), half=(0.1, 0.25, 0.6))  # narrow and tall: top at y = 0.05
    knees = torch.stack([T(0.15, 0.3, 2.8), T(-0.15, 0.3, 2.8)])
    assert riding_loss(T(0, -0.05, 3.0), knees, bike, UP) < 1e-3
    assert riding_loss(T(0.9, -0.05, 3.0), knees + T(0.9, 0, 0), bike, UP) > 0.1


@pytest.mark.parametrize("relation, good, bad", [
    ("next to", (0.8, 0, 3.0), (0, 0, 2.0)),
    ("in front of", (0, 0, 3.8), (0, 0, 2.2)),  # the person in front of it: object behind the back
    ("behind", (0, 0, 2.2), (0, 0, 3.8)),
    ("above", (0, 0.6, 3.0), (0, -1.5, 3.0)),
    ("below", (0, -1.5, 3.0), (0, 0.6, 3.0)),
])
def test_spatial_relations_in_body_frame(relation, good, bad):
    j = standing_joints()
    origin, R = body_frame(j["pelvis"], j["left_hip"], j["right_hip"], j["neck"])
    lg = spatial_loss(relation, origin, R, box(good, half=(0.2, 0.2, 0.2)))
    lb = spatial_loss(relation, origin, R, box(bad, half=(0.2, 0.2, 0.2)))
    assert lg < 1e-9 < lb
    # camera independence: turning the person and the object together changes nothing
    j90 = standing_joints(90)
    o90, R90 = body_frame(j90["pelvis"], j90["left_hip"], j90["right_hip"], j90["neck"])
    a = math.radians(90)
    rot = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64)
    moved = rot @ (T(*bad) - j["pelvis"]) + j["pelvis"]
    assert torch.allclose(spatial_loss(relation, o90, R90, box(moved.tolist(), rotation=rot)), lb)


def test_inverse_spatial():
    j = standing_joints()
    origin, R = body_frame(j["pelvis"], j["left_hip"], j["right_hip"], j["neck"])
    held_in_front = box((0, 0, 2.5))  # "a box in front of him"
    assert spatial_loss("in front of", origin, R, held_in_front, inverse=True) < 1e-9
    assert spatial_loss("in front of", origin, R, held_in_front, inverse=False) > 0


def _geometry(requires_grad=False):
    joints = {k: v.clone().requires_grad_(requires_grad) for k, v in standing_joints().items()}
    center = T(0.3, 0.2, 2.6).requires_grad_(requires_grad)
    return RelationGeometry(joints=joints, head_forward=head_forward(30), box=box(center.tolist()), up=UP), joints


@pytest.mark.parametrize("name", RELATIONS)
def test_every_parsed_relation_has_a_finite_differentiable_term(name):
    spec = SPEC_BY_NAME[name]
    joints = {k: v.clone().requires_grad_(True) for k, v in standing_joints().items()}
    center = T(0.3, 0.2, 2.6).requires_grad_(True)
    geom = RelationGeometry(joints=joints, head_forward=head_forward(30),
                            box=ObjectBox(center, T(0.2, 0.2, 0.2), torch.eye(3, dtype=torch.float64)), up=UP)
    rel = {"relation": name, "subject": list(spec.subject), "mode": spec.mode, "weight": spec.weight,
           "confidence": 1.0, "inverse": False}
    loss = relation_loss(rel, geom)
    assert loss.ndim == 0 and torch.isfinite(loss) and loss >= 0
    loss.backward()
    assert torch.isfinite(center.grad).all()
    assert all(v.grad is None or torch.isfinite(v.grad).all() for v in joints.values())


def test_total_is_weighted_by_confidence():
    geom, _ = _geometry()
    rels = [{"relation": "looking at", "subject": ["head"], "mode": "all", "weight": 2.0, "confidence": 0.5},
            {"relation": "holding", "subject": ["right hand"], "mode": "any", "weight": 1.0, "confidence": 1.0}]
    total, terms = total_relation_loss(rels, geom)
    assert set(terms) == {"looking at", "holding"}
    assert torch.allclose(total, 2.0 * 0.5 * terms["looking at"] + terms["holding"])


def test_gradient_descent_satisfies_sitting_and_looking():
    seat_center = T(0.6, 0.5, 3.5).requires_grad_(True)
    yaw = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)  # radians
    opt = torch.optim.Adam([seat_center, yaw], lr=0.05)
    pelvis, head = T(0, 0, 3.0), T(0, -0.65, 3.0)
    target = T(1.0, -0.65, 2.0)
    for _ in range(300):
        opt.zero_grad()
        a = yaw
        fwd = torch.stack([-torch.sin(a), torch.zeros((), dtype=torch.float64), -torch.cos(a)])
        seat = ObjectBox(seat_center, T(0.25, 0.1, 0.25), torch.eye(3, dtype=torch.float64))
        loss = sitting_on_loss(pelvis, seat, UP) + looking_at_loss(head, fwd, target)
        loss.backward()
        opt.step()
    assert sitting_on_loss(pelvis, ObjectBox(seat_center.detach(), T(0.25, 0.1, 0.25),
                                             torch.eye(3, dtype=torch.float64)), UP) < 1e-4
    a = yaw.detach()
    fwd = torch.stack([-torch.sin(a), torch.zeros((), dtype=torch.float64), -torch.cos(a)])
    assert looking_at_loss(head, fwd, target) < 1e-3


def test_band_terms_are_robust_to_a_far_part():
    """A part far outside its band (a flipped limb) pulls less than a moderately wrong one."""
    from stages.core.guidance.relations import ROBUST_M, distance_band_loss

    ball = box((0.0, 0.0, 3.0), half=(0.1, 0.1, 0.1))
    grads = {}
    for v in (0.05, ROBUST_M / math.sqrt(3), 0.6):
        x = T(0.1 + 0.30 + v, 0.0, 3.0).requires_grad_(True)  # v beyond the 30 cm band
        loss = distance_band_loss(x[None], ball, 0.0, 0.30)
        loss.backward()
        grads[v] = float(x.grad.norm())
        assert float(loss) <= ROBUST_M**2
    assert grads[0.6] < 0.25 * grads[ROBUST_M / math.sqrt(3)]
    assert grads[0.05] > 0
