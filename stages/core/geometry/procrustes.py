"""Similarity alignment: Umeyama Procrustes with correspondences, and ICP when topologies differ.

A :class:`Similarity` maps ``x -> s * R @ x + t`` (same convention as ``object/pose.json``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Similarity:
    """x -> s * R @ x + t.  R (3, 3) proper rotation, t (3,), s > 0."""

    s: float
    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def identity() -> "Similarity":
        return Similarity(1.0, np.eye(3), np.zeros(3))

    @staticmethod
    def translation(t) -> "Similarity":
        return Similarity(1.0, np.eye(3), np.asarray(t, dtype=np.float64).reshape(3))

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3)."""
        return self.s * np.asarray(x, dtype=np.float64) @ self.R.T + self.t

    def compose(self, inner: "Similarity") -> "Similarity":
        """self after inner."""
        return Similarity(self.s * inner.s, self.R @ inner.R, self.s * self.R @ inner.t + self.t)

    def to_dict(self) -> dict:
        return {"s": float(self.s), "R": self.R.tolist(), "t": self.t.tolist(), "convention": "x -> s * R @ x + t"}


def similarity_procrustes(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
                          allow_scale: bool = True) -> Similarity:
    """Least-squares similarity with dst_i ~ s R src_i + t (Umeyama 1991).  src, dst (N, 3), N >= 3.

    ``weights`` (N,) optional non-negative.  ``allow_scale=False`` gives the rigid fit (s = 1).
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise ValueError(f"procrustes: {len(src)} source points vs {len(dst)} target points")
    if len(src) < 3:
        raise ValueError("procrustes: need at least 3 corresponding points")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs  # (3, 3) = sum w dst' src'^T
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var_s = float((w * (xs**2).sum(1)).sum())
    s = float(np.trace(np.diag(S) @ D) / var_s) if allow_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return Similarity(s, R, t)


def icp_similarity(src: np.ndarray, dst: np.ndarray, init: Similarity | None = None, iters: int = 50,
                   allow_scale: bool = True, tol: float = 1e-7) -> Similarity:
    """Similarity aligning point set ``src`` (N,3) to ``dst`` (M,3) without correspondences.

    Symmetric ICP: each iteration pairs every source point with its nearest target point and
    every target point with its nearest source point, and solves :func:`similarity_procrustes`
    on both pair sets (the symmetric pairing stops the scale from collapsing).  Starts from
    ``init`` (default: centroid translation).  Local method: a good ``init`` matters.
    """
    from scipy.spatial import cKDTree

    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    T = init or Similarity.translation(dst.mean(0) - src.mean(0))
    dst_tree = cKDTree(dst)
    prev = np.inf
    for _ in range(iters):
        moved = T.apply(src)
        d1, i1 = dst_tree.query(moved)
        d2, i2 = cKDTree(moved).query(dst)
        err = float(np.mean(d1**2) + np.mean(d2**2))
        a = np.concatenate([src, src[i2]])
        b = np.concatenate([dst[i1], dst])
        T = similarity_procrustes(a, b, allow_scale=allow_scale)
        if abs(prev - err) < tol * max(err, 1e-12):
            break
        prev = err
    return T
