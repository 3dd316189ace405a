"""Weight-free depth cues: where along its viewing rays the object sits, judged against the fitted human.

The rotation search fixes the object's image footprint; what is left is one scale ``k`` about the
camera centre (``t -> k t``, ``s -> k s`` leaves the image unchanged).  Candidates for ``k``:

- **human contact**: the object centre at the mean depth of the caption's contact parts;
- **mirrored contact**: that depth mirrored about the pelvis.  A 2D keypoint fit cannot tell a limb
  reaching toward the camera from one reaching away (both project alike), so a flipped arm or leg
  puts the contact parts on the wrong side of the body and the object with them;
- the **size prior** (category table) when nothing else is known.

Evidence and constraints:

- **occlusion**: where the object mask covers the fitted body's silhouette the object is in front of
  the body; where the human mask covers the object's silhouette it is behind.  Among the contact
  candidates the one with clearly fewer violations wins (the plain contact depth on ties);
- **near relation** (no contact, not on the floor; "reaching toward", "catching" in the caption's
  relations): the size-prior depth is pulled toward the depth of the relation's part nearest to the
  object in the image (a product of log-normal priors: size spread ``SIZE_LOG_SIGMA``, nearness
  ``NEAR_LOG_SIGMA``);
- **floor**: the plane through the human's lowest vertex, normal to the body's down axis.  The object
  cannot sink below it (``k`` is clamped), and an object said to lie on the floor ("floor"/"ground"
  in the caption, or a floor-standing category such as a chair) with no contact is put on it.  The
  floor needs the object's lowest point, hence its rotation: it is skipped when the silhouette fit is
  poor (search IoU < ``FLOOR_MIN_IOU``).

Arrays: object vertices (V, 3) in the camera frame at the start pose, faces (F, 3), K (3, 3),
masks (H, W) bool, depth maps (H, W) float with inf where empty.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

HUMAN_CONTACT, MIRRORED_CONTACT = "human contact", "mirrored contact"  # the sources from the contact parts
FLOOR = "floor"  # the source when the floor plane alone set the depth (an object on the floor, no contact)
OCCLUSION_SIZE = 128  # longest side (pixels) of the maps the occlusion test renders
OCCLUSION_MARGIN_M = 0.03  # depth differences below this are no evidence either way
OCCLUSION_GAIN = 0.05  # the mirrored depth must lower the violation fraction by at least this much
FLOOR_TEXT = re.compile(r"\b(floor|ground)\b", re.IGNORECASE)
FLOOR_MIN_IOU = 0.8  # the floor uses the posed object's lowest point: only trusted when the silhouette fits
NEAR_RELATIONS = ("reaching toward", "catching", "throwing")  # the object is within reach of the subject parts
SIZE_LOG_SIGMA = 0.3  # spread of a category's true size about the table's (log metres)
NEAR_LOG_SIGMA = 0.3  # spread of the object's depth about the near part's depth (log metres): trusted as the size prior


@dataclass
class DepthChoice:
    """k: scale about the camera to apply to (t, s); source: the cue that set it; info: the evidence."""

    k: float
    source: str
    info: dict = field(default_factory=dict)


def floor_plane(vertices: np.ndarray, down: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit down axis n (3,), offset d): the floor is ``{x : n . x = d}`` through the lowest vertex (V, 3)."""
    n = np.asarray(down, np.float64)
    n = n / max(np.linalg.norm(n), 1e-12)
    return n, float((np.asarray(vertices, np.float64) @ n).max())


def floor_scale(points: np.ndarray, n: np.ndarray, d: float) -> float | None:
    """Scale k about the camera putting the lowest of ``points`` (N, 3) on the floor; None if it never gets there.

    The camera centre is the origin, so scaled points ``k p`` reach the floor ``n . x = d`` when
    ``k max(n . p) = d``; an object whose bottom is not below the camera (``max(n . p) <= 0``), or a
    camera below the floor (``d <= 0``), has no such k.
    """
    low = float((np.asarray(points, np.float64) @ n).max())
    if low <= 1e-6 or d <= 1e-6:
        return None
    return d / low


def occlusion_violation(obj_depth: np.ndarray, human_depth: np.ndarray, obj_mask: np.ndarray,
                        human_mask: np.ndarray, margin: float = OCCLUSION_MARGIN_M) -> float:
    """Fraction of the object's rendered pixels whose depth order contradicts the masks (0 = consistent).

    Violations: object pixels of the mask behind the body (the body would hide them), and human
    pixels (not object) where the rendered object is in front of the body (it would hide the human).
    """
    both = np.isfinite(obj_depth) & np.isfinite(human_depth)
    hidden_yet_seen = both & obj_mask & (human_depth < obj_depth - margin)
    covering_yet_unseen = both & human_mask & ~obj_mask & (obj_depth < human_depth - margin)
    n = max(int(np.isfinite(obj_depth).sum()), 1)
    return float(hidden_yet_seen.sum() + covering_yet_unseen.sum()) / n


