"""`tehor optimize`: text-guided human–object optimization (paper §3.3, §S6.2).

Reads the init stages' files, optimizes body pose/shape, object pose (6D rotation, translation,
log-scale) and both Gaussian sets for N steps with
L = w_rgb L_rgb + w_mask L_mask + w_appr L_appr + w_contact L_contact + w_coll L_collision
(+ w_rel L_relation, the text relation prior: ``--relation auto`` (default) applies it whenever the
caption has relations, parsed on the fly when caption.json lists none; with contact parts the contact
relations (holding, sitting on, ...) are left to L_contact and the rest get ``w_relation_contact``;
``--relation-dof depth`` (default) lets it move the object only along its viewing rays, so an object init-object put on
the floor gets no relation), and writes ``optimize/``: posed ``human.ply``,
``object.ply``, ``body.npz``, ``object_pose.json``, ``losses.csv``, ``losses.png``,
``renders/`` (front before/after, 4 novel views), ``turntable.gif``, ``checkpoint.pt``.

Backends (the text guidance of L_appr): ``sds`` (Stable Diffusion via diffusers, ``--sd-model``),
``clip`` (``--clip-model``), ``none``; ``auto`` picks sds when an SD model is given (or the
default id is in the local HF cache), else clip when a CLIP model is given, else none and says
so once.

Learning rates: the paper's (1e-2 object pose, 1e-4 human pose/shape, 1e-4 Gaussians) are the
defaults; ``--paper-lrs`` pins all of them whatever else is given.  The object's depth-scale along its
viewing rays (``log_depth``, not in the paper) has its own group, rate ``--lr-object-depth`` (1e-2) and
Adam eps (3e-3: weak gradients move it in proportion).  Until session 9 the human pose/shape rate was
1e-3 (the keypoint fit was worse then and 1e-4 could not correct it); on both the benchmark and the
held-out scenes 1e-4 is now better on contact scenes (docs/departures.md "Back to the paper's human
learning rate").  The synthetic check (tests/test_optimize_synthetic.py, object perturbed 15 cm /
20°, the human at the truth): object Chamfer 17.0 cm -> 4.4 cm at 64² in 100 steps (at 1e-3 it took 60
steps to reach 1.8 cm; why the body's rate matters here was not traced), -> 4.7 cm at 128² in 200
steps, 0% human vertices inside.

Contact-dependent option (docs/departures.md "Optimizer defaults"): captions without contact parts
can optimize the object pose at ``lr_object_pose_noncontact`` (default None = ``lr_object_pose``).  ``tau_start`` enables a
coarse-to-fine contact τ (off by default: no measured gain).  ``contact_object_grad`` and
``collision_object_grad`` scale L_contact's and L_collision's gradients on the object: by default 0.03 and
0.1 when init-object took the object's depth from the human contact (then these terms move mostly the body,
the less certain side), else 1 (docs/departures.md "Contact moves the body after a contact init", sessions
12 and 13).
The object's translation keeps its z (``ObjectPose.base_t``): only ``log_depth`` moves it along its rays.

Resume: every ``--checkpoint-every`` steps and on Ctrl-C the state is saved to
``.tehor-resume/optimize.pt`` in the workspace (scratch, outside the atomic outputs);
``--resume`` continues from it (or from a finished run's ``optimize/checkpoint.pt`` when more
steps are asked) bit-exactly on CPU.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from stages.base import BackendUnavailable, Stage, StageContext, StageFailed, StageResult, UsageError
from stages.optimize.loop import OptimConfig, Optimization, Targets
from stages.optimize.losses import LossWeights

INPUTS = ("input.png", "camera.json", "caption.json", "masks/human.png", "masks/object.png", "human/body.npz",
          "human/gaussians.ply", "human/binding.npz", "object/gaussians.ply", "object/pose.json", "background.png")
OUTPUTS = ("optimize/human.ply", "optimize/object.ply", "optimize/body.npz", "optimize/object_pose.json",
           "optimize/losses.csv", "optimize/losses.png", "optimize/renders/front_before.png",
           "optimize/renders/front_after.png", "optimize/turntable.gif", "optimize/checkpoint.pt")
MESH_CANDIDATES = ("object/mesh.obj", "object/mesh.glb")
RESUME_FILE = ".tehor-resume/optimize.pt"
# the paper optimizes the object's whole pose at 1e-2; log_depth (our depth channel) moves at that rate too
PAPER_LRS = {"lr_object_pose": 1e-2, "lr_object_depth": 1e-2, "lr_human_pose": 1e-4, "lr_contact_limbs": 1e-4,
             "lr_gaussians": 1e-4}
NOVEL_AZIMUTHS = (90.0, 180.0, 270.0)
STEPS_GUIDED, STEPS_UNGUIDED = 200, 80  # optimize steps when --steps is not given (OptimizeParams.steps)
# params that may differ between an interrupted run and its --resume
RESUME_FREE = ("steps", "resume", "checkpoint_every")


@dataclass
class OptimizeParams:
    backend: str = "auto"  # guidance: auto | none | sds | clip
    sd_model: str | None = None
    clip_model: str | None = None
    # None: STEPS_GUIDED (200, the paper's N) with text guidance, STEPS_UNGUIDED (80) without: without L_appr
    # longer runs drift from the init (docs/departures.md, sessions 12 and 15)
    steps: int | None = None
    lr_object_pose: float = 1e-2
    # ObjectPose.log_depth (scale about the camera, invisible to the image): only contact, collision and
    # the relation prior move it.  Plain Adam turns contact's weak gradients (~1e-3) into full-rate steps
    # (hold-both-hands' box slid 13 cm after one hand); its group's eps (OptimConfig.object_depth_eps,
    # 3e-3) keeps such weak pulls proportional (docs/departures.md "Object depth: its own Adam group")
    lr_object_depth: float = 1e-2
    lr_human_pose: float = 1e-4  # the paper's (was 1e-3 until session 9: docs/departures.md)
    # the pose of the limbs that carry the caption's contact parts (BodyModel.limb_bones: a hand's arm from
    # the clavicle to the elbow, a foot's leg; the hips and a shoulder none): the keypoint fit leaves such limbs
    # 4-8 cm off along the viewing rays, which the image cannot see and L_contact can fix; the rest of the body
    # keeps lr_human_pose
    # (the paper has one rate: --paper-lrs sets this to 1e-4; docs/departures.md, session 15)
    lr_contact_limbs: float = 3e-3
    lr_gaussians: float = 1e-4
    lr_decay: float = 0.1  # final / initial learning rate (exponential decay)
    paper_lrs: bool = False
    # term weights: LossWeights (stages/optimize/losses.py) holds the defaults and why
    w_rgb: float = LossWeights.rgb
    w_mask: float = LossWeights.mask
    w_appr: float = LossWeights.appr
    w_contact: float = LossWeights.contact
    w_collision: float = LossWeights.collision
    w_relation: float = 1.0
    # L_relation weight when the caption names contact parts: there L_contact (the paper's term) already
    # ties the object to the body, and a mis-fitted body makes the relation drag the object off the
    # image evidence (synthetic sit-on, 40 steps: object CD 3.3 -> 21.7 cm at weight 1).  See departures.md.
    w_relation_contact: float = 0.1
    # object pose lr when the caption names no contact parts (None: lr_object_pose).  5e-2 helped the
    # relation prior move objects that init-object had placed metres off; once init-object's depth cues
    # put them within ~10 cm it only added drift, so the default is the paper's rate (docs/departures.md).
    lr_object_pose_noncontact: float | None = None
    # The text relation prior, "auto" = on when the caption has relations (contact relations are left to
    # L_contact when the caption names contact parts).  Its first formulation (every pose parameter,
    # squared terms) moved well-placed objects away and was off by default; the bounded one (depth dof,
    # dead zone, robust terms, depth prior) is near-neutral on a good init and pulls a wrong depth back
    # (bench/relation_prior.py, docs/departures.md "Relation prior, bounded").
    relation: str = "auto"  # off | auto | on
    # what L_relation may move: "depth" (default) = the object only along its viewing rays (the pose's
    # log_depth, which the image terms cannot see), the body not at all; "full" = every object pose and
    # body parameter (the first formulation: it dragged objects off their silhouettes, docs/departures.md)
    relation_dof: str = "depth"
    # with relation_dof "depth": L_relation also gets relation_depth_prior * log_depth^2, the init depth's
    # own evidence (init-object's depth cues).  Adam moves a parameter at its full rate whatever the size
    # of a consistent gradient, so without a counter-term a weak pull (one mis-fitted hand) slides the
    # object along its rays to the end of the log_depth bound.  0 disables it.
    relation_depth_prior: float = 0.1
    tau: float = 0.10
    # coarse-to-fine contact τ (m), annealed to tau; None: the paper's fixed τ.  Off by default: on the
    # synthetic scenes (40 steps, 128²) 0.5 m gave no measurable gain (see docs/departures.md).
    tau_start: float | None = None
    tau_anneal: float = 0.5  # share of the steps over which τ anneals
    # scale of L_contact's gradient on the object; None = auto: CONTACT_OBJECT_GRAD_SAME_BODY when
    # init-object took the object's depth from the contacting parts (depth_cues.from_contact), else 1 (the
    # paper's) — docs/departures.md "Contact moves the body after a contact init"
    contact_object_grad: float | None = None
    # the same for L_collision (auto: COLLISION_OBJECT_GRAD_SAME_BODY after a contact init, where penetration
    # is resolved mostly by moving the limbs, not by pushing the object out along its rays), else 1 —
    # docs/departures.md, session 12
    collision_object_grad: float | None = None
    # L_mask: "composite" (the paper's: each group's visible alpha in the front render) or "amodal" (each
    # group rendered alone, its error ignored on the other's mask; measured not better: docs/departures.md, session 9)
    mask_mode: str = "composite"
    guidance_scale: float = 15.0
    t_min: float = 0.02
    t_max: float = 0.98
    grad_clip: float = 1.0
    upper_body_prob: float = 0.5
    resolution: int | None = None  # longer side of the front view; default 256 on CPU, 512 on CUDA
    renderer: str = "auto"  # auto | cpu | torch | gsplat
    seed: int = 0
    sdf_every: int = 10
    checkpoint_every: int = 50
    resume: bool = False
    smplx_dir: str | None = None
    turntable_frames: int = 24


def _hf_cached(model_id: str) -> bool:
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return False
    try:
        hit = try_to_load_from_cache(model_id, "model_index.json")
    except Exception:  # invalid ids etc.
        return False
    return isinstance(hit, str)


def resolve_backend(p: OptimizeParams, ws: Path) -> str:
    if p.backend != "auto":
        return p.backend
    if p.sd_model:
        return "sds"
    from stages.core.guidance.base import DEFAULT_SD_MODEL

    if _hf_cached(DEFAULT_SD_MODEL):
        return "sds"
    return "clip" if p.clip_model else "none"


def resolved_steps(p: OptimizeParams, backend: str) -> int:
    """``--steps``, else STEPS_UNGUIDED (80) for guidance ``none`` and STEPS_GUIDED (200, the paper's N) otherwise."""
    if p.steps is not None:
        return int(p.steps)
    return STEPS_UNGUIDED if backend == "none" else STEPS_GUIDED


def dynamic_inputs(p: OptimizeParams, ws: Path) -> list[str]:
    return [m for m in MESH_CANDIDATES if (Path(ws) / m).is_file()][:1]


def _validate(p: OptimizeParams) -> None:
    if p.backend not in ("auto", "none", "sds", "clip"):
        raise UsageError(f"optimize --guidance {p.backend}: choose auto, none, sds or clip")
    if p.steps is not None and p.steps < 1:
        raise UsageError(f"optimize --steps {p.steps}: must be >= 1")
    for name in PAPER_LRS:
        if not getattr(p, name) >= 0:
            raise UsageError(f"optimize --{name.replace('_', '-')} {getattr(p, name)}: must be >= 0")
    if not 0 < p.lr_decay <= 1:
        raise UsageError(f"optimize --lr-decay {p.lr_decay}: must be in (0, 1]")
    if p.lr_object_pose_noncontact is not None and not p.lr_object_pose_noncontact >= 0:
        raise UsageError(f"optimize --lr-object-pose-noncontact {p.lr_object_pose_noncontact}: must be >= 0")
    for name in ("w_rgb", "w_mask", "w_appr", "w_contact", "w_collision", "w_relation", "w_relation_contact"):
        if not getattr(p, name) >= 0:
            raise UsageError(f"optimize --{name.replace('_', '-')} {getattr(p, name)}: weights must be >= 0")
    for name in ("contact_object_grad", "collision_object_grad"):
        if getattr(p, name) is not None and not getattr(p, name) >= 0:
            raise UsageError(f"optimize --{name.replace('_', '-')} {getattr(p, name)}: must be >= 0")
    if p.mask_mode not in ("composite", "amodal"):
        raise UsageError(f"optimize --mask-mode {p.mask_mode}: choose composite or amodal")
    if p.relation not in ("auto", "on", "off"):
        raise UsageError(f"optimize --relation {p.relation}: choose auto, on or off")
    if p.relation_depth_prior < 0:
        raise UsageError(f"optimize --relation-depth-prior must be >= 0 (got {p.relation_depth_prior})")
    if p.relation_dof not in ("depth", "full"):
        raise UsageError(f"optimize --relation-dof {p.relation_dof}: choose depth or full")
    if not p.tau > 0 or (p.tau_start is not None and not p.tau_start > 0) or not 0 <= p.tau_anneal <= 1:
        raise UsageError(f"optimize --tau {p.tau} / --tau-start {p.tau_start} / --tau-anneal {p.tau_anneal}: "
                         "need tau > 0, tau-start > 0 (or none), 0 <= tau-anneal <= 1")
    if p.resolution is not None and not 16 <= p.resolution <= 4096:
        raise UsageError(f"optimize --resolution {p.resolution}: choose 16..4096")
    if p.renderer not in ("auto", "cpu", "torch", "gsplat"):
        raise UsageError(f"optimize --renderer {p.renderer}: choose auto, cpu, torch or gsplat")
    if not 0 <= p.t_min <= p.t_max <= 1:
        raise UsageError(f"optimize --t-min/--t-max {p.t_min}/{p.t_max}: need 0 <= min <= max <= 1")
    if not 0 <= p.upper_body_prob <= 1:
        raise UsageError(f"optimize --upper-body-prob {p.upper_body_prob}: must be in [0, 1]")
    if p.sdf_every < 1 or p.checkpoint_every < 0 or p.turntable_frames < 2:
        raise UsageError("optimize: --sdf-every >= 1, --checkpoint-every >= 0, --turntable-frames >= 2")


def effective_lrs(p: OptimizeParams, contact: bool = True) -> dict[str, float]:
    """The group lrs: the paper's with ``--paper-lrs``, else the params (the object pose rate is
    ``lr_object_pose_noncontact`` for captions without contact parts, when set)."""
    if p.paper_lrs:
        return dict(PAPER_LRS)
    lrs = {k: getattr(p, k) for k in PAPER_LRS}
    if not contact and p.lr_object_pose_noncontact is not None:
        lrs["lr_object_pose"] = p.lr_object_pose_noncontact
    return lrs


# L_contact's and L_collision's object-side gradient scales when init-object placed the object's depth from
# the same fitted body's contacting parts: contact then holds no depth evidence the object lacks, and the
# limbs are the less certain side (docs/departures.md "Contact moves the body after a contact init").
# Collision's since session 12; contact's 0.1 -> 0.03 in session 13: at 0.1 its steady pull still walked
# objects along their rays, away from good inits (docs/departures.md, session 13)
CONTACT_OBJECT_GRAD_SAME_BODY = 0.03
COLLISION_OBJECT_GRAD_SAME_BODY = 0.1


def object_grad(value: float | None, depth_source: str | None, same_body: float) -> float:
    """An explicit ``--contact-object-grad`` / ``--collision-object-grad`` ``value`` when set, else
    ``same_body`` (:data:`CONTACT_OBJECT_GRAD_SAME_BODY` / :data:`COLLISION_OBJECT_GRAD_SAME_BODY`) for an
    object whose depth init-object took from the contacting parts (``depth_cues.from_contact``), else 1.0."""
    from stages.object.depth_cues import from_contact

    if value is not None:
        return float(value)
    return float(same_body) if from_contact(depth_source) else 1.0


def relation_weight(p: OptimizeParams, relations: list[dict], contact: bool) -> float:
    """Weight of L_relation: 0 without relations, ``w_relation_contact`` when the caption names contact
    parts, else ``w_relation``."""
    if not relations:
        return 0.0
    return p.w_relation_contact if contact else p.w_relation


# ---- inputs -------------------------------------------------------------------------------

def _resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    if img.shape[1] == w and img.shape[0] == h:
        return img.astype(np.float32)
    return cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)


