"""Pinhole cameras in the OpenCV convention (x right, y down, z forward; world = input camera).

``viewmat`` is the 4x4 world-to-camera matrix, ``K`` the 3x3 intrinsics.  ``camera.json`` in a
workspace stores ``fx fy cx cy width height`` (and where the focal length came from).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch

DEFAULT_FOV_DEG = 60.0  # horizontal-or-vertical FoV along the image's longer side, when nothing is known


@dataclass
class Camera:
    """Intrinsics (fx, fy, cx, cy in pixels) + image size + world-to-camera viewmat (4, 4)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    viewmat: torch.Tensor | None = None

    @property
    def K(self) -> torch.Tensor:
        """(3, 3) float32 intrinsics."""
        return torch.tensor([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def world_to_cam(self) -> torch.Tensor:
        return self.viewmat if self.viewmat is not None else torch.eye(4)

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized to width x height."""
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height, self.viewmat)

    @staticmethod
    def from_fov(width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG) -> "Camera":
        """Square pixels, principal point at the centre, ``fov_deg`` across the longer side."""
        f = 0.5 * max(width, height) / math.tan(math.radians(fov_deg) / 2)
        return Camera(f, f, width / 2, height / 2, width, height)

    @staticmethod
    def from_focal_35mm(width: int, height: int, focal_35mm: float) -> "Camera":
        """From an EXIF 35 mm-equivalent focal length (36 mm across the longer side)."""
        f = focal_35mm / 36.0 * max(width, height)
        return Camera(f, f, width / 2, height / 2, width, height)

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    @staticmethod
    def from_dict(d: dict) -> "Camera":
        return Camera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))

    @staticmethod
    def load(path: Path) -> "Camera":
        return Camera.from_dict(json.loads(Path(path).read_text()))


def look_at(eye, target, up=(0.0, -1.0, 0.0)) -> torch.Tensor:
    """World-to-camera (4, 4) for a camera at ``eye`` looking at ``target`` (OpenCV axes; ``up`` is world up, -y)."""
    eye = torch.as_tensor(eye, dtype=torch.float32)
    target = torch.as_tensor(target, dtype=torch.float32)
    up = torch.as_tensor(up, dtype=torch.float32)
    z = target - eye
    z = z / z.norm().clamp_min(1e-12)
    x = torch.linalg.cross(-up, z)  # camera x (right) = down x forward (OpenCV: x = y × z)
    if x.norm() < 1e-6:  # looking straight along up: pick any perpendicular
        x = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0]) if abs(float(z[2])) < 0.9 else torch.tensor([1.0, 0.0, 0.0]), z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)  # camera y (down) = forward x right
    R = torch.stack([x, y, z])  # rows: camera axes in world coordinates
    M = torch.eye(4)
    M[:3, :3] = R
    M[:3, 3] = -R @ eye
    return M


def orbit_viewmat(center, radius: float, elevation_deg: float, azimuth_deg: float) -> torch.Tensor:
    """Camera on a sphere around ``center`` looking at it.

    Azimuth 0, elevation 0 puts the camera on the input camera's side (-z of ``center``), so
    (0, 0) is the front view; positive elevation looks from above (world up is -y).
    """
    c = torch.as_tensor(center, dtype=torch.float32)
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    offset = torch.tensor([math.sin(az) * math.cos(el), -math.sin(el), -math.cos(az) * math.cos(el)])
    return look_at(c + radius * offset, c)
