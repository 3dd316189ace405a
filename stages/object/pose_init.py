"""Weight-free object pose initialization: rotation search + box-solved translation + mask-IoU refinement.

For each candidate rotation R the translation (or the scale) is solved so that the projected
mesh's bounding box matches the mask's box: either the metric size ``s`` is known (``--size-m``
or the category table) and the depth follows, or the depth is known (tied to the human's depth
when the caption names contact, or read from a depth map) and ``s`` follows.  Candidates are
scored by silhouette IoU against the mask in a low-resolution crop; the best ``top_k`` (32) are
re-scored with the image colours when the mesh is coloured (this breaks the front/back flip that a
silhouette alone cannot see), and the best ``N_REFINE`` (12) of those are refined by local rotation
hill-climbing on the same score.

All arrays numpy: vertices (V, 3) canonical, faces (F, 3), K (3, 3), mask (H, W) bool, image (H, W, 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stages.object.pose import axis_angle_to_matrix, uniform_rotations
from stages.object.raster import mask_iou, render_mesh, silhouette

SEARCH_SIZE = 96  # longest side (pixels) of the crop in which candidates are scored
COLOR_WEIGHT = 0.5
# finalists hill-climbed (5 until session 14): 512 candidates lie ~20 degrees apart, so the one nearest the true
# rotation can start 6th-12th and only win after refinement (docs/departures.md, session 14)
N_REFINE = 12


@dataclass
class PoseEstimate:
    """R (3, 3), t (3,), s (metres, bbox diagonal), score (IoU - colour term), iou at search resolution."""

    R: np.ndarray
    t: np.ndarray
    s: float
    score: float
    iou: float
    info: dict = field(default_factory=dict)


@dataclass
class SearchView:
    """The crop of the image the search works in: K_crop (3, 3), mask (h, w) bool, image (h, w, 3) or None."""

    K: np.ndarray
    mask: np.ndarray
    image: np.ndarray | None
    box: np.ndarray  # mask bbox in crop pixels (x0, y0, x1, y1), pixel-edge coordinates
    ignore: np.ndarray | None = None  # (h, w) bool: pixels left out of the IoU (possible occluders: the human)


def mask_box(mask: np.ndarray) -> np.ndarray:
    """(x0, y0, x1, y1) of a bool mask in continuous pixel-edge coordinates (x1 exclusive)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError("object mask is empty")
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)


def make_search_view(mask: np.ndarray, K: np.ndarray, image: np.ndarray | None = None,
                     size: int = SEARCH_SIZE, margin: float = 0.5, ignore: np.ndarray | None = None) -> SearchView:
    """Crop around the mask box (``margin`` x its size on each side) and resize to ``size`` px."""
    import cv2

    x0, y0, x1, y1 = mask_box(mask)
    side = max(x1 - x0, y1 - y0) * (1 + 2 * margin)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    left, top = cx - side / 2, cy - side / 2
    scale = size / side
    # crop pixel = (orig - [left, top]) * scale
    A = np.array([[scale, 0, -left * scale], [0, scale, -top * scale]], np.float64)
    crop_mask = cv2.warpAffine(mask.astype(np.float32), A, (size, size), flags=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR) > 0.5
    if not crop_mask.any():
        crop_mask = cv2.warpAffine(mask.astype(np.float32), A, (size, size), flags=cv2.INTER_LINEAR) > 0.25
    crop_ignore = None
    if ignore is not None:
        crop_ignore = cv2.warpAffine(ignore.astype(np.float32), A, (size, size), flags=cv2.INTER_LINEAR) > 0.5
        crop_ignore &= ~crop_mask
    crop_img = None
    if image is not None:
        crop_img = cv2.warpAffine(np.asarray(image, np.float32), A, (size, size), flags=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    Kc = np.array(K, np.float64).copy()
    Kc[0, 0] *= scale
    Kc[1, 1] *= scale
    Kc[0, 2] = (Kc[0, 2] - left) * scale
    Kc[1, 2] = (Kc[1, 2] - top) * scale
    box = (np.array([x0, y0, x1, y1]) - np.array([left, top, left, top])) * scale
    return SearchView(K=Kc, mask=crop_mask, image=crop_img, box=box, ignore=crop_ignore)


def solve_placement(verts: np.ndarray, R: np.ndarray, K: np.ndarray, box: np.ndarray, s: float | None = None,
                    depth: float | None = None, iters: int = 6) -> tuple[np.ndarray, float]:
    """Translation t (3,) and scale s making the projected bbox of ``s * R @ verts + t`` match ``box``.

    Exactly one of ``s`` (metric size known; depth solved) or ``depth`` (object-centre z known;
    size solved) is given.  Fixed-point iteration on the box centre and diagonal (a few steps
    converge: the box of a perspective projection is nearly affine in (x/z, y/z, 1/z)).
    """
    if (s is None) == (depth is None):
        raise ValueError("give exactly one of s or depth")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    bw, bh = box[2] - box[0], box[3] - box[1]
    bdiag = math.hypot(bw, bh)
    bcx, bcy = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    P = verts @ R.T  # rotated, unit-size
    if s is None:
        z = float(depth)
        ext = np.ptp(P[:, :2], axis=0)
        s = float(z * bdiag / max(math.hypot(fx * ext[0], fy * ext[1]), 1e-9))
    else:
        ext = np.ptp(P[:, :2], axis=0) * s
        z = float(math.hypot(fx * ext[0], fy * ext[1]) / max(bdiag, 1e-9))
    t = np.array([(bcx - cx) * z / fx, (bcy - cy) * z / fy, z])
    for _ in range(iters):
        Q = s * P + t
        zq = np.maximum(Q[:, 2], 1e-6)
        u = fx * Q[:, 0] / zq + cx
        v = fy * Q[:, 1] / zq + cy
        pdiag = math.hypot(np.ptp(u), np.ptp(v))
        ratio = pdiag / max(bdiag, 1e-9)
        pcx, pcy = 0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max())
        if depth is None:  # move along the depth to fix the size
            t[2] = t[2] * ratio
        else:  # grow the object about its centre to fix the size
            s = s / ratio
        t[0] += (bcx - pcx) * t[2] / fx
        t[1] += (bcy - pcy) * t[2] / fy
        if abs(ratio - 1) < 1e-4 and abs(bcx - pcx) < 1e-3 and abs(bcy - pcy) < 1e-3:
            break
    return t, float(s)


