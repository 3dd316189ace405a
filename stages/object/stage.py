"""`tehor init-object`: object mask, canonical shape, Gaussians and pose (paper §3.1, §3.2, §S6.1).

Writes ``masks/object.png``, ``object/mesh.obj`` (or ``mesh.glb`` for textured meshes; canonical),
``object/gaussians.ply`` (canonical), ``object/pose.json`` and ``object/preview.png``.

Mask: ``--mask FILE`` | ``--bbox`` + GrabCut (human pixels excluded) | Grounded-SAM
(``--dino-model`` + ``--sam-model`` local folders, prompted with the caption's object).
Shape: ``--mesh FILE`` | ``--command "…{image}…{out}…"`` | ``--primitive box|cylinder|sphere|auto``.
Pose: rotation search + box-solved translation with a metric size (``--size-m`` or the category
table), hill-climbed on silhouette IoU (+ image colours for coloured meshes), then refined
through the Gaussian renderer; the depth comes from ``--depth-model`` depth aligned to the human's
metric depth (backend "depth"), else from the fitted human (``stages.object.depth_cues``): the
contact parts' depth (mirrored about the pelvis when the masks' occlusion order says the limb is
flipped), a near relation's hand, and the floor under the human's feet.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.base import FILE, BackendUnavailable, Stage, StageContext, StageFailed, StageResult, UsageError

MASK_OUT = "masks/object.png"
GAUSSIANS_OUT = "object/gaussians.ply"
POSE_OUT = "object/pose.json"
PREVIEW_OUT = "object/preview.png"
SEARCH_MAX_FACES = 1500  # rotation search and refinement silhouettes
VIEW_MAX_FACES = 50_000  # full-size silhouette and preview; the exported mesh keeps every face


@dataclass
class ObjectParams:
    backend: str = "auto"  # auto | search | depth ("depth" needs --depth-model)
    mask: Path | None = field(default=None, metadata=FILE)
    bbox: str | None = None
    dino_model: Path | None = None
    sam_model: Path | None = None
    prompt: str | None = None  # Grounded-SAM text (default: the caption's object)
    mesh: Path | None = field(default=None, metadata=FILE)
    primitive: str | None = None  # box | cylinder | sphere | auto (default when no --mesh/--command)
    command: str | None = None
    command_timeout_s: float = 3600.0
    size_m: float | None = None
    depth_model: Path | None = None
    rotations: int = 512
    refine_steps: int = 10
    n_gaussians: int = 20_000
    placement: str = "area"  # area | vertices
    fit_views: int = 0  # > 0: fit Gaussian colours/opacities/scales to mesh renders from this many views (paper: 360)
    fit_size: int = 64  # render size of those views
    # the text relation prior's depth cue: "auto" = a near relation in the caption ("reaching toward",
    # "catching") pulls the size-prior depth toward its body part (depth_cues.py); "off" ignores relations
    relation: str = "auto"  # auto | off
    seed: int = 0


def resolve_backend(p: ObjectParams, ws: Path) -> str:
    if p.backend == "auto":
        return "depth" if p.depth_model is not None else "search"
    return p.backend


def _validate(p: ObjectParams) -> None:
    if p.backend not in ("auto", "search", "depth"):
        raise UsageError(f"init-object --backend {p.backend}: choose auto, search or depth")
    if p.backend == "depth" and p.depth_model is None:
        raise UsageError("init-object --backend depth needs --depth-model DIR (local ZoeDepth / Depth Anything weights)")
    shape_flags = [n for n, v in (("--mesh", p.mesh), ("--primitive", p.primitive), ("--command", p.command)) if v]
    if len(shape_flags) > 1:
        raise UsageError(f"init-object: give only one of {', '.join(shape_flags)}")
    if p.primitive is not None and p.primitive not in ("box", "cylinder", "sphere", "auto"):
        raise UsageError(f"init-object --primitive {p.primitive}: choose box, cylinder, sphere or auto")
    if (p.dino_model is None) != (p.sam_model is None):
        raise UsageError("init-object: Grounded-SAM needs both --dino-model DIR and --sam-model DIR")
    if p.mask is not None and (p.bbox or p.dino_model):
        raise UsageError("init-object: give --mask, or --bbox, or --dino-model/--sam-model, not several")
    if p.size_m is not None and not p.size_m > 0:
        raise UsageError(f"init-object --size-m {p.size_m}: must be > 0 (the object's bbox diagonal in metres)")
    if p.rotations < 64:
        raise UsageError(f"init-object --rotations {p.rotations}: use at least 64 candidates")
    if p.n_gaussians < 100:
        raise UsageError(f"init-object --gaussians {p.n_gaussians}: use at least 100")
    if p.fit_views < 0 or p.fit_size < 16:
        raise UsageError("init-object: --fit-views must be >= 0 and --fit-size >= 16")
    if p.relation not in ("auto", "off"):
        raise UsageError(f"init-object --relation {p.relation}: choose auto or off")
    if p.placement not in ("area", "vertices"):
        raise UsageError(f"init-object --placement {p.placement}: choose area or vertices")
    for flag, d in (("--dino-model", p.dino_model), ("--sam-model", p.sam_model), ("--depth-model", p.depth_model)):
        if d is not None and not Path(d).is_dir():
            raise BackendUnavailable(f"init-object {flag} {d}: not a folder with model weights",
                                     hint="download the model (save_pretrained layout) to a local folder and pass it")


def _caption(ctx: StageContext) -> tuple[str | None, list[str], str | None]:
    """(object word, contact parts, holistic description) from caption.json (None / [] when absent)."""
    if not ctx.has("caption.json"):
        return None, [], None
    from stages.caption.parsing import contact_parts_of

    cap = ctx.read_json("caption.json")
    obj = cap.get("object") if isinstance(cap, dict) else None
    holistic = cap.get("holistic") if isinstance(cap, dict) else None
    return obj, contact_parts_of(cap), holistic if isinstance(holistic, str) else None


# ---- mask -----------------------------------------------------------------------------------
def object_mask(ctx: StageContext, p: ObjectParams, image: np.ndarray, human: np.ndarray | None,
                object_word: str | None) -> tuple[np.ndarray, dict]:
    from stages.object.masks import ModelLoadError, grabcut_mask, grounded_sam_mask, parse_bbox

    h, w = image.shape[:2]
    if p.mask is not None:
        from stages.core.imageio import read_mask

        path = Path(p.mask)
        if not path.is_file():
            raise UsageError(f"init-object --mask {path}: file not found")
        try:
            m = read_mask(path)
        except Exception as e:  # PIL raises several types for broken images
            raise UsageError(f"init-object --mask {path}: not a readable image ({type(e).__name__})") from None
        if m.shape != (h, w):
            raise UsageError(f"init-object --mask {path}: size {m.shape[1]}x{m.shape[0]} differs from input.png {w}x{h}")
        if not m.any():
            raise UsageError(f"init-object --mask {path}: mask is empty")
        return m, {"mask_source": "file"}
    if p.bbox:
        try:
            box = parse_bbox(p.bbox, w, h)
            m = grabcut_mask(image, box, exclude=human, seed=p.seed)
        except ValueError as e:
            raise UsageError(f"init-object: {e}") from None
        return m, {"mask_source": "grabcut", "bbox": list(box)}
    if p.dino_model is not None:
        prompt = p.prompt or object_word
        if not prompt:
            raise UsageError("init-object: Grounded-SAM needs a prompt: run `tehor caption` or give --prompt WORD")
        try:
            m, info = grounded_sam_mask(image, prompt, Path(p.dino_model), Path(p.sam_model), exclude=human,
                                        device=ctx.device)
        except ImportError as e:
            raise BackendUnavailable(f"init-object Grounded-SAM: {e}", hint="pip install 'tehor[diffusion]'") from None
        except ModelLoadError as e:
            raise BackendUnavailable(f"init-object {e}", hint="--dino-model/--sam-model must be transformers save_pretrained folders") from None
        if not m.any():
            raise StageFailed(f"init-object: Grounded-SAM found no '{prompt}' pixels; give --bbox or --mask instead")
        return m, {"mask_source": "grounded-sam", **info}
    raise UsageError("init-object needs the object's location: --mask FILE, --bbox x0,y0,x1,y1, "
                     "or --dino-model DIR --sam-model DIR")


# ---- shape ----------------------------------------------------------------------------------
def object_shape(ctx: StageContext, p: ObjectParams, image, mask, object_word):
    from stages.core.imageio import write_rgb
    from stages.object.pose_init import mask_box
    from stages.object.shape import (
        ShapeError,
        object_image,
        run_generator,
        shape_from_file,
        shape_from_primitive,
    )

    try:
        if p.mesh is not None:
            return shape_from_file(Path(p.mesh))
        if p.command:
            img_path = write_rgb(ctx.output("object/object_image.png"), object_image(image, mask))
            gen_dir = ctx.out / ".generator"
            res = run_generator(p.command, img_path.resolve(), gen_dir.resolve(), p.command_timeout_s, ctx.log)
            import shutil

            shutil.rmtree(gen_dir, ignore_errors=True)
            return res
        x0, y0, x1, y1 = mask_box(mask)
        return shape_from_primitive(p.primitive or "auto", object_word, (y1 - y0) / max(x1 - x0, 1.0))
    except ShapeError as e:
        raise (UsageError if e.usage else StageFailed)(f"init-object {e}") from None


# ---- pose -----------------------------------------------------------------------------------
def _similarity_about_camera(t: np.ndarray, s: float, k: float) -> tuple[np.ndarray, float]:
    """Scale object and its distance by k about the camera centre: the image stays the same."""
    return t * k, s * k


def run(ctx: StageContext, p: ObjectParams) -> StageResult:
    from stages.core.camera import Camera
    from stages.core.mesh_io import cluster_decimate, is_textured, save_mesh, vertex_colors
    from stages.object.object_gaussians import mesh_to_gaussians
    from stages.object.pose import save_object_pose
    from stages.object.pose_init import search_pose
    from stages.object.primitives import size_for_object
    from stages.object.raster import mask_iou, silhouette

    _validate(p)
    backend = resolve_backend(p, ctx.ws)
    image = ctx.read_image("input.png")
    cam = Camera.load(ctx.input("camera.json"))
    h, w = image.shape[:2]
    if (cam.width, cam.height) != (w, h):
        cam = cam.scaled(w, h)
    K = cam.K.double().numpy()
    object_word, contact, holistic = _caption(ctx)
    human = ctx.read_mask("masks/human.png") if ctx.has("masks/human.png") else None
    if human is not None and human.shape != (h, w):
        raise UsageError(f"init-object: masks/human.png is {human.shape[1]}x{human.shape[0]}, input.png {w}x{h}; rerun init-human")
    info: dict = {"object": object_word, "contact": contact}

    mask, mask_info = object_mask(ctx, p, image, human, object_word)
    info.update(mask_info)
    ctx.write_mask(MASK_OUT, mask)

    shape = object_shape(ctx, p, image, mask, object_word)
    canon = shape.canonical.mesh
    info.update({"shape_source": shape.source, "faces": int(len(canon.faces)), "vertices": int(len(canon.vertices))})
    mesh_rel = "object/mesh.glb" if is_textured(canon) else "object/mesh.obj"
    save_mesh(canon, ctx.output(mesh_rel))

    # ---- pose: rotation search with the metric size prior; the human may hide part of the object
    occluder = None if human is None else (human & ~mask)
    size_m = p.size_m if p.size_m is not None else size_for_object(object_word)
    info["size_source"] = "--size-m" if p.size_m is not None else f"table:{object_word or 'default'}"
    search_mesh = cluster_decimate(canon, SEARCH_MAX_FACES)
    view_mesh = cluster_decimate(canon, VIEW_MAX_FACES)  # for full-size silhouettes and the preview
    sv, sf = np.asarray(search_mesh.vertices, np.float64), np.asarray(search_mesh.faces)
    colors = vertex_colors(search_mesh)
    with ctx.task("object rotation search", total=p.rotations) as task:
        est = search_pose(sv, sf, mask, K, size_m=size_m, image=image, colors=colors, n_rotations=p.rotations,
                          progress=task.advance, ignore=occluder)
    R, t, s = est.R, est.t, est.s
    info.update({"search_iou": round(est.iou, 4), "candidates": p.rotations})

    # ---- metric depth: depth model aligned to the human, else the human's contact parts
    human_depth = _load_human(ctx, contact, _near_parts(ctx) if p.relation == "auto" else [], info)
    depth_source = "size prior"
    if backend == "depth":
        t, s, depth_info = _depth_model_alignment(ctx, p, image, K, mask, sv, sf, R, t, s, human_depth)
        info["depth_model"] = depth_info
        if depth_info.get("applied"):
            depth_source = "depth model"
    if depth_source == "size prior" and human_depth is not None:
        from stages.object.depth_cues import choose_depth, mentions_floor
        from stages.object.primitives import is_floor_standing

        if human_depth.contact_depth() is not None:
            info["contact_depth_m"] = round(human_depth.contact_depth(), 4)
        on_floor = mentions_floor(holistic) or is_floor_standing(object_word)
        choice = choose_depth(s * sv @ R.T + t, sf, K, mask, human, human_depth, float(t[2]), on_floor=on_floor,
                              fit_iou=est.iou)
        t, s = _similarity_about_camera(t, s, choice.k)
        depth_source = choice.source
        info["depth_cues"] = choice.info | {"on_floor": on_floor}
    info["depth_source"] = depth_source

    # ---- refinement through the Gaussian renderer (mask IoU), on a small Gaussian set of the search mesh
    if p.refine_steps > 0:
        from stages.object.pose_refine import REFINE_GAUSSIANS, refine_pose_iou

        coarse = mesh_to_gaussians(search_mesh, n=REFINE_GAUSSIANS, seed=p.seed)
        R, t, s, ref_info = refine_pose_iou(coarse, R, t, s, mask, K, steps=p.refine_steps,
                                            fix_depth=depth_source != "size prior", mesh=(sv, sf), ignore=occluder)
        info["refine"] = ref_info

    # ---- object Gaussians (canonical), coloured from the mesh or, at the final pose, the image's visible pixels
    gauss = mesh_to_gaussians(canon, n=p.n_gaussians, image=image, K=K, pose=(R, t, s), mask=mask,
                              placement=p.placement, seed=p.seed)
    if p.fit_views > 0:
        from stages.object.object_gaussians import fit_gaussians_to_mesh

        with ctx.task(f"fitting Gaussians to {p.fit_views} mesh views", total=p.fit_views) as task:
            gauss, fit_losses = fit_gaussians_to_mesh(gauss, view_mesh, n_views=p.fit_views, size=p.fit_size,
                                                      seed=p.seed, progress=task.advance)
        info["fit"] = {"views": p.fit_views, "loss_first": round(fit_losses[0], 4), "loss_last": round(fit_losses[-1], 4)}

    full_sil = silhouette(s * np.asarray(view_mesh.vertices) @ R.T + t, np.asarray(view_mesh.faces), K, w, h)
    info["mask_iou"] = round(mask_iou(full_sil, mask, occluder), 4)  # over pixels the human does not cover
    ctx.log.info("object pose: iou %.3f, depth %.3f m, size %.3f m (%s)", info["mask_iou"], t[2], s, depth_source)

    _write_gaussians(ctx, gauss)
    save_object_pose(ctx.output(POSE_OUT), R, t, s, source=backend, depth_source=depth_source,
                     mask_iou=info["mask_iou"], mesh=mesh_rel)
    ctx.write_image(PREVIEW_OUT, preview_image(image, view_mesh, R, t, s, K, mask))
    return StageResult(backend=backend, info=info)


def _near_parts(ctx: StageContext) -> list[str]:
    """Body parts a caption relation puts the object near without contact (``depth_cues.NEAR_RELATIONS``)."""
    from stages.object.depth_cues import NEAR_RELATIONS

    if not ctx.has("caption.json"):
        return []
    cap = ctx.read_json("caption.json")
    rels = cap.get("relations", []) if isinstance(cap, dict) else []
    parts: list[str] = []
    for r in rels if isinstance(rels, list) else []:
        if isinstance(r, dict) and r.get("relation") in NEAR_RELATIONS and not r.get("inverse"):
            parts += [p for p in r.get("subject") or [] if isinstance(p, str) and p not in parts and p != "body"]
    return parts


def _load_human(ctx: StageContext, contact: list[str], near: list[str], info: dict):
    if not ctx.has("human/body.npz"):
        return None
    try:
        from stages.object.depth import load_human

        return load_human(ctx.input("human/body.npz"), contact, near)
    except (ImportError, ValueError, KeyError, OSError) as e:
        ctx.log.warning("human depth unavailable (%s); object depth from the size prior", e)
        info["human_depth_error"] = str(e)[:200]
        return None


def _depth_model_alignment(ctx, p, image, K, mask, sv, sf, R, t, s, human_depth):
    """Shift the pose along its viewing ray so the rendered visible depth matches the aligned depth map."""
    from stages.object.depth import align_depth, predict_depth
    from stages.object.masks import ModelLoadError
    from stages.object.raster import render_mesh

    h, w = image.shape[:2]
    try:
        pred = predict_depth(image, Path(p.depth_model), device=ctx.device)
    except ImportError as e:
        raise BackendUnavailable(f"init-object --depth-model: {e}", hint="pip install 'tehor[diffusion]'") from None
    except ModelLoadError as e:
        raise BackendUnavailable(f"init-object {e}",
                                 hint="give a save_pretrained folder of a transformers depth-estimation model") from None
    reference = human_depth.depth_map(K, w, h) if human_depth is not None else None
    depth, info = align_depth(pred, reference)
    if depth is None:
        ctx.log.warning("relative depth model without a human to align to: depth not used")
        info["applied"] = False
        return t, s, info
    rendered = render_mesh(s * sv @ R.T + t, sf, K, w, h)
    both = rendered.alpha & mask & np.isfinite(depth)
    if both.sum() < 4:
        info["applied"] = False
        return t, s, info
    k = float(np.median(depth[both]) / np.median(rendered.depth[both]))
    k = float(np.clip(k, 0.05, 20.0))
    t, s = _similarity_about_camera(t, s, k)
    info.update({"applied": True, "ratio": round(k, 4)})
    return t, s, info


def _write_gaussians(ctx: StageContext, gauss) -> None:
    try:
        from stages.core.ply import write_ply
    except ImportError:
        raise StageFailed("init-object: stages.core.ply (Gaussian PLY writer) is not available in this checkout") from None
    write_ply(ctx.output(GAUSSIANS_OUT), gauss)


def preview_image(image, canon, R, t, s, K, mask) -> np.ndarray:
    """Posed object (shaded, coloured) blended over the image, with the mask outline in yellow."""
    import cv2

    from stages.core.mesh_io import vertex_colors
    from stages.object.raster import render_mesh

    h, w = image.shape[:2]
    r = render_mesh(s * np.asarray(canon.vertices) @ np.asarray(R).T + t, np.asarray(canon.faces), K, w, h,
                    vertex_colors=vertex_colors(canon), shade=True)
    out = image.copy()
    out[r.alpha] = 0.35 * image[r.alpha] + 0.65 * r.rgb[r.alpha]
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out8 = (np.clip(out, 0, 1) * 255).astype(np.uint8).copy()
    cv2.drawContours(out8, contours, -1, (255, 220, 0), 1)
    return out8


STAGE = Stage(
    name="init-object",
    version="4",  # 4: the rotation search hill-climbs its best 12 finalists (was 5; pose_init.N_REFINE)
    inputs=("input.png", "camera.json"),
    optional_inputs=("caption.json", "masks/human.png", "human/body.npz"),
    outputs=(MASK_OUT, GAUSSIANS_OUT, POSE_OUT, PREVIEW_OUT),
    params=ObjectParams,
    backends=("search", "depth"),
    run=run,
    resolve_backend=resolve_backend,
    summary="object mask, canonical mesh + Gaussians, pose (R, t, s)",
)
