"""Tiny random-weight Stable Diffusion and CLIP folders built from configs (no download).

Used by tests and offline smoke runs to exercise the real loading + guidance code.  The
tokenizer is byte-level with no merges (every character is a token).
"""

from __future__ import annotations

from pathlib import Path


def _byte_vocab() -> dict[str, int]:
    """GPT-2/CLIP byte-to-unicode alphabet, each char with and without the end-of-word suffix."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    chars = [chr(c) for c in cs]
    vocab: dict[str, int] = {}
    for c in chars:
        vocab[c] = len(vocab)
    for c in chars:
        vocab[c + "</w>"] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return vocab


def tiny_clip_tokenizer(max_length: int = 16):
    from transformers import CLIPTokenizer

    return CLIPTokenizer(vocab=_byte_vocab(), merges=[], model_max_length=max_length)


def _text_config(max_length: int, hidden: int = 32):
    from transformers import CLIPTextConfig

    return CLIPTextConfig(vocab_size=len(_byte_vocab()), hidden_size=hidden, intermediate_size=64,
                          num_hidden_layers=2, num_attention_heads=2, max_position_embeddings=max_length,
                          projection_dim=hidden, bos_token_id=len(_byte_vocab()) - 2,
                          eos_token_id=len(_byte_vocab()) - 1, pad_token_id=len(_byte_vocab()) - 1)


def make_tiny_sd(path: Path, seed: int = 0, latent_size: int = 8, prediction_type: str = "epsilon") -> Path:
    """Write a diffusers-layout SD folder with a ~0.5M-parameter UNet/VAE/text encoder.

    Images are ``2 * latent_size`` pixels square (the tiny VAE downsamples by 2).
    """
    import torch
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextModel

    path = Path(path)
    torch.manual_seed(seed)
    max_len = 16
    unet = UNet2DConditionModel(sample_size=latent_size, in_channels=4, out_channels=4, layers_per_block=1,
                                block_out_channels=(32, 64), down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                                up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=32,
                                attention_head_dim=8, norm_num_groups=8)
    vae = AutoencoderKL(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(16, 32),
                        down_block_types=("DownEncoderBlock2D", "DownEncoderBlock2D"),
                        up_block_types=("UpDecoderBlock2D", "UpDecoderBlock2D"), norm_num_groups=8,
                        sample_size=2 * latent_size)
    text_encoder = CLIPTextModel(_text_config(max_len))
    scheduler = DDPMScheduler(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012,
                              beta_schedule="scaled_linear", prediction_type=prediction_type)
    unet.save_pretrained(path / "unet")
    vae.save_pretrained(path / "vae")
    text_encoder.save_pretrained(path / "text_encoder")
    tiny_clip_tokenizer(max_len).save_pretrained(path / "tokenizer")
    scheduler.save_pretrained(path / "scheduler")
    return path


def make_tiny_clip(path: Path, seed: int = 0, image_size: int = 32) -> Path:
    """Write a transformers CLIPModel folder (+ tokenizer) with random weights."""
    import torch
    from transformers import CLIPConfig, CLIPModel, CLIPVisionConfig

    path = Path(path)
    torch.manual_seed(seed)
    max_len = 16
    vision = CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                              image_size=image_size, patch_size=8, projection_dim=32)
    config = CLIPConfig(text_config=_text_config(max_len).to_dict(), vision_config=vision.to_dict(), projection_dim=32)
    CLIPModel(config).save_pretrained(path)
    tiny_clip_tokenizer(max_len).save_pretrained(path)
    return path
