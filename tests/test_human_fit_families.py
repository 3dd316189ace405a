"""Pose-family multi-start (stages/human/fitting.py): a seated person, which the standing start alone
cannot reach (the thighs point at the camera, so their 2D projection barely changes as they swing forward).
Scene from stages.synth (noisy keypoints with dropout, GT silhouette), scored by root-aligned vertex error."""

from __future__ import annotations

import fixtures_human
import pytest
import torch

anny_body = pytest.fixture(scope="session")(fixtures_human.anny)


@pytest.fixture(scope="module")
def seated_scene():
    from stages.synth.scene import generate_scene

    return generate_scene("sit-on", seed=0, size=160)


def _vertex_error_cm(body, true_params, fit_params) -> float:
    """Mean per-vertex distance after aligning the pelvis joints (the benchmark's root alignment)."""
    with torch.no_grad():
        a, b = body.forward(true_params), body.forward(fit_params)
    pel = body.joint_index("pelvis")
    return 100.0 * float(((a.vertices - a.joints[pel]) - (b.vertices - b.joints[pel])).norm(dim=1).mean())


def test_caption_hints_pick_families():
    from stages.human.fitting import families_for_caption

    assert families_for_caption("A person is sitting on a chair.") == ("sitting",)
    assert families_for_caption("A person is resting their right foot on a ball. right foot") == ("right_leg_raised",)
    assert families_for_caption("A person is looking at a box on the floor.") == ()
    assert families_for_caption(None) == ()


def test_seated_person_is_fitted_from_the_sitting_family(anny_body, seated_scene):
    from stages.human.fitting import FitConfig, families_for_caption, fit_body

    s = seated_scene
    hinted = families_for_caption(s.caption["description"])
    fast = dict(steps=50, silhouette_steps=50, global_steps=20, probe_steps=30, yaw_starts=(0.0,),
                silhouette_anchors=2000, silhouette_size=96)
    standing = fit_body(anny_body, s.camera, s.keypoints, s.human_mask, FitConfig(families=("standing",), **fast))
    multi = fit_body(anny_body, s.camera, s.keypoints, s.human_mask,
                     FitConfig(families=("standing", "sitting", "right_leg_raised"), hinted=hinted, **fast))
    err_standing = _vertex_error_cm(anny_body, s.body_params, standing.params)
    err_multi = _vertex_error_cm(anny_body, s.body_params, multi.params)
    print(f"seated person: standing start {err_standing:.1f} cm, pose families {err_multi:.1f} cm ({multi.family})")
    assert multi.family == "sitting"
    assert err_multi < 9.0
    assert err_multi < 0.5 * err_standing


def test_backward_limit_keeps_thighs_in_front(anny_body, seated_scene):
    """Without the caption hint the sitting start must still beat standing on the fit energy alone."""
    from stages.human.fitting import FitConfig, fit_body

    s = seated_scene
    fast = dict(steps=0, silhouette_steps=0, global_steps=20, probe_steps=30, yaw_starts=(0.0,))
    r = fit_body(anny_body, s.camera, s.keypoints, s.human_mask, FitConfig(families=("standing", "sitting"), **fast))
    assert r.family == "sitting"
    with torch.no_grad():
        out = anny_body.forward(r.params, vertices=False)
    from stages.core.rotations import axis_angle_to_matrix

    R = axis_angle_to_matrix(r.params.global_orient)
    for side in ("left", "right"):
        d = R.T @ (out.joints[anny_body.joint_index(f"{side}_knee")] - out.joints[anny_body.joint_index(f"{side}_hip")])
        assert float(d[2]) < 0.0  # the knee is in front of the hip (the person faces -z)


