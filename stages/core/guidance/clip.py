"""CLIP guidance (the paper's ablation of L_appr): cosine distance between the CLIP embedding of
the rendered view and that of P_holistic.  ``loss = 1 − cos(E_img(render), E_txt(prompt))``.

The image is resized (bilinear, differentiable) to the vision tower's input size and normalized
with the model's preprocessor mean/std (CLIP's defaults when the folder has no preprocessor file).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from stages.base import BackendUnavailable, UsageError
from stages.core.guidance.base import GuidanceOutput

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class ClipGuidance:
    """``model``: a transformers ``CLIPModel``; ``tokenizer``: its tokenizer."""

    name = "clip"

    def __init__(self, model, tokenizer, *, device: str = "cpu", mean=CLIP_MEAN, std=CLIP_STD):
        self.model, self.tokenizer, self.device = model.to(device).eval(), tokenizer, device
        self.model.requires_grad_(False)
        self.image_size = int(model.config.vision_config.image_size)
        self.mean = torch.tensor(mean, device=device).view(1, 3, 1, 1)
        self.std = torch.tensor(std, device=device).view(1, 3, 1, 1)
        self._text: dict[str, torch.Tensor] = {}
        self._target: torch.Tensor | None = None

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu") -> "ClipGuidance":
        try:
            import transformers
            from transformers import AutoTokenizer, CLIPModel
        except ImportError:
            raise BackendUnavailable("--guidance clip needs transformers", hint="pip install transformers") from None
        from stages.core.guidance.sds import quiet_hf_logging

        quiet_hf_logging(transformers)
        path = Path(path)
        if not path.is_dir():
            raise UsageError(f"--clip-model {path}: not a folder (pass a local CLIP model folder)")
        try:
            model = CLIPModel.from_pretrained(str(path), local_files_only=True)
            tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError) as e:
            raise UsageError(f"--clip-model {path}: cannot load a CLIP model ({str(e).splitlines()[0]})") from None
        mean, std = CLIP_MEAN, CLIP_STD
        pre = path / "preprocessor_config.json"
        if pre.is_file():
            cfg = json.loads(pre.read_text())
            mean, std = tuple(cfg.get("image_mean", mean)), tuple(cfg.get("image_std", std))
        return cls(model, tokenizer, device=device, mean=mean, std=std)

    @torch.no_grad()
    def encode_text(self, prompt: str) -> torch.Tensor:
        """(D,) unit-norm text embedding, cached."""
        if prompt not in self._text:
            max_len = int(self.model.config.text_config.max_position_embeddings)
            tok = self.tokenizer(prompt, padding="max_length", max_length=max_len, truncation=True,
                                 return_tensors="pt").to(self.device)
            e = self.model.get_text_features(input_ids=tok.input_ids, attention_mask=tok.attention_mask)
            e = _features(e)[0]
            self._text[prompt] = e / e.norm().clamp_min(1e-12)
        return self._text[prompt]

    def set_prompt(self, prompt: str) -> None:
        self._target = self.encode_text(prompt)

    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """(H, W, 3) in [0, 1] -> (D,) unit-norm image embedding, differentiable."""
        x = image.permute(2, 0, 1)[None].to(self.device, torch.float32)
        x = torch.nn.functional.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                                            align_corners=False)
        x = (x - self.mean) / self.std
        e = _features(self.model.get_image_features(pixel_values=x))[0]
        return e / e.norm().clamp_min(1e-12)

    def __call__(self, image: torch.Tensor, generator: torch.Generator | None = None) -> GuidanceOutput:
        if self._target is None:
            raise RuntimeError("set_prompt() first")
        cos = (self.encode_image(image) * self._target).sum()
        return GuidanceOutput(loss=1.0 - cos, info={"clip_cos": float(cos.detach())})


def _features(out) -> torch.Tensor:
    """transformers >= 5 may return a model output instead of a tensor from get_*_features."""
    if isinstance(out, torch.Tensor):
        return out
    for key in ("pooler_output", "image_embeds", "text_embeds"):
        v = getattr(out, key, None)
        if isinstance(v, torch.Tensor):
            return v
    raise TypeError(f"unexpected CLIP feature output {type(out).__name__}")
