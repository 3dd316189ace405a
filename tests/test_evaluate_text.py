"""CLIPScore / VQAScore on tiny random-weight transformers models built from configs (no download)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from stages.base import StageContext, UsageError


def tiny_blip2(path, decoder_only: bool = True):
    """A ~100k-parameter BLIP-2 (OPT or T5 language model) + processor, random weights."""
    from transformers import (
        Blip2Config,
        Blip2ForConditionalGeneration,
        Blip2Processor,
        Blip2QFormerConfig,
        Blip2VisionConfig,
        BlipImageProcessor,
        OPTConfig,
        T5Config,
    )

    from stages.core.guidance.tiny import tiny_clip_tokenizer

    tok = tiny_clip_tokenizer(256)
    proc = Blip2Processor(BlipImageProcessor(size={"height": 32, "width": 32}), tok, num_query_tokens=4)
    V = len(tok)
    if decoder_only:
        text = OPTConfig(vocab_size=V, hidden_size=32, num_hidden_layers=1, ffn_dim=64, num_attention_heads=2,
                         max_position_embeddings=256, word_embed_proj_dim=32, pad_token_id=tok.pad_token_id,
                         bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id)
    else:
        text = T5Config(vocab_size=V, d_model=32, d_kv=8, d_ff=64, num_layers=1, num_heads=2,
                        pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id,
                        decoder_start_token_id=tok.pad_token_id)
    cfg = Blip2Config(
        vision_config=Blip2VisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                                        image_size=32, patch_size=8).to_dict(),
        qformer_config=Blip2QFormerConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                          intermediate_size=64, encoder_hidden_size=32, vocab_size=V).to_dict(),
        text_config=text.to_dict(), num_query_tokens=4, image_token_index=tok.convert_tokens_to_ids("<image>"))
    torch.manual_seed(0)
    Blip2ForConditionalGeneration(cfg).save_pretrained(path)
    proc.save_pretrained(path)
    return path


def tiny_instructblip(path):
    """A tiny InstructBLIP with a T5 language model (the paper's InstructBLIP-FlanT5 layout), random weights."""
    from transformers import (
        BlipImageProcessor,
        InstructBlipConfig,
        InstructBlipForConditionalGeneration,
        InstructBlipProcessor,
        InstructBlipQFormerConfig,
        InstructBlipVisionConfig,
        T5Config,
    )

    from stages.core.guidance.tiny import tiny_clip_tokenizer

    tok, qtok = tiny_clip_tokenizer(256), tiny_clip_tokenizer(256)
    proc = InstructBlipProcessor(image_processor=BlipImageProcessor(size={"height": 32, "width": 32}), tokenizer=tok,
                                 qformer_tokenizer=qtok, num_query_tokens=4)
    cfg = InstructBlipConfig(
        vision_config=InstructBlipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                                               num_attention_heads=2, image_size=32, patch_size=8).to_dict(),
        qformer_config=InstructBlipQFormerConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                                 intermediate_size=64, encoder_hidden_size=32,
                                                 vocab_size=len(qtok)).to_dict(),
        text_config=T5Config(vocab_size=len(tok), d_model=32, d_kv=8, d_ff=64, num_layers=1, num_heads=2,
                             pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id,
                             decoder_start_token_id=tok.pad_token_id).to_dict(),
        num_query_tokens=4, image_token_index=tok.convert_tokens_to_ids("<image>"))
    torch.manual_seed(0)
    InstructBlipForConditionalGeneration(cfg).save_pretrained(path)
    proc.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    from stages.core.guidance.tiny import make_tiny_clip

    root = tmp_path_factory.mktemp("models")
    return {"clip": make_tiny_clip(root / "clip"), "opt": tiny_blip2(root / "opt"),
            "t5": tiny_blip2(root / "t5", decoder_only=False), "iblip": tiny_instructblip(root / "iblip")}