def _color_error(view: SearchView, verts_cam: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> float:
    """Mean L1 colour difference between the flat-coloured render and the image over their overlap (0..1)."""
    h, w = view.mask.shape
    r = render_mesh(verts_cam, faces, view.K, w, h, vertex_colors=colors)
    both = r.alpha & view.mask  # colours compared on visible object pixels only
    if both.sum() < 4:
        return 1.0
    return float(np.abs(r.rgb[both] - view.image[both]).mean())


def score_pose(view: SearchView, verts: np.ndarray, faces: np.ndarray, R, t, s, colors=None) -> tuple[float, float]:
    """(score, iou) of a pose in the search crop; score = IoU - COLOR_WEIGHT * colour error when coloured."""
    h, w = view.mask.shape
    cam = s * verts @ np.asarray(R).T + t
    sil = silhouette(cam, faces, view.K, w, h)
    iou = mask_iou(sil, view.mask, view.ignore)
    score = iou
    if colors is not None and view.image is not None:
        score = iou - COLOR_WEIGHT * _color_error(view, cam, faces, colors)
    return score, iou


def search_pose(verts: np.ndarray, faces: np.ndarray, mask: np.ndarray, K: np.ndarray, *,
                size_m: float | None = None, depth_m: float | None = None, image: np.ndarray | None = None,
                colors: np.ndarray | None = None, n_rotations: int = 512, top_k: int = 32,
                refine_steps: int = 3, n_refine: int = N_REFINE, rotations: np.ndarray | None = None, progress=None,
                ignore: np.ndarray | None = None) -> PoseEstimate:
    """Best pose of a canonical mesh for an object mask.

    verts (V, 3) canonical (unit diagonal), faces (F, 3); give ``size_m`` (bbox diagonal, metres)
    or ``depth_m`` (object-centre depth).  ``colors`` (V, 3) and ``image`` (H, W, 3) switch on
    the colour term for the final candidates.  ``n_rotations`` >= 64 candidates (super-Fibonacci).
    ``ignore`` (H, W) bool: pixels where the object may be hidden (the human mask), left out of the IoU.
    ``n_refine``: how many of the ``top_k`` finalists (best first) are hill-climbed.
    """
    if n_rotations < 1:
        raise ValueError("n_rotations must be >= 1")
    view = make_search_view(mask, K, image, ignore=ignore)
    use_color = colors is not None and image is not None and _has_color_variation(colors)
    cands = uniform_rotations(n_rotations) if rotations is None else np.asarray(rotations)
    scored = []
    for i, R in enumerate(cands):
        t, s = solve_placement(verts, R, view.K, view.box, s=size_m, depth=depth_m)
        _, iou = score_pose(view, verts, faces, R, t, s)
        scored.append((iou, i, t, s))
        if progress is not None and i % 64 == 63:
            progress(64)
    scored.sort(key=lambda x: -x[0])
    finalists = []
    for iou, i, t, s in scored[:top_k]:
        sc, _ = score_pose(view, verts, faces, cands[i], t, s, colors if use_color else None)
        finalists.append(PoseEstimate(cands[i], t, s, sc, iou))
    finalists.sort(key=lambda p: -p.score)
    refined = [
        refine_rotation(view, verts, faces, p, size_m=size_m, depth_m=depth_m, colors=colors if use_color else None,
                        levels=refine_steps)
        for p in finalists[:n_refine]
    ]
    best = max(refined, key=lambda p: p.score)
    best.info.update({"candidates": int(len(cands)), "search_iou": best.iou, "color_term": bool(use_color)})
    # report t, s in the full image's camera: the crop only rescales pixels, so depth and size are shared
    return best


def refine_rotation(view: SearchView, verts, faces, start: PoseEstimate, *, size_m=None, depth_m=None, colors=None,
                    levels: int = 3, tries: int = 16, seed: int = 0) -> PoseEstimate:
    """Hill-climb the rotation with random axis perturbations of 16, 8, 4 ... degrees (placement re-solved)."""
    rng = np.random.default_rng(seed)
    best = start
    step = math.radians(16.0)
    for _ in range(levels):
        for _round in range(4):
            improved = False
            axes = rng.normal(size=(tries, 3))
            axes /= np.linalg.norm(axes, axis=1, keepdims=True)
            for a in axes:
                R = axis_angle_to_matrix(a * step) @ best.R
                t, s = solve_placement(verts, R, view.K, view.box, s=size_m, depth=depth_m)
                sc, iou = score_pose(view, verts, faces, R, t, s, colors)
                if sc > best.score + 1e-6:
                    best = PoseEstimate(R, t, s, sc, iou, dict(best.info))
                    improved = True
            if not improved:
                break
        step /= 2.0
    return best


def _has_color_variation(colors: np.ndarray) -> bool:
    return float(np.asarray(colors).std(axis=0).max()) > 0.02
