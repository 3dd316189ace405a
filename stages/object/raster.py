"""A small CPU triangle rasterizer (OpenCV fills) for mesh silhouettes, colours and depth.

Used where the pose search needs hundreds of cheap, exact silhouettes of a mesh and where a
mesh has to be seen as pixels (visibility for colouring Gaussians, previews, synthetic
fixtures).  Not differentiable: gradient refinement goes through ``stages.core.render``.

Vertices are given in camera coordinates (OpenCV axes); faces behind ``near`` are dropped.
Colour/depth rendering uses the painter's algorithm (faces sorted far to near), exact for
non-intersecting faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUBPIXEL_BITS = 4  # cv2 fixed-point shift: 1/16 pixel vertex precision


@dataclass
class MeshRender:
    """rgb (H, W, 3) float32, alpha (H, W) bool, depth (H, W) float32 (inf outside), face_id (H, W) int32 (-1 outside)."""

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    face_id: np.ndarray


def project(verts_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(V, 3) camera-space points -> (V, 2) pixel coordinates (pixel centres at integer + 0.5 convention of cv2: x = u - 0.5)."""
    z = np.maximum(verts_cam[:, 2], 1e-9)
    u = K[0, 0] * verts_cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * verts_cam[:, 1] / z + K[1, 2]
    return np.stack([u, v], axis=1)


def _fixed_point(uv: np.ndarray) -> np.ndarray:
    # cv2 pixel (i, j) covers [i, i+1) in continuous coordinates whose centre is i + 0.5
    return np.round((uv - 0.5) * (1 << SUBPIXEL_BITS)).astype(np.int32)


def _front_faces(verts_cam: np.ndarray, faces: np.ndarray, near: float) -> np.ndarray:
    zmin = verts_cam[faces][:, :, 2].min(axis=1)
    return np.nonzero(zmin > near)[0]


def silhouette(verts_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int, height: int,
               near: float = 1e-3) -> np.ndarray:
    """Binary silhouette (H, W) bool of a mesh: every pixel whose centre is covered, plus the pixels
    cv2 draws along the triangle edges (a rim of at most one pixel; tests compare to an exact reference)."""
    import cv2

    img = np.zeros((height, width), np.uint8)
    keep = _front_faces(verts_cam, faces, near)
    if len(keep) == 0:
        return img.astype(bool)
    uv = _fixed_point(project(verts_cam, K))
    tris = uv[faces[keep]]
    # skip faces entirely outside the image (cv2 clips the rest)
    lim = np.array([width, height]) << SUBPIXEL_BITS
    inside = ~((tris.max(1) < 0).any(1) | (tris.min(1) >= lim).any(1))
    for tri in tris[inside]:
        cv2.fillConvexPoly(img, tri, 1, lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
    return img.astype(bool)


def render_mesh(verts_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int, height: int,
                vertex_colors: np.ndarray | None = None, background: float | np.ndarray = 0.0,
                near: float = 1e-3, shade: bool = False) -> MeshRender:
    """Flat-shaded render: each face gets the mean colour of its vertices (V, 3) (or gray).

    ``shade``: multiply by a headlight term |n . view| (helps previews read as 3D).
    """
    import cv2

    rgb = np.empty((height, width, 3), np.float32)
    rgb[:] = np.asarray(background, np.float32)
    depth = np.full((height, width), np.inf, np.float32)
    face_id = np.full((height, width), -1, np.int32)
    keep = _front_faces(verts_cam, faces, near)
    if len(keep) == 0:
        return MeshRender(rgb, face_id >= 0, depth, face_id)
    tri_cam = verts_cam[faces[keep]]
    order = np.argsort(-tri_cam[:, :, 2].mean(axis=1))  # far first
    keep, tri_cam = keep[order], tri_cam[order]
    uv = _fixed_point(project(verts_cam, K))
    tris = uv[faces[keep]]
    if vertex_colors is None:
        fcol = np.full((len(keep), 3), 0.6, np.float32)
    else:
        fcol = np.asarray(vertex_colors, np.float32)[faces[keep]].mean(axis=1)
    if shade:
        n = np.cross(tri_cam[:, 1] - tri_cam[:, 0], tri_cam[:, 2] - tri_cam[:, 0])
        c = tri_cam.mean(1)
        cosv = np.abs((n * c).sum(1)) / np.maximum(np.linalg.norm(n, axis=1) * np.linalg.norm(c, axis=1), 1e-12)
        fcol = fcol * (0.35 + 0.65 * cosv[:, None]).astype(np.float32)
    fdepth = tri_cam[:, :, 2].mean(axis=1).astype(np.float32)
    lim = np.array([width, height]) << SUBPIXEL_BITS
    for k in range(len(keep)):
        tri = tris[k]
        if (tri.max(0) < 0).any() or (tri.min(0) >= lim).any():
            continue
        cv2.fillConvexPoly(face_id, tri, int(k), lineType=cv2.LINE_8, shift=SUBPIXEL_BITS)
    inside = face_id >= 0
    local = face_id[inside]
    rgb[inside] = fcol[local]
    depth[inside] = fdepth[local]
    face_id[inside] = keep[local]
    return MeshRender(rgb, inside, depth, face_id)


def mask_iou(a: np.ndarray, b: np.ndarray, ignore: np.ndarray | None = None) -> float:
    """Intersection over union of two bool masks (1.0 when both are empty).

    ``ignore`` (bool, same shape): pixels left out of both counts, e.g. where the human may occlude the object.
    """
    if ignore is not None:
        keep = ~ignore
        a, b = a & keep, b & keep
    inter = np.logical_and(a, b).sum()
    union = np.logical_or(a, b).sum()
    return float(inter / union) if union else 1.0