@dataclass
class Loaded:
    scene: object
    targets: Targets
    caption: dict
    camera: object
    canon_bounds: tuple[torch.Tensor, torch.Tensor] | None
    object_depth_source: str | None = None  # object/pose.json "depth_source" (init-object), if any


def load_inputs(ctx: StageContext, p: OptimizeParams, resolution: int) -> Loaded:
    from stages.core.body import load_body_model
    from stages.core.body.human_gaussians import HumanGaussians
    from stages.core.body.params import BodyParams
    from stages.core.camera import Camera
    from stages.core.ply import read_ply
    from stages.object.pose import PoseFileError, depth_source, read_object_pose
    from stages.optimize.scene import Scene

    caption = ctx.read_json("caption.json")
    if not isinstance(caption, dict):
        raise UsageError(f"{ctx.ws / 'caption.json'}: expected a JSON object; rerun `tehor caption`")
    try:
        cam = Camera.load(ctx.input("camera.json"))
    except (KeyError, ValueError, TypeError) as e:
        raise UsageError(f"{ctx.ws / 'camera.json'}: needs fx fy cx cy width height ({e})") from None
    image = ctx.read_image("input.png")
    if image.shape[:2] != (cam.height, cam.width):
        raise UsageError(f"{ctx.ws / 'camera.json'} is for {cam.width}x{cam.height} but input.png is "
                         f"{image.shape[1]}x{image.shape[0]}; rerun `tehor caption IMAGE`")
    k = resolution / max(cam.width, cam.height)
    W, H = max(1, round(cam.width * k)), max(1, round(cam.height * k))
    cam_s = cam.scaled(W, H)
    hm = ctx.read_mask("masks/human.png")
    om = ctx.read_mask("masks/object.png")
    bg = ctx.read_image("background.png")
    for name, a in (("masks/human.png", hm), ("masks/object.png", om), ("background.png", bg)):
        if a.shape[:2] != image.shape[:2]:
            raise UsageError(f"{ctx.ws / name} is {a.shape[1]}x{a.shape[0]}, input.png {image.shape[1]}x{image.shape[0]}; "
                             "rerun the stage that made it")
    try:
        params = BodyParams.load(ctx.input("human/body.npz"))
    except ValueError as e:
        raise UsageError(f"{e}; rerun `tehor init-human`") from None
    try:
        body = load_body_model(params.model, smplx_dir=p.smplx_dir)
    except ValueError as e:
        raise UsageError(f"{ctx.ws / 'human/body.npz'}: {e}") from None
    try:
        human = HumanGaussians.load(ctx.input("human/gaussians.ply"), ctx.input("human/binding.npz"), body)
    except ValueError as e:
        raise UsageError(f"{e}; rerun `tehor init-human`") from None
    obj = read_ply(ctx.input("object/gaussians.ply"))
    try:
        R, t, s, pose_record = read_object_pose(ctx.input("object/pose.json"))
    except PoseFileError as e:
        raise UsageError(f"{e}; rerun `tehor init-object`") from None
    verts = faces = None
    bounds = None
    mesh_rel = dynamic_inputs(p, ctx.ws)
    if mesh_rel:
        from stages.core.mesh_io import MeshInvalid
        from stages.core.mesh_io import load_mesh as load_object_mesh

        try:
            mesh = load_object_mesh(ctx.input(mesh_rel[0]))
        except (MeshInvalid, ValueError) as e:
            raise UsageError(f"{ctx.ws / mesh_rel[0]}: {e}; rerun `tehor init-object`") from None
        verts = torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32)
        faces = torch.as_tensor(np.asarray(mesh.faces), dtype=torch.long)
    if verts is not None:
        bounds = (verts.min(0).values, verts.max(0).values)
    else:
        ctx.log.warning("optimize: no object/mesh.obj|glb — collision uses the object's Gaussian centres only")
        bounds = (obj.means.min(0).values, obj.means.max(0).values)
    contact = caption.get("contact") or []
    if not isinstance(contact, list):
        raise UsageError(f"{ctx.ws / 'caption.json'}: 'contact' must be a list of body parts; rerun `tehor caption`")
    scene = Scene(body, params, human, obj, R, t, s, verts, faces,
                  limb_bones=body.limb_bones([str(c) for c in contact]))
    novel = max(W, H)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    targets = Targets(image=f(_resize(image, W, H)), human_mask=f(_resize(hm.astype(np.float32), W, H)),
                      object_mask=f(_resize(om.astype(np.float32), W, H)), background=f(_resize(bg, W, H)),
                      K=cam_s.K, novel_background=f(_resize(bg, novel, novel)),
                      prompt=str(caption.get("holistic") or caption.get("description") or ""), contact_parts=[str(c) for c in contact])
    return Loaded(scene, targets, caption, cam_s, bounds, depth_source(pose_record))