def test_clipscore_matches_direct_clip_features(models):
    from transformers import CLIPModel

    from stages.core.guidance.clip import CLIP_MEAN, CLIP_STD
    from stages.core.guidance.tiny import tiny_clip_tokenizer
    from stages.evaluate.text_align import clip_scores

    rng = np.random.default_rng(0)
    images = [rng.random((24, 40, 3)).astype(np.float32) for _ in range(4)]
    r = clip_scores(str(models["clip"]), images, "a person holding a box")
    model = CLIPModel.from_pretrained(str(models["clip"]))
    tok = tiny_clip_tokenizer(16)("a person holding a box", padding="max_length", max_length=16,
                                                                  truncation=True, return_tensors="pt")

    def feats(out):
        return out if isinstance(out, torch.Tensor) else out.pooler_output

    with torch.no_grad():
        t = feats(model.get_text_features(**tok))[0]
        cos = []
        for im in images:
            sq = torch.from_numpy(im[:, 8:32]).permute(2, 0, 1)[None]  # centre 24 x 24 crop
            x = torch.nn.functional.interpolate(sq, size=(32, 32), mode="bilinear", align_corners=False)
            x = (x - torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)) / torch.tensor(CLIP_STD).view(1, 3, 1, 1)
            e = feats(model.get_image_features(pixel_values=x))[0]
            cos.append(float(torch.nn.functional.cosine_similarity(e, t, dim=0)))
    assert r["clip_cosine"] == pytest.approx(np.mean(cos), abs=1e-5)
    assert r["clipscore_per_view"] == pytest.approx([2.5 * max(c, 0) for c in cos], abs=1e-5)


@pytest.mark.parametrize("kind", ["opt", "t5", "iblip"])
def test_vqascore_is_the_answer_likelihood(models, kind):
    from PIL import Image
    from transformers import (
        Blip2ForConditionalGeneration,
        Blip2Processor,
        InstructBlipForConditionalGeneration,
        InstructBlipProcessor,
    )

    from stages.evaluate.text_align import VQA_QUESTION, vqa_scores

    im = np.random.default_rng(1).random((24, 32, 3)).astype(np.float32)
    r = vqa_scores(str(models[kind]), [im], "a person holding a box")
    assert 0.0 < r["vqascore"] < 1.0
    # reference: the model's own loss with labels on the answer tokens only
    model_cls, proc_cls = ((InstructBlipForConditionalGeneration, InstructBlipProcessor) if kind == "iblip"
                           else (Blip2ForConditionalGeneration, Blip2Processor))
    model = model_cls.from_pretrained(str(models[kind])).eval()
    proc = proc_cls.from_pretrained(str(models[kind]))
    pil = Image.fromarray((im * 255 + 0.5).astype(np.uint8))
    q = VQA_QUESTION.format(text="a person holding a box")
    with torch.no_grad():
        if kind in ("t5", "iblip"):
            inputs = proc(images=pil, text=q, return_tensors="pt")
            labels = proc.tokenizer("Yes", return_tensors="pt").input_ids
            loss = model(**inputs, labels=labels).loss
        else:
            inputs = proc(images=pil, text=f"Question: {q} Answer:", return_tensors="pt")
            ans = proc.tokenizer(" Yes", add_special_tokens=False, return_tensors="pt").input_ids
            ids = torch.cat([inputs["input_ids"], ans], 1)
            labels = torch.full_like(ids, -100)
            labels[:, -ans.shape[1]:] = ans
            loss = model(input_ids=ids, pixel_values=inputs["pixel_values"], labels=labels).loss
    assert r["vqascore"] == pytest.approx(float(torch.exp(-loss)), rel=1e-4)


def test_vqa_model_errors(tmp_path, models):
    from stages.evaluate.text_align import vqa_scores

    with pytest.raises(UsageError, match="not a folder"):
        vqa_scores(str(tmp_path / "none"), [], "x")
    with pytest.raises(UsageError, match="not supported"):
        vqa_scores(str(models["clip"]), [], "x")


def test_evaluate_stage_text_alignment_only(tmp_path, models):
    from stages.evaluate.stage import STAGE, EvalParams

    ws = tmp_path / "ws"
    (ws / "mesh").mkdir(parents=True)
    human = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    human.apply_translation((0, 0, 3))
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    box.apply_translation((0.4, 0, 3))
    human.export(ws / "mesh/human_mesh.obj")
    box.export(ws / "mesh/object_mesh.obj")
    (ws / "caption.json").write_text(json.dumps({"holistic": "A person holds a box."}))
    out = tmp_path / "out"
    out.mkdir()
    STAGE.run(StageContext(ws=ws, out=out, stage="evaluate"),
              EvalParams(clip_model=str(models["clip"]), vqa_model=str(models["opt"]), render_size=48))
    r = json.loads((out / "eval.json").read_text())["text_alignment"]
    assert r["text"] == "A person holds a box."
    assert len(r["clipscore_per_view"]) == 4 and len(r["vqascore_per_view"]) == 4
    assert 0 <= r["clipscore"] <= 2.5 and 0 < r["vqascore"] < 1
    renders = sorted(p.name for p in (out / "eval/renders").iterdir())
    assert renders == ["az000.png", "az090.png", "az180.png", "az270.png"]
    (ws / "caption.json").unlink()
    with pytest.raises(UsageError, match="--text"):
        STAGE.run(StageContext(ws=ws, out=out, stage="evaluate"), EvalParams(clip_model=str(models["clip"])))
