"""COCO-WholeBody hand keypoints set the wrist's rotation, which COCO-17 leaves to the pose prior
(stages/human/fitting.py).  Scene from stages.synth: the right hand holds a bottle with the forearm
pointing at the camera; scored by the angle of the wrist -> middle fingertip direction against the GT."""

from __future__ import annotations

import fixtures_human
import pytest
import torch

anny_body = pytest.fixture(scope="session")(fixtures_human.anny)


def _hand_direction_error_deg(body, fit_params, true_params, side: str) -> float:
    from stages.core.body import WHOLEBODY

    with torch.no_grad():
        a, b = body.keypoints(body.forward(fit_params)), body.keypoints(body.forward(true_params))
    w, m = WHOLEBODY.index(f"{side}_hand_wrist"), WHOLEBODY.index(f"{side}_middle4")
    u, v = a[m] - a[w], b[m] - b[w]
    return float(torch.rad2deg(torch.acos((u @ v / (u.norm() * v.norm())).clamp(-1.0, 1.0))))


def test_hand_keypoints_orient_the_hand(anny_body):
    from stages.human.fitting import FitConfig, families_for_caption, fit_body
    from stages.synth.scene import generate_scene

    s = generate_scene("hold-right-hand", seed=1, size=160)
    assert (s.keypoints[44:, 2] > 0).sum() > 15  # the right hand's points are in the file
    cfg = FitConfig(hinted=families_for_caption(s.caption["description"]), steps=50, silhouette_steps=50,
                    global_steps=20, probe_steps=30, yaw_starts=(0.0,), silhouette_anchors=2000, silhouette_size=96)
    body_only = s.keypoints.copy()
    body_only[17:, 2] = 0.0  # what a COCO-17 detector gives
    coco = fit_body(anny_body, s.camera, body_only, s.human_mask, cfg)
    whole = fit_body(anny_body, s.camera, s.keypoints, s.human_mask, cfg)
    e_coco = _hand_direction_error_deg(anny_body, coco.params, s.body_params, "right")
    e_whole = _hand_direction_error_deg(anny_body, whole.params, s.body_params, "right")
    print(f"right hand direction error: COCO-17 {e_coco:.1f} deg, with hand keypoints {e_whole:.1f} deg")
    assert e_whole < 10.0
    assert e_whole < 0.5 * e_coco
    assert whole.projected.shape == (65, 2)


def test_finger_joints_and_tips_do_not_move_the_fit(anny_body):
    """The fingers are not fitted, so only the palm points (wrist, thumb base, knuckles) count: a curled
    hand's tips (here: every non-palm hand point moved by 25 px) leave the fit unchanged."""
    from stages.core.body import WHOLEBODY
    from stages.human.fitting import PALM, FitConfig, fit_body
    from stages.synth.scene import generate_scene

    s = generate_scene("hold-right-hand", seed=1, size=128)
    cfg = FitConfig(families=("standing",), steps=4, silhouette_steps=0, global_steps=3, probe_steps=3, yaw_starts=(0.0,))
    curled = s.keypoints.copy()
    fingers = [i for i in range(23, len(WHOLEBODY)) if i not in PALM]
    assert len(fingers) == 30 and len(PALM) == 12
    curled[fingers, :2] += 25.0
    a = fit_body(anny_body, s.camera, s.keypoints, None, cfg).params
    b = fit_body(anny_body, s.camera, curled, None, cfg).params
    assert torch.equal(a.pose, b.pose) and torch.equal(a.transl, b.transl)
    moved = s.keypoints.copy()
    moved[PALM[6:], :2] += 25.0  # the right palm points do count
    c = fit_body(anny_body, s.camera, moved, None, cfg).params
    assert not torch.equal(a.pose, c.pose)
