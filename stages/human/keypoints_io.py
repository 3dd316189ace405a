"""2D keypoint files -> COCO-17 arrays (17, 3) of (x, y, confidence) in pixels.

Accepted JSON layouts (the first person with the most visible keypoints is used):
- COCO-17: ``{"keypoints": [x, y, v] * 17}``, a COCO annotation file ``{"annotations": [...]}``,
  ``[[x, y, c], ...]`` (17 rows, or 17 x 2 without confidence), or tehor's own ``human/keypoints.json``.
- OpenPose: ``{"people": [{"pose_keypoints_2d": [...]}]}`` with BODY_25 (75 numbers) or COCO-18 (54).
COCO visibility flags v (0 unlabelled, 1 occluded, 2 visible) become confidences 0, 0.5, 1; scores in
[0, 1] are kept.  Coordinates that all lie in [0, 1.5] are taken as normalized and scaled to pixels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stages.base import UsageError
from stages.core.body import COCO17

# BODY_25 / COCO-18 index of each COCO-17 keypoint.
FROM_BODY25 = [0, 16, 15, 18, 17, 5, 2, 6, 3, 7, 4, 12, 9, 13, 10, 14, 11]
FROM_COCO18 = [0, 15, 14, 17, 16, 5, 2, 6, 3, 7, 4, 11, 8, 12, 9, 13, 10]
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
                    out.append((np.asarray(flat, dtype=np.float64), "openpose"))
            if not out:
                raise UsageError(f"{path}: OpenPose file with no person (empty 'people' or no pose_keypoints_2d)")
            return out
        if "annotations" in data:
            anns = [a for a in data["annotations"] if isinstance(a, dict) and "keypoints" in a]
            if not anns:
                raise UsageError(f"{path}: COCO annotation file with no 'keypoints' entry")
            return [(np.asarray(a["keypoints"], dtype=np.float64), "coco") for a in anns]
        if "keypoints" in data:
            return [(np.asarray(data["keypoints"], dtype=np.float64), "coco")]
        raise UsageError(f"{path}: no 'keypoints', 'annotations' or 'people' key; expected COCO-17 or OpenPose JSON")
    if isinstance(data, list):
        if data and isinstance(data[0], dict):
            return [p for d in data for p in _as_people(d, path)]
        return [(np.asarray(data, dtype=np.float64), "coco")]
    raise UsageError(f"{path}: expected a JSON object or list of keypoints")


def _to_coco17(a: np.ndarray, layout: str, path: Path) -> np.ndarray:
    flat = a.reshape(-1)
    if layout == "openpose" or flat.size in (75, 54):
        if flat.size == 75:
            return flat.reshape(25, 3)[FROM_BODY25]
        if flat.size == 54:
            return flat.reshape(18, 3)[FROM_COCO18]
        raise UsageError(f"{path}: OpenPose pose_keypoints_2d has {flat.size} numbers; expected 75 (BODY_25) or 54 (COCO-18)")
    if flat.size == 51:
        k = flat.reshape(17, 3).copy()
        v = k[:, 2]
        if set(np.unique(v)).issubset({0.0, 1.0, 2.0}) and (v == 2).any():
            k[:, 2] = np.select([v == 2, v == 1], [1.0, 0.5], 0.0)
        return k
    if flat.size == 34:
        return np.concatenate([flat.reshape(17, 2), np.ones((17, 1))], 1)
    raise UsageError(f"{path}: {flat.size} numbers per person; expected 17 COCO keypoints as x,y,v (51) or x,y (34), "
                     "or OpenPose BODY_25 (75)")


def load_keypoints(path: Path, width: int, height: int) -> np.ndarray:
    """COCO-17 (17, 3) float32 (x px, y px, confidence in [0, 1]); UsageError with a one-line reason."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--keypoints {path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UsageError(f"--keypoints {path}: not valid JSON ({e})")
    try:
        people = [_to_coco17(a, layout, path) for a, layout in _as_people(data, path)]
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
    if vis.sum() < MIN_VISIBLE:
        raise UsageError(f"--keypoints {path}: only {int(vis.sum())} visible keypoints; the fit needs at least {MIN_VISIBLE}")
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
    rec = {"format": "coco17", "names": list(COCO17), "keypoints": np.round(k, 3).tolist(), "source": source,
           "image_size": [int(width), int(height)]}
    if fitted is not None:
        rec["fitted"] = np.round(fitted, 3).tolist()
    return rec
