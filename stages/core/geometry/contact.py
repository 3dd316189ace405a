"""Contact maps and contact scores (paper section 4.2).

Predicted contact: human vertices within ``thresh`` (5 cm) of the object *surface* (exact
point-to-triangle distance, or nearest point when the object is a point cloud).  Scores are
precision / recall / F1 over the GT human's vertices; the treatment of samples where the GT has
no contact is an explicit policy (:data:`NO_CONTACT_POLICIES`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from stages.core.geometry.nearest import closest_on_mesh, nearest_distance, nearest_index
from stages.core.geometry.sampling import as_vf

__all__ = ["contact_vertices", "contact_f1", "transfer_contact", "nearest_distance", "NO_CONTACT_POLICIES"]

NO_CONTACT_POLICIES = {
    "skip": "samples whose GT has no contact vertex get f1/precision/recall = null and are left out of means",
    "score": "GT without contact: F1 = 1 if the prediction has no contact either, else 0",
}


def contact_vertices(human_verts: Any, object_mesh: Any, thresh: float = 0.05) -> np.ndarray:
    """(V,) bool: human vertices within ``thresh`` metres of the object surface (mesh-like or (Q,3) points)."""
    pts = np.asarray(human_verts.detach().cpu() if hasattr(human_verts, "detach") else human_verts, np.float64)
    pts = pts.reshape(-1, 3)
    if isinstance(object_mesh, (np.ndarray, torch.Tensor)):
        with torch.no_grad():
            return (nearest_distance(torch.from_numpy(pts), object_mesh) < thresh).numpy()
    return closest_on_mesh(pts, object_mesh, max_distance=thresh).distance < thresh


def contact_f1(pred: np.ndarray, gt: np.ndarray, no_contact: str = "skip") -> dict:
    """Precision, recall, F1 of a predicted contact map vs the GT one (both (V,) bool on the same vertices).

    With GT contact: P = TP / |pred| (0 when nothing is predicted), R = TP / |gt|, F1 = 2PR/(P+R)
    (0 when P + R = 0).  Without GT contact, see :data:`NO_CONTACT_POLICIES`.
    Returns ``{"precision", "recall", "f1", "tp", "n_pred", "n_gt", "gt_has_contact"}``.
    """
    if no_contact not in NO_CONTACT_POLICIES:
        raise ValueError(f"contact_f1: unknown no-contact policy {no_contact!r} ({' | '.join(NO_CONTACT_POLICIES)})")
    pred = np.asarray(pred, dtype=bool).reshape(-1)
    gt = np.asarray(gt, dtype=bool).reshape(-1)
    if pred.shape != gt.shape:
        raise ValueError(f"contact_f1: prediction has {pred.size} labels, GT has {gt.size}")
    tp, n_pred, n_gt = int((pred & gt).sum()), int(pred.sum()), int(gt.sum())
    out = {"tp": tp, "n_pred": n_pred, "n_gt": n_gt, "gt_has_contact": n_gt > 0}
    if n_gt == 0:
        if no_contact == "skip":
            return out | {"precision": None, "recall": None, "f1": None}
        score = 1.0 if n_pred == 0 else 0.0
        return out | {"precision": score, "recall": score, "f1": score}
    p = tp / n_pred if n_pred else 0.0
    r = tp / n_gt
    f1 = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return out | {"precision": p, "recall": r, "f1": f1}


def transfer_contact(target_verts: Any, source_mesh: Any, source_labels: np.ndarray) -> np.ndarray:
    """Carry per-vertex labels from one topology to another (e.g. Anny prediction -> SMPL-X GT).

    Each target vertex (T, 3) takes the label of the vertex of ``source_mesh``'s closest
    triangle that is nearest to its closest surface point.  ``source_mesh`` may also be a (V, 3)
    point cloud (then: label of the nearest point).  Returns (T,) labels.
    """
    labels = np.asarray(source_labels)
    tv = np.asarray(target_verts, dtype=np.float64).reshape(-1, 3)
    if isinstance(source_mesh, np.ndarray) or isinstance(source_mesh, torch.Tensor):
        src = np.asarray(source_mesh, dtype=np.float64).reshape(-1, 3)
        return labels[nearest_index(tv, src)]
    v, f = as_vf(source_mesh)
    if len(labels) != len(v):
        raise ValueError(f"transfer_contact: {len(labels)} labels for {len(v)} source vertices")
    hit = closest_on_mesh(tv, (v, f))
    corners = f[hit.face]  # (T, 3)
    dist = np.linalg.norm(v[corners] - hit.point[:, None], axis=2)
    return labels[corners[np.arange(len(tv)), dist.argmin(axis=1)]]
