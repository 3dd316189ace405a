"""`tehor caption`: P_holistic, P_contact (paper §3.2, §S5) and the interaction relations -> caption.json.

caption.json::

    {"object": "chair", "holistic": "A man sits on a chair.", "contact": ["hips", "left thigh", ...],
     "raw": {"holistic_answer": ..., "contact_answer": ..., "unmapped": [...], ...},
     "backend": "manual|openai|hf", "model": ..., "prompt_version": "tehor-s5-v1",
     "relations": [{"relation": "sitting on", "subject": ["hips"], "confidence": 1.0, "phrase": "sits on",
                    "method": "rule"}], "relations_unmatched": [...], "relation_matcher": "rules|embedding"}
"""

from __future__ import annotations

import io
import os
import shlex
import subprocess
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from stages.base import FILE, Stage, StageContext, StageFailed, StageResult, UsageError
from stages.caption.backend_manual import caption_from_fields, caption_manual
from stages.caption.prompts import PROMPT_VERSION
from stages.caption.two_stage import Caption, caption_two_stage

BACKENDS = ("manual", "openai", "hf")


@dataclass
class CaptionParams:
    backend: str = "auto"  # auto | manual | openai | hf
    object: str | None = None
    description: str | None = None
    contact: str | None = None  # "left hand, right hand" | "none"
    from_file: Path | None = field(default=None, metadata=FILE)
    model: str | None = None  # openai: model name (default gpt-4o); hf: local model directory
    base_url: str | None = None  # openai: endpoint, default https://api.openai.com/v1
    api_key_env: str = "OPENAI_API_KEY"  # the variable holding the key (the key itself is never stored)
    timeout: float = 60.0
    retries: int = 3
    retry_backoff: float = 1.0
    max_image_side: int = 1024  # openai: longer image side sent (downscaled when larger)
    max_new_tokens: int = 128  # hf
    relation_matcher: str = "auto"  # auto | rules | embedding | off
    edit: bool = False


def resolve_backend(p: CaptionParams, ws: Path) -> str:
    """"auto": typed fields -> manual; an existing --model DIR -> hf; --base-url or a model name -> openai."""
    if p.backend != "auto":
        if p.backend not in BACKENDS:
            raise UsageError(f"caption: --backend {p.backend!r} unknown; choose auto, {', '.join(BACKENDS)}")
        return p.backend
    if p.object or p.description or p.contact or p.from_file:
        return "manual"
    if p.model and Path(p.model).expanduser().is_dir():
        return "hf"
    if p.base_url or p.model:
        return "openai"
    return "manual"


def _image_png(ctx: StageContext, max_side: int) -> bytes:
    """input.png as PNG bytes, downscaled so that its longer side is at most ``max_side``."""
    path = ctx.input("input.png")
    from PIL import Image

    with Image.open(path) as im:
        if max(im.size) <= max_side and im.format == "PNG" and im.mode == "RGB":
            return path.read_bytes()
        im = im.convert("RGB")
        scale = min(1.0, max_side / max(im.size))
        if scale < 1.0:
            im = im.resize((max(1, round(im.width * scale)), max(1, round(im.height * scale))), Image.LANCZOS)
        buf = io.BytesIO()
        im.save(buf, format="PNG")
        return buf.getvalue()


def _caption_openai(ctx: StageContext, p: CaptionParams) -> tuple[Caption, str]:
    from stages.caption.backend_openai import DEFAULT_BASE_URL, DEFAULT_MODEL, get_client

    client = get_client(base_url=p.base_url or DEFAULT_BASE_URL, model=p.model or DEFAULT_MODEL,
                        api_key_env=p.api_key_env, timeout=float(p.timeout), retries=int(p.retries),
                        backoff=float(p.retry_backoff))
    png = _image_png(ctx, p.max_image_side)
    with ctx.task(f"caption via {client.model}", total=2) as t:
        def ask(prompt: str) -> str:
            answer = client.ask(prompt, png, log=ctx.log)
            t.advance()
            return answer

        return caption_two_stage(ask, "openai", ctx.log), client.model


def _caption_hf(ctx: StageContext, p: CaptionParams) -> tuple[Caption, str]:
    from stages.caption.backend_hf import load_vlm

    vlm = load_vlm(p.model, device=ctx.device, max_new_tokens=p.max_new_tokens)
    image = ctx.read_image("input.png")
    with ctx.task(f"caption via {vlm.name}", total=2) as t:
        def ask(prompt: str) -> str:
            answer = vlm.ask(prompt, image)
            t.advance()
            return answer

        return caption_two_stage(ask, "hf", ctx.log), str(p.model)


