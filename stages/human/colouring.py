"""Colour the human Gaussians from the image (paper §3.2, embedded backend).

Anchors whose posed centre is visible — in front of the rendered depth (within ``depth_tol``),
on a surface facing the camera, and inside the (slightly eroded) human mask — take the image
colour at their projection (bilinear).  Occluded anchors get a smooth fill: an inverse-distance
weighted mean of the ``k`` nearest visible anchors in the canonical space (so a hidden arm
takes the colour of the visible parts of that arm, not of the torso in front of it).
"""

from __future__ import annotations

import numpy as np
import torch

from stages.core.body import BodyParams, HumanGaussians
from stages.core.camera import Camera
from stages.core.rotations import quat_to_matrix


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W, C) image at (N, 2) pixel coordinates (x, y; pixel centres at integers) -> (N, C)."""
    H, W = image.shape[:2]
    x = np.clip(uv[:, 0], 0, W - 1)
    y = np.clip(uv[:, 1], 0, H - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def colour_anchors(hg: HumanGaussians, params: BodyParams, image: np.ndarray, mask: np.ndarray | None, camera: Camera,
                   depth_tol: float = 0.03, k: int = 8, erode_px: int = 2) -> tuple[torch.Tensor, np.ndarray]:
    """Return (rgb (N, 3) float32 tensor, visible (N,) bool)."""
    import cv2
    from scipy.spatial import cKDTree

    from stages.core.render import render

    H, W = image.shape[:2]
    with torch.no_grad():
        g = hg.posed(params)
        depth = render(g, torch.eye(4), camera.K, W, H).depth.numpy()
        means = g.means.numpy()
        normals = (quat_to_matrix(g.quats)[:, :, 2]).numpy()  # local z of the surface discs
    z = means[:, 2]
    uv = np.stack([camera.fx * means[:, 0] / np.maximum(z, 1e-6) + camera.cx,
                   camera.fy * means[:, 1] / np.maximum(z, 1e-6) + camera.cy], 1)
    px = np.round(uv).astype(int)
    inside = (z > 1e-3) & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    pxc = np.clip(px, 0, [W - 1, H - 1])
    d_at = depth[pxc[:, 1], pxc[:, 0]]
    front = (d_at > 0) & (z <= d_at + depth_tol)
    facing = np.abs((normals * means).sum(1)) / np.maximum(np.linalg.norm(means, axis=1), 1e-9) > 0.2
    visible = inside & front & facing
    if mask is not None:
        m = mask.astype(np.uint8)
        if erode_px > 0:
            m = cv2.erode(m, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
        visible &= m[pxc[:, 1], pxc[:, 0]] > 0
    rgb = hg.rgb.detach().numpy().astype(np.float32).copy()
    if visible.any():
        rgb[visible] = sample_bilinear(image.astype(np.float32), uv[visible])
        hidden = ~visible
        if hidden.any():
            with torch.no_grad():
                canon = hg.canonical().means.numpy()
            tree = cKDTree(canon[visible])
            kk = min(k, int(visible.sum()))
            dist, idx = tree.query(canon[hidden], k=kk)
            dist, idx = dist.reshape(len(dist), -1), idx.reshape(len(idx), -1)
            w = 1.0 / np.maximum(dist, 1e-4)
            w /= w.sum(1, keepdims=True)
            rgb[hidden] = (w[..., None] * rgb[visible][idx]).sum(1)
    return torch.from_numpy(np.clip(rgb, 0.0, 1.0)), visible
