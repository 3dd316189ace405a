"""Pictures of a reconstruction: meshes rendered (as surface Gaussians) over the input or from a side.

``comparison_strip`` makes the benchmark's picture: input | before | after | turntable frame,
where before/after are the initial and final human (blue) and object (orange) meshes over the
dimmed input image, and the turntable frame shows the final state from ``azimuth`` degrees.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from stages.core.camera import Camera
from stages.core.gaussians import Gaussians
from stages.synth.surface import surface_gaussians

HUMAN_RGB = np.array([0.45, 0.62, 0.9])
OBJECT_RGB = np.array([0.95, 0.55, 0.2])


def _shaded(mesh: trimesh.Trimesh, rgb: np.ndarray, n: int, seed: int) -> Gaussians:
    """Surface Gaussians coloured by ``rgb`` times a fixed headlight-ish shading of the vertex normals."""
    nrm = np.asarray(mesh.vertex_normals)
    light = np.array([0.3, -0.5, -0.8])
    light /= np.linalg.norm(light)
    shade = 0.45 + 0.55 * np.clip(np.abs(nrm @ light), 0, 1)
    colors = np.clip(shade[:, None] * rgb[None], 0, 1)
    return surface_gaussians(np.asarray(mesh.vertices), np.asarray(mesh.faces), n, colors=colors, seed=seed)


def render_meshes(human: trimesh.Trimesh, obj: trimesh.Trimesh, cam: Camera, viewmat: torch.Tensor | None = None,
                  background: np.ndarray | None = None, n: int = 30000) -> np.ndarray:
    """(H, W, 3) float32: human and object meshes from ``viewmat`` (default: the input camera)."""
    from stages.core.render import render

    g = Gaussians.cat([_shaded(human, HUMAN_RGB, n, 0), _shaded(obj, OBJECT_RGB, max(n // 4, 2000), 1)])
    bg = torch.as_tensor(background if background is not None else np.full(3, 0.97), dtype=torch.float32)
    with torch.no_grad():
        r = render(g, viewmat if viewmat is not None else torch.eye(4), cam.K, cam.width, cam.height, background=bg)
    return r.rgb.clamp(0, 1).numpy()


def turntable_viewmat(centre: np.ndarray, azimuth_deg: float) -> torch.Tensor:
    """(4, 4) world-to-camera for the input camera orbited by ``azimuth_deg`` about the vertical
    (world -y) axis through ``centre``: ``x_cam = R (x - centre) + centre``."""
    from stages.synth.posing import rotvec_to_matrix

    R = rotvec_to_matrix([0.0, np.radians(azimuth_deg), 0.0])
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(centre) - R @ np.asarray(centre)
    return torch.as_tensor(M, dtype=torch.float32)


def comparison_strip(image: np.ndarray, cam: Camera, before: tuple[trimesh.Trimesh, trimesh.Trimesh],
                     after: tuple[trimesh.Trimesh, trimesh.Trimesh], azimuth: float = 60.0) -> np.ndarray:
    """(H, 4W, 3): input | before | after | turntable frame of the final state."""
    dim = 0.35 * image + 0.6
    b = render_meshes(*before, cam, background=dim)
    a = render_meshes(*after, cam, background=dim)
    centre = np.concatenate([np.asarray(after[0].vertices), np.asarray(after[1].vertices)]).mean(0)
    t = render_meshes(*after, cam, viewmat=turntable_viewmat(centre, azimuth))
    return np.concatenate([image, b, a, t], axis=1).astype(np.float32)
