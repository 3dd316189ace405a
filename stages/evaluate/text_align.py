"""Text alignment of a reconstruction (paper S1): CLIPScore and VQAScore on four renders.

Renders: the coloured meshes of ``mesh/`` (flat shading, CPU rasterizer), the scene turned by
0, 90, 180, 270 degrees about its vertical axis and seen from the input camera, over
``background.png`` when present (white otherwise); saved as ``eval/renders/az<deg>.png``.

- CLIPScore (Hessel et al. 2021): ``2.5 * max(cos(E_img, E_txt), 0)`` with a local CLIP model,
  the image centre-cropped to a square then resized to the model's input; mean over views.
- VQAScore (Lin et al. 2024): the probability a generative VQA model (BLIP-2 or InstructBLIP,
  local folder) gives the answer "Yes" to ``Does this figure show "{text}"? Please answer yes or
  no.``; ``exp(-mean token NLL)`` of the answer tokens; mean over views.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.base import BackendUnavailable, StageContext, UsageError

AZIMUTHS = (0.0, 90.0, 180.0, 270.0)
VQA_QUESTION = 'Does this figure show "{text}"? Please answer yes or no.'
VQA_ANSWER = "Yes"
CLIP_W = 2.5


def description(ctx: StageContext, text: str | None) -> str:
    if text:
        return text
    if ctx.has("caption.json"):
        holistic = ctx.read_json("caption.json").get("holistic")
        if holistic:
            return str(holistic)
    raise UsageError("evaluate: CLIP/VQA scores need a description: pass --text or run `tehor caption` first")


def render_four_views(ctx: StageContext, size: int) -> list[np.ndarray]:
    """Four (H, W, 3) float32 renders of mesh/ (see module doc)."""
    from stages.core.camera import Camera
    from stages.core.mesh_io import MeshInvalid, load_mesh, vertex_colors
    from stages.mesh.preview import render_views

    verts, faces, colors, n = [], [], [], 0
    for rel in ("mesh/human_mesh.obj", "mesh/object_mesh.obj"):
        try:
            m = load_mesh(ctx.input(rel))
        except MeshInvalid as e:
            raise UsageError(f"{e}; rerun `tehor to-mesh`") from None
        c = vertex_colors(m)
        verts.append(np.asarray(m.vertices, np.float64))
        faces.append(np.asarray(m.faces) + n)
        colors.append(c if c is not None else np.full((len(m.vertices), 3), 0.6, np.float32))
        n += len(m.vertices)
    camera = Camera.load(ctx.ws / "camera.json") if ctx.has("camera.json") else None
    background = ctx.read_image("background.png") if ctx.has("background.png") else 1.0
    return render_views(np.concatenate(verts), np.concatenate(faces), np.concatenate(colors), camera, size, AZIMUTHS,
                        background=background)


def _square(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    s = min(h, w)
    y, x = (h - s) // 2, (w - s) // 2
    return image[y : y + s, x : x + s]


def clip_scores(model_dir: str, images: list[np.ndarray], text: str, device: str = "cpu") -> dict:
    import torch

    from stages.core.guidance.clip import ClipGuidance

    clip = ClipGuidance.from_pretrained(Path(model_dir), device=device)
    t = clip.encode_text(text)
    with torch.no_grad():
        cos = [float((clip.encode_image(torch.from_numpy(np.ascontiguousarray(_square(im)))) * t).sum())
               for im in images]
    scores = [CLIP_W * max(c, 0.0) for c in cos]
    return {"clipscore": float(np.mean(scores)), "clipscore_per_view": scores, "clip_cosine": float(np.mean(cos))}


def _load_vqa(model_dir: str, device: str):
    try:
        import transformers
        from transformers import AutoConfig, AutoProcessor
    except ImportError:
        raise BackendUnavailable("--vqa-model needs transformers", hint="pip install transformers") from None
    path = Path(model_dir)
    if not path.is_dir():
        raise UsageError(f"--vqa-model {path}: not a folder (pass a local BLIP-2 / InstructBLIP model folder)")
    try:
        config = AutoConfig.from_pretrained(str(path), local_files_only=True)
        classes = {"blip-2": "Blip2ForConditionalGeneration", "instructblip": "InstructBlipForConditionalGeneration"}
        if config.model_type not in classes:
            raise UsageError(f"--vqa-model {path}: model type {config.model_type!r} is not supported "
                             "(BLIP-2 or InstructBLIP, e.g. InstructBLIP-FlanT5-XL as in the paper)")
        model = getattr(transformers, classes[config.model_type]).from_pretrained(str(path), local_files_only=True)
        processor = AutoProcessor.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError) as e:
        raise UsageError(f"--vqa-model {path}: cannot load the model ({str(e).splitlines()[0]})") from None
    return model.to(device).eval(), processor


def vqa_scores(model_dir: str, images: list[np.ndarray], text: str, device: str = "cpu") -> dict:
    import torch
    from PIL import Image

    model, processor = _load_vqa(model_dir, device)
    tok = processor.tokenizer
    question = VQA_QUESTION.format(text=text)
    encoder_decoder = bool(getattr(model.config, "use_decoder_only_language_model", True) is False)
    answer_ids = tok(VQA_ANSWER if encoder_decoder else " " + VQA_ANSWER, add_special_tokens=encoder_decoder,
                     return_tensors="pt").input_ids.to(device)
    probs = []
    for im in images:
        pil = Image.fromarray((np.clip(im, 0, 1) * 255 + 0.5).astype(np.uint8))
        with torch.no_grad():
            if encoder_decoder:
                inputs = processor(images=pil, text=question, return_tensors="pt").to(device)
                logits = model(**inputs, labels=answer_ids).logits[0]  # (n_ans, V)
                targets = answer_ids[0]
            else:
                prompt = f"Question: {question} Answer:"
                inputs = processor(images=pil, text=prompt, return_tensors="pt").to(device)
                ids = torch.cat([inputs["input_ids"], answer_ids], dim=1)
                mask = torch.ones_like(ids)
                extra = {k: v for k, v in inputs.items() if k not in ("input_ids", "attention_mask")}
                out = model(input_ids=ids, attention_mask=mask, **extra).logits[0]  # (L, V)
                n = answer_ids.shape[1]
                logits, targets = out[-n - 1 : -1], answer_ids[0]
            nll = torch.nn.functional.cross_entropy(logits.float(), targets, reduction="mean")
            probs.append(float(torch.exp(-nll)))
    return {"vqascore": float(np.mean(probs)), "vqascore_per_view": probs}


def text_alignment(ctx: StageContext, p) -> dict:
    """CLIPScore and/or VQAScore of the workspace's meshes vs the description; renders saved under eval/renders/."""
    text = description(ctx, p.text)
    images = render_four_views(ctx, p.render_size)
    for az, im in zip(AZIMUTHS, images, strict=True):
        ctx.write_image(f"eval/renders/az{int(az):03d}.png", im)
    out: dict = {"text": text, "views_deg": list(AZIMUTHS), "renders": "eval/renders/az{000,090,180,270}.png",
                 "conventions": {"renders": "coloured meshes of mesh/, scene turned about its vertical axis, input "
                                 "camera, over background.png when present",
                                 "clipscore": f"{CLIP_W} * max(cos, 0), mean over views (Hessel et al. 2021); "
                                              "centre square crop",
                                 "vqascore": f"P('{VQA_ANSWER}') = exp(-mean answer-token NLL) for the question "
                                             f"'{VQA_QUESTION}', mean over views (Lin et al. 2024)"}}
    if p.clip_model:
        out |= clip_scores(p.clip_model, images, text, ctx.device) | {"clip_model": str(p.clip_model)}
    if p.vqa_model:
        out |= vqa_scores(p.vqa_model, images, text, ctx.device) | {"vqa_model": str(p.vqa_model)}
    return out
