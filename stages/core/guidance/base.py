"""The guidance interface: a rendered image + a prompt -> a differentiable appearance loss.

Every backend maps an image tensor ``(H, W, 3)`` float in [0, 1] (a composited novel view) to
a scalar loss whose gradient w.r.t. the image is the guidance signal.  Backends hold their own
models and cache the prompt's text embeddings; they never import heavy libraries at module
import time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch

from stages.base import UsageError

GUIDANCE_KINDS = ("none", "sds", "clip")
DEFAULT_SD_MODEL = "stabilityai/stable-diffusion-2-1-base"


@dataclass
class GuidanceOutput:
    """``loss``: scalar tensor (differentiable w.r.t. the image); ``info``: floats for logging."""

    loss: torch.Tensor
    info: dict[str, float] = field(default_factory=dict)


class Guidance(Protocol):
    name: str

    def set_prompt(self, prompt: str) -> None:
        """Encode (and cache) the text condition."""

    def __call__(self, image: torch.Tensor, generator: torch.Generator | None = None) -> GuidanceOutput:
        """``image`` (H, W, 3) in [0, 1] -> loss (scalar)."""


class NoGuidance:
    """No text guidance: a zero loss (keeps the graph shape of the loop unchanged)."""

    name = "none"

    def set_prompt(self, prompt: str) -> None:
        pass

    def __call__(self, image: torch.Tensor, generator: torch.Generator | None = None) -> GuidanceOutput:
        return GuidanceOutput(loss=image.sum() * 0.0, info={})


def resolve_device(device: str) -> str:
    """"auto" -> "cuda" when available, else "cpu"; validates explicit names."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda"):
        raise UsageError(f"--device {device!r}: use auto, cpu or cuda")
    if device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device is available; use --device cpu")
    return device


def load_guidance(kind: str, prompt: str = "", *, sd_model: str | Path | None = None,
                  clip_model: str | Path | None = None, device: str = "cpu",
                  guidance_scale: float = 15.0, t_range: tuple[float, float] = (0.02, 0.98),
                  grad_clip: float = 1.0, **kwargs: Any) -> Guidance:
    """Build the guidance backend ``kind`` ("none" | "sds" | "clip") and set its prompt.

    Raises :class:`~stages.base.BackendUnavailable` when the library or weights are missing.
    """
    if kind not in GUIDANCE_KINDS:
        raise UsageError(f"--guidance {kind!r}: use one of {', '.join(GUIDANCE_KINDS)}")
    g: Guidance
    if kind == "none":
        g = NoGuidance()
    elif kind == "sds":
        from stages.core.guidance.sds import StableDiffusionSDS

        g = StableDiffusionSDS.from_pretrained(sd_model or DEFAULT_SD_MODEL, device=device,
                                               guidance_scale=guidance_scale, t_range=t_range,
                                               grad_clip=grad_clip, **kwargs)
    else:
        from stages.core.guidance.clip import ClipGuidance

        if clip_model is None:
            raise UsageError("--guidance clip needs --clip-model DIR (a local CLIP model folder)")
        g = ClipGuidance.from_pretrained(clip_model, device=device)
    g.set_prompt(prompt)
    return g
