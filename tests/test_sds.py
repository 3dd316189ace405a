"""SDS math with plain noise-predictor functions, and the diffusers / CLIP backends on tiny models."""

from __future__ import annotations

import pytest
import torch

from stages.base import BackendUnavailable, UsageError
from stages.core.guidance.sds import cfg_combine, sample_timestep, sds_gradient, sds_loss, timestep_bounds


def _alphas_cumprod(T: int = 1000) -> torch.Tensor:
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, T) ** 2
    return torch.cumprod(1.0 - betas, dim=0)


def _true_noise_predictor(x0: torch.Tensor, a_bar: torch.Tensor):
    """A predictor that knows x0 and returns exactly the noise that made x_t."""

    def predict(x_t, t):
        a = a_bar[t[0]]
        return (x_t - a.sqrt() * x0) / (1 - a).sqrt()

    return predict


def test_true_noise_gives_zero_gradient():
    g = torch.Generator().manual_seed(0)
    a_bar = _alphas_cumprod()
    z = torch.randn(2, 4, 8, 8, generator=g)
    for t in (20, 500, 980):
        eps = torch.randn(z.shape, generator=g)
        step = sds_gradient(z, _true_noise_predictor(z, a_bar), a_bar, t, eps, grad_clip=None)
        assert step.grad.abs().max() < 1e-4
        assert step.w_t == pytest.approx(float(1 - a_bar[t]))


def test_shifted_prediction_moves_latents_against_shift():
    g = torch.Generator().manual_seed(1)
    a_bar = _alphas_cumprod()
    z = torch.randn(1, 4, 8, 8, generator=g)
    eps = torch.randn(z.shape, generator=g)
    delta = torch.zeros_like(z)
    delta[:, 0] = 0.3  # predictions biased up in channel 0 only
    true = _true_noise_predictor(z, a_bar)
    step = sds_gradient(z, lambda x, t: true(x, t) + delta, a_bar, 600, eps, grad_clip=None)
    w = float(1 - a_bar[600])
    torch.testing.assert_close(step.grad, w * delta, atol=1e-5, rtol=1e-4)
    # a gradient-descent step through the loss lowers channel 0 and leaves the others
    latents = z.clone().requires_grad_(True)
    sds_loss(latents, step.grad).backward()
    torch.testing.assert_close(latents.grad, step.grad)
    moved = z - 1.0 * latents.grad
    assert (moved[:, 0] < z[:, 0]).all()
    torch.testing.assert_close(moved[:, 1:], z[:, 1:])


def test_sds_pulls_latents_towards_predicted_clean_image():
    """A predictor whose implied x0 is a target: SDS descent shrinks the distance to it."""
    g = torch.Generator().manual_seed(2)
    a_bar = _alphas_cumprod()
    target = torch.randn(1, 4, 8, 8, generator=g)
    z = torch.randn(1, 4, 8, 8, generator=g)
    start = float((z - target).norm())
    toward = _true_noise_predictor(target, a_bar)
    for _ in range(50):
        t = sample_timestep(1000, generator=g)
        eps = torch.randn(z.shape, generator=g)
        z = z - 0.5 * sds_gradient(z, toward, a_bar, t, eps, grad_clip=None).grad
    assert float((z - target).norm()) < 0.5 * start


def test_gradient_clipped_to_unit_norm_per_image():
    a_bar = _alphas_cumprod()
    z = torch.zeros(3, 4, 8, 8)
    eps = torch.zeros_like(z)
    scale = torch.tensor([0.0, 1e-3, 10.0]).view(3, 1, 1, 1)
    step = sds_gradient(z, lambda x, t: torch.ones_like(x) * scale, a_bar, 900, eps, grad_clip=1.0)
    norms = step.grad.flatten(1).norm(dim=1)
    assert norms[2] == pytest.approx(1.0, rel=1e-5)
    assert norms[1] == pytest.approx(float(1 - a_bar[900]) * 1e-3 * 16, rel=1e-4)  # untouched
    assert norms[0] == 0 and step.clipped


def test_cfg_and_timesteps():
    u, c = torch.tensor([1.0]), torch.tensor([2.0])
    assert cfg_combine(u, c, 1.0) == c and cfg_combine(u, c, 0.0) == u and cfg_combine(u, c, 15.0) == 16.0
    assert timestep_bounds(1000) == (20, 980)
    g = torch.Generator().manual_seed(0)
    ts = [sample_timestep(1000, generator=g) for _ in range(300)]
    assert min(ts) >= 20 and max(ts) <= 980 and max(ts) - min(ts) > 800
    with pytest.raises(UsageError):
        timestep_bounds(1000, (0.9, 0.1))


# ---- real diffusers / transformers code on tiny random-weight models ----------------------------

@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    pytest.importorskip("diffusers")
    from stages.core.guidance.tiny import make_tiny_clip, make_tiny_sd

    root = tmp_path_factory.mktemp("hf")
    return {"sd": make_tiny_sd(root / "sd"), "sd_v": make_tiny_sd(root / "sd_v", prediction_type="v_prediction"),
            "clip": make_tiny_clip(root / "clip")}


@pytest.mark.parametrize("which", ["sd", "sd_v"])
def test_stable_diffusion_sds_end_to_end(tiny_models, which):
    from stages.core.guidance import load_guidance

    sds = load_guidance("sds", "a person holding a red cup", sd_model=tiny_models[which])
    assert sds.guidance_scale == 15.0 and sds.image_size == 16
    image = torch.rand(24, 24, 3, requires_grad=True)  # resized to the model's 16 px inside
    out = sds(image, torch.Generator().manual_seed(0))
    out.loss.backward()
    assert image.grad is not None and torch.isfinite(image.grad).all() and image.grad.abs().sum() > 0
    assert 20 <= out.info["t"] <= 980 and out.info["w_t"] > 0
    assert 0.5 * min(out.info["grad_norm"], 1.0) ** 2 == pytest.approx(float(out.loss.detach()), rel=1e-4)
    # same seed -> same loss; text embeddings were computed once per prompt
    again = sds(image.detach(), torch.Generator().manual_seed(0))
    assert float(again.loss) == float(out.loss)
    assert set(sds._embeddings) == {"", "a person holding a red cup"}


def test_sds_missing_weights_are_reported(tmp_path):
    pytest.importorskip("diffusers")
    from stages.core.guidance import load_guidance

    with pytest.raises(BackendUnavailable) as e:
        load_guidance("sds", "x", sd_model="nobody/not-a-cached-model")
    assert "--sd-model" in e.value.hint
    (tmp_path / "unet").mkdir()
    with pytest.raises(UsageError, match="missing vae"):
        load_guidance("sds", "x", sd_model=tmp_path)
    with pytest.raises(UsageError, match="--guidance"):
        load_guidance("magic", "x")


def test_clip_guidance_end_to_end(tiny_models):
    from stages.core.guidance import load_guidance

    clip = load_guidance("clip", "a person sitting on a chair", clip_model=tiny_models["clip"])
    image = torch.rand(40, 40, 3, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    out = clip(image)
    assert 0.0 <= float(out.loss) <= 2.0
    out.loss.backward()
    assert torch.isfinite(image.grad).all() and image.grad.abs().sum() > 0
    # following the gradient raises the image-text cosine
    better = (image.detach() - 5.0 * image.grad / image.grad.norm()).clamp(0, 1)
    assert float(clip(better).loss) < float(out.loss)
    with pytest.raises(UsageError, match="--clip-model"):
        load_guidance("clip", "x")