# ---- extra terms ------------------------------------------------------------------------------

def relation_term(relations: list[dict], bounds, dof: str = "depth", depth_prior: float = 0.0, body_out=None):
    """The L_relation extra term: returns (total, {"rel_<relation>": unweighted term}) so every
    applied relation gets its own losses.csv column / losses.png panel.

    ``dof="depth"``: the term sees the object scaled about the camera centre by
    ``e^(log_depth - sg(log_depth))`` (value 1, so the pose is unchanged) with everything else
    detached: its only gradient is on ``log_depth``, the object's depth along its viewing rays, which
    the image terms cannot see; the body is detached; ``depth_prior * log_depth^2`` is added (logged as
    ``rel_depth_prior``).  ``body_out`` (a ``BodyOutput``; with ``dof="depth"``): the body the relations are
    measured against instead of the current one — the stage passes init-human's fit, because the image terms
    move the head and limbs by several degrees during optimize and the relation would chase them (look-at:
    the fitted gaze left the 10° cone by step 5, then the term pulled the ball 8 cm along its ray;
    docs/departures.md "Relation prior against the fitted body").  ``dof="full"``: gradients on every pose
    and body parameter, the current body."""
    from stages.core.guidance import relations as rel
    from stages.optimize.pose import depth_gate

    lo, hi = bounds
    needs_points = any(r.get("relation") in rel.SEAT_RELATIONS for r in relations)
    fixed_body = body_out.detach() if body_out is not None and dof == "depth" else None

    def term(loop: Optimization, fwd, step: int):
        points = loop.scene.object_points(fwd) if needs_points else None
        body_out, R, t, s = fwd.body, fwd.R, fwd.t, fwd.s
        if dof == "depth":
            k = depth_gate(fwd.log_depth)
            R, t, s = R.detach(), t.detach() * k, s.detach() * k
            points = None if points is None else points.detach() * k
            body_out = fixed_body if fixed_body is not None else body_out.detach()
        box = rel.object_box(lo, hi, R, t, s)
        geom = rel.relation_geometry(loop.scene.body, body_out, box, object_points=points)
        total, terms = rel.total_relation_loss(relations, geom)
        if dof == "depth" and depth_prior > 0:
            terms["depth prior"] = fwd.log_depth ** 2
            total = total + depth_prior * terms["depth prior"]
        return total, {f"rel_{k.replace(' ', '_')}": float(v.detach()) for k, v in terms.items()}

    return term