def _small_view(K: np.ndarray, width: int, height: int, size: int = OCCLUSION_SIZE):
    """(K (3, 3), w, h) of the image shrunk so its longest side is at most ``size``."""
    f = min(1.0, size / max(width, height))
    Ks = np.array(K, np.float64).copy()
    Ks[:2] *= f
    return Ks, max(int(round(width * f)), 1), max(int(round(height * f)), 1)


def _resize_mask(mask: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    if mask.shape == (h, w):
        return mask
    return cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5


def mentions_floor(text: str | None) -> bool:
    """Whether a caption places the object on the floor / ground."""
    return bool(text) and FLOOR_TEXT.search(text) is not None


def from_contact(source: str | None) -> bool:
    """Whether a :class:`DepthChoice` source (as stored in pose.json, suffixes such as " + floor" included)
    took the depth from the contact parts."""
    return bool(source) and source.split(" + ")[0] in (HUMAN_CONTACT, MIRRORED_CONTACT)


def from_floor(source: str | None) -> bool:
    """Whether the floor plane alone set the depth (the object rests on the floor): then the depth is not free
    along the viewing rays, which would lift the object off the floor or sink it in.  A floor *clamp* of another
    cue (" + floor") is not: that object may still move up off the floor."""
    return source == FLOOR


def choose_depth(obj_verts: np.ndarray, obj_faces: np.ndarray, K: np.ndarray, obj_mask: np.ndarray,
                 human_mask: np.ndarray | None, human, centre_z: float, *, on_floor: bool = False,
                 fit_iou: float = 1.0) -> DepthChoice:
    """The object's depth scale k from the human (``stages.object.depth.HumanDepth`` or None).

    obj_verts (V, 3): the object in the camera frame at the size-prior pose (k = 1 keeps it);
    centre_z: that pose's centre depth (t_z); on_floor: the caption or category puts it on the floor;
    fit_iou: the rotation search's silhouette IoU -- below ``FLOOR_MIN_IOU`` the rotation (hence the
    object's lowest point) is too uncertain for the floor cue, which is then skipped.
    """
    from stages.object.raster import render_mesh

    if human is None:
        return DepthChoice(1.0, "size prior")
    info: dict = {}
    zc = human.contact_depth()
    cands: list[tuple[str, float]] = []
    if zc is not None:
        cands.append((HUMAN_CONTACT, zc / centre_z))
        if human.root is not None:
            zm = 2.0 * float(human.root[2]) - zc
            if zm > 0.1:
                cands.append((MIRRORED_CONTACT, zm / centre_z))
    k, source = (cands[0][1], cands[0][0]) if cands else (1.0, "size prior")
    h, w = obj_mask.shape
    if len(cands) > 1 and human_mask is not None:
        Ks, sw, sh = _small_view(K, w, h)
        hd = render_mesh(human.vertices, human.faces, Ks, sw, sh).depth
        om, hm = _resize_mask(obj_mask, sw, sh), _resize_mask(human_mask, sw, sh)
        scores = {}
        for name, kk in cands:
            od = render_mesh(kk * obj_verts, obj_faces, Ks, sw, sh).depth
            scores[name] = occlusion_violation(od, hd, om, hm)
        info["occlusion_violation"] = {n: round(v, 4) for n, v in scores.items()}
        if scores[MIRRORED_CONTACT] < scores[HUMAN_CONTACT] - OCCLUSION_GAIN:
            k, source = dict(cands)[MIRRORED_CONTACT], MIRRORED_CONTACT
    if zc is None and not on_floor and human.near_vertices:
        c = obj_verts.mean(0)
        near = human.nearest_part_depth(K, (K @ c)[:2] / max(float(c[2]), 1e-6))
        if near is not None and near[1] > 0:
            a, b = 1.0 / SIZE_LOG_SIGMA ** 2, 1.0 / NEAR_LOG_SIGMA ** 2
            log_z = (a * np.log(centre_z) + b * np.log(near[1])) / (a + b)
            k, source = float(np.exp(log_z)) / centre_z, f"size prior + near {near[0]}"
            info["near_part"] = {"part": near[0], "depth_m": round(near[1], 4)}
    if human.down is not None and fit_iou < FLOOR_MIN_IOU:
        info["floor_skipped"] = f"search IoU {fit_iou:.2f} < {FLOOR_MIN_IOU}"
    elif human.down is not None:
        n, d = floor_plane(human.vertices, human.down)
        kf = floor_scale(obj_verts, n, d)
        if kf is not None:
            info["floor_scale"] = round(kf, 4)
            if on_floor and zc is None:
                k, source = kf, FLOOR
            elif k > kf:
                k, source = kf, f"{source} + floor"
    info["depth_m"] = round(k * centre_z, 4)
    return DepthChoice(float(k), source, info)
