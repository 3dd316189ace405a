"""2D keypoint files -> tehor's keypoint arrays (65, 3) of (x, y, confidence) in pixels.

Rows follow ``stages.core.body.WHOLEBODY``: COCO-17, then 6 foot and 2 x 21 hand keypoints in
COCO-WholeBody order (its 68 face points are dropped).  A file with the body only leaves the foot and
hand rows at confidence 0.  Accepted JSON layouts (the first person with the most visible keypoints is used):
- COCO-17: ``{"keypoints": [x, y, v] * 17}``, a COCO annotation file ``{"annotations": [...]}``,
  ``[[x, y, c], ...]`` (17 rows, or 17 x 2 without confidence), or tehor's own ``human/keypoints.json``
  (17 or 65 rows).
- COCO-WholeBody (ViTPose / RTMPose / DWPose wholebody): 133 keypoints in any of the layouts above, or
  a COCO-WholeBody annotation with ``keypoints`` (17), ``foot_kpts``, ``lefthand_kpts``, ``righthand_kpts``.
- OpenPose: ``{"people": [{"pose_keypoints_2d": [...]}]}`` with BODY_25 (75 numbers; its 6 foot points are
  kept) or COCO-18 (54), plus ``hand_left_keypoints_2d`` / ``hand_right_keypoints_2d`` (63 each) when present.
COCO visibility flags v (0 unlabelled, 1 occluded, 2 visible) become confidences 0, 0.5, 1; scores in
[0, 1] are kept.  Coordinates that all lie in [0, 1.5] are taken as normalized and scaled to pixels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stages.base import UsageError
from stages.core.body import BODY_ROWS, WHOLEBODY

# BODY_25 / COCO-18 index of each COCO-17 keypoint.
FROM_BODY25 = [0, 16, 15, 18, 17, 5, 2, 6, 3, 7, 4, 12, 9, 13, 10, 14, 11]
FROM_COCO18 = [0, 15, 14, 17, 16, 5, 2, 6, 3, 7, 4, 11, 8, 12, 9, 13, 10]
FROM_BODY25_FEET = [19, 20, 21, 22, 23, 24]  # LBigToe, LSmallToe, LHeel, RBigToe, RSmallToe, RHeel
N_FEET, N_HAND = 6, 21
N_KEYPOINTS = len(WHOLEBODY)  # 65
FACE_SLICE = slice(23, 91)  # COCO-WholeBody rows dropped (68 face points)
MIN_VISIBLE = 5
VISIBLE = 0.1  # confidence above which a keypoint counts as visible


def _as_people(data, path: Path) -> list[tuple[np.ndarray, str]]:
    """Candidate (array, layout) pairs from any supported JSON structure."""
    if isinstance(data, dict):
        if "people" in data:
            out = []
            for person in data["people"] or []:
                flat = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
                if flat is not None:
                    hands = []
                    for side in ("left", "right"):
                        h = np.asarray(person.get(f"hand_{side}_keypoints_2d") or np.zeros(3 * N_HAND), dtype=np.float64)
                        if h.size != 3 * N_HAND:
                            raise UsageError(f"{path}: OpenPose hand_{side}_keypoints_2d has {h.size} numbers; "
                                             f"expected {3 * N_HAND} (21 x, y, score)")
                        hands.append(h.reshape(-1))
                    out.append((np.concatenate([np.asarray(flat, dtype=np.float64).reshape(-1)] + hands), "openpose+hands"))
            if not out:
                raise UsageError(f"{path}: OpenPose file with no person (empty 'people' or no pose_keypoints_2d)")
            return out
        if "annotations" in data:
            anns = [a for a in data["annotations"] if isinstance(a, dict) and "keypoints" in a]
            if not anns:
                raise UsageError(f"{path}: COCO annotation file with no 'keypoints' entry")
            return [_coco_entry(a) for a in anns]
        if "keypoints" in data:
            return [_coco_entry(data)]
        raise UsageError(f"{path}: no 'keypoints', 'annotations' or 'people' key; expected COCO-17 or OpenPose JSON")
    if isinstance(data, list):
        if data and isinstance(data[0], dict):
            return [p for d in data for p in _as_people(d, path)]
        return [(np.asarray(data, dtype=np.float64), "coco")]
    raise UsageError(f"{path}: expected a JSON object or list of keypoints")


def _coco_entry(d: dict) -> tuple[np.ndarray, str]:
    """A COCO(-WholeBody) person dict -> (flat keypoints, layout); a WholeBody annotation's parts are joined
    into the 133-point order (face points zero: they are dropped anyway)."""
    body = np.asarray(d["keypoints"], dtype=np.float64).reshape(-1)
    if body.size == 51 and any(k in d for k in ("foot_kpts", "lefthand_kpts", "righthand_kpts")):
        parts = [np.asarray(d.get(k) or np.zeros(3 * n), dtype=np.float64).reshape(-1)
                 for k, n in (("foot_kpts", N_FEET), ("face_kpts", 68), ("lefthand_kpts", N_HAND), ("righthand_kpts", N_HAND))]
        return np.concatenate([body] + parts), "coco"
    return body, "coco"


def pad_keypoints(k: np.ndarray) -> np.ndarray:
    """(17, 3) or (65, 3) -> (65, 3): the foot and hand rows of a body-only array at confidence 0."""
    k = np.asarray(k)
    if k.shape[0] == N_KEYPOINTS:
        return k
    out = np.zeros((N_KEYPOINTS, k.shape[1]), dtype=k.dtype)
    out[: k.shape[0]] = k
    return out


def _coco_visibility(k: np.ndarray) -> np.ndarray:
    """COCO flags v in {0, 1, 2} (with some 2) -> confidences 0 / 0.5 / 1; scores are kept."""
    v = k[:, 2]
    if set(np.unique(v)).issubset({0.0, 1.0, 2.0}) and (v == 2).any():
        k[:, 2] = np.select([v == 2, v == 1], [1.0, 0.5], 0.0)
    return k


def _to_wholebody(a: np.ndarray, layout: str, path: Path) -> np.ndarray:
    flat = a.reshape(-1)
    if layout != "openpose+hands" and flat.size in (75, 54):  # BODY_25 / COCO-18 rows outside a "people" file
        flat, layout = np.concatenate([flat, np.zeros(6 * N_HAND)]), "openpose+hands"
    if layout == "openpose+hands":
        body, hands = flat[: flat.size - 6 * N_HAND], flat[flat.size - 6 * N_HAND:]
        if body.size == 75:
            b = body.reshape(25, 3)
            k = np.concatenate([b[FROM_BODY25], b[FROM_BODY25_FEET], hands.reshape(2 * N_HAND, 3)])
        elif body.size == 54:
            k = np.concatenate([body.reshape(18, 3)[FROM_COCO18], np.zeros((N_FEET, 3)), hands.reshape(2 * N_HAND, 3)])
        else:
            raise UsageError(f"{path}: OpenPose pose_keypoints_2d has {body.size} numbers; expected 75 (BODY_25) or 54 (COCO-18)")
        return k
    if flat.size in (133 * 3, 133 * 2):
        k = flat.reshape(133, -1)
        k = np.concatenate([k[: FACE_SLICE.start], k[FACE_SLICE.stop:]])
    elif flat.size in (N_KEYPOINTS * 3, N_KEYPOINTS * 2, 51, 34):
        k = flat.reshape(flat.size // (3 if flat.size in (N_KEYPOINTS * 3, 51) else 2), -1)
    else:
        raise UsageError(f"{path}: {flat.size} numbers per person; expected 17 COCO keypoints as x,y,v (51) or x,y (34), "
                         "133 COCO-WholeBody keypoints (399 or 266), or OpenPose BODY_25 (75)")
    if k.shape[1] == 2:
        k = np.concatenate([k, np.ones((len(k), 1))], 1)
    return pad_keypoints(_coco_visibility(k.copy()))


def load_keypoints(path: Path, width: int, height: int) -> np.ndarray:
    """Keypoints (65, 3) float32 (x px, y px, confidence in [0, 1]; rows: WHOLEBODY); UsageError with a
    one-line reason."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--keypoints {path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UsageError(f"--keypoints {path}: not valid JSON ({e})")
    try:
        people = [_to_wholebody(a, layout, path) for a, layout in _as_people(data, path)]
    except (TypeError, ValueError) as e:
        raise UsageError(f"--keypoints {path}: keypoints are not numbers ({e})")
    people.sort(key=lambda k: -int((k[:, 2] > VISIBLE).sum()))
    k = people[0].astype(np.float64)
    if not np.isfinite(k).all():
        raise UsageError(f"--keypoints {path}: contains NaN or infinite values; mark missing keypoints with confidence 0")
    k[:, 2] = np.clip(k[:, 2], 0.0, 1.0)
    vis = k[:, 2] > VISIBLE
    if not vis.any():
        raise UsageError(f"--keypoints {path}: every keypoint is invisible (confidence 0); nothing to fit")
    if vis[BODY_ROWS].sum() < MIN_VISIBLE:
        raise UsageError(f"--keypoints {path}: only {int(vis[BODY_ROWS].sum())} visible body keypoints; the fit needs at "
                         f"least {MIN_VISIBLE} of the 17 COCO ones")
    if max(width, height) > 10 and np.abs(k[vis, :2]).max() <= 1.5:
        k[:, 0] *= width
        k[:, 1] *= height
    inside = (k[vis, 0] > -0.5 * width) & (k[vis, 0] < 1.5 * width) & (k[vis, 1] > -0.5 * height) & (k[vis, 1] < 1.5 * height)
    if not inside.all():
        raise UsageError(f"--keypoints {path}: keypoints lie far outside the {width}x{height} image; "
                         "are they for another image size?")
    return k.astype(np.float32)


def keypoints_record(k: np.ndarray, source: str, width: int, height: int, fitted: np.ndarray | None = None) -> dict:
    """What ``human/keypoints.json`` holds (readable back by :func:`load_keypoints`)."""
    k = pad_keypoints(k)
    rec = {"format": "wholebody65", "names": list(WHOLEBODY), "keypoints": np.round(k, 3).tolist(), "source": source,
           "image_size": [int(width), int(height)]}
    if fitted is not None:
        rec["fitted"] = np.round(pad_keypoints(fitted), 3).tolist()
    return rec
