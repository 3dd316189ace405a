"""Writing the optimize/ outputs: losses.csv, losses.png (PIL line plots), renders, turntable.gif."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import torch

from stages.core.imageio import to_uint8

PLOT_TERMS = ("total", "rgb", "mask", "appr", "contact", "collision", "relation")


def write_losses_csv(path: Path, history: list[dict[str, float]]) -> Path:
    keys: list[str] = []
    for row in history:
        keys.extend(k for k in row if k not in keys)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, restval="")
        w.writeheader()
        for row in history:
            w.writerow({k: (int(v) if k == "step" else f"{v:.6g}") for k, v in row.items()})
    return Path(path)


def plot_losses(history: list[dict[str, float]], terms=PLOT_TERMS, panel=(320, 150)) -> np.ndarray:
    """A grid of small line plots (one per non-constant term, log10 y when positive) as uint8 (H, W, 3)."""
    from PIL import Image, ImageDraw

    series = {}
    for k in terms:
        ys = np.array([r.get(k, float("nan")) for r in history], dtype=np.float64)
        if np.isfinite(ys).any() and np.nanmax(np.abs(ys)) > 0:
            series[k] = ys
    cols = 2
    rows = max(1, math.ceil(len(series) / cols))
    pw, ph = panel
    img = Image.new("RGB", (cols * pw, rows * ph), "white")
    draw = ImageDraw.Draw(img)
    for i, (name, ys) in enumerate(series.items()):
        x0, y0 = (i % cols) * pw, (i // cols) * ph
        left, top, right, bottom = x0 + 46, y0 + 18, x0 + pw - 8, y0 + ph - 18
        draw.rectangle([left, top, right, bottom], outline=(180, 180, 180))
        log = bool(np.nanmin(ys) > 0)
        v = np.log10(ys) if log else ys
        ok = np.isfinite(v)
        lo, hi = float(np.nanmin(v[ok])), float(np.nanmax(v[ok]))
        if hi - lo < 1e-12:
            lo, hi = lo - 0.5, hi + 0.5
        n = max(1, len(v) - 1)
        pts = [(left + (right - left) * j / n, bottom - (bottom - top) * (float(v[j]) - lo) / (hi - lo))
               for j in range(len(v)) if ok[j]]
        if len(pts) > 1:
            draw.line(pts, fill=(30, 90, 200), width=2)
        fmt = (lambda e: f"{10 ** e:.3g}") if log else (lambda e: f"{e:.3g}")
        draw.text((x0 + 4, y0 + 3), f"{name}{' (log)' if log else ''}", fill=(0, 0, 0))
        draw.text((x0 + 2, top), fmt(hi), fill=(90, 90, 90))
        draw.text((x0 + 2, bottom - 10), fmt(lo), fill=(90, 90, 90))
        draw.text((right - 40, bottom + 3), f"{len(v)} st", fill=(90, 90, 90))
    return np.asarray(img)


def write_gif(path: Path, frames: list[np.ndarray], fps: float = 12.0) -> Path:
    from PIL import Image

    ims = [Image.fromarray(to_uint8(f) if f.dtype != np.uint8 else f) for f in frames]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)
    return Path(path)


def to_numpy_image(t: torch.Tensor) -> np.ndarray:
    return t.detach().clamp(0, 1).cpu().numpy().astype(np.float32)
