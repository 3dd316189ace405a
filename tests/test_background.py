"""inpaint-bg: OpenCV backend quality on a synthetic scene, errors, and the diffusers path on a tiny random pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stages.background.inpaint import composite, dilate, opencv_inpaint
from stages.background.stage import STAGE, BackgroundParams
from stages.base import BackendUnavailable, UsageError
from stages.core.imageio import read_rgb, write_mask, write_rgb


def _scene(h=96, w=128):
    """Smooth background; a red 'human' rectangle and a blue 'object' disc."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    bg = np.stack([0.3 + 0.4 * xx / w, 0.5 + 0.2 * yy / h, 0.4 + 0.1 * np.sin(xx / 9)], -1).astype(np.float32)
    human = (xx > 20) & (xx < 50) & (yy > 15) & (yy < 85)
    obj = (xx - 85) ** 2 + (yy - 55) ** 2 < 15 ** 2
    img = bg.copy()
    img[human] = [0.9, 0.1, 0.1]
    img[obj] = [0.1, 0.1, 0.9]
    return img, bg, human, obj


def _workspace(tmp_path):
    img, bg, human, obj = _scene()
    ws = tmp_path / "ws"
    (ws / "masks").mkdir(parents=True)
    write_rgb(ws / "input.png", img)
    write_mask(ws / "masks/human.png", human)
    write_mask(ws / "masks/object.png", obj)
    (ws / "caption.json").write_text(json.dumps({"object": "ball", "holistic": "", "contact": []}))
    out = tmp_path / "out"
    out.mkdir()
    return ws, out, img, bg, human, obj


def test_dilate_and_composite():
    m = np.zeros((20, 20), bool)
    m[10, 10] = True
    assert dilate(m, 3).sum() > 20 and dilate(m, 3)[10, 13] and not dilate(m, 3)[10, 15]
    a, b = np.zeros((20, 20, 3), np.float32), np.ones((20, 20, 3), np.float32)
    c = composite(a, b, m, feather_px=0)
    assert c[10, 10].min() == 1 and c.sum() == 3


def test_opencv_inpaint_removes_human_and_object(tmp_path):
    from stages.base import StageContext

    ws, out, img, bg, human, obj = _workspace(tmp_path)
    ctx = StageContext(ws=ws, out=out, stage="inpaint-bg")
    res = STAGE.run(ctx, BackgroundParams())
    assert res.backend == "opencv"
    back = read_rgb(out / "background.png")
    hole = human | obj
    err_before = np.abs(img[hole] - bg[hole]).mean()
    err_after = np.abs(back[hole] - bg[hole]).mean()
    assert err_after < 0.1 * err_before and err_after < 0.06
    # red and blue are gone
    assert back[human][:, 0].mean() < 0.75 and back[obj][:, 2].mean() < 0.6
    # outside the dilated holes the input is kept exactly (8-bit)
    far = ~dilate(hole, res.info["dilate_px"] + 4)
    assert np.abs(back[far] - img[far]).max() <= 1 / 255 + 1e-6
    hum_only = read_rgb(out / "background/object_removed.png")
    obj_only = read_rgb(out / "background/human_removed.png")
    assert np.abs(hum_only[human] - img[human]).max() < 1e-2  # the human stays
    assert np.abs(hum_only[obj] - bg[obj]).mean() < 0.06  # the object is gone
    assert np.abs(obj_only[obj] - img[obj]).max() < 1e-2 and np.abs(obj_only[human] - bg[human]).mean() < 0.06


def test_opencv_inpaint_downscaled_working_resolution_matches_full():
    img, bg, human, obj = _scene(192, 256)
    hole = dilate(human | obj, 3)
    full = opencv_inpaint(img, hole, max_side=4096)
    small = opencv_inpaint(img, hole, max_side=128)
    assert np.abs(full[hole] - small[hole]).mean() < 0.03
    assert np.abs(small[hole] - bg[hole]).mean() < 0.06