# relations that are contact: with contact parts in the caption, L_contact (the paper's term, robust through
# its τ) already enforces them; on the synthetic benchmark adding them as L_relation moved contact objects
# after mis-fitted limbs (mean contact CD_object 14.0 -> 16.2 cm, docs/departures.md)
CONTACT_RELATIONS = ("holding", "carrying", "sitting on", "lying on", "leaning on", "standing on", "riding",
                     "kicking")


def split_contact_relations(relations: list[dict], has_contact: bool) -> tuple[list[dict], list[dict]]:
    """(applied, left to L_contact): with contact parts, the contact relations are L_contact's."""
    if not has_contact:
        return list(relations), []
    keep = [r for r in relations if r.get("relation") not in CONTACT_RELATIONS]
    return keep, [r for r in relations if r.get("relation") in CONTACT_RELATIONS]


def floor_locked_relations(relations: list[dict], dof: str, depth_source: str | None) -> tuple[list[dict], list[dict]]:
    """(applied, locked by the floor): with ``dof="depth"`` L_relation moves the object only along its viewing
    rays; when init-object set the depth from the floor plane (``depth_cues.from_floor``: an object on the
    floor, no contact) that move lifts it off the floor or sinks it in, so no relation is applied.  The floor
    comes from the fitted feet, a steadier cue than a fitted arm's pointing ray (held-out point-at s2: the ray
    pulled the box 13 cm along its rays, 4 cm into the floor; docs/departures.md, session 14)."""
    from stages.object.depth_cues import from_floor

    if dof == "depth" and from_floor(depth_source):
        return [], list(relations)
    return list(relations), []


