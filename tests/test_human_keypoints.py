"""Keypoint files: COCO-17 / COCO-WholeBody / OpenPose BODY_25 (+ hands) / COCO-18 / tehor layouts, and clear
errors for bad files.  Every loader returns the 65 WHOLEBODY rows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stages.base import UsageError
from stages.human.keypoints_io import FROM_BODY25, FROM_BODY25_FEET, keypoints_record, load_keypoints


def _coco(n=17, v=2.0):
    k = np.zeros((n, 3))
    k[:, 0] = np.linspace(50, 150, n)
    k[:, 1] = np.linspace(20, 300, n)
    k[:, 2] = v
    return k


def _write(tmp_path, data, name="kp.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return p


def test_coco_flat_flags_and_annotation_file(tmp_path):
    k = _coco()
    k[3, 2] = 0
    k[4, 2] = 1
    out = load_keypoints(_write(tmp_path, {"keypoints": k.reshape(-1).tolist()}), 200, 320)
    assert out.shape == (65, 3) and out.dtype == np.float32
    assert (out[17:] == 0).all()  # no feet / hands in a COCO-17 file: confidence 0
    out = out[:17]
    assert out[3, 2] == 0 and out[4, 2] == 0.5 and out[0, 2] == 1.0
    assert np.allclose(out[:, :2], k[:, :2])
    ann = {"annotations": [{"keypoints": _coco(v=0).reshape(-1).tolist()}, {"keypoints": k.reshape(-1).tolist()}]}
    assert np.allclose(load_keypoints(_write(tmp_path, ann), 200, 320)[:17], out)  # the person with visible keypoints
    rows = load_keypoints(_write(tmp_path, k[:, :2].tolist()), 200, 320)
    assert np.allclose(rows[:17, 2], 1.0) and (rows[17:, 2] == 0).all()


def _wholebody133(v=2.0):
    k = np.zeros((133, 3))
    k[:, 0] = np.linspace(40, 160, 133)
    k[:, 1] = np.linspace(20, 300, 133)
    k[:, 2] = v
    return k


def test_coco_wholebody_drops_the_face_and_keeps_feet_and_hands(tmp_path):
    from stages.core.body import WHOLEBODY

    k = _wholebody133()
    out = load_keypoints(_write(tmp_path, {"keypoints": k.reshape(-1).tolist()}), 200, 320)
    assert out.shape == (65, 3) and len(WHOLEBODY) == 65
    assert np.allclose(out[:23, :2], k[:23, :2])  # body + feet
    assert np.allclose(out[23:, :2], k[91:, :2])  # left hand 91-111, right hand 112-132
    assert np.allclose(out[:, 2], 1.0)
    assert WHOLEBODY[23] == "left_hand_wrist" and WHOLEBODY[44] == "right_hand_wrist" and WHOLEBODY[64] == "right_pinky4"
    # the COCO-WholeBody annotation layout: body, foot_kpts, lefthand_kpts, righthand_kpts in separate lists
    ann = {"annotations": [{"keypoints": k[:17].reshape(-1).tolist(), "foot_kpts": k[17:23].reshape(-1).tolist(),
                            "face_kpts": k[23:91].reshape(-1).tolist(), "lefthand_kpts": k[91:112].reshape(-1).tolist(),
                            "righthand_kpts": k[112:].reshape(-1).tolist()}]}
    assert np.allclose(load_keypoints(_write(tmp_path, ann), 200, 320), out)
    no_hands = {"annotations": [{"keypoints": k[:17].reshape(-1).tolist(), "foot_kpts": k[17:23].reshape(-1).tolist()}]}
    part = load_keypoints(_write(tmp_path, no_hands), 200, 320)
    assert np.allclose(part[:23], out[:23]) and (part[23:] == 0).all()


def test_hands_alone_are_not_enough_to_fit(tmp_path):
    k = _wholebody133()
    k[:17, 2] = 0
    with pytest.raises(UsageError, match="visible body keypoints"):
        load_keypoints(_write(tmp_path, {"keypoints": k.reshape(-1).tolist()}), 200, 320)


def test_openpose_body25_and_coco18_map_to_coco17_and_hands_to_wholebody(tmp_path):
    b25 = np.zeros((25, 3))
    b25[:, 0] = np.arange(25) * 5 + 10
    b25[:, 1] = 100
    b25[:, 2] = 0.9
    out = load_keypoints(_write(tmp_path, {"people": [{"pose_keypoints_2d": b25.reshape(-1).tolist()}]}), 200, 200)
    assert np.allclose(out[:17, 0], b25[FROM_BODY25, 0])
    assert np.allclose(out[17:23, 0], b25[FROM_BODY25_FEET, 0])  # BODY_25's toes and heels are the WholeBody feet
    assert (out[23:] == 0).all()
    assert out[5, 0] == b25[5, 0]  # left shoulder = BODY_25 LShoulder (5)
    assert out[6, 0] == b25[2, 0]  # right shoulder = BODY_25 RShoulder (2)
    c18 = np.ones((18, 3)) * [30, 40, 0.8]
    out18 = load_keypoints(_write(tmp_path, {"people": [{"pose_keypoints_2d": c18.reshape(-1).tolist()}]}), 200, 200)
    assert out18.shape == (65, 3) and (out18[17:] == 0).all()
    rows25 = load_keypoints(_write(tmp_path, b25.tolist()), 200, 200)  # BODY_25 rows without the "people" wrapper
    assert np.allclose(rows25, out)
    hand = np.stack([np.linspace(60, 90, 21), np.full(21, 120.0), np.full(21, 0.7)], 1)
    person = {"pose_keypoints_2d": b25.reshape(-1).tolist(), "hand_right_keypoints_2d": hand.reshape(-1).tolist()}
    both = load_keypoints(_write(tmp_path, {"people": [person]}), 200, 200)
    assert (both[23:44] == 0).all() and np.allclose(both[44:], hand)


def test_own_record_round_trips_and_normalized_coordinates(tmp_path):
    k = _coco(v=0.7).astype(np.float32)
    rec = keypoints_record(k, "file", 200, 320, fitted=k[:, :2])
    assert rec["format"] == "wholebody65" and len(rec["keypoints"]) == len(rec["names"]) == len(rec["fitted"]) == 65
    back = load_keypoints(_write(tmp_path, rec), 200, 320)
    assert np.allclose(back[:17], k, atol=1e-3) and (back[17:] == 0).all()
    assert np.allclose(load_keypoints(_write(tmp_path, keypoints_record(back, "file", 200, 320)), 200, 320), back)
    norm = k.copy()
    norm[:, 0] /= 200
    norm[:, 1] /= 320
    scaled = load_keypoints(_write(tmp_path, {"keypoints": norm.reshape(-1).tolist()}), 200, 320)
    assert np.allclose(scaled[:17, :2], k[:, :2], atol=1e-3)


@pytest.mark.parametrize(
    "data, match",
    [
        ({"keypoints": [1, 2, 3] * 10}, "30 numbers"),
        ({"people": [{"pose_keypoints_2d": [1.0] * 60}]}, "60 numbers"),
        ({"people": [{"pose_keypoints_2d": [1.0] * 75, "hand_left_keypoints_2d": [1.0] * 42}]}, "hand_left_keypoints_2d has 42"),
        ({"keypoints": (_coco() * [1, 1, 0]).reshape(-1).tolist()}, "invisible"),
        ({"people": []}, "no person"),
        ({"foo": 1}, "no 'keypoints'"),
        ({"keypoints": [["a", "b", "c"]] * 17}, "not numbers"),
    ],
)
def test_bad_files_give_one_line_usage_errors(tmp_path, data, match):
    with pytest.raises(UsageError, match=match):
        load_keypoints(_write(tmp_path, data), 200, 320)


def test_nan_few_visible_far_outside_and_not_json(tmp_path):
    k = _coco()
    k[2, 0] = float("nan")
    p = tmp_path / "nan.json"
    p.write_text(json.dumps({"keypoints": k.reshape(-1).tolist()}).replace("NaN", "NaN"))
    with pytest.raises(UsageError, match="NaN"):
        load_keypoints(p, 200, 320)
    few = _coco()
    few[4:, 2] = 0
    with pytest.raises(UsageError, match="only 4 visible body keypoints"):
        load_keypoints(_write(tmp_path, {"keypoints": few.reshape(-1).tolist()}), 200, 320)
    far = _coco() * [10, 10, 1]
    with pytest.raises(UsageError, match="outside"):
        load_keypoints(_write(tmp_path, {"keypoints": far.reshape(-1).tolist()}), 200, 320)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(UsageError, match="not valid JSON"):
        load_keypoints(tmp_path / "bad.json", 200, 320)
    with pytest.raises(UsageError, match="no such file"):
        load_keypoints(tmp_path / "missing.json", 200, 320)


def test_mediapipe_landmarks_map_to_body_feet_and_palm_rows():
    """The conversion alone (MediaPipe itself is optional): pixels, confidences, and only the rows it has."""
    from stages.core.body import WHOLEBODY
    from stages.human.fitting import PALM
    from stages.human.mediapipe_backend import MEDIAPIPE_TO_COCO17, landmarks_to_keypoints

    lm = np.stack([np.linspace(0.1, 0.9, 33), np.linspace(0.2, 0.8, 33), np.full(33, 0.9)], 1)
    k = landmarks_to_keypoints(lm, 200, 100)
    assert k.shape == (65, 3)
    assert np.allclose(k[:17, 0], lm[MEDIAPIPE_TO_COCO17, 0] * 200) and np.allclose(k[:17, 1], lm[MEDIAPIPE_TO_COCO17, 1] * 100)
    assert np.allclose(k[WHOLEBODY.index("right_heel"), :2], lm[30, :2] * [200, 100])
    assert np.allclose(k[WHOLEBODY.index("left_pinky1"), :2], lm[17, :2] * [200, 100])
    seen = set(np.nonzero(k[:, 2] > 0)[0].tolist())
    assert len(seen) == 17 + 10 and len(seen & set(PALM)) == 6  # wrist + index + pinky knuckles per hand
