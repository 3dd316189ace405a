"""MediaPipe person segmentation and pose (optional: ``pip install mediapipe``), imported lazily.

Uses the bundled legacy "solutions" Pose model (no separate model download).  Its 33 landmarks are
mapped to tehor's 65 keypoint rows (``stages.core.body.WHOLEBODY``): the COCO-17 body, the heels and
foot tips (as the big toes), and per hand the wrist, index and pinky knuckles — three of the palm points
the fit uses; their visibility scores become confidences.
"""

from __future__ import annotations

import numpy as np

from stages.base import BackendUnavailable, StageFailed

# MediaPipe Pose landmark index of each COCO-17 keypoint.
MEDIAPIPE_TO_COCO17 = [0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28]
# ... and of the WHOLEBODY foot / hand rows it has ("foot index" = the foot's tip, next to the big toe's;
# "index" / "pinky" = those fingers' knuckles, MCP)
MEDIAPIPE_TO_WHOLEBODY = {"left_heel": 29, "right_heel": 30, "left_big_toe": 31, "right_big_toe": 32,
                          "left_hand_wrist": 15, "right_hand_wrist": 16, "left_index1": 19, "right_index1": 20,
                          "left_pinky1": 17, "right_pinky1": 18}
HINT = "pip install mediapipe  (or pass --keypoints FILE and --mask FILE)"


def available() -> bool:
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        return False
    return True


def _solutions():
    try:
        import mediapipe as mp
    except ImportError as e:
        raise BackendUnavailable(f"MediaPipe is not installed ({e})", hint=HINT)
    pose = getattr(getattr(mp, "solutions", None), "pose", None)
    if pose is None:
        raise BackendUnavailable("this MediaPipe build has no legacy solutions.pose API", hint="pip install 'mediapipe<0.10.30'")
    return pose


def detect(image: np.ndarray, want_mask: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """(keypoints (65, 3) px + confidence, person mask (H, W) bool or None) for a float RGB image."""
    pose = _solutions()
    H, W = image.shape[:2]
    rgb8 = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    with pose.Pose(static_image_mode=True, model_complexity=2, enable_segmentation=want_mask) as model:
        res = model.process(rgb8)
    if res.pose_landmarks is None:
        raise StageFailed("MediaPipe found no person in input.png; pass --keypoints FILE (COCO-17, COCO-WholeBody or OpenPose JSON)")
    lm = np.array([[p.x, p.y, p.visibility] for p in res.pose_landmarks.landmark], dtype=np.float64)
    kp = landmarks_to_keypoints(lm, W, H)
    mask = None
    if want_mask and res.segmentation_mask is not None:
        mask = np.asarray(res.segmentation_mask) > 0.5
    return kp, mask


def landmarks_to_keypoints(landmarks: np.ndarray, width: int, height: int) -> np.ndarray:
    """MediaPipe Pose landmarks (33, 3): normalized x, y and visibility -> keypoints (65, 3) px + confidence
    (rows MediaPipe has no landmark for at confidence 0)."""
    from stages.core.body import WHOLEBODY

    lm = np.asarray(landmarks, dtype=np.float64)
    out = np.zeros((len(WHOLEBODY), 3), dtype=np.float32)
    rows = list(range(len(MEDIAPIPE_TO_COCO17))) + [WHOLEBODY.index(n) for n in MEDIAPIPE_TO_WHOLEBODY]
    src = MEDIAPIPE_TO_COCO17 + list(MEDIAPIPE_TO_WHOLEBODY.values())
    out[rows] = lm[src] * [width, height, 1.0]
    return out
