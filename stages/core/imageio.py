"""Image files <-> arrays.  Inside the code images are float32 HxWx3 in [0, 1]; on disk 8-bit PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file as float32 HxWx3 in [0, 1] (alpha dropped, gray expanded, 16-bit scaled)."""
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        return pil_to_rgb(im)


def pil_to_rgb(im) -> np.ndarray:
    """A PIL image of any mode as float32 HxWx3 in [0, 1]; RGBA is composited over white."""
    from PIL import Image

    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        a = np.asarray(im).astype(np.float32)
        scale = 65535.0 if a.max() > 255 else 255.0
        a = np.clip(a / scale, 0.0, 1.0)
        return np.repeat(a[..., None], 3, axis=2)
    if im.mode == "F":
        a = np.clip(np.asarray(im).astype(np.float32), 0.0, 1.0)
        return np.repeat(a[..., None], 3, axis=2)
    if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
        rgba = np.asarray(im.convert("RGBA")).astype(np.float32) / 255.0
        alpha = rgba[..., 3:4]
        return rgba[..., :3] * alpha + (1.0 - alpha)
    if im.mode != "RGB":
        im = im.convert("RGB")
    assert isinstance(im, Image.Image)
    return np.asarray(im).astype(np.float32) / 255.0


def to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(np.asarray(img, dtype=np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def write_rgb(path: Path, img: np.ndarray) -> Path:
    """Write float HxWx3 in [0, 1] (or uint8) as an 8-bit PNG."""
    from PIL import Image

    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = to_uint8(a)
    Image.fromarray(a).save(path)
    return path


def read_mask(path: Path) -> np.ndarray:
    """Read a mask image as bool HxW: any non-zero pixel (of any channel, or alpha when present) is inside."""
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        if im.mode in ("RGBA", "LA"):
            a = np.asarray(im)[..., -1]
            if a.min() < 255:
                return a > 127
            im = im.convert("L")
        a = np.asarray(im.convert("L") if im.mode not in ("L", "1", "I", "I;16") else im)
    return a > (a.max() / 2 if a.max() > 1 else 0)


def write_mask(path: Path, mask: np.ndarray) -> Path:
    from PIL import Image

    Image.fromarray((np.asarray(mask) > 0.5).astype(np.uint8) * 255).save(path)
    return path
