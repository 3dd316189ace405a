"""Random novel views for the appearance loss (paper §S6.2, "Appearance rendering").

Scene views: spherical coordinates around the scene centre with r ∈ [1.0, 2.5] m, elevation
∈ [−30°, 30°], azimuth ∈ [−180°, 180°] (uniform).  Upper-body views: around the body's spine
joint with r ∈ [0.7, 1.5] m and the same angle ranges.  Azimuth 0 / elevation 0 is the input
camera's side (``stages.core.camera.orbit_viewmat``).  Each step draws an upper-body view with
probability ``upper_body_prob`` (0.5 by default: the paper "additionally" uses them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from stages.core.camera import orbit_viewmat

SCENE_RADIUS = (1.0, 2.5)
UPPER_RADIUS = (0.7, 1.5)
ELEVATION_DEG = (-30.0, 30.0)
AZIMUTH_DEG = (-180.0, 180.0)
NOVEL_FOV_DEG = 60.0


@dataclass
class View:
    """A camera: viewmat (4, 4) world->camera, K (3, 3), size in pixels, and how it was drawn."""

    viewmat: torch.Tensor
    K: torch.Tensor
    width: int
    height: int
    kind: str  # "scene" | "upper" | "front" | "fixed"
    radius: float = 0.0
    elevation: float = 0.0
    azimuth: float = 0.0


def intrinsics(size: int, fov_deg: float = NOVEL_FOV_DEG) -> torch.Tensor:
    """(3, 3) square-pixel intrinsics for a ``size``² image with ``fov_deg`` field of view."""
    f = 0.5 * size / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])


def _uniform(lo_hi: tuple[float, float], generator: torch.Generator | None) -> float:
    lo, hi = lo_hi
    return lo + (hi - lo) * float(torch.rand((), generator=generator))


def orbit_view(center, radius: float, elevation: float, azimuth: float, size: int, kind: str = "fixed",
               fov_deg: float = NOVEL_FOV_DEG) -> View:
    return View(orbit_viewmat(center, radius, elevation, azimuth), intrinsics(size, fov_deg), size, size, kind,
                radius, elevation, azimuth)


def sample_view(scene_center: torch.Tensor, spine: torch.Tensor, size: int, generator: torch.Generator | None = None,
                upper_body_prob: float = 0.5, fov_deg: float = NOVEL_FOV_DEG) -> View:
    """One random view: an upper-body view around ``spine`` (3,) with probability ``upper_body_prob``,
    else a scene view around ``scene_center`` (3,)."""
    upper = float(torch.rand((), generator=generator)) < upper_body_prob
    radius = _uniform(UPPER_RADIUS if upper else SCENE_RADIUS, generator)
    elevation = _uniform(ELEVATION_DEG, generator)
    azimuth = _uniform(AZIMUTH_DEG, generator)
    center = (spine if upper else scene_center).detach().float()
    return orbit_view(center, radius, elevation, azimuth, size, "upper" if upper else "scene", fov_deg)


def camera_position(viewmat: torch.Tensor) -> torch.Tensor:
    """World position (3,) of a world->camera matrix's centre."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    return -R.T @ t
