"""`tehor inpaint-bg`: the 2D background with human and object removed (paper §3.2, §S6.1).

Writes ``background.png`` (human + object removed, masks dilated), and the two single-removal
images the init stages can use: ``background/object_removed.png`` (the human alone over the
background: object pixels inpainted, the paper's "object-removed image" for the human) and
``background/human_removed.png`` (the object alone: human inpainted).
Backends: ``opencv`` (Telea / Navier-Stokes, no weights) and ``diffusers`` (an inpainting
pipeline from ``--model DIR``, local weights).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from stages.base import BackendUnavailable, Stage, StageContext, StageFailed, StageResult, UsageError

BACKGROUND = "background.png"
OBJECT_REMOVED = "background/object_removed.png"
HUMAN_REMOVED = "background/human_removed.png"


@dataclass
class BackgroundParams:
    backend: str = "auto"  # auto | opencv | diffusers ("auto": diffusers when --model is given)
    model: Path | None = None
    dilate_px: int | None = None  # default: 1% of the image diagonal (>= 3 px)
    method: str = "telea"  # opencv: telea | ns
    radius: int = 5  # opencv inpainting radius (pixels at the working resolution)
    max_side: int = 512  # working resolution of the opencv fill
    prompt: str | None = None  # diffusers: default "empty background, no people, no <object>"
    negative_prompt: str | None = None
    steps: int = 25
    guidance: float = 1.5
    size: int = 512  # diffusers working resolution (longer side)
    seed: int = 0
    extras: bool = True  # also write the object-removed and human-removed images


def resolve_backend(p: BackgroundParams, ws: Path) -> str:
    if p.backend == "auto":
        return "diffusers" if p.model is not None else "opencv"
    return p.backend


def _validate(p: BackgroundParams, backend: str) -> None:
    if backend not in ("opencv", "diffusers"):
        raise UsageError(f"inpaint-bg --backend {p.backend}: choose auto, opencv or diffusers")
    if backend == "diffusers" and p.model is None:
        raise UsageError("inpaint-bg --backend diffusers needs --model DIR (a local diffusers inpainting pipeline)")
    if p.model is not None and not Path(p.model).is_dir():
        raise BackendUnavailable(f"inpaint-bg --model {p.model}: not a folder",
                                 hint="save an inpainting pipeline with save_pretrained (e.g. stable-diffusion-2-inpainting) and pass its folder")
    if p.method not in ("telea", "ns"):
        raise UsageError(f"inpaint-bg --method {p.method}: choose telea or ns")
    if p.dilate_px is not None and p.dilate_px < 0:
        raise UsageError(f"inpaint-bg --dilate {p.dilate_px}: must be >= 0")
    if p.radius < 1 or p.max_side < 16 or p.steps < 1 or p.size < 64:
        raise UsageError("inpaint-bg: --radius >= 1, --max-side >= 16, --steps >= 1 and --size >= 64 please")


def _object_word(ctx: StageContext) -> str | None:
    if not ctx.has("caption.json"):
        return None
    cap = ctx.read_json("caption.json")
    return cap.get("object") if isinstance(cap, dict) else None


def run(ctx: StageContext, p: BackgroundParams) -> StageResult:
    from stages.background.inpaint import default_dilation, diffusers_inpaint, dilate, opencv_inpaint

    backend = resolve_backend(p, ctx.ws)
    _validate(p, backend)
    image = ctx.read_image("input.png")
    h, w = image.shape[:2]
    masks = {}
    for name in ("human", "object"):
        m = ctx.read_mask(f"masks/{name}.png")
        if m.shape != (h, w):
            raise UsageError(f"inpaint-bg: masks/{name}.png is {m.shape[1]}x{m.shape[0]} but input.png is {w}x{h}; "
                             f"rerun `tehor init-{name}`")
        masks[name] = m
    px = default_dilation(h, w) if p.dilate_px is None else int(p.dilate_px)
    human_d, object_d = dilate(masks["human"], px), dilate(masks["object"], px)
    holes = {BACKGROUND: human_d | object_d}
    if p.extras:
        holes[OBJECT_REMOVED] = object_d & ~masks["human"]
        holes[HUMAN_REMOVED] = human_d & ~masks["object"]
    info = {"dilate_px": px, "hole_fraction": round(float(holes[BACKGROUND].mean()), 4)}
    if holes[BACKGROUND].mean() > 0.95:
        raise StageFailed("inpaint-bg: human and object cover more than 95% of the image; nothing to inpaint from")

    if backend == "opencv":
        fill = lambda img, hole: opencv_inpaint(img, hole, radius=p.radius, method=p.method, max_side=p.max_side)  # noqa: E731
        info["method"] = p.method
    else:
        pipe = _load_pipeline(p, ctx.device)
        obj = _object_word(ctx)
        prompt = p.prompt or ("empty background, no people" + (f", no {obj}" if obj else ""))
        negative = p.negative_prompt or ("person, human, body" + (f", {obj}" if obj else ""))
        info.update({"prompt": prompt, "negative_prompt": negative, "steps": p.steps, "guidance": p.guidance})

        def fill(img, hole):
            try:
                return diffusers_inpaint(img, hole, pipe, prompt=prompt, negative_prompt=negative, steps=p.steps,
                                         guidance=p.guidance, seed=p.seed, size=p.size)
            except FloatingPointError as e:
                raise StageFailed(f"inpaint-bg: {e}") from None

    with ctx.task(f"inpainting ({backend})", total=len(holes)) as task:
        for rel, hole in holes.items():
            ctx.write_image(rel, fill(image, hole))
            task.advance()
    ctx.log.info("inpaint-bg: %s, dilation %d px, hole %.1f%% of the image", backend, px, 100 * info["hole_fraction"])
    return StageResult(backend=backend, info=info)


def _load_pipeline(p: BackgroundParams, device: str):
    from stages.background.inpaint import load_inpaint_pipeline

    try:
        return load_inpaint_pipeline(Path(p.model), device=device)
    except ImportError as e:
        raise BackendUnavailable(f"inpaint-bg diffusers backend: {e}", hint="pip install 'tehor[diffusion]'") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        raise BackendUnavailable(f"inpaint-bg --model {p.model}: cannot load an inpainting pipeline ({first})",
                                 hint="the folder must be a diffusers save_pretrained inpainting pipeline (model_index.json)") from None


STAGE = Stage(
    name="inpaint-bg",
    version="1",
    inputs=("input.png", "masks/human.png", "masks/object.png"),
    optional_inputs=("caption.json",),
    outputs=(BACKGROUND,),
    params=BackgroundParams,
    backends=("opencv", "diffusers"),
    run=run,
    resolve_backend=resolve_backend,
    summary="background with human and object removed (+ single-removal images)",
)