def applied_relations(caption: dict, mode: str) -> list[dict]:
    """The relations L_relation uses: caption.json's ``relations`` or, when it has none, those
    parsed on the fly from ``holistic``/``description`` (rules); [] with ``--relation off``.
    ``auto`` (the default) and ``on`` both apply them when there are any."""
    if mode == "off":
        return []
    from stages.caption.relation_parser import relations_for_caption

    try:
        rels = relations_for_caption(caption)
    except (TypeError, ValueError, KeyError) as e:
        raise UsageError(f"caption.json: cannot read its relations ({e}); rerun `tehor caption`") from None
    return [r for r in rels if isinstance(r, dict) and r.get("relation")]


# ---- checkpoints ------------------------------------------------------------------------------

def _atomic_save(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _compatible(ck: dict, p: OptimizeParams, backend: str) -> list[str]:
    saved = ck.get("params", {})
    now = {f.name: getattr(p, f.name) for f in fields(p)}
    now["backend"] = backend
    return [k for k in now if k not in RESUME_FREE and saved.get(k) != now[k]]


def _load_resume(ctx: StageContext, p: OptimizeParams, backend: str) -> dict | None:
    for path in (ctx.ws / RESUME_FILE, ctx.ws / "optimize/checkpoint.pt"):
        if path.is_file():
            try:
                ck = torch.load(path, map_location="cpu", weights_only=False)
            except Exception as e:  # corrupt / foreign file
                raise UsageError(f"--resume: cannot read {path} ({type(e).__name__}); delete it and rerun without --resume") from None
            diff = _compatible(ck, p, backend)
            if diff:
                raise UsageError(f"--resume: {path} was made with different settings ({', '.join(diff)}); "
                                 "rerun with the same options or without --resume")
            return ck
    return None


# ---- outputs ----------------------------------------------------------------------------------

def _render_views(loop: Optimization, fwd, size: int, frames: int):
    from stages.core.render import render
    from stages.optimize.views import orbit_view

    g, _ = fwd.all_gaussians()
    pts = g.means.detach()
    center = 0.5 * (pts.min(0).values + pts.max(0).values)
    radius = float(center[2].abs().clamp(1.0, 4.0))  # orbit at about the input camera's distance
    bg = loop.targets.novel_background
    if bg.shape[0] != size:
        bg = torch.nn.functional.interpolate(bg.permute(2, 0, 1)[None], size=(size, size), mode="area")[0].permute(1, 2, 0)

    def shot(el, az):
        v = orbit_view(center, radius, el, az, size)
        return render(g, v.viewmat, v.K, size, size, background=bg, backend=loop.config.render_backend).rgb

    novel = {f"novel_az{int(az):03d}": shot(10.0, az) for az in NOVEL_AZIMUTHS}
    novel["novel_top"] = shot(30.0, 45.0)
    turntable = [shot(10.0, 360.0 * i / frames) for i in range(frames)]
    return novel, turntable


def write_outputs(ctx: StageContext, loop: Optimization, before_rgb: torch.Tensor, p: OptimizeParams,
                  ck: dict) -> dict:
    from stages.core.ply import write_ply
    from stages.object.pose import save_object_pose
    from stages.optimize.outputs import PLOT_TERMS, plot_losses, to_numpy_image, write_gif, write_losses_csv

    with torch.no_grad():
        fwd = loop.scene.forward()
        write_ply(ctx.output("optimize/human.ply"), fwd.human.detach())
        write_ply(ctx.output("optimize/object.ply"), fwd.object.detach())
        loop.scene.body_params().detach().save(ctx.output("optimize/body.npz"))
        R, t, s = loop.scene.pose.numpy()
        save_object_pose(ctx.output("optimize/object_pose.json"), R, t, s, source="tehor optimize")
        front = loop._render_front(fwd)
        ctx.write_image("optimize/renders/front_before.png", to_numpy_image(before_rgb))
        ctx.write_image("optimize/renders/front_after.png", to_numpy_image(front.rgb))
        size = min(512, max(loop.targets.width, loop.targets.height))
        novel, turntable = _render_views(loop, fwd, size, p.turntable_frames)
        for name, img in novel.items():
            ctx.write_image(f"optimize/renders/{name}.png", to_numpy_image(img))
        write_gif(ctx.output("optimize/turntable.gif"), [to_numpy_image(f) for f in turntable])
    write_losses_csv(ctx.output("optimize/losses.csv"), loop.history)
    rel_cols = sorted({k for row in loop.history for k in row if k.startswith("rel_")})
    ctx.write_image("optimize/losses.png", plot_losses(loop.history, terms=PLOT_TERMS + tuple(rel_cols)))
    torch.save(ck, ctx.output("optimize/checkpoint.pt"))
    return {"object_pose": {"R": R.tolist(), "t": t.tolist(), "s": s}}


# ---- run ------------------------------------------------------------------------------------

def run(ctx: StageContext, p: OptimizeParams) -> StageResult:
    _validate(p)
    backend = resolve_backend(p, ctx.ws)
    steps = resolved_steps(p, backend)
    device = ctx.device if ctx.device in ("cpu", "cuda") else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise BackendUnavailable("optimize --device cuda: no CUDA device is available", hint="use --device cpu")
    resolution = p.resolution or (512 if device == "cuda" else 256)
    torch.manual_seed(p.seed)
    loaded = load_inputs(ctx, p, resolution)
    prompt = loaded.targets.prompt
    note = None
    if backend == "none":
        note = "no text-guidance weights configured (--sd-model / --clip-model): running without L_appr"
        ctx.log.warning("optimize: %s", note)
    elif not prompt:
        raise UsageError(f"{ctx.ws / 'caption.json'}: no 'holistic' prompt for --guidance {backend}; rerun `tehor caption`")
    from stages.core.guidance import load_guidance

    guidance = load_guidance(backend, prompt, sd_model=p.sd_model, clip_model=p.clip_model, device=device,
                             guidance_scale=p.guidance_scale, t_range=(p.t_min, p.t_max), grad_clip=p.grad_clip)
    has_contact = bool(loaded.targets.contact_parts)
    lrs = effective_lrs(p, contact=has_contact)
    relations, by_contact = split_contact_relations(applied_relations(loaded.caption, p.relation), has_contact)
    if by_contact:
        ctx.log.info("optimize: relation prior: %s left to L_contact (the caption names contact parts)",
                     ", ".join(r["relation"] for r in by_contact))
    source = loaded.object_depth_source
    relations, by_floor = floor_locked_relations(relations, p.relation_dof, source)
    if by_floor:
        ctx.log.info("optimize: relation prior: %s off: init-object put the object on the floor, and its "
                     "depth-only term would lift it off or sink it in", ", ".join(r["relation"] for r in by_floor))
    weights = LossWeights(rgb=p.w_rgb, mask=p.w_mask, appr=p.w_appr if backend != "none" else 0.0,
                          contact=p.w_contact, collision=p.w_collision,
                          relation=relation_weight(p, relations, has_contact))
    config = OptimConfig(steps=steps, lr_decay=p.lr_decay, weights=weights, tau=p.tau, tau_start=p.tau_start,
                         tau_anneal=p.tau_anneal,
                         contact_object_grad=object_grad(p.contact_object_grad, source, CONTACT_OBJECT_GRAD_SAME_BODY),
                         collision_object_grad=object_grad(p.collision_object_grad, source, COLLISION_OBJECT_GRAD_SAME_BODY),
                         sdf_every=p.sdf_every, mask_mode=p.mask_mode,
                         upper_body_prob=p.upper_body_prob, novel_size=max(loaded.targets.width, loaded.targets.height),
                         render_backend=p.renderer, seed=p.seed, **lrs)
    extra = {}
    if relations:
        init_body = None
        if p.relation_dof == "depth":  # the body init-human fitted (before any resume), see relation_term
            with torch.no_grad():
                init_body = loaded.scene.body.forward(loaded.scene.body_params())
        extra["relation"] = relation_term(relations, loaded.canon_bounds, p.relation_dof, p.relation_depth_prior,
                                          body_out=init_body)
        ctx.log.info("optimize: relation prior (--relation %s, weight %g): %s", p.relation, weights.relation,
                     ", ".join(f"{r['relation']}({'/'.join(r.get('subject') or [])})" for r in relations))
    elif p.relation != "off":
        ctx.log.info("optimize: the caption has no relations; L_relation is 0")
    loop = Optimization(loaded.scene, loaded.targets, config, guidance, extra_terms=extra, log=ctx.log)
    limb_names = [loaded.scene.body.bone_names[b] for b in loaded.scene.limb_bones.tolist()]
    if limb_names:
        ctx.log.info("optimize: the contacting limbs' %d bones (%s) move at lr %g, the rest of the body at %g",
                     len(limb_names), ", ".join(sorted(loaded.targets.contact_parts)), lrs["lr_contact_limbs"],
                     lrs["lr_human_pose"])

    params_record = {f.name: getattr(p, f.name) for f in fields(p)}
    params_record["backend"] = backend
    resumed_from = None
    if p.resume:
        ck = _load_resume(ctx, p, backend)
        if ck is None:
            ctx.log.info("optimize: --resume: no checkpoint in this workspace; starting at step 0")
        else:
            try:
                loop.load_checkpoint(ck)
            except (KeyError, ValueError) as e:
                raise UsageError(f"--resume: the checkpoint does not match these inputs ({e}); rerun without --resume") from None
            resumed_from = loop.step_index
            ctx.log.info("optimize: resumed at step %d", resumed_from)

    with torch.no_grad():
        before = loop._render_front(loop.scene.forward()).rgb

    def save_resume(ck: dict) -> None:
        _atomic_save({**ck, "params": params_record}, ctx.ws / RESUME_FILE)

    t0 = time.perf_counter()
    with ctx.task("optimize", total=steps) as task:
        if resumed_from:
            task.advance(resumed_from)

        def on_step(row: dict) -> None:
            done = row["step"] + 1 - (resumed_from or 0)
            it_s = done / max(1e-9, time.perf_counter() - t0)
            fields_ = {k: row[k] for k in ("total", "rgb", "mask", "appr", "contact", "collision", "relation") if row.get(k)}
            task.advance(1, **fields_, it_s=round(it_s, 2))

        try:
            loop.run(on_step=on_step, on_checkpoint=save_resume, checkpoint_every=p.checkpoint_every)
        except KeyboardInterrupt:
            ctx.log.warning("optimize: interrupted; state at step %d saved to %s — rerun with --resume to continue",
                            loop.step_index, ctx.ws / RESUME_FILE)
            raise
    seconds = time.perf_counter() - t0
    final = {**loop.checkpoint(), "params": params_record}
    result = write_outputs(ctx, loop, before, p, final)
    (ctx.ws / RESUME_FILE).unlink(missing_ok=True)
    last = loop.history[-1] if loop.history else {}
    if not all(math.isfinite(v) for v in last.values()):
        raise StageFailed("optimize: the last step is not finite; see optimize/losses.csv")
    info = {"steps": steps, "resumed_from": resumed_from, "guidance": backend, "note": note,
            "relations": [{k: r.get(k) for k in ("relation", "subject", "weight", "confidence", "inverse")}
                          for r in relations],
            "relations_left_to_contact": [r["relation"] for r in by_contact],
            "relations_off_on_floor": [r["relation"] for r in by_floor], "relation_dof": p.relation_dof,
            "relation_weight": weights.relation,
            "contact_tau": {"start": p.tau_start, "final": p.tau, "anneal": p.tau_anneal},
            "contact_object_grad": config.contact_object_grad, "collision_object_grad": config.collision_object_grad,
            "object_depth_source": loaded.object_depth_source,
            "learning_rates": lrs, "lr_preset": "paper" if p.paper_lrs else "tehor-default",
            "contact_limbs": limb_names,
            "final": {k: round(v, 6) for k, v in last.items() if k in ("total", "rgb", "mask", "appr", "contact",
                                                                        "collision", "relation")},
            "rollbacks": [e for e in loop.events if e["event"] == "rollback"], "seconds": round(seconds, 2),
            "phase_seconds": {k: round(v, 3) for k, v in loop.phase_seconds().items()},
            "resolution": [loaded.targets.width, loaded.targets.height], **result}
    ctx.write_json("optimize/info.json", json.loads(json.dumps(info, default=str)))
    return StageResult(backend=backend, info=info)


STAGE = Stage(
    name="optimize",
    # 7: log_depth in its own group; 8: its Adam eps 1e-2, lr 1e-2; 9: eps 3e-3; 10: contact_object_grad;
    # 11: relations measured against init-human's fit; 12: the gaze's dead zone 15 deg (LOOK_TOL_DEG);
    # 13: the collision SDF's far "inside" signs checked by the winding number (stages.core.geometry.sdf);
    # 14: the object's t_z held (log_depth alone moves the depth), collision_object_grad;
    # 15: contact's object side 0.03 after a contact init (was 0.1, shared with collision);
    # 16: no depth-only relation for an object init-object put on the floor (floor_locked_relations);
    # 17: the limbs that carry the contact parts in their own group (contact_limbs, lr_contact_limbs 3e-3);
    # --steps defaults to 80 without text guidance (200 with it)
    version="17",
    inputs=INPUTS,
    outputs=OUTPUTS,
    params=OptimizeParams,
    backends=("none", "sds", "clip"),
    run=run,
    optional_inputs=(),
    resolve_backend=resolve_backend,
    dynamic_inputs=dynamic_inputs,
    summary="jointly optimize the human and object (recon + appearance + contact + collision)",
)