def test_errors(tmp_path):
    from stages.base import StageContext

    ws, out, *_ = _workspace(tmp_path)
    ctx = StageContext(ws=ws, out=out, stage="inpaint-bg")
    with pytest.raises(UsageError, match="--model"):
        STAGE.run(ctx, BackgroundParams(backend="diffusers"))
    with pytest.raises(BackendUnavailable, match="not a folder"):
        STAGE.run(ctx, BackgroundParams(model=tmp_path / "nope"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(BackendUnavailable, match="cannot load"):
        STAGE.run(ctx, BackgroundParams(model=tmp_path / "empty"))
    with pytest.raises(UsageError, match="method"):
        STAGE.run(ctx, BackgroundParams(method="magic"))
    write_mask(ws / "masks/object.png", np.zeros((10, 10), bool))
    with pytest.raises(UsageError, match="rerun `tehor init-object`"):
        STAGE.run(ctx, BackgroundParams())
    (ws / "masks/human.png").unlink()
    with pytest.raises(UsageError, match="masks/human.png"):
        STAGE.run(ctx, BackgroundParams())


def make_tiny_inpaint_pipeline(path, seed: int = 0):
    """A diffusers StableDiffusionInpaintPipeline with random ~0.5M-parameter parts, saved with save_pretrained."""
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, StableDiffusionInpaintPipeline, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    from stages.core.guidance.tiny import tiny_clip_tokenizer

    torch.manual_seed(seed)
    tok = tiny_clip_tokenizer(16)
    unet = UNet2DConditionModel(sample_size=16, in_channels=9, out_channels=4, layers_per_block=1,
                                block_out_channels=(32, 64), down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                                up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=32,
                                attention_head_dim=8, norm_num_groups=8)
    vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(16, 32),
                        down_block_types=("DownEncoderBlock2D", "DownEncoderBlock2D"),
                        up_block_types=("UpDecoderBlock2D", "UpDecoderBlock2D"), norm_num_groups=8, sample_size=32)
    n = len(tok.get_vocab())
    text = CLIPTextModel(CLIPTextConfig(vocab_size=n, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                        num_attention_heads=2, max_position_embeddings=16, projection_dim=32,
                                        bos_token_id=n - 2, eos_token_id=n - 1, pad_token_id=n - 1))
    sched = DDIMScheduler(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
                          steps_offset=1)
    pipe = StableDiffusionInpaintPipeline(vae=vae, text_encoder=text, tokenizer=tok, unet=unet, scheduler=sched,
                                          safety_checker=None, feature_extractor=None, requires_safety_checker=False)
    pipe.save_pretrained(str(path))
    return path


def test_diffusers_backend_end_to_end_on_tiny_random_pipeline(tmp_path):
    from stages.base import StageContext

    model = make_tiny_inpaint_pipeline(tmp_path / "tiny-inpaint")
    ws, out, img, *_ = _workspace(tmp_path)
    ctx = StageContext(ws=ws, out=out, stage="inpaint-bg")
    res = STAGE.run(ctx, BackgroundParams(model=model, steps=2, size=64, extras=False))
    assert res.backend == "diffusers" and "ball" in res.info["negative_prompt"]
    back = read_rgb(out / "background.png")
    assert back.shape == img.shape and np.isfinite(back).all()
    # outside the holes the input is kept; inside, the random pipeline wrote something else
    from stages.core.imageio import read_mask

    img = read_rgb(ws / "input.png")
    holes = dilate(read_mask(ws / "masks/human.png") | read_mask(ws / "masks/object.png"), res.info["dilate_px"] + 6)
    assert np.abs(back[~holes] - img[~holes]).max() <= 1 / 255 + 1e-6
    assert np.abs(back[read_mask(ws / "masks/object.png")] - img[read_mask(ws / "masks/object.png")]).mean() > 0.01


def test_cli_inpaint_bg_and_cache(tmp_path):
    from typer.testing import CliRunner

    from tehor_cli.app import app

    ws, *_ = _workspace(tmp_path)
    r = CliRunner().invoke(app, ["inpaint-bg", str(ws), "--no-extras", "--dilate", "2"])
    assert r.exit_code == 0, r.output
    assert (ws / "background.png").is_file() and not (ws / "background/object_removed.png").exists()
    r2 = CliRunner().invoke(app, ["inpaint-bg", str(ws), "--no-extras", "--dilate", "2"])
    assert r2.exit_code == 0 and "up to date" in r2.output.lower()
    r3 = CliRunner().invoke(app, ["inpaint-bg", str(ws), "--backend", "magic"])
    assert r3.exit_code == 2 and "choose auto, opencv or diffusers" in r3.output
