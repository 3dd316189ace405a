"""A project-made synthetic object scene: a known, asymmetric, coloured mesh at a known pose.

Used by tests and bench/ to check the pose init and the masks without downloaded data.  The
mesh (an L-shaped block with a knob, faces coloured by their normal's direction) has no proper
rotational symmetry, so rotation errors need no symmetry correction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.core.mesh_io import canonicalize, with_vertex_colors
from stages.object.pose import random_rotations
from stages.object.raster import render_mesh

# colour of a face by its dominant normal direction: +x, -x, +y, -y, +z, -z
AXIS_COLORS = np.array(
    [[0.9, 0.2, 0.2], [0.2, 0.8, 0.8], [0.2, 0.8, 0.2], [0.8, 0.2, 0.8], [0.2, 0.3, 0.9], [0.9, 0.8, 0.2]],
    np.float32,
)


def asymmetric_mesh():
    """Canonical (centred, unit diagonal) L-block + knob with per-vertex colours by face normal."""
    import trimesh

    parts = [
        trimesh.creation.box(extents=[1.0, 0.3, 0.45], transform=trimesh.transformations.translation_matrix([0, 0.35, 0])),
        trimesh.creation.box(extents=[0.3, 1.0, 0.45], transform=trimesh.transformations.translation_matrix([-0.35, 0, 0])),
        trimesh.creation.box(extents=[0.25, 0.25, 0.3], transform=trimesh.transformations.translation_matrix([0.3, 0.0, -0.3])),
    ]
    parts = [p.subdivide() for p in parts]
    # unshared vertices per face so that each face gets one flat colour
    verts, faces, colors = [], [], []
    off = 0
    for p in parts:
        tri = np.asarray(p.vertices)[p.faces]
        n = np.asarray(p.face_normals)
        axis = np.abs(n).argmax(1)
        sign = (np.take_along_axis(n, axis[:, None], 1)[:, 0] < 0).astype(int)
        col = AXIS_COLORS[axis * 2 + sign]
        verts.append(tri.reshape(-1, 3))
        faces.append(off + np.arange(len(tri) * 3).reshape(-1, 3))
        colors.append(np.repeat(col, 3, axis=0))
        off += len(tri) * 3
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    mesh = with_vertex_colors(mesh, np.concatenate(colors))
    return canonicalize(mesh).mesh


@dataclass
class ObjectScene:
    """image (H, W, 3), mask (H, W) bool, K (3, 3), true pose R (3, 3), t (3,), s, the canonical mesh."""

    image: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    s: float
    mesh: object


def textured_background(h: int, w: int, seed: int) -> np.ndarray:
    """A smooth random colour field with mild noise (so GrabCut and inpainting see some texture)."""
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.random((6, 6, 3)).astype(np.float32) * 0.5 + 0.25
    bg = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    bg += rng.normal(0, 0.02, size=bg.shape).astype(np.float32)
    return np.clip(bg, 0, 1)


def make_object_scene(seed: int, size: int = 192, mesh=None, s: float = 0.5, depth: float = 2.0) -> ObjectScene:
    """Render ``mesh`` (default :func:`asymmetric_mesh`) at a random rotation near the image centre."""
    rng = np.random.default_rng(seed)
    mesh = asymmetric_mesh() if mesh is None else mesh
    from stages.core.mesh_io import vertex_colors

    f = 1.2 * size
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    R = random_rotations(1, seed=seed)[0]
    t = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), depth * rng.uniform(0.9, 1.1)])
    verts = s * np.asarray(mesh.vertices) @ R.T + t
    bg = textured_background(size, size, seed + 1000)
    r = render_mesh(verts, np.asarray(mesh.faces), K, size, size, vertex_colors=vertex_colors(mesh), shade=False)
    image = np.where(r.alpha[..., None], r.rgb, bg)
    return ObjectScene(image=image.astype(np.float32), mask=r.alpha, K=K, R=R, t=t, s=s, mesh=mesh)


def jittered_box(mask: np.ndarray, frac: float, seed: int) -> tuple[int, int, int, int]:
    """The mask's bbox with each edge moved by up to ``frac`` x the box size (clipped to the image)."""
    rng = np.random.default_rng(seed)
    ys, xs = np.nonzero(mask)
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    w, h = x1 - x0, y1 - y0
    d = rng.uniform(-frac, frac, size=4) * np.array([w, h, w, h])
    H, W = mask.shape
    bx = np.array([x0, y0, x1, y1]) + d
    bx = np.clip(np.round(bx), 0, [W, H, W, H]).astype(int)
    return int(bx[0]), int(bx[1]), int(bx[2]), int(bx[3])
