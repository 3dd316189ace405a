"""Object masks: a box refined by OpenCV GrabCut (human pixels excluded), and Grounded-SAM.

GrabCut: the user's box is grown by ``margin`` (boxes are rarely tight); inside the box is
"probably object", the grown band "probably background", outside and on the human mask
"surely background".  The largest connected component is kept and holes are filled.

Grounded-SAM (transformers): GroundingDINO finds the box of the caption's object word, SAM
segments it.  Both models load from local folders only (``--dino-model``, ``--sam-model``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def parse_bbox(text: str, width: int, height: int) -> tuple[int, int, int, int]:
    """"x0,y0,x1,y1" (pixels) -> ints clipped to the image; ValueError with a readable message."""
    try:
        vals = [float(v) for v in str(text).replace(" ", "").split(",")]
    except ValueError:
        raise ValueError(f"--bbox {text!r}: expected four numbers x0,y0,x1,y1") from None
    if len(vals) != 4 or not all(np.isfinite(vals)):
        raise ValueError(f"--bbox {text!r}: expected four numbers x0,y0,x1,y1")
    x0, y0, x1, y1 = vals
    x0, x1 = sorted((x0, x1))
    y0, y1 = sorted((y0, y1))
    x0, y0 = max(0, int(round(x0))), max(0, int(round(y0)))
    x1, y1 = min(width, int(round(x1))), min(height, int(round(y1)))
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise ValueError(f"--bbox {text!r}: box is empty or outside the {width}x{height} image")
    return x0, y0, x1, y1


def grabcut_mask(image: np.ndarray, box: tuple[int, int, int, int], exclude: np.ndarray | None = None,
                 margin: float = 0.15, iters: int = 5, seed: int = 0) -> np.ndarray:
    """Object mask (H, W) bool from a box with GrabCut.  image (H, W, 3) float [0, 1]; exclude (H, W) bool = never object."""
    import cv2

    h, w = image.shape[:2]
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    gx0, gy0 = max(0, int(x0 - margin * bw)), max(0, int(y0 - margin * bh))
    gx1, gy1 = min(w, int(x1 + margin * bw)), min(h, int(y1 + margin * bh))
    gc = np.full((h, w), cv2.GC_BGD, np.uint8)
    gc[gy0:gy1, gx0:gx1] = cv2.GC_PR_BGD
    gc[y0:y1, x0:x1] = cv2.GC_PR_FGD
    if exclude is not None:
        gc[exclude] = cv2.GC_BGD
    if not (gc == cv2.GC_PR_FGD).any():
        raise ValueError("the box lies entirely on the human mask; give a box around the object")
    img8 = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)[..., ::-1].copy()  # BGR
    cv2.setRNGSeed(seed)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    has_bg = (gc == cv2.GC_BGD).any() or (gc == cv2.GC_PR_BGD).any()
    if has_bg:
        try:
            cv2.grabCut(img8, gc, None, bgd, fgd, iters, cv2.GC_INIT_WITH_MASK)
        except cv2.error:  # degenerate colour statistics (e.g. flat image): keep the box
            pass
    mask = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    if exclude is not None:
        mask &= ~exclude
    mask = clean_mask(mask)
    if mask.sum() < 0.05 * bw * bh:  # GrabCut collapsed: fall back to the box itself
        mask = np.zeros((h, w), bool)
        mask[y0:y1, x0:x1] = True
        if exclude is not None:
            mask &= ~exclude
    return mask


def clean_mask(mask: np.ndarray) -> np.ndarray:
    """Keep the largest connected component and fill its holes."""
    import cv2

    m = mask.astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return mask.astype(bool)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    m = (labels == biggest).astype(np.uint8)
    # fill holes: flood the background from the border
    pad = np.pad(m, 1)
    flood = pad.copy()
    ff = np.zeros((pad.shape[0] + 2, pad.shape[1] + 2), np.uint8)
    cv2.floodFill(flood, ff, (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    return (m > 0) | holes


class ModelLoadError(RuntimeError):
    """A local model folder could not be loaded (one line: which folder and why)."""


def load_pretrained(loader, path: Path, what: str):
    """``loader.from_pretrained(path, local_files_only=True)`` with any failure turned into :class:`ModelLoadError`."""
    try:
        return loader.from_pretrained(str(path), local_files_only=True)
    except ImportError:
        raise
    except Exception as e:  # transformers raises OSError, ValueError, KeyError, TypeError ... for bad folders
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        raise ModelLoadError(f"{what} {path}: cannot load ({first})") from None


def grounded_sam_mask(image: np.ndarray, prompt: str, dino_dir: Path, sam_dir: Path, *,
                      exclude: np.ndarray | None = None, box_threshold: float = 0.3, text_threshold: float = 0.25,
                      device: str = "cpu") -> tuple[np.ndarray, dict]:
    """Grounded-SAM through transformers: GroundingDINO box for ``prompt``, then SAM's mask inside it.

    image (H, W, 3) float [0, 1].  Returns (mask (H, W) bool, info with the box and scores).
    When no detection passes ``box_threshold`` the best-scoring box is used and info says so.
    """
    import torch
    from PIL import Image
    from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor, SamModel, SamProcessor

    pil = Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8))
    h, w = image.shape[:2]
    text = prompt.strip().lower().rstrip(".") + "."
    dino_proc = load_pretrained(AutoProcessor, dino_dir, "--dino-model")
    dino = load_pretrained(AutoModelForZeroShotObjectDetection, dino_dir, "--dino-model").to(device).eval()
    inputs = dino_proc(images=pil, text=text, return_tensors="pt").to(device)
    with torch.no_grad():
        out = dino(**inputs)
    # best box by its max logit over the prompt's own tokens (not [CLS] / [SEP] / "." / padding)
    ids = inputs["input_ids"][0]
    special = set(getattr(dino_proc.tokenizer, "all_special_ids", [])) | set(dino_proc.tokenizer.convert_tokens_to_ids(["."]))
    word = torch.tensor([int(i) not in special for i in ids.tolist()], dtype=torch.bool)
    logits = out.logits[0, :, : len(ids)].sigmoid()  # (queries, prompt tokens)
    if word.any():
        logits = logits[:, word.to(logits.device)]
    scores = logits.max(dim=-1).values
    best = int(scores.argmax())
    cxcywh = out.pred_boxes[0, best].float().cpu().numpy()
    cx, cy, bw, bh = cxcywh * np.array([w, h, w, h])
    box = [max(0.0, cx - bw / 2), max(0.0, cy - bh / 2), min(float(w), cx + bw / 2), min(float(h), cy + bh / 2)]
    if box[2] - box[0] < 2 or box[3] - box[1] < 2:  # degenerate box: widen to at least a few pixels
        box = [max(0.0, cx - 2), max(0.0, cy - 2), min(float(w), cx + 2), min(float(h), cy + 2)]
    info = {"box": [round(float(b), 2) for b in box], "box_score": float(scores[best]),
            "below_threshold": bool(float(scores[best]) < box_threshold), "prompt": text}

    sam_proc = load_pretrained(SamProcessor, sam_dir, "--sam-model")
    sam = load_pretrained(SamModel, sam_dir, "--sam-model").to(device).eval()
    sam_in = sam_proc(images=pil, input_boxes=[[box]], return_tensors="pt").to(device)
    with torch.no_grad():
        sam_out = sam(**sam_in, multimask_output=False)
    masks = sam_proc.image_processor.post_process_masks(
        sam_out.pred_masks.cpu(), sam_in["original_sizes"].cpu(), sam_in["reshaped_input_sizes"].cpu()
    )
    mask = masks[0][0, 0].numpy().astype(bool)
    info["sam_iou_pred"] = float(sam_out.iou_scores.reshape(-1)[0])
    if exclude is not None:
        mask &= ~exclude
    if mask.any():
        mask = clean_mask(mask)
    return mask, info