def test_occluded_arm_mirrors_its_partner(anny_body):
    """Elbow and wrist keypoints of the right arm missing: the right arm copies the left (mirrored)."""
    from stages.human.fitting import FitConfig, fit_body

    s = fixtures_human.synthetic_person(anny_body, width=180, height=240, n=4000, noise_px=0.0)
    kp = s["keypoints"].copy()
    from stages.core.body import COCO17

    for n in ("right_elbow", "right_wrist"):
        kp[COCO17.index(n), 2] = 0.0
    cfg = FitConfig(steps=40, silhouette_steps=0, global_steps=10, probe_steps=20, yaw_starts=(0.0,),
                    families=("standing",))
    ix = anny_body.joint_index
    sagittal = torch.tensor([1.0, -1.0, -1.0])
    r = fit_body(anny_body, s["camera"], kp, None, cfg)
    off = FitConfig(**{**cfg.__dict__, "mirror_weight": 0.0})
    r0 = fit_body(anny_body, s["camera"], kp, None, off)
    gap = (r.params.pose[ix("right_shoulder")] - sagittal * r.params.pose[ix("left_shoulder")]).norm()
    gap0 = (r0.params.pose[ix("right_shoulder")] - sagittal * r0.params.pose[ix("left_shoulder")]).norm()
    assert float(gap) < 0.5 * float(gap0)


def _upper_arm_z(body, params) -> dict[str, float]:
    """Body-frame z of each upper arm's unit direction (the person faces -z: < 0 is in front)."""
    from stages.core.rotations import axis_angle_to_matrix

    with torch.no_grad():
        out = body.forward(params, vertices=False)
    R = axis_angle_to_matrix(params.global_orient)
    z = {}
    for side in ("left", "right"):
        d = R.T @ (out.joints[body.joint_index(f"{side}_elbow")] - out.joints[body.joint_index(f"{side}_shoulder")])
        z[side] = float(d[2] / d.norm())
    return z


def test_upper_arms_do_not_swing_behind_the_shoulders(anny_body, monkeypatch):
    """Holding a box with both hands: the 2D keypoints fit an elbow in front of the shoulder and one
    behind it alike.  With the upper-arm BACKWARD_LIMIT (0.1) the fit keeps both (nearly) in front, as
    the GT has them; with the old 0.4 limit the left one swung back and the elbows landed farther off."""
    import stages.human.fitting as fitting
    from stages.synth.scene import generate_scene

    s = generate_scene("hold-both-hands", seed=0, size=160)
    cfg = fitting.FitConfig(steps=60, silhouette_steps=30, global_steps=20, probe_steps=30, yaw_starts=(0.0,),
                            families=("standing", "forearms_forward"), hinted=("forearms_forward",),
                            silhouette_anchors=2000, silhouette_size=96)

    def elbow_error_cm(params) -> float:
        with torch.no_grad():
            a, b = anny_body.forward(s.body_params, vertices=False), anny_body.forward(params, vertices=False)
        ix = anny_body.joint_index
        err = [((a.joints[ix(j)] - a.joints[ix("pelvis")]) - (b.joints[ix(j)] - b.joints[ix("pelvis")])).norm()
               for j in ("left_elbow", "right_elbow")]
        return 100.0 * float(sum(err) / 2)

    kp = s.keypoints.copy()
    kp[17:, 2] = 0.0  # a COCO-17 detector: with the hand keypoints both limits keep the arms in front
    fit = fitting.fit_body(anny_body, s.camera, kp, s.human_mask, cfg)
    for a, b in (("left_shoulder", "left_elbow"), ("right_shoulder", "right_elbow")):
        monkeypatch.setitem(fitting.BACKWARD_LIMIT, (a, b), 0.4)
    loose = fitting.fit_body(anny_body, s.camera, kp, s.human_mask, cfg)
    z, z_loose = _upper_arm_z(anny_body, fit.params), _upper_arm_z(anny_body, loose.params)
    err, err_loose = elbow_error_cm(fit.params), elbow_error_cm(loose.params)
    print(f"upper-arm z {z} (limit 0.4: {z_loose}); elbow error {err:.1f} cm (limit 0.4: {err_loose:.1f} cm)")
    assert max(z.values()) < 0.15 and max(z_loose.values()) > 0.15
    assert err < err_loose
