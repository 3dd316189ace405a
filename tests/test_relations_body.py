"""L_relation on the real Anny body: geometry gathered from a posed body, gradients to the pose."""

from __future__ import annotations

import math

import pytest
import torch

from stages.core.guidance.relations import ObjectBox, looking_at_loss, relation_geometry, relation_loss


@pytest.fixture(scope="module")
def body():
    from stages.core.body import load_body_model

    try:
        return load_body_model("anny")
    except Exception as e:  # pragma: no cover - environment without Anny's data
        pytest.skip(f"Anny body unavailable: {e}")


def _posed(body, head_yaw: float = 0.0, requires_grad: bool = False):
    p = body.default_params()
    p.transl = torch.tensor([0.0, 0.0, 3.0])
    pose = p.pose.clone()
    pose[body.joint_index("head")] = torch.tensor([0.0, head_yaw, 0.0])
    p.pose = pose.requires_grad_(requires_grad)
    return p


def test_head_forward_follows_the_head_bone(body):
    target = ObjectBox(torch.tensor([0.0, -0.6, 2.0]), torch.full((3,), 0.1))  # in front of the face
    facing = relation_geometry(body, body.forward(_posed(body)), target)
    turned = relation_geometry(body, body.forward(_posed(body, head_yaw=math.pi / 2)), target)
    assert torch.allclose(facing.head_forward, torch.tensor([0.0, 0.0, -1.0]), atol=0.02)
    lf = looking_at_loss(facing.joints["head"], facing.head_forward, target.center)
    lt = looking_at_loss(turned.joints["head"], turned.head_forward, target.center)
    assert lf < 0.01 and lt > 0.9
    _, R = facing.frame()
    # body forward faces the camera (the average adult's rest posture leans ~2 degrees: R[2] y = -0.03)
    assert torch.allclose(R[2], torch.tensor([0.0, 0.0, -1.0]), atol=0.05)


def test_relation_gradient_reaches_the_pose(body):
    p = _posed(body, head_yaw=1.0, requires_grad=True)
    target = ObjectBox(torch.tensor([0.0, -0.6, 2.0]), torch.full((3,), 0.1))
    geom = relation_geometry(body, body.forward(p), target)
    loss = relation_loss({"relation": "looking at", "subject": ["head"], "mode": "all"}, geom)
    loss.backward()
    g = p.pose.grad[body.joint_index("head")]
    assert torch.isfinite(p.pose.grad).all() and g[1] > 0  # lowering the yaw turns the head back
    hold = relation_loss({"relation": "holding", "subject": ["right hand"], "mode": "any"},
                         relation_geometry(body, body.forward(p), target))
    assert torch.isfinite(hold) and hold > 0


def test_carrying_on_the_shoulder_uses_the_skin(body):
    out = body.forward(_posed(body))
    shoulder_pts = out.vertices[body.part_vertices("right shoulder")]
    top = shoulder_pts[shoulder_pts[:, 1].argmin()].detach()  # highest shoulder vertex (y down)
    on_shoulder = ObjectBox(top + torch.tensor([0.0, -0.1, 0.0]), torch.full((3,), 0.1))  # resting on it
    floating = ObjectBox(top + torch.tensor([0.0, -0.4, 0.0]), torch.full((3,), 0.1))
    rel = {"relation": "carrying", "subject": ["right shoulder"], "mode": "all"}
    assert relation_loss(rel, relation_geometry(body, out, on_shoulder)) < 1e-4
    assert relation_loss(rel, relation_geometry(body, out, floating)) > 0.01  # robust: a 30 cm float costs ~ROBUST_M^2
