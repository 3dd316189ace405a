"""Mesh pictures: the input-camera view of the scene turned about its vertical axis (CPU rasterizer).

Turntable convention: the scene is rotated by ``azimuth`` degrees about the world vertical axis
(-y is up, OpenCV) through its bounding-box centre and seen from the input camera, so azimuth 0
is the input view and 90 / 180 / 270 look at the person's side / back / other side.
"""

from __future__ import annotations

import math

import numpy as np


def turntable(points: np.ndarray, center: np.ndarray, azimuth_deg: float) -> np.ndarray:
    """(N, 3) points rotated by ``azimuth_deg`` about the vertical (y) axis through ``center`` (3,)."""
    a = math.radians(azimuth_deg)
    R = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    return (np.asarray(points, np.float64) - center) @ R.T + center


def render_views(verts: np.ndarray, faces: np.ndarray, colors: np.ndarray, camera, size: int,
                 azimuths=(0.0, 90.0), background: float | np.ndarray = 1.0) -> list[np.ndarray]:
    """One (H, W, 3) float32 image per azimuth.  verts (V, 3) world = camera frame, faces (F, 3),
    colors (V, 3) in [0, 1]; ``camera``: stages.core.camera.Camera or None (60 degree FoV square);
    images are scaled so that the longer side is ``size`` pixels.  Flat shading with a headlight.
    ``background``: a grey level or an (h, w, 3) image in [0, 1] (resized to the render)."""
    from stages.core.camera import Camera
    from stages.object.raster import render_mesh

    if camera is None:
        camera = Camera.from_fov(size, size)
    scale = size / max(camera.width, camera.height)
    cam = camera.scaled(max(16, round(camera.width * scale)), max(16, round(camera.height * scale)))
    K = cam.K.double().numpy()
    if isinstance(background, np.ndarray):
        from PIL import Image

        im8 = Image.fromarray((np.clip(background, 0, 1) * 255 + 0.5).astype(np.uint8))
        background = np.asarray(im8.resize((cam.width, cam.height), Image.BILINEAR), np.float32) / 255.0
    center = 0.5 * (verts.min(0) + verts.max(0))
    colors = np.asarray(colors, np.float32)
    return [render_mesh(turntable(verts, center, az), faces, K, cam.width, cam.height, colors,
                        background=background, shade=True).rgb for az in azimuths]


def render_preview(hv, hf, hc, ov, of, oc, camera, size: int) -> np.ndarray:
    """Front view (input camera) | side view (scene turned 90 degrees).  -> (H, 2W, 3) float32."""
    verts = np.concatenate([hv, ov])
    faces = np.concatenate([hf, of + len(hv)])
    colors = np.concatenate([hc, oc])
    return np.concatenate(render_views(verts, faces, colors, camera, size, (0.0, 90.0)), axis=1)
