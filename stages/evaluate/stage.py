"""`tehor evaluate`: CD_human, CD_object, contact P/R/F1, collision vs GT meshes (paper section 4.2),
optionally CLIPScore / VQAScore on renders (paper S1).  Writes ``eval.json``.

Prediction: ``mesh/human_mesh.obj`` + ``mesh/object_mesh.obj`` (from ``tehor to-mesh``), or with
``gaussians`` the centres of ``optimize/human.ply`` / ``optimize/object.ply`` (the paper's dagger
rows).  GT: ``--gt DIR`` (see ``stages/evaluate/gt.py``), default ``WS/gt/`` when an adapter made it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.base import FILE, Stage, StageContext, StageResult, UsageError
from stages.core.geometry.contact import NO_CONTACT_POLICIES
from stages.evaluate.align import ALIGN_MODES, Shape
from stages.evaluate.gt import gt_files, load_gt

MESH_INPUTS = ("mesh/human_mesh.obj", "mesh/object_mesh.obj")
GAUSSIAN_INPUTS = ("optimize/human.ply", "optimize/object.ply")


@dataclass
class EvalParams:
    backend: str = "metrics"
    gt: str | None = None  # GT folder; default: WS/gt when present
    gt_files: tuple[str, ...] = field(default=(), metadata=FILE)  # the GT folder's files, filled by the CLI so
    # that they are hashed into the cache key (when empty they are found in ``gt`` at run time, unhashed)
    align: str = "root"  # root | procrustes | none
    samples: int = 10000  # surface samples per mesh for CD
    seed: int = 0
    contact_thresh: float = 0.05  # metres
    no_contact: str = "skip"  # skip | score
    cd_mode: str = "points"  # points | surface
    gaussians: bool = False  # score Gaussian centres instead of meshes
    clip_model: str | None = None  # local CLIP folder -> CLIPScore
    vqa_model: str | None = None  # local BLIP-2 / InstructBLIP folder -> VQAScore
    text: str | None = None  # description for CLIP/VQA (default caption.json "holistic")
    render_size: int = 224


def _gt_dir(p: EvalParams, ws: Path) -> Path | None:
    if p.gt:
        return Path(p.gt)
    return ws / "gt" if (ws / "gt").is_dir() else None


def _dynamic_inputs(p: EvalParams, ws: Path) -> list[str]:
    rels = list(GAUSSIAN_INPUTS if p.gaussians else MESH_INPUTS)
    rels += ["mesh/mesh_info.json", "optimize/body.npz", "optimize/object_pose.json", "caption.json",
             "background.png", "camera.json"]
    gdir = _gt_dir(p, ws)
    if gdir is not None and not p.gt_files and gdir.is_dir():
        try:
            for f in gt_files(gdir):
                if f.resolve().is_relative_to(ws.resolve()):
                    rels.append(f.resolve().relative_to(ws.resolve()).as_posix())
        except UsageError:
            pass
    return [r for r in rels if (ws / r).is_file() or r in (GAUSSIAN_INPUTS if p.gaussians else MESH_INPUTS)]


def _check(p: EvalParams) -> None:
    if p.align not in ALIGN_MODES:
        raise UsageError(f"evaluate: --align {p.align}: choose {' | '.join(ALIGN_MODES)}")
    if p.no_contact not in NO_CONTACT_POLICIES:
        raise UsageError(f"evaluate: --no-contact {p.no_contact}: choose {' | '.join(NO_CONTACT_POLICIES)}")
    if p.cd_mode not in ("points", "surface"):
        raise UsageError(f"evaluate: --cd-mode {p.cd_mode}: choose points | surface")
    if p.samples < 100:
        raise UsageError(f"evaluate: --samples must be >= 100 (got {p.samples})")
    if not p.contact_thresh > 0:
        raise UsageError(f"evaluate: --contact-thresh must be > 0 (got {p.contact_thresh})")


def _load_mesh(ctx: StageContext, rel: str) -> Shape:
    from stages.core.geometry import as_vf, load_mesh

    try:
        return Shape(*as_vf(load_mesh(ctx.input(rel))))
    except ValueError as e:
        raise UsageError(f"{e}; rerun `tehor to-mesh`") from None


def _gaussian_centres(ctx: StageContext, rel: str) -> Shape:
    from stages.mesh.colors import read_gaussian_points

    try:
        return Shape(read_gaussian_points(ctx.input(rel)).means)
    except ValueError as e:
        raise UsageError(f"{e}; rerun `tehor optimize`") from None


def _pred_pelvis(ctx: StageContext) -> tuple[np.ndarray | None, str]:
    if ctx.has("mesh/mesh_info.json"):
        info = ctx.read_json("mesh/mesh_info.json")
        if "pelvis" in info:
            return np.asarray(info["pelvis"], float), "mesh/mesh_info.json"
    if ctx.has("optimize/body.npz"):
        import torch

        from stages.core.body import BodyParams, load_body_model

        try:
            params = BodyParams.load(ctx.ws / "optimize/body.npz")
            if params.model == "anny":
                body = load_body_model("anny")
                with torch.no_grad():
                    out = body.forward(params)
                return out.joints[body.joint_index("pelvis")].double().numpy(), "optimize/body.npz (Anny)"
            return params.transl.double().numpy(), "optimize/body.npz transl (root joint position)"
        except ValueError:
            pass
    return None, "none"


def _posed_template(ctx: StageContext) -> Shape | None:
    """The optimized object pose applied to the canonical object mesh (collision for Gaussian rows: no
    mesh conversion); falls back to mesh/object_mesh.obj."""
    from stages.mesh.stage import object_mesh_input

    rel = object_mesh_input(ctx.ws)
    if not (ctx.has(rel) and ctx.has("optimize/object_pose.json")):
        return _load_mesh(ctx, "mesh/object_mesh.obj") if ctx.has("mesh/object_mesh.obj") else None
    from stages.core.geometry import as_vf, load_mesh
    from stages.object.pose import PoseFileError, apply_pose, load_object_pose

    try:
        v, f = as_vf(load_mesh(ctx.ws / rel))
        R, t, s = load_object_pose(ctx.ws / "optimize/object_pose.json")
    except (ValueError, PoseFileError) as e:
        raise UsageError(f"{e}") from None
    return Shape(apply_pose(v, R, t, s), f)


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def run(ctx: StageContext, p: EvalParams) -> StageResult:
    from stages.evaluate.metrics import score_sample

    _check(p)
    gdir = _gt_dir(p, ctx.ws)
    files = tuple(Path(f) for f in p.gt_files) or (gt_files(gdir) if gdir is not None else ())
    if not files and not (p.clip_model or p.vqa_model):
        raise UsageError("evaluate: no ground truth — pass --gt DIR (human_mesh.*, object_mesh.*), "
                         "or --clip-model / --vqa-model for text alignment only")
    result: dict = {"sample": ctx.ws.name, "prediction": "gaussian centres" if p.gaussians else "meshes"}
    info: dict = {}
    if files:
        gt = load_gt(files)
        if p.gaussians:
            ph, po = _gaussian_centres(ctx, GAUSSIAN_INPUTS[0]), _gaussian_centres(ctx, GAUSSIAN_INPUTS[1])
            coll = _posed_template(ctx)
        else:
            ph, po = _load_mesh(ctx, MESH_INPUTS[0]), _load_mesh(ctx, MESH_INPUTS[1])
            coll = None
        pelvis, pelvis_src = _pred_pelvis(ctx) if p.align == "root" else (None, "unused")
        with ctx.task("metrics"):
            metrics = score_sample(ph, po, gt, align_mode=p.align, pred_pelvis=pelvis, n=p.samples, seed=p.seed,
                                   thresh=p.contact_thresh, no_contact=p.no_contact, cd_mode=p.cd_mode,
                                   collision_object=coll)
        metrics["conventions"]["predicted_pelvis_from"] = pelvis_src
        if p.gaussians:
            metrics["conventions"]["collision_object"] = ("the canonical object mesh under optimize/object_pose.json "
                                                          "(no mesh conversion), else mesh/object_mesh.obj")
        result |= metrics
        result["meta"] = gt.meta
        result["gt_files"] = gt.files
        result["gt_sha256"] = {name: _sha256(Path(path)) for name, path in gt.files.items()}
        info = {k: metrics[k] for k in ("cd_human_cm", "cd_object_cm", "contact_f1", "collision")}
    if p.clip_model or p.vqa_model:
        from stages.evaluate.text_align import text_alignment

        with ctx.task("text alignment"):
            ta = text_alignment(ctx, p)
        result["text_alignment"] = ta
        info |= {k: ta.get(k) for k in ("clipscore", "vqascore")}
    ctx.write_json("eval.json", result)
    ctx.log.info("eval: %s", json.dumps(info))
    return StageResult(backend="metrics", info=info)


STAGE = Stage(
    name="evaluate",
    version="1",
    inputs=(),
    outputs=("eval.json",),
    params=EvalParams,
    backends=("metrics",),
    run=run,
    dynamic_inputs=_dynamic_inputs,
    summary="CD, contact F1, collision vs GT meshes; CLIPScore/VQAScore (paper 4.2, S1)",
)