def _relations(cap: Caption, matcher: str, log) -> dict[str, Any]:
    if matcher == "off":
        return {"relations": [], "relations_unmatched": [], "relation_matcher": "off"}
    from stages.caption.relation_parser import parse_relations

    rp = parse_relations(cap.holistic, cap.object, cap.contact, matcher=matcher)
    if rp.unmatched:
        log.info("caption: text without a relation (kept in relations_unmatched): %s", "; ".join(rp.unmatched))
    return {"relations": [asdict(r) for r in rp.relations], "relations_unmatched": rp.unmatched,
            "relation_matcher": rp.matcher}


def _record(cap: Caption, backend: str, model: str | None, matcher: str, log) -> dict[str, Any]:
    rec = {"object": cap.object, "holistic": cap.holistic, "contact": cap.contact, "raw": cap.raw,
           "backend": backend, "model": model, "prompt_version": PROMPT_VERSION}
    rec.update(_relations(cap, matcher, log))
    return rec


def _edit(ctx: StageContext, path: Path, rec: dict[str, Any], matcher: str) -> dict[str, Any]:
    """Open caption.json in $EDITOR, then re-validate what the human wrote."""
    import json

    editor = os.environ.get("VISUAL") or os.environ.get("EDITOR")
    if not editor:
        raise UsageError("caption --edit: set $EDITOR (e.g. export EDITOR=nano)")
    try:
        rc = subprocess.call(shlex.split(editor) + [str(path)])
    except OSError as e:
        raise UsageError(f"caption --edit: cannot start $EDITOR={editor!r} ({e.strerror})") from None
    if rc != 0:
        raise StageFailed(f"caption --edit: {editor} exited with status {rc}; caption.json left unchanged")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UsageError(f"caption --edit: the edited caption.json is not valid JSON ({e}); rerun with --edit") from None
    if not isinstance(data, dict):
        raise UsageError("caption --edit: the edited caption.json must be a JSON object")
    cap = caption_from_fields(data.get("object"), data.get("holistic"), data.get("contact"), "caption --edit")
    raw = dict(rec.get("raw") or {})
    raw["edited"] = True
    cap.raw = raw
    changed_text = (cap.holistic, cap.object, cap.contact) != (rec["holistic"], rec["object"], rec["contact"])
    out = {**rec, "object": cap.object, "holistic": cap.holistic, "contact": cap.contact, "raw": raw}
    if changed_text or "relations" not in data:
        out.update(_relations(cap, matcher, ctx.log))
    else:
        out["relations"] = data["relations"]
    return out


def run(ctx: StageContext, p: CaptionParams) -> StageResult:
    backend = resolve_backend(p, ctx.ws)
    if p.relation_matcher not in ("auto", "rules", "embedding", "off"):
        raise UsageError(f"caption: --relation-matcher {p.relation_matcher!r} unknown; choose auto, rules, embedding, off")
    ctx.input("input.png")
    if backend == "manual":
        cap, model = caption_manual(p.object, p.description, p.contact, p.from_file), None
    elif backend == "openai":
        cap, model = _caption_openai(ctx, p)
    else:
        cap, model = _caption_hf(ctx, p)
    rec = _record(cap, backend, model, p.relation_matcher, ctx.log)
    path = ctx.write_json("caption.json", rec)
    if p.edit:
        rec = _edit(ctx, path, rec, p.relation_matcher)
        path = ctx.write_json("caption.json", rec)
    unmapped = rec["raw"].get("unmapped") or []
    ctx.log.info("caption: %s | %s | contact: %s", rec["object"], rec["holistic"], ", ".join(rec["contact"]) or "none")
    return StageResult(backend=backend, info={
        "object": rec["object"], "contact": rec["contact"], "unmapped": unmapped, "model": model,
        "relations": [r["relation"] for r in rec["relations"]], "relations_unmatched": rec["relations_unmatched"],
    })


STAGE = Stage(
    name="caption",
    version="1",
    inputs=("input.png",),
    outputs=("caption.json",),
    params=CaptionParams,
    backends=BACKENDS,
    run=run,
    resolve_backend=resolve_backend,
    summary="describe the interaction: object, holistic sentence, contacting body parts, relations",
)
