"""An upper arm flipped in depth (stages/human/limb_flip.py) and the fit's use of it for a hand in contact
(FitConfig.front_hands).  Scene from stages.synth: "carry a box with both hands", whose true arms are in
front of the body."""

from __future__ import annotations

import fixtures_human
import pytest
import torch

anny_body = pytest.fixture(scope="session")(fixtures_human.anny)


def test_points_on_ray_are_on_the_ray_at_the_length():
    from stages.human.limb_flip import points_on_ray

    centre = torch.tensor([0.1, -0.2, 3.0])
    p = centre + torch.tensor([0.2, 0.1, 0.0])  # a ray passing ~0.22 from the centre
    pts = points_on_ray(p, centre, 0.35)
    assert len(pts) == 2 and float(pts[0].norm()) < float(pts[1].norm())  # nearest first
    u = p / p.norm()
    for q in pts:
        assert float((q / q.norm() - u).norm()) < 1e-5
        assert abs(float((q - centre).norm()) - 0.35) < 1e-5
    assert points_on_ray(p, centre, 0.01) == []  # the ray misses a small sphere


def _side_joints(body, params, side):
    with torch.no_grad():
        j = body.forward(params, vertices=False).joints
    return j[[body.joint_index(f"{side}_{n}") for n in ("elbow", "wrist")]]


def test_front_flip_keeps_the_image_and_moves_the_elbow_to_the_front(anny_body):
    from stages.human.fitting import project
    from stages.human.limb_flip import front_depth, front_flip
    from stages.synth.scene import generate_scene

    s = generate_scene("hold-both-hands", seed=1, size=128)
    back, gain = front_flip(anny_body, s.body_params, "right")  # the true arm is forward: its flip goes back
    assert gain < -0.05
    fwd, gain2 = front_flip(anny_body, back, "right")
    assert gain2 > 0.05
    for a in (back, fwd):
        px0 = project(_side_joints(anny_body, s.body_params, "right"), s.camera)
        px = project(_side_joints(anny_body, a, "right"), s.camera)
        assert float((px - px0).norm(dim=1).max()) < 1.0  # the same elbow and wrist in the image (pixels)
    e_true, e_back = _side_joints(anny_body, s.body_params, "right")[0], _side_joints(anny_body, back, "right")[0]
    assert front_depth(s.body_params, e_back) < front_depth(s.body_params, e_true) - 0.05
    # the other arm is untouched
    assert torch.equal(back.pose[anny_body.joint_index("left_shoulder")], s.body_params.pose[anny_body.joint_index("left_shoulder")])


def test_fit_flips_a_contact_hand_arm_to_the_front_and_only_when_asked(anny_body):
    from stages.human.fitting import FitConfig, fit_body
    from stages.human.limb_flip import front_flip
    from stages.synth.scene import generate_scene

    s = generate_scene("hold-both-hands", seed=1, size=128)
    back, _ = front_flip(anny_body, s.body_params, "right")
    none = dict(steps=0, silhouette_steps=0, global_steps=0, probe_steps=0, yaw_starts=(0.0,), front_steps=40)
    fit = fit_body(anny_body, s.camera, s.keypoints, None, FitConfig(front_hands=("right", "left"), **none), start=back)
    rec = {r["side"]: r for r in fit.front_flips}
    assert rec["right"]["kept"] and rec["right"]["energy_flipped"] <= 1.1 * rec["right"]["energy"]
    assert not rec["left"]["kept"]  # the true left arm is in front already: no flip moves it forward

    def elbow_error(p):
        return float((_side_joints(anny_body, p, "right")[0] - _side_joints(anny_body, s.body_params, "right")[0]).norm())

    assert elbow_error(fit.params) < 0.5 * elbow_error(back)
    off = fit_body(anny_body, s.camera, s.keypoints, None, FitConfig(front_hands=("right",), front_margin=0.0, **none),
                   start=back)
    assert off.front_flips == [] and torch.equal(off.params.pose, back.pose)
    assert len(fit.losses) == 40 and fit.losses[-1]["phase"] == "front-right-flipped"


def test_contact_hands_of_a_caption():
    from stages.caption.parsing import contact_parts_of
    from stages.human.stage import contact_hands

    assert contact_hands({"contact": ["left hand", "right hand"]}) == ("left", "right")
    assert contact_hands({"contact": ["right hand", "hips"]}) == ("right",)
    assert contact_hands({"contact": "right foot, none"}) == ()
    assert contact_hands({}) == () and contact_hands({"contact": None}) == ()
    assert contact_parts_of({"contact": "hips, right thigh"}) == ["hips", "right thigh"]
    assert contact_parts_of("not a record") == []
