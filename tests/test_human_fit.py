"""Body fitting: the standing start (facing, depth) and, marked slow, the issue's accuracy check on a
synthetic image of a known Anny pose with 3 px keypoint noise (vertex error < 6 cm, mask IoU > 0.85)."""

from __future__ import annotations

import math

import fixtures_human
import numpy as np
import pytest
import torch

anny_body = pytest.fixture(scope="session")(fixtures_human.anny)


def test_standing_start_faces_the_right_way_at_the_right_depth(anny_body):
    from stages.human.fitting import standing_start

    s = fixtures_human.synthetic_person(anny_body, width=180, height=240, n=4000, noise_px=0.0)
    p = standing_start(anny_body, s["camera"], s["keypoints"])
    assert abs(float(p.global_orient[1])) < 1e-6  # facing the camera
    assert abs(float(p.transl[2]) - 3.2) < 0.35
    flipped = s["keypoints"].copy()
    flipped[:, 0] = 180 - flipped[:, 0]  # the person's left now appears on the image's left: seen from behind
    p2 = standing_start(anny_body, s["camera"], flipped)
    assert abs(abs(float(p2.global_orient[1])) - math.pi) < 1e-6


def test_fit_reduces_keypoint_error(anny_body):
    from stages.human.fitting import FitConfig, fit_body

    s = fixtures_human.synthetic_person(anny_body, width=180, height=240, n=4000, noise_px=0.0)
    cfg = FitConfig(steps=30, silhouette_steps=0, global_steps=10, probe_steps=10, yaw_starts=(0.0,))
    r = fit_body(anny_body, s["camera"], s["keypoints"], None, cfg)
    first = r.losses[0]["keypoints"]
    assert r.losses[-1]["keypoints"] < 0.5 * first
    assert r.reprojection_px < 6.0


@pytest.mark.slow
def test_fit_accuracy_on_known_pose_with_noise(anny_body):
    """Issue 4 check: mean per-vertex error after root alignment < 6 cm, mask IoU > 0.85."""
    from stages.core.body import HumanGaussians
    from stages.core.render import render
    from stages.human.fitting import fit_body

    s = fixtures_human.synthetic_person(anny_body, noise_px=3.0)
    r = fit_body(anny_body, s["camera"], s["keypoints"], s["mask"])
    with torch.no_grad():
        true, fit = anny_body.forward(s["params"]), anny_body.forward(r.params)
        pel = anny_body.joint_index("pelvis")
        err = ((true.vertices - true.joints[pel]) - (fit.vertices - fit.joints[pel])).norm(dim=1).mean()
        hg = HumanGaussians.create(anny_body, n=20000, seed=11)
        cam = s["camera"]
        alpha = render(hg.posed(r.params), torch.eye(4), cam.K, cam.width, cam.height).alpha.numpy()
    m = alpha > 0.5
    iou = float((m & s["mask"]).sum() / (m | s["mask"]).sum())
    print(f"vertex error {100 * float(err):.1f} cm, mask IoU {iou:.3f}, reprojection {r.reprojection_px:.1f} px")
    assert iou > 0.85
    assert float(err) < 0.06
    assert np.isfinite(r.reprojection_px)
