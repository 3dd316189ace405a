"""A procedural background image: a far wall (vertical gradient + value noise) and a tiled floor.

The floor is the plane ``y = floor_y`` of the camera frame (y down), so its tiles recede in
perspective consistently with the scene's camera; the wall is the plane ``z = wall_z``.
"""

from __future__ import annotations

import numpy as np

from stages.synth.textures import value_noise


def procedural_background(
    width: int,
    height: int,
    K: np.ndarray,
    floor_y: float,
    rng: np.random.Generator,
    wall_z: float = 7.0,
) -> np.ndarray:
    """float32 (H, W, 3) in [0, 1].  ``K`` (3, 3) intrinsics; ``floor_y`` the floor height in camera coordinates."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    dx, dy = (u - cx) / fx, (v - cy) / fy  # ray directions (dx, dy, 1)

    top = rng.uniform(0.35, 0.85, 3)
    bottom = np.clip(top * rng.uniform(0.6, 0.9) + rng.uniform(-0.1, 0.1, 3), 0, 1)
    t = np.clip(v / height, 0, 1)[..., None]
    wall = top * (1 - t) + bottom * t
    wall_pts = np.stack([dx * wall_z, dy * wall_z, np.full_like(dx, wall_z)], -1).reshape(-1, 3)
    n = value_noise(wall_pts / 0.6, seed=int(rng.integers(0, 2**31 - 1))).reshape(height, width, 1)
    wall = wall * (0.85 + 0.3 * n)

    # floor: rays going down (dy > 0) that hit y = floor_y before the wall
    floor_a = rng.uniform(0.25, 0.7, 3)
    floor_b = np.clip(floor_a * rng.uniform(0.6, 0.85), 0, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(dy > 1e-6, floor_y / dy, np.inf)
    hit = depth < wall_z
    depth = np.minimum(depth, wall_z)
    fxw, fzw = dx * depth, depth
    tile = float(rng.uniform(0.4, 0.7))
    checker = (np.floor(fxw / tile) + np.floor(fzw / tile)) % 2
    floor = floor_a * (1 - checker[..., None]) + floor_b * checker[..., None]
    fog = np.clip(depth / wall_z, 0, 1)[..., None] ** 2
    floor = floor * (1 - 0.5 * fog) + wall * 0.5 * fog
    img = np.where(hit[..., None], floor, wall)
    return np.clip(img, 0, 1).astype(np.float32)
