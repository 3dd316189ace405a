"""Metric depth cues for the object pose: the human's depth (from ``human/body.npz``) and a
monocular depth model (ZoeDepth / Depth Anything / DPT through transformers, local weights)
aligned to the human's metric depth, as in the paper (§3.2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class HumanDepth:
    """The posed human in the camera frame: vertices (V, 3), faces (F, 3), and the contact-part vertex ids.

    root (3,): the pelvis joint; down (3,): the body's unit "down" axis in the camera frame (the
    body frame's +y turned by the global orientation) -- both None when unknown.
    """

    vertices: np.ndarray
    faces: np.ndarray
    contact_vertices: np.ndarray  # (C,) int; empty when the caption names no (known) part
    root: np.ndarray | None = None
    down: np.ndarray | None = None
    near_vertices: dict[str, np.ndarray] = field(default_factory=dict)  # part -> (P,) ids the object is near

    def nearest_part_depth(self, K: np.ndarray, pixel: np.ndarray) -> tuple[str, float] | None:
        """(part, mean camera z) of the ``near_vertices`` part whose image centroid is closest to ``pixel`` (2,)."""
        best = None
        for name, ids in self.near_vertices.items():
            if len(ids) == 0:
                continue
            c = self.vertices[ids].mean(0)
            uv = (K @ c)[:2] / max(c[2], 1e-6)
            d = float(np.linalg.norm(uv - np.asarray(pixel, np.float64)))
            if best is None or d < best[0]:
                best = (d, name, float(c[2]))
        return None if best is None else (best[1], best[2])

    def contact_depth(self) -> float | None:
        """Mean camera z of the contacting parts' vertices (None without contact)."""
        if len(self.contact_vertices) == 0:
            return None
        return float(np.mean(self.vertices[self.contact_vertices, 2]))

    def depth_map(self, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """(H, W) float32 depth of the human surface (inf where no human)."""
        from stages.object.raster import render_mesh

        return render_mesh(self.vertices, self.faces, K, width, height).depth


def load_human(body_path: Path, contact_parts: list[str], near_parts: list[str] = ()) -> HumanDepth:
    """Posed body vertices from a ``body.npz`` via ``stages.core.body``; raises ValueError/ImportError.

    contact_parts: the parts touching the object; near_parts: parts a caption relation puts the
    object near without touching (reaching toward, catching: the hands).
    """
    import torch

    from stages.core.body import BodyParams, load_body_model

    params = BodyParams.load(body_path)
    body = load_body_model(params.model)
    with torch.no_grad():
        out = body.forward(params)
    verts = out.vertices.detach().cpu().numpy().astype(np.float64)
    faces = body.faces.cpu().numpy().astype(np.int64)
    ids: list[int] = []
    for part in contact_parts:
        try:
            ids.extend(int(i) for i in body.part_vertices(part).tolist())
        except (KeyError, ValueError):
            continue
    from stages.object.pose import axis_angle_to_matrix

    root = out.joints[body.joint_index("pelvis")].detach().cpu().numpy().astype(np.float64)
    orient = params.global_orient.detach().cpu().numpy().astype(np.float64).reshape(3)
    down = axis_angle_to_matrix(orient) @ np.array([0.0, 1.0, 0.0])
    near: dict[str, np.ndarray] = {}
    for part in near_parts:
        try:
            near[part] = body.part_vertices(part).cpu().numpy().astype(np.int64)
        except (KeyError, ValueError):
            continue
    return HumanDepth(verts, faces, np.unique(np.asarray(ids, np.int64)), root=root, down=down, near_vertices=near)


@dataclass
class DepthPrediction:
    """depth (H, W) float32 at the image size; kind: "metric" or "inverse" (relative disparity)."""

    depth: np.ndarray
    kind: str
    model: str


def predict_depth(image: np.ndarray, model_dir: Path, device: str = "cpu") -> DepthPrediction:
    """Monocular depth with a transformers depth-estimation model from a local folder.

    ZoeDepth and Depth Anything "metric" models predict metres; other DPT / Depth Anything models
    predict relative inverse depth (disparity).  image (H, W, 3) float [0, 1].
    Raises ``stages.object.masks.ModelLoadError`` when the folder does not load.
    """
    import torch
    import torch.nn.functional as F
    from PIL import Image
    from transformers import AutoConfig, AutoImageProcessor, AutoModelForDepthEstimation

    from stages.object.masks import load_pretrained

    cfg = load_pretrained(AutoConfig, model_dir, "--depth-model")
    proc = load_pretrained(AutoImageProcessor, model_dir, "--depth-model")
    model = load_pretrained(AutoModelForDepthEstimation, model_dir, "--depth-model").to(device).eval()
    pil = Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8))
    inputs = proc(images=pil, return_tensors="pt").to(device)
    with torch.no_grad():
        pred = model(**inputs).predicted_depth
    if pred.ndim == 3:
        pred = pred[:, None]
    h, w = image.shape[:2]
    depth = F.interpolate(pred.float(), size=(h, w), mode="bilinear", align_corners=False)[0, 0].cpu().numpy()
    metric = cfg.model_type == "zoedepth" or getattr(cfg, "depth_estimation_type", "relative") == "metric"
    return DepthPrediction(depth.astype(np.float32), "metric" if metric else "inverse", cfg.model_type)


def align_depth(pred: DepthPrediction, reference: np.ndarray | None) -> tuple[np.ndarray | None, dict]:
    """Metric depth (H, W) from a prediction, least-squares aligned to a reference metric depth map.

    reference (H, W): human depth, inf where unknown.  Metric predictions get a scale only
    (depth ~ a * pred); inverse ones an affine fit in disparity (1/depth ~ a * pred + b).
    Returns (depth or None when an inverse prediction has no reference, info).
    """
    info: dict = {"kind": pred.kind, "model": pred.model}
    valid = None if reference is None else np.isfinite(reference) & (reference > 0) & np.isfinite(pred.depth)
    if valid is None or valid.sum() < 10:
        if pred.kind == "metric":
            info["aligned"] = False
            return np.maximum(pred.depth, 1e-3), info
        info["aligned"] = False
        return None, info
    x = pred.depth[valid].astype(np.float64)
    ref = reference[valid].astype(np.float64)
    if pred.kind == "metric":
        a = float((x * ref).sum() / max((x * x).sum(), 1e-12))
        depth = a * pred.depth
        info.update({"aligned": True, "scale": a})
    else:
        A = np.stack([x, np.ones_like(x)], axis=1)
        (a, b), *_ = np.linalg.lstsq(A, 1.0 / ref, rcond=None)
        disp = a * pred.depth + b
        disp_min = 1.0 / max(float(ref.max()) * 10.0, 1e-3)
        depth = 1.0 / np.maximum(disp, disp_min)
        info.update({"aligned": True, "scale": float(a), "shift": float(b)})
    return depth.astype(np.float32), info
