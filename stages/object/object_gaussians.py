"""Mesh -> canonical object Gaussians (paper §3.2, §S6.1).

Centroids on the surface (area-uniform samples, or the mesh vertices as in the paper), colours
from the mesh's vertex colours / texture or, for uncoloured meshes, from the image's visible
object pixels under a given pose; tangential scales from the local sample spacing, thin along
the surface normal, oriented so the Gaussian's z axis is the normal.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from stages.core.gaussians import Gaussians
from stages.core.mesh_io import sample_surface, surface_colors, vertex_colors
from stages.object.pose import matrix_to_quat

DEFAULT_N = 20_000
VISIBILITY_MAX_FACES = 50_000


def mesh_to_gaussians(mesh, n: int = DEFAULT_N, image: np.ndarray | None = None, K: np.ndarray | None = None,
                      pose: tuple[np.ndarray, np.ndarray, float] | None = None, mask: np.ndarray | None = None,
                      placement: str = "area", color_source: str = "auto", opacity: float = 0.95,
                      thinness: float = 0.1, scale_factor: float = 0.7, seed: int = 0) -> Gaussians:
    """Canonical object Gaussians from a (canonical) ``trimesh.Trimesh``.

    n: number of Gaussians for ``placement="area"`` (ignored for ``"vertices"``: one per vertex).
    image (H, W, 3) float in [0, 1], K (3, 3), pose (R (3,3), t (3,), s), mask (H, W) bool: used
    to colour Gaussians from the image when ``color_source`` is "image", or "auto" and the mesh
    has no colour variation.  thinness: normal scale / tangential scale.  scale_factor:
    tangential sigma / mean distance to the 3 nearest neighbours.
    Returns Gaussians with means (N, 3), quats (N, 4) wxyz, log_scales (N, 3), opacity_logits (N,), rgb (N, 3).
    """
    if placement not in ("area", "vertices"):
        raise ValueError(f"placement must be 'area' or 'vertices', got {placement!r}")
    if color_source not in ("auto", "mesh", "image"):
        raise ValueError(f"color_source must be auto, mesh or image, got {color_source!r}")
    if placement == "vertices":
        points = np.asarray(mesh.vertices, np.float64)
        normals = np.asarray(mesh.vertex_normals, np.float64)
        colors = vertex_colors(mesh)
    else:
        points, face_index, bary = sample_surface(mesh, n, seed=seed)
        normals = np.asarray(mesh.face_normals, np.float64)[face_index]
        colors = surface_colors(mesh, face_index, bary)
    use_image = color_source == "image" or (
        color_source == "auto" and (colors is None or float(colors.std(axis=0).max()) < 0.02)
    )
    if use_image and image is not None and K is not None and pose is not None:
        colors = colors_from_image(mesh, points, normals, image, K, pose, mask)
    elif color_source == "image":
        raise ValueError("color_source='image' needs image, K and pose")
    if colors is None:
        colors = np.full((len(points), 3), 0.6, np.float32)

    spacing = local_spacing(points)
    sigma_t = np.maximum(spacing * scale_factor, 1e-5)
    log_scales = np.log(np.stack([sigma_t, sigma_t, np.maximum(sigma_t * thinness, 1e-6)], axis=1))
    quats = matrix_to_quat(frames_from_normals(normals))
    p = float(np.clip(opacity, 1e-4, 1 - 1e-4))
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return Gaussians(
        means=f32(points),
        quats=f32(quats),
        log_scales=f32(log_scales),
        opacity_logits=torch.full((len(points),), math.log(p / (1 - p)), dtype=torch.float32),
        rgb=f32(np.clip(colors, 0, 1)),
    )


def local_spacing(points: np.ndarray, k: int = 3) -> np.ndarray:
    """Mean distance (N,) from each point to its ``k`` nearest other points."""
    from scipy.spatial import cKDTree

    if len(points) <= 1:
        return np.full(len(points), 0.01)
    k = min(k, len(points) - 1)
    d, _ = cKDTree(points).query(points, k=k + 1)
    return np.asarray(d[:, 1:], np.float64).mean(axis=1)


def frames_from_normals(normals: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) whose third column is the unit normal (N, 3) (degenerate normals -> +z)."""
    n = np.asarray(normals, np.float64)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 1e-12, n / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(helper, n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return np.stack([t1, t2, n], axis=2)


def colors_from_image(mesh, points: np.ndarray, normals: np.ndarray, image: np.ndarray, K: np.ndarray,
                      pose: tuple[np.ndarray, np.ndarray, float], mask: np.ndarray | None = None) -> np.ndarray:
    """Colour canonical surface points (N, 3) from the image pixels where they are visible under ``pose``.

    Visible = facing the camera and the rasterized (flat, per-face) depth at the projected pixel is
    within 8% of the object size of the point's depth (and inside ``mask`` when given).  Hidden points get the median colour of the visible object pixels.
    """
    from stages.core.mesh_io import cluster_decimate
    from stages.object.raster import project, render_mesh

    R, t, s = pose
    mesh = cluster_decimate(mesh, VISIBILITY_MAX_FACES)  # the depth test needs no more detail
    h, w = image.shape[:2]
    cam = s * points @ np.asarray(R).T + t
    verts_cam = s * np.asarray(mesh.vertices) @ np.asarray(R).T + t
    r = render_mesh(verts_cam, np.asarray(mesh.faces), K, w, h)
    uv = project(cam, K)
    px = np.clip(np.floor(uv).astype(int), 0, [w - 1, h - 1])
    inside_img = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (cam[:, 2] > 0)
    d_img = r.depth[px[:, 1], px[:, 0]]
    n_cam = normals @ np.asarray(R).T
    facing = (n_cam * cam).sum(axis=1) < 0  # normal points towards the camera
    visible = inside_img & facing & (np.abs(d_img - cam[:, 2]) < 0.08 * s)
    obj_pixels = r.alpha if mask is None else (mask & r.alpha if (mask & r.alpha).any() else mask)
    if mask is not None:
        visible &= mask[px[:, 1], px[:, 0]]
    fill = np.median(image[obj_pixels], axis=0) if obj_pixels.any() else np.full(3, 0.6)
    colors = np.tile(np.asarray(fill, np.float32), (len(points), 1))
    colors[visible] = image[px[visible, 1], px[visible, 0]]
    return colors


def view_directions(n: int) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere (Fibonacci lattice), (n, 3)."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def fit_gaussians_to_mesh(g: Gaussians, mesh, n_views: int = 360, steps: int | None = None, size: int = 64,
                          lr: float = 0.01, distance: float = 2.0, fov_deg: float = 40.0, seed: int = 0,
                          backend: str = "auto", progress=None) -> tuple[Gaussians, list[float]]:
    """Optimize colours, opacities and scales of canonical Gaussians to match renders of the mesh (paper §S6.1).

    Targets: the (flat, vertex-coloured) mesh rendered by :mod:`stages.object.raster` from ``n_views``
    viewpoints spread uniformly on a sphere of radius ``distance`` (the paper uses 360), on white.
    Each Adam step renders one view with ``stages.core.render`` and takes L1 on colour + 0.5 L1 on
    alpha.  Means stay on the surface (not optimized).  Returns (new Gaussians, per-step losses).
    """
    from stages.core.camera import look_at
    from stages.core.render import render
    from stages.object.raster import render_mesh

    steps = n_views if steps is None else steps
    f = 0.5 * size / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    Kt = torch.tensor(K, dtype=torch.float32)
    verts = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces)
    colors = vertex_colors(mesh)
    dirs = view_directions(n_views)
    views = []
    for d in dirs:
        M = look_at(torch.tensor(d * distance, dtype=torch.float32), torch.zeros(3)).double().numpy()
        cam = verts @ M[:3, :3].T + M[:3, 3]
        r = render_mesh(cam, faces, K, size, size, vertex_colors=colors, background=1.0)
        views.append((torch.tensor(M, dtype=torch.float32), torch.from_numpy(r.rgb), torch.from_numpy(r.alpha.astype(np.float32))))
    params = {
        "rgb": g.rgb.detach().clone().requires_grad_(True),
        "opacity_logits": g.opacity_logits.detach().clone().requires_grad_(True),
        "log_scales": g.log_scales.detach().clone().requires_grad_(True),
    }
    opt = torch.optim.Adam([{"params": [params["rgb"]], "lr": lr}, {"params": [params["opacity_logits"]], "lr": 5 * lr},
                            {"params": [params["log_scales"]], "lr": 0.5 * lr}])
    order = np.random.default_rng(seed).permutation(max(steps, n_views))[:steps] % n_views
    white = torch.ones(3)
    losses = []
    for k in order:
        viewmat, target_rgb, target_alpha = views[int(k)]
        cur = Gaussians(g.means.detach(), g.quats.detach(), params["log_scales"], params["opacity_logits"], params["rgb"])
        out = render(cur, viewmat, Kt, size, size, background=white, backend=backend)
        loss = (out.rgb - target_rgb).abs().mean() + 0.5 * (out.alpha - target_alpha).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            params["rgb"].clamp_(0.0, 1.0)
        losses.append(float(loss.detach()))
        if progress is not None:
            progress(1)
    fitted = Gaussians(g.means.detach(), g.quats.detach(), params["log_scales"].detach(), params["opacity_logits"].detach(),
                       params["rgb"].detach())
    return fitted, losses
