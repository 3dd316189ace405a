"""Inpainting backends: OpenCV (Telea / Navier-Stokes, no weights) and a diffusers inpainting pipeline.

Both take image (H, W, 3) float32 [0, 1] and a bool hole mask (H, W) and return the filled image
(H, W, 3); pixels outside the (feathered) hole are the input's own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def dilate(mask: np.ndarray, px: int) -> np.ndarray:
    """Grow a bool mask by ``px`` pixels (elliptic structuring element)."""
    import cv2

    if px <= 0:
        return mask.astype(bool)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), k) > 0


def default_dilation(height: int, width: int) -> int:
    """1% of the image diagonal, at least 3 pixels."""
    return max(3, int(round(0.01 * float(np.hypot(height, width)))))


def composite(original: np.ndarray, filled: np.ndarray, hole: np.ndarray, feather_px: int = 2) -> np.ndarray:
    """Filled pixels inside the hole, the original outside, a soft seam ``feather_px`` wide just outside the hole."""
    import cv2

    w = hole.astype(np.float32)
    if feather_px > 0:
        grown = dilate(hole, feather_px).astype(np.float32)
        w = np.maximum(w, cv2.GaussianBlur(grown, (0, 0), feather_px / 2.0))
        w[hole] = 1.0
    return (w[..., None] * filled + (1 - w[..., None]) * original).astype(np.float32)


def _resize(img: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    import cv2

    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if size[0] < img.shape[1] else cv2.INTER_LINEAR)
    return cv2.resize(img, size, interpolation=interp)


def opencv_inpaint(image: np.ndarray, hole: np.ndarray, radius: int = 5, method: str = "telea",
                   max_side: int = 512) -> np.ndarray:
    """OpenCV inpainting at up to ``max_side`` pixels (large holes fill much faster small), composited at full size."""
    import cv2

    if method not in ("telea", "ns"):
        raise ValueError(f"inpaint method {method!r}: choose telea or ns")
    if not hole.any():
        return image.astype(np.float32).copy()
    h, w = hole.shape
    scale = min(1.0, max_side / max(h, w))
    sw, sh = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    small = _resize(image.astype(np.float32), (sw, sh)) if scale < 1 else image.astype(np.float32)
    small_hole = (_resize(hole.astype(np.uint8), (sw, sh), nearest=True) > 0) if scale < 1 else hole
    small_hole = dilate(small_hole, 1) if scale < 1 else small_hole
    img8 = (np.clip(small, 0, 1) * 255 + 0.5).astype(np.uint8)
    flag = cv2.INPAINT_TELEA if method == "telea" else cv2.INPAINT_NS
    filled8 = cv2.inpaint(img8, small_hole.astype(np.uint8) * 255, radius, flag)
    filled = filled8.astype(np.float32) / 255.0
    if scale < 1:
        filled = _resize(filled, (w, h))
    return composite(image.astype(np.float32), filled, hole)


def load_inpaint_pipeline(model_dir: Path, device: str = "cpu"):
    """A diffusers inpainting pipeline from a local ``save_pretrained`` folder (no download)."""
    import torch
    from diffusers import AutoPipelineForInpainting

    # fp16 on CUDA; on CPU the saved dtype's default float32 (no dtype argument: its name changed across versions)
    extra = {"torch_dtype": torch.float16} if device.startswith("cuda") else {}
    pipe = AutoPipelineForInpainting.from_pretrained(str(model_dir), local_files_only=True, safety_checker=None, **extra)
    pipe = pipe.to(device)
    pipe.set_progress_bar_config(disable=True)
    return pipe


def diffusers_inpaint(image: np.ndarray, hole: np.ndarray, pipe, prompt: str = "background",
                      negative_prompt: str = "person, human, object", steps: int = 25, guidance: float = 1.5,
                      seed: int = 0, size: int = 512) -> np.ndarray:
    """Inpaint with a diffusers pipeline at ``size`` (longer side, multiple of 8), composited at full size.

    guidance 1.5 follows the paper's SmartEraser setting (§S6.1).
    """
    import torch
    from PIL import Image

    if not hole.any():
        return image.astype(np.float32).copy()
    h, w = hole.shape
    scale = size / max(h, w)
    sw, sh = max(8, int(round(w * scale / 8)) * 8), max(8, int(round(h * scale / 8)) * 8)
    img_small = _resize(image.astype(np.float32), (sw, sh))
    hole_small = dilate(_resize(hole.astype(np.uint8), (sw, sh), nearest=True) > 0, 1)
    pil_img = Image.fromarray((np.clip(img_small, 0, 1) * 255 + 0.5).astype(np.uint8))
    pil_mask = Image.fromarray(hole_small.astype(np.uint8) * 255)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    out = pipe(prompt=prompt, negative_prompt=negative_prompt, image=pil_img, mask_image=pil_mask,
               height=sh, width=sw, num_inference_steps=steps, guidance_scale=guidance, generator=gen,
               output_type="np")
    filled = np.asarray(out.images[0], dtype=np.float32)
    if not np.isfinite(filled).all():
        raise FloatingPointError("the inpainting pipeline produced NaN (try fp32: --device cpu, or another model)")
    filled = _resize(np.clip(filled, 0, 1), (w, h))
    return composite(image.astype(np.float32), filled, hole)
