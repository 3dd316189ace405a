"""The hf caption backend on tiny Llava models built from configs and saved locally (no download).

Two models go through the real ``--model DIR`` loading path (AutoProcessor +
AutoModelForImageTextToText): one with random weights (its garbage answer must fail cleanly), and
one whose weights are set so that greedy decoding follows a fixed word chain — the transformer
blocks' output projections are zero, so the last hidden state is the last prompt token's one-hot
embedding and the LM head maps each word to its successor.  The holistic prompt ends with
"hand." and the contact prompt with "none", so each prompt gets its own answer.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("transformers")
pytest.importorskip("tokenizers")

from stages.base import StageFailed, UsageError  # noqa: E402
from stages.caption.stage import STAGE, CaptionParams  # noqa: E402
from stages.core.imageio import write_rgb  # noqa: E402

HOLISTIC_CHAIN = "hand. Output: ball, A man kicks it with his right foot.".split()
CONTACT_CHAIN = "none right foot.".split()


def _build(path, chained: bool):
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import (
        CLIPImageProcessor,
        CLIPVisionConfig,
        LlamaConfig,
        LlavaConfig,
        LlavaForConditionalGeneration,
        LlavaProcessor,
        PreTrainedTokenizerFast,
    )

    vocab = {"<pad>": 0, "<s>": 1, "</s>": 2, "<unk>": 3, "<image>": 4}
    for w in HOLISTIC_CHAIN + CONTACT_CHAIN:
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.decoder = decoders.WordPiece(prefix="##")  # joins words with spaces
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>", unk_token="<unk>",
                                        pad_token="<pad>", extra_special_tokens={"image_token": "<image>"})
    hidden = 32
    vision = CLIPVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                              image_size=32, patch_size=16, projection_dim=16)
    text = LlamaConfig(vocab_size=hidden, hidden_size=hidden, intermediate_size=32, num_hidden_layers=1,
                       num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=2048,
                       bos_token_id=1, eos_token_id=2, pad_token_id=0, tie_word_embeddings=False)
    cfg = LlavaConfig(vision_config=vision, text_config=text, image_token_index=4, vision_feature_layer=-1,
                      vision_feature_select_strategy="default")
    torch.manual_seed(0)
    model = LlavaForConditionalGeneration(cfg).eval()
    if chained:
        successor = {}
        for chain in (HOLISTIC_CHAIN, CONTACT_CHAIN):
            for a, b in zip(chain, chain[1:] + ["</s>"], strict=True):
                assert successor.get(a, b) == b
                successor[a] = b
        with torch.no_grad():
            lm = model.model.language_model
            lm.embed_tokens.weight.copy_(torch.eye(hidden))
            for layer in lm.layers:
                layer.self_attn.o_proj.weight.zero_()
                layer.mlp.down_proj.weight.zero_()
            lm.norm.weight.fill_(1.0)
            head = torch.zeros(hidden, hidden)
            for a, b in successor.items():
                head[vocab[b], vocab[a]] = 10.0
            head[vocab["</s>"], vocab["<unk>"]] = 10.0
            model.lm_head.weight.copy_(head)
    processor = LlavaProcessor(
        image_processor=CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}),
        tokenizer=tokenizer, patch_size=16, vision_feature_select_strategy="default", num_additional_image_tokens=1,
        chat_template="{% for m in messages %}{% for c in m['content'] %}{% if c['type'] == 'image' %}<image> "
                      "{% else %}{{ c['text'] }}{% endif %}{% endfor %}{% endfor %}",
    )
    model.save_pretrained(path)
    processor.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def chained_dir(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("vlm_chain"), chained=True)


@pytest.fixture(scope="module")
def random_dir(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("vlm_random"), chained=False)


@pytest.fixture
def ctx(stage_ctx):
    rng = np.random.default_rng(0)
    write_rgb(stage_ctx.ws / "input.png", rng.random((40, 56, 3)).astype(np.float32))
    return stage_ctx


def test_hf_two_stage_caption(ctx, chained_dir):
    res = STAGE.run(ctx, CaptionParams(model=str(chained_dir), relation_matcher="rules"))  # auto -> hf
    cap = json.loads((ctx.out / "caption.json").read_text())
    assert res.backend == "hf" and cap["backend"] == "hf" and cap["model"] == str(chained_dir)
    assert cap["raw"]["holistic_answer"] == "Output: ball, A man kicks it with his right foot."
    assert cap["raw"]["contact_answer"] == "right foot."
    assert cap["object"] == "ball" and cap["contact"] == ["right foot"]
    assert cap["relations"][0]["relation"] == "kicking" and cap["relations"][0]["subject"] == ["right foot"]


def test_hf_random_weights_fail_cleanly(ctx, random_dir):
    with pytest.raises(StageFailed, match=r"caption \(hf\): malformed holistic answer"):
        STAGE.run(ctx, CaptionParams(backend="hf", model=str(random_dir), max_new_tokens=8))


def test_hf_model_dir_errors(ctx, tmp_path):
    with pytest.raises(UsageError, match="--model DIR"):
        STAGE.run(ctx, CaptionParams(backend="hf"))
    with pytest.raises(UsageError, match="not a directory"):
        STAGE.run(ctx, CaptionParams(backend="hf", model=str(tmp_path / "nope")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(UsageError, match="no config.json"):
        STAGE.run(ctx, CaptionParams(backend="hf", model=str(tmp_path / "empty")))
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text('{"model_type": "not-a-model"}')
    with pytest.raises(UsageError, match="cannot load"):
        STAGE.run(ctx, CaptionParams(backend="hf", model=str(bad)))
