"""``human/preview.png``: the input, and the fitted human rendered over it with both keypoint sets."""

from __future__ import annotations

import numpy as np
import torch

from stages.core.body import BodyParams, HumanGaussians
from stages.core.camera import Camera

# limbs for drawing (rows of stages.core.body.WHOLEBODY): COCO-17, ankle -> toes / heel, wrist -> each finger
SKELETON = [(5, 7), (7, 9), (6, 8), (8, 10), (5, 6), (5, 11), (6, 12), (11, 12), (11, 13), (13, 15), (12, 14),
            (14, 16), (0, 5), (0, 6), (15, 17), (15, 18), (15, 19), (16, 20), (16, 21), (16, 22)]
for _root in (23, 44):  # left / right hand: its wrist row, then 4 rows per finger
    SKELETON += [(_root if k == 0 else _root + 1 + 4 * f + k - 1, _root + 1 + 4 * f + k) for f in range(5) for k in range(4)]


def draw_keypoints(img8: np.ndarray, kp: np.ndarray, color, min_conf: float = 0.1, radius: int = 3) -> None:
    """Keypoints (17 or 65 rows; x, y[, confidence]) and their limbs; hand and foot points drawn smaller."""
    import cv2

    def shown(i: int) -> bool:
        return kp.shape[1] < 3 or kp[i, 2] > min_conf

    for a, b in SKELETON:
        if b < len(kp) and shown(a) and shown(b):
            cv2.line(img8, tuple(int(v) for v in kp[a, :2]), tuple(int(v) for v in kp[b, :2]), color, 1, cv2.LINE_AA)
    for i, p in enumerate(kp):
        if shown(i):
            cv2.circle(img8, (int(p[0]), int(p[1])), radius if i < 17 else max(1, radius - 2), color, -1, cv2.LINE_AA)


def make_preview(image: np.ndarray, hg: HumanGaussians, params: BodyParams, camera: Camera, keypoints: np.ndarray | None,
                 fitted: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(preview uint8 (H, 2W, 3): input | fit overlay, rendered alpha (H, W) float)."""
    from stages.core.imageio import to_uint8
    from stages.core.render import render

    H, W = image.shape[:2]
    with torch.no_grad():
        out = render(hg.posed(params), torch.eye(4), camera.K, W, H)
    rgb, alpha = out.rgb.numpy(), out.alpha.numpy()
    overlay = image * (1 - 0.8 * alpha[..., None]) + rgb * 0.8 * alpha[..., None]
    left, right = to_uint8(image).copy(), to_uint8(overlay).copy()
    if keypoints is not None:
        draw_keypoints(left, keypoints, (0, 200, 0))
        draw_keypoints(right, keypoints, (0, 200, 0), radius=2)
    if fitted is not None:
        draw_keypoints(right, fitted, (230, 30, 30), radius=2)
    return np.concatenate([left, right], 1), alpha
