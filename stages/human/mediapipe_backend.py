"""MediaPipe person segmentation and pose (optional: ``pip install mediapipe``), imported lazily.

Uses the bundled legacy "solutions" Pose model (no separate model download).  Landmarks are
mapped to COCO-17; their visibility scores become confidences.
"""

from __future__ import annotations

import numpy as np

from stages.base import BackendUnavailable, StageFailed

# MediaPipe Pose landmark index of each COCO-17 keypoint.
MEDIAPIPE_TO_COCO17 = [0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28]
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
    """(COCO-17 keypoints (17, 3) px + confidence, person mask (H, W) bool or None) for a float RGB image."""
    pose = _solutions()
    H, W = image.shape[:2]
    rgb8 = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    with pose.Pose(static_image_mode=True, model_complexity=2, enable_segmentation=want_mask) as model:
        res = model.process(rgb8)
    if res.pose_landmarks is None:
        raise StageFailed("MediaPipe found no person in input.png; pass --keypoints FILE (COCO-17 or OpenPose JSON)")
    lm = res.pose_landmarks.landmark
    kp = np.array([[lm[i].x * W, lm[i].y * H, lm[i].visibility] for i in MEDIAPIPE_TO_COCO17], dtype=np.float32)
    mask = None
    if want_mask and res.segmentation_mask is not None:
        mask = np.asarray(res.segmentation_mask) > 0.5
    return kp, mask
