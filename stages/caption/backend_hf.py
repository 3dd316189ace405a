"""Local transformers vision-language model (``--model DIR``): Llava, Qwen2-VL, Idefics, SmolVLM ...

Any directory that ``AutoProcessor`` + ``AutoModelForImageTextToText`` load.  transformers is
imported here only, when this backend runs.  Models are cached per process so a batch loads once.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stages.base import BackendUnavailable, StageFailed, UsageError


@dataclass
class LocalVLM:
    processor: Any
    model: Any
    name: str
    device: str
    max_new_tokens: int = 128

    def ask(self, prompt: str, image: np.ndarray) -> str:
        """Greedy answer to ``prompt`` about ``image`` (float32 HxWx3 in [0, 1])."""
        import torch
        from PIL import Image

        pil = Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8))
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
        if getattr(self.processor, "chat_template", None):
            text = self.processor.apply_chat_template(messages, add_generation_prompt=True)
        else:
            image_token = getattr(self.processor, "image_token", "<image>")
            text = f"{image_token}\n{prompt}\n"
        try:
            inputs = self.processor(images=pil, text=text, return_tensors="pt").to(self.device)
            with torch.no_grad():
                out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        except (ValueError, RuntimeError, IndexError) as e:
            raise StageFailed(f"caption (hf): generation with {self.name} failed: {str(e).splitlines()[0][:200]}") from None
        new_tokens = out[0, inputs["input_ids"].shape[1]:]
        return self.processor.decode(new_tokens, skip_special_tokens=True).strip()


_MODELS: dict[tuple[str, str, int], LocalVLM] = {}


def load_vlm(model_dir: str | Path | None, device: str = "cpu", max_new_tokens: int = 128) -> LocalVLM:
    """Load (once per process) the VLM in ``model_dir``; clear one-line errors for every failure."""
    if not model_dir:
        raise UsageError("caption (hf): give the local model directory with --model DIR")
    path = Path(model_dir).expanduser()
    if not path.is_dir():
        raise UsageError(f"caption (hf): --model {model_dir}: not a directory (the hf backend needs local weights)")
    if not (path / "config.json").is_file():
        raise UsageError(f"caption (hf): {path} has no config.json — point --model at a saved transformers model")
    key = (str(path.resolve()), device, max_new_tokens)
    if key in _MODELS:
        return _MODELS[key]
    try:
        import transformers
        from transformers import AutoModelForImageTextToText, AutoProcessor
    except ImportError:
        raise BackendUnavailable(
            "caption (hf): transformers is not installed", hint="pip install 'tehor[diffusion]' (or pip install transformers)"
        ) from None
    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    try:
        processor = AutoProcessor.from_pretrained(str(path), local_files_only=True)
        model = AutoModelForImageTextToText.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError, KeyError) as e:
        raise UsageError(f"caption (hf): cannot load a vision-language model from {path}: {str(e).splitlines()[0][:200]}") from None
    model = model.to(device).eval()
    vlm = LocalVLM(processor=processor, model=model, name=path.name, device=device, max_new_tokens=max_new_tokens)
    logging.getLogger("tehor").info("caption (hf): loaded %s (%s)", path, type(model).__name__)
    _MODELS[key] = vlm
    return vlm
