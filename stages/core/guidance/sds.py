"""Score distillation sampling (DreamFusion, paper Eq. 2) with a Stable Diffusion backend.

Conventions (also in README):

* Timesteps: t is drawn uniformly from the integer steps ``[round(0.02 T), round(0.98 T)]`` of
  the scheduler's ``T = num_train_timesteps`` (1000 for SD 2.1), i.e. t ∈ [0.02, 0.98].
* Noising: ``x_t = sqrt(ᾱ_t) x_0 + sqrt(1 − ᾱ_t) ε`` (DDPM forward process, ε ~ N(0, I)).
* Classifier-free guidance: ``ε̂ = ε_uncond + s (ε_cond − ε_uncond)`` with s = 15 (the
  unconditional branch uses the empty prompt ""); v-prediction models are converted to ε first.
* Weight: ``w_t = 1 − ᾱ_t``.
* SDS gradient w.r.t. the latents: ``g = w_t (ε̂ − ε)`` (the U-Net Jacobian is skipped, as in
  DreamFusion).  Clipping: ``g`` is rescaled so that its L2 norm (per image, over all latent
  elements) is at most ``grad_clip`` = 1.0 ("clip loss gradients to a maximum norm of 1.0").
* Loss: ``0.5 ‖z − sg(z − g)‖²`` whose gradient w.r.t. the latents ``z`` is exactly ``g``; its
  value ``0.5 ‖g‖²`` is what is logged.  The gradient flows on through the VAE encoder into the
  rendered image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch

from stages.base import BackendUnavailable, UsageError
from stages.core.guidance.base import GuidanceOutput

NoisePredictor = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
INSTALL_HINT = "pip install 'tehor[diffusion]'  (diffusers, transformers, safetensors)"


def timestep_bounds(num_train_timesteps: int, t_range: tuple[float, float] = (0.02, 0.98)) -> tuple[int, int]:
    """Inclusive integer timestep bounds for the fractional range ``t_range``."""
    lo, hi = t_range
    if not 0.0 <= lo <= hi <= 1.0:
        raise UsageError(f"SDS t range {t_range}: need 0 <= min <= max <= 1")
    t_lo = max(1, round(lo * num_train_timesteps))
    t_hi = min(num_train_timesteps - 1, round(hi * num_train_timesteps))
    return t_lo, max(t_lo, t_hi)


def sample_timestep(num_train_timesteps: int, t_range=(0.02, 0.98), generator: torch.Generator | None = None) -> int:
    """One integer timestep, uniform over :func:`timestep_bounds` (drawn with ``generator``)."""
    lo, hi = timestep_bounds(num_train_timesteps, t_range)
    return int(torch.randint(lo, hi + 1, (1,), generator=generator).item())


def cfg_combine(eps_uncond: torch.Tensor, eps_cond: torch.Tensor, scale: float) -> torch.Tensor:
    """Classifier-free guidance: ``ε_uncond + scale (ε_cond − ε_uncond)``."""
    return eps_uncond + scale * (eps_cond - eps_uncond)


@dataclass
class SDSStep:
    """``grad`` (B, C, h, w): the (clipped) SDS gradient w.r.t. the latents; diagnostics for logging."""

    grad: torch.Tensor
    t: int
    w_t: float
    grad_norm: float  # before clipping (max over the batch)
    clipped: bool


def sds_gradient(latents: torch.Tensor, noise_predictor: NoisePredictor, alphas_cumprod: torch.Tensor, t: int,
                 noise: torch.Tensor, grad_clip: float | None = 1.0) -> SDSStep:
    """The SDS gradient ``w_t (ε̂(x_t, t) − ε)`` for latents (B, C, h, w).

    ``noise_predictor(x_t (B, C, h, w), t (B,) long) -> ε̂ (B, C, h, w)`` is called without
    gradient; ``alphas_cumprod`` (T,) is the scheduler's ᾱ; ``noise`` (B, C, h, w) is ε.
    ``grad_clip``: maximum L2 norm of the gradient per image (None: no clipping).
    """
    a_bar = alphas_cumprod[t].to(device=latents.device, dtype=torch.float32)
    z = latents.detach().float()
    eps = noise.to(device=z.device, dtype=torch.float32)
    x_t = a_bar.sqrt() * z + (1.0 - a_bar).sqrt() * eps
    with torch.no_grad():
        t_batch = torch.full((z.shape[0],), t, dtype=torch.long, device=z.device)
        eps_hat = noise_predictor(x_t.to(latents.dtype), t_batch).float()
    w_t = float(1.0 - a_bar)
    grad = w_t * (eps_hat - eps)
    norms = grad.flatten(1).norm(dim=1)  # (B,)
    grad_norm = float(norms.max())
    clipped = False
    if grad_clip is not None and math.isfinite(grad_norm) and grad_norm > grad_clip:
        grad = grad * (grad_clip / norms.clamp_min(grad_clip)).view(-1, *([1] * (grad.dim() - 1)))
        clipped = True
    return SDSStep(grad=grad.to(latents.dtype), t=t, w_t=w_t, grad_norm=grad_norm, clipped=clipped)


def sds_loss(latents: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """Scalar ``0.5 ‖z − sg(z − g)‖²``: its gradient w.r.t. ``latents`` is ``grad``."""
    target = (latents - grad).detach()
    return 0.5 * ((latents.float() - target.float()) ** 2).sum()


def _require_diffusers():
    try:
        import diffusers
        import transformers
    except ImportError as e:
        raise BackendUnavailable(f"--guidance sds needs diffusers and transformers ({e.name} is not installed)",
                                 hint=INSTALL_HINT) from None
    quiet_hf_logging(diffusers, transformers)


def quiet_hf_logging(*libs) -> None:
    """No weight-loading progress bars / info chatter from diffusers / transformers (errors still raise)."""
    for lib in libs:
        utils = getattr(lib, "utils", None)
        logging_mod = getattr(utils, "logging", None)
        if logging_mod is None:
            continue
        for fn in ("disable_progress_bar", "set_verbosity_error"):
            if hasattr(logging_mod, fn):
                getattr(logging_mod, fn)()


class StableDiffusionSDS:
    """SDS guidance from a Stable Diffusion folder (diffusers layout: unet/ vae/ text_encoder/
    tokenizer/ scheduler/).  fp16 on CUDA, fp32 on CPU; prompt embeddings cached per prompt."""

    name = "sds"

    def __init__(self, unet, vae, text_encoder, tokenizer, scheduler, *, device: str = "cpu",
                 dtype: torch.dtype = torch.float32, guidance_scale: float = 15.0,
                 t_range: tuple[float, float] = (0.02, 0.98), grad_clip: float | None = 1.0):
        self.unet, self.vae, self.text_encoder, self.tokenizer = unet, vae, text_encoder, tokenizer
        self.device, self.dtype = device, dtype
        self.guidance_scale, self.t_range, self.grad_clip = guidance_scale, t_range, grad_clip
        self.num_train_timesteps = int(scheduler.config.num_train_timesteps)
        self.prediction_type = getattr(scheduler.config, "prediction_type", "epsilon")
        self.alphas_cumprod = scheduler.alphas_cumprod.to(device=device, dtype=torch.float32)
        self.vae_scale = 2 ** (len(vae.config.block_out_channels) - 1)
        self.image_size = int(unet.config.sample_size) * self.vae_scale
        self.scaling_factor = float(getattr(vae.config, "scaling_factor", 0.18215))
        self._embeddings: dict[str, torch.Tensor] = {}
        self._cond: torch.Tensor | None = None
        for m in (unet, vae, text_encoder):
            m.requires_grad_(False)
            m.eval()

    @classmethod
    def from_pretrained(cls, model: str | Path, device: str = "cpu", **kwargs: Any) -> "StableDiffusionSDS":
        """Load from a local diffusers folder, or a hub id already in the local HF cache (offline)."""
        _require_diffusers()
        from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
        from transformers import CLIPTextModel, CLIPTokenizer

        path = Path(model)
        local = path.is_dir()
        if local:
            missing = [s for s in ("unet", "vae", "text_encoder", "tokenizer", "scheduler") if not (path / s).is_dir()]
            if missing:
                raise UsageError(f"--sd-model {path}: not a Stable Diffusion folder (missing {', '.join(missing)}/)")
        dtype = torch.float16 if device == "cuda" else torch.float32
        src = str(path) if local else str(model)
        try:
            common = {"local_files_only": True}
            unet = UNet2DConditionModel.from_pretrained(src, subfolder="unet", torch_dtype=dtype, **common)
            vae = AutoencoderKL.from_pretrained(src, subfolder="vae", torch_dtype=dtype, **common)
            text_encoder = CLIPTextModel.from_pretrained(src, subfolder="text_encoder", torch_dtype=dtype, **common)
            tokenizer = CLIPTokenizer.from_pretrained(src, subfolder="tokenizer", **common)
            scheduler = DDPMScheduler.from_pretrained(src, subfolder="scheduler", **common)
        except (OSError, ValueError) as e:
            if local:
                raise UsageError(f"--sd-model {path}: cannot load ({str(e).splitlines()[0]})") from None
            raise BackendUnavailable(
                f"--guidance sds: Stable Diffusion weights {model!r} are not available locally",
                hint=f"download them where there is internet (`hf download {model}`) and pass --sd-model DIR",
            ) from None
        return cls(unet.to(device), vae.to(device), text_encoder.to(device), tokenizer, scheduler,
                   device=device, dtype=dtype, **kwargs)

    # ---- text ---------------------------------------------------------------------------
    @torch.no_grad()
    def encode_text(self, prompt: str) -> torch.Tensor:
        """(1, L, D) text-encoder hidden states for ``prompt``, cached."""
        if prompt not in self._embeddings:
            ids = self.tokenizer(prompt, padding="max_length", max_length=self.tokenizer.model_max_length,
                                 truncation=True, return_tensors="pt").input_ids.to(self.device)
            self._embeddings[prompt] = self.text_encoder(ids)[0].to(self.dtype)
        return self._embeddings[prompt]

    def set_prompt(self, prompt: str) -> None:
        self._cond = torch.cat([self.encode_text(""), self.encode_text(prompt)])  # (2, L, D): uncond, cond

    # ---- image <-> latents --------------------------------------------------------------
    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """(H, W, 3) in [0, 1] -> latents (1, 4, s, s) (posterior mean x scaling factor), differentiable."""
        x = image.permute(2, 0, 1)[None].to(self.device, torch.float32)
        if x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            x = torch.nn.functional.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                                                align_corners=False)
        x = (2.0 * x - 1.0).to(self.dtype)
        return self.vae.encode(x).latent_dist.mean * self.scaling_factor

    def predict_noise(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """CFG noise prediction ε̂ (B, 4, s, s) for a batch of noisy latents."""
        if self._cond is None:
            raise RuntimeError("set_prompt() first")
        b = x_t.shape[0]
        cond = self._cond.repeat_interleave(b, dim=0)  # (2B, L, D): B uncond then B cond
        out = self.unet(torch.cat([x_t, x_t]), torch.cat([t, t]), encoder_hidden_states=cond).sample
        if self.prediction_type == "v_prediction":  # ε = sqrt(ᾱ) v + sqrt(1 − ᾱ) x_t
            a = self.alphas_cumprod[t[0]]
            out = a.sqrt() * out + (1 - a).sqrt() * torch.cat([x_t, x_t])
        eps_uncond, eps_cond = out.chunk(2)
        return cfg_combine(eps_uncond.float(), eps_cond.float(), self.guidance_scale)

    def __call__(self, image: torch.Tensor, generator: torch.Generator | None = None) -> GuidanceOutput:
        latents = self.encode_image(image)
        t = sample_timestep(self.num_train_timesteps, self.t_range, generator)
        noise = torch.randn(latents.shape, generator=generator, dtype=torch.float32).to(self.device)
        step = sds_gradient(latents, self.predict_noise, self.alphas_cumprod, t, noise, self.grad_clip)
        loss = sds_loss(latents, step.grad)
        return GuidanceOutput(loss=loss, info={"t": float(t), "w_t": step.w_t, "grad_norm": step.grad_norm,
                                               "clipped": float(step.clipped)})
