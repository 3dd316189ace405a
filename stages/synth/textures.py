"""Procedural textures: colours as functions of 3D points, so any sampling density looks the same.

A texture maps points (N, 3) (in the frame the pattern is attached to: the object frame, or the
body's rest pose for clothing) to RGB (N, 3) in [0, 1].  Patterns: ``solid``, ``stripes``,
``checker``, ``noise`` (smooth value noise).  All are deterministic given their parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATTERNS = ("solid", "stripes", "checker", "noise")


@dataclass(frozen=True)
class Texture:
    """``pattern`` in :data:`PATTERNS`; two colours; ``period`` in metres; ``axis`` for stripes; ``seed`` for noise."""

    pattern: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float] = (1.0, 1.0, 1.0)
    period: float = 0.08
    axis: int = 2
    seed: int = 0

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) -> rgb (N, 3) float32 in [0, 1]."""
        p = np.asarray(points, dtype=np.float64)
        a = np.asarray(self.color_a, dtype=np.float64)
        b = np.asarray(self.color_b, dtype=np.float64)
        if self.pattern == "solid":
            w = np.zeros(len(p))
        elif self.pattern == "stripes":
            w = (np.floor(p[:, self.axis] / (self.period / 2)) % 2).astype(np.float64)
        elif self.pattern == "checker":
            w = (np.floor(p / (self.period / 2)).sum(axis=1) % 2).astype(np.float64)
        elif self.pattern == "noise":
            w = value_noise(p / self.period, self.seed)
        else:
            raise ValueError(f"unknown pattern {self.pattern!r}; choose one of {', '.join(PATTERNS)}")
        rgb = a[None] * (1 - w[:, None]) + b[None] * w[:, None]
        return np.clip(rgb, 0.0, 1.0).astype(np.float32)


def _lattice_hash(ijk: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice points (N, 3) -> pseudo-random values in [0, 1) (a fixed integer hash)."""
    h = (ijk[:, 0] * 73856093) ^ (ijk[:, 1] * 19349663) ^ (ijk[:, 2] * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF).astype(np.float64) / float(0x1000000)


def value_noise(p: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth 3D value noise in [0, 1]: trilinear (smoothstep-weighted) blend of lattice values.  p (N, 3)."""
    base = np.floor(p).astype(np.int64)
    f = p - base
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                corner = base + np.array([dx, dy, dz])
                wx = f[:, 0] if dx else 1 - f[:, 0]
                wy = f[:, 1] if dy else 1 - f[:, 1]
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += wx * wy * wz * _lattice_hash(corner, seed)
    return out


def random_texture(rng: np.random.Generator, patterns=PATTERNS[1:]) -> Texture:
    """A random saturated two-colour texture (for objects and clothes)."""
    pattern = str(rng.choice(list(patterns)))
    a = _random_color(rng)
    b = np.clip(1.0 - a + rng.uniform(-0.15, 0.15, 3), 0.05, 0.95)
    return Texture(
        pattern=pattern,
        color_a=tuple(float(v) for v in a),
        color_b=tuple(float(v) for v in b),
        period=float(rng.uniform(0.05, 0.12)),
        axis=int(rng.integers(0, 3)),
        seed=int(rng.integers(0, 2**31 - 1)),
    )


def _random_color(rng: np.random.Generator) -> np.ndarray:
    """A saturated colour (HSV with s, v in [0.55, 0.95])."""
    import colorsys

    h, s, v = rng.uniform(0, 1), rng.uniform(0.55, 0.95), rng.uniform(0.55, 0.95)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


SKIN_TONES = ((0.96, 0.80, 0.69), (0.87, 0.67, 0.52), (0.68, 0.49, 0.36), (0.45, 0.31, 0.22))
