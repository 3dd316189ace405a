"""Aligning a prediction to the GT before scoring (paper section 4.2: root; CHORE/BEHAVE: Procrustes).

- ``root``: translate the prediction so that its root (pelvis) lands on the GT root.  When either
  side lacks a pelvis, both sides use the area-weighted centroid of the human surface (point
  clouds: the mean point) — stated in the result.
- ``procrustes``: one similarity (s, R, t) fitted on the combined human + object.  With the same
  vertex count on both sides (same topology: e.g. SMPL-X vs SMPL-X and the GT object template)
  Umeyama on vertex correspondences; otherwise symmetric ICP on surface samples started from the
  root alignment.
- ``none``: scored as is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.core.geometry import Similarity, icp_similarity, sample_surface, similarity_procrustes
from stages.core.geometry.sampling import face_areas

ALIGN_MODES = ("root", "procrustes", "none")


@dataclass
class Shape:
    """A predicted or GT part: vertices (V, 3) and faces (F, 3) or None for a point cloud."""

    v: np.ndarray
    f: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        return self.f is not None

    def centroid(self) -> np.ndarray:
        if self.f is None or len(self.f) == 0:
            return self.v.mean(0)
        a = face_areas(self.v, self.f)
        return (a[:, None] * self.v[self.f].mean(1)).sum(0) / a.sum()

    def samples(self, n: int, seed: int) -> np.ndarray:
        return sample_surface((self.v, self.f), n, seed)[0] if self.is_mesh else self.v

    def moved(self, T: Similarity) -> "Shape":
        return Shape(T.apply(self.v), self.f)


def align(mode: str, pred_h: Shape, pred_o: Shape, gt_h: Shape, gt_o: Shape,
          pred_pelvis: np.ndarray | None, gt_pelvis: np.ndarray | None, n: int = 5000, seed: int = 0
          ) -> tuple[Similarity, dict]:
    """The similarity to apply to the prediction, and a description of how it was found."""
    if mode not in ALIGN_MODES:
        raise ValueError(f"unknown alignment {mode!r} ({' | '.join(ALIGN_MODES)})")
    if mode == "none":
        return Similarity.identity(), {"mode": "none"}
    if pred_pelvis is not None and gt_pelvis is not None:
        root = Similarity.translation(np.asarray(gt_pelvis, float) - np.asarray(pred_pelvis, float))
        root_desc = "pelvis translation (predicted body's root joint -> GT root joint)"
    else:
        root = Similarity.translation(gt_h.centroid() - pred_h.centroid())
        missing = "prediction" if pred_pelvis is None else "GT (meta.json pelvis)"
        root_desc = f"human surface centroid translation (no pelvis for the {missing})"
    if mode == "root":
        return root, {"mode": "root", "method": root_desc, "transform": root.to_dict()}
    if (pred_h.is_mesh and pred_o.is_mesh and len(pred_h.v) == len(gt_h.v) and len(pred_o.v) == len(gt_o.v)):
        T = similarity_procrustes(np.concatenate([pred_h.v, pred_o.v]), np.concatenate([gt_h.v, gt_o.v]))
        method = "Umeyama similarity on vertex correspondences of the combined human + object"
    else:
        src = np.concatenate([pred_h.samples(n, seed), pred_o.samples(n, seed)])
        dst = np.concatenate([gt_h.samples(n, seed), gt_o.samples(n, seed)])
        T = icp_similarity(src, dst, init=root)
        method = (f"symmetric ICP similarity on {n} + {n} surface samples of the combined human + object "
                  f"(topologies differ), started from {root_desc}")
    return T, {"mode": "procrustes", "method": method, "transform": T.to_dict()}
