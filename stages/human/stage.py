"""``tehor init-human WS``: body model fit + skinned human Gaussians coloured from the image (paper §3.2).

Inputs: input.png, camera.json.  User files: ``--mask`` (human mask), ``--keypoints`` (COCO-17,
COCO-WholeBody or OpenPose JSON, hands and feet used when present), or MediaPipe when installed;
``--smplx-params`` / ``--gaussians`` import the paper's models' outputs (Multi-HMR-style SMPL-X
parameters, LHM-style canonical Gaussians) and skip the fit / the colouring; ``--body-params``
imports a body in tehor's own ``body.npz`` format (another workspace's fit, a dataset's ground truth:
``bench/hoi.py --body gt`` uses it).
Outputs: human/body.npz, human/gaussians.ply, human/binding.npz, human/keypoints.json,
masks/human.png, human/preview.png.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from stages.base import FILE, BackendUnavailable, Stage, StageContext, StageResult, UsageError

OUTPUTS = ("human/body.npz", "human/gaussians.ply", "human/binding.npz", "human/keypoints.json", "masks/human.png",
           "human/preview.png")


@dataclass
class HumanParams:
    backend: str = "auto"  # auto | fit | import (auto: import when --smplx-params or --body-params is given)
    mask: Path | None = field(default=None, metadata=FILE)
    keypoints: Path | None = field(default=None, metadata=FILE)
    smplx_params: Path | None = field(default=None, metadata=FILE)
    body_params: Path | None = field(default=None, metadata=FILE)  # a tehor body.npz (any body model)
    gaussians: Path | None = field(default=None, metadata=FILE)
    smplx_dir: str | None = None  # folder with SMPLX_NEUTRAL.npz; selects the SMPL-X body model
    body_model: str = "auto"  # auto | anny | smplx
    n_gaussians: int = 40_000
    steps: int = 150
    silhouette_steps: int = 100
    starts: int = 3  # yaw multi-start (0, -0.6, +0.6 rad around the facing estimate)
    pose_starts: str = "auto"  # pose families crossed with the yaw starts: auto (all) | standing | comma list
    global_steps: int = 25  # per start
    probe_steps: int = 40  # per start
    # a hand the caption puts in contact may have its upper arm flipped in depth to the body's front for up to
    # this fraction more fit energy (stages.human.limb_flip); 0 turns the flip off
    front_margin: float = 0.1
    seed: int = 0


def resolve_backend(p: HumanParams, ws: Path) -> str:
    if p.backend not in ("auto", "fit", "import"):
        raise UsageError(f"--backend {p.backend}: choose auto, fit or import")
    if p.smplx_params is not None and p.body_params is not None:
        raise UsageError("--smplx-params and --body-params both give the body: pass one of them")
    imported = p.smplx_params is not None or p.body_params is not None
    if p.backend == "auto":
        return "import" if imported else "fit"
    if p.backend == "import" and not imported:
        raise UsageError("--backend import needs --smplx-params FILE (SMPL-X parameters from Multi-HMR / Open3DHOI) "
                         "or --body-params FILE (a tehor body.npz)")
    if p.backend == "fit" and imported:
        raise UsageError("--backend fit fits the body to the keypoints: drop --smplx-params / --body-params, "
                         "or use --backend import")
    return p.backend


def load_body_file(path: Path):
    """``--body-params``: a tehor ``body.npz`` (``BodyParams``); UsageError when it is missing or not one."""
    from stages.core.body import BodyParams

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--body-params {path}: no such file")
    try:
        return BodyParams.load(path)
    except ValueError as e:
        raise UsageError(f"--body-params {e}") from None


def _model_name(p: HumanParams, given=None) -> str:
    """The body model to load; ``given``: the ``--body-params`` body (it names its model)."""
    if p.body_model not in ("auto", "anny", "smplx"):
        raise UsageError(f"--body-model {p.body_model}: choose auto, anny or smplx")
    if given is not None:
        model = given.model
        if p.body_model not in ("auto", model):
            raise UsageError(f"--body-params {p.body_params} is a {model} body but --body-model is {p.body_model}")
        return model
    if p.body_model == "auto":
        return "smplx" if (p.smplx_dir or p.smplx_params) else "anny"
    return p.body_model


def _fit_size(a: np.ndarray, width: int, height: int, what: str) -> np.ndarray:
    """Resize a user mask to the workspace image when only the scale differs (ingest may have downscaled)."""
    import cv2

    h, w = a.shape[:2]
    if (w, h) == (width, height):
        return a
    if abs(w / h - width / height) > 0.01:
        raise UsageError(f"{what} is {w}x{h} but input.png is {width}x{height} (another aspect ratio); "
                         "give a mask of the input image")
    return cv2.resize(a.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0


def load_smplx_params(path: Path) -> dict:
    """SMPL-X parameters from .npz / .json / .pkl (arrays may carry a leading batch dimension of 1)."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--smplx-params {path}: no such file")
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
        elif path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        elif path.suffix in (".pkl", ".pickle"):
            import pickle

            with open(path, "rb") as fh:
                data = pickle.load(fh)  # the user's own file
        else:
            raise UsageError(f"--smplx-params {path}: use .npz, .json or .pkl")
    except (OSError, ValueError, json.JSONDecodeError) as e:
        raise UsageError(f"--smplx-params {path}: cannot read ({e})")
    if isinstance(data, list) and data:
        data = data[0]
    if not isinstance(data, dict) or "body_pose" not in data:
        raise UsageError(f"--smplx-params {path}: expected keys global_orient, body_pose, betas, transl (SMPL-X)")
    out = {}
    for k, v in data.items():
        try:
            a = np.asarray(v, dtype=np.float32)
        except (TypeError, ValueError):
            continue
        if not np.isfinite(a).all():
            raise UsageError(f"--smplx-params {path}: {k} contains NaN or infinite values")
        out[k] = a.reshape(-1) if a.ndim > 1 and a.shape[0] == 1 else a
    return out


def run(ctx: StageContext, p: HumanParams) -> StageResult:
    from stages.core.body import BODY_ROWS, FEET_ROWS, HAND_ROWS, WHOLEBODY, HumanGaussians, load_body_model
    from stages.core.camera import Camera
    from stages.human import mediapipe_backend
    from stages.human.keypoints_io import VISIBLE, keypoints_record, load_keypoints

    t0 = time.perf_counter()
    backend = resolve_backend(p, ctx.ws)
    image = ctx.read_image("input.png")
    H, W = image.shape[:2]
    camera = Camera.load(ctx.input("camera.json"))
    if (camera.width, camera.height) != (W, H):
        camera = camera.scaled(W, H)
    if p.n_gaussians < 100:
        raise UsageError(f"--n-gaussians {p.n_gaussians}: use at least 100")
    given = load_body_file(p.body_params) if p.body_params is not None else None
    model = _model_name(p, given)
    body = load_body_model(model, smplx_dir=p.smplx_dir)
    torch.manual_seed(p.seed)
    info: dict = {"body_model": model}

    # ---- mask and keypoints ------------------------------------------------------------
    mask, mask_source = None, None
    if p.mask is not None:
        if not Path(p.mask).is_file():
            raise UsageError(f"--mask {p.mask}: no such file")
        from stages.core.imageio import read_mask

        mask = _fit_size(read_mask(p.mask), W, H, f"--mask {p.mask}")
        if not mask.any():
            raise UsageError(f"--mask {p.mask}: the mask is empty (no white pixels)")
        mask_source = "file"
    kp, kp_source = None, None
    if p.keypoints is not None:
        kp, kp_source = load_keypoints(p.keypoints, W, H), "file"
    need_kp = backend == "fit" and kp is None
    if (need_kp or mask is None) and mediapipe_backend.available():
        mp_kp, mp_mask = mediapipe_backend.detect(image, want_mask=mask is None)
        if kp is None:
            kp, kp_source = mp_kp, "mediapipe"
        if mask is None and mp_mask is not None and mp_mask.any():
            mask, mask_source = mp_mask, "mediapipe"
    if backend == "fit" and kp is None:
        raise BackendUnavailable("init-human needs 2D keypoints: pass --keypoints FILE (COCO-17, COCO-WholeBody or OpenPose "
                                 "JSON) or install MediaPipe", hint=mediapipe_backend.HINT)
    info.update(keypoints_source=kp_source, mask_source=mask_source or "fitted body")
    if kp is not None:
        seen = np.asarray(kp)[:, 2] > VISIBLE
        info["keypoints_visible"] = {"body": int(seen[BODY_ROWS].sum()), "feet": int(seen[FEET_ROWS].sum()),
                                     "hands": int(seen[HAND_ROWS].sum())}

    # ---- body parameters --------------------------------------------------------------
    if backend == "import" and given is not None:
        params = given
        try:
            body.check_params(params)
        except ValueError as e:
            raise UsageError(f"--body-params {p.body_params}: {e}") from None
        projected = None
        info["fit"] = f"imported {Path(p.body_params).name} ({params.model})"
    elif backend == "import":
        if model != "smplx":
            raise UsageError("--smplx-params needs the SMPL-X body model: pass --smplx-dir FOLDER")
        params = body.params_from_smplx(load_smplx_params(p.smplx_params))
        projected = None
        info["fit"] = "imported SMPL-X parameters"
    else:
        from stages.human.fitting import FitConfig, families_for_caption, fit_body

        if p.starts < 1 or p.steps < 0 or p.silhouette_steps < 0:
            raise UsageError("--starts must be >= 1 and --steps / --silhouette-steps >= 0")
        if not 0.0 <= p.front_margin <= 1.0:
            raise UsageError(f"--front-margin {p.front_margin}: use a fraction in [0, 1] (0 turns the flip off)")
        yaws = FitConfig().yaw_starts
        families = _pose_families(p.pose_starts)
        caption = _caption(ctx)
        hint_text = _caption_text(caption)
        cfg = FitConfig(steps=p.steps, silhouette_steps=min(p.silhouette_steps, p.steps), global_steps=p.global_steps,
                        probe_steps=p.probe_steps, yaw_starts=tuple(yaws[i % len(yaws)] for i in range(p.starts)),
                        families=families, hinted=families_for_caption(hint_text, families),
                        front_hands=contact_hands(caption), front_margin=p.front_margin)
        total = (len(cfg.families) * len(cfg.yaw_starts) * (cfg.global_steps + cfg.probe_steps) + cfg.steps
                 + 2 * cfg.front_steps * len(cfg.front_hands))  # at most: a flip to the front refits twice
        with ctx.task("fitting the body", total=total) as task:
            fit = fit_body(body, camera, kp, mask, cfg, task=task, log=ctx.log)
        params, projected = fit.params, fit.projected
        info.update(reprojection_px=round(fit.reprojection_px, 2), fit_steps=len(fit.losses), pose_family=fit.family,
                    caption_hints=list(cfg.hinted), front_flips=fit.front_flips,
                    final_losses={k: v for k, v in fit.losses[-1].items() if k != "phase"})
    t_fit = time.perf_counter()

    # ---- Gaussians ---------------------------------------------------------------------
    if p.gaussians is not None:
        from stages.core.ply import read_ply

        canon = read_ply(p.gaussians)
        if model == "smplx":  # LHM-style canonical Gaussians live in SMPL-X's own canonical frame
            from stages.core.rotations import matrix_to_quat, quat_multiply

            canon.means = body.native_to_canonical(canon.means, params.shape)
            canon.quats = quat_multiply(matrix_to_quat(body._C)[None].expand(len(canon), 4), canon.quats)
        hg = HumanGaussians.bind(body, canon, shape=params.shape)
        info["gaussians"] = f"imported {len(hg)} from {Path(p.gaussians).name}"
    else:
        hg = HumanGaussians.create(body, n=p.n_gaussians, shape=params.shape, seed=p.seed)
        from stages.human.colouring import colour_anchors

        rgb, visible = colour_anchors(hg, params, image, mask, camera)
        hg.rgb = rgb
        info.update(gaussians=len(hg), visible_fraction=round(float(visible.mean()), 3))
    t_gauss = time.perf_counter()

    # ---- outputs -------------------------------------------------------------------------
    from stages.human.preview import make_preview

    preview, alpha = make_preview(image, hg, params, camera, kp, projected)
    fitted_mask = alpha > 0.5
    if mask is None:
        mask = fitted_mask
    else:
        union = (mask | fitted_mask).sum()
        info["mask_iou"] = round(float((mask & fitted_mask).sum() / max(union, 1)), 3)
    params.save(ctx.output("human/body.npz"))
    hg.save(ctx.output("human/gaussians.ply"), ctx.output("human/binding.npz"))
    if kp is None:
        kp_out, kp_source = np.concatenate([projected if projected is not None else _project_fitted(body, params, camera),
                                            np.ones((len(WHOLEBODY), 1), np.float32)], 1), "fitted"
    else:
        kp_out = kp
    ctx.write_json("human/keypoints.json", keypoints_record(kp_out, kp_source, W, H, projected))
    ctx.write_mask("masks/human.png", mask)
    ctx.write_image("human/preview.png", preview)
    info["seconds"] = {"fit": round(t_fit - t0, 1), "gaussians": round(t_gauss - t_fit, 1),
                       "total": round(time.perf_counter() - t0, 1)}
    ctx.log.info("init-human: %s", info)
    return StageResult(backend=backend, info=info)


def _pose_families(spec: str) -> tuple[str, ...]:
    """``--pose-starts``: "auto" = every POSE_FAMILIES entry, else a comma list of family names."""
    from stages.human.fitting import POSE_FAMILIES

    if spec.strip() == "auto":
        return tuple(POSE_FAMILIES)
    names = tuple(n.strip() for n in spec.split(",") if n.strip())
    unknown = [n for n in names if n not in POSE_FAMILIES]
    if unknown or not names:
        raise UsageError(f"--pose-starts {spec}: choose auto or a comma list of {', '.join(POSE_FAMILIES)}")
    return names


def _caption(ctx: StageContext) -> dict:
    """caption.json when caption ran and it is readable, else {} (the caption stage owns that file's errors;
    the fit only loses its hints)."""
    path = ctx.ws / "caption.json"
    if not path.is_file():
        return {}
    try:
        cap = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return {}
    return cap if isinstance(cap, dict) else {}


def _caption_text(cap: dict) -> str:
    """The caption's description + holistic sentence + contact parts (a hint for the pose families)."""
    from stages.caption.parsing import contact_parts_of

    return f"{cap.get('description') or ''} {cap.get('holistic') or ''} {' '.join(contact_parts_of(cap))}"


def contact_hands(cap: dict) -> tuple[str, ...]:
    """The sides ("left", "right") whose hand is among the caption's contact parts."""
    from stages.caption.parsing import contact_parts_of

    parts = {p.lower() for p in contact_parts_of(cap)}
    return tuple(side for side in ("left", "right") if f"{side} hand" in parts)


def _project_fitted(body, params, camera) -> np.ndarray:
    from stages.human.fitting import project

    with torch.no_grad():
        return project(body.keypoints(body.forward(params)), camera).numpy()


STAGE = Stage(
    name="init-human",
    # 7: the fit starts from, and is pulled to, the average adult (anny_model.ADULT_SHAPE); 6: a contact hand's
    # upper arm may flip to the body's front; 5: COCO-WholeBody feet + hands
    version="7",
    inputs=("input.png", "camera.json"),
    optional_inputs=("caption.json",),  # its text hints at the pose family (sitting, a raised leg, ...)
    outputs=OUTPUTS,
    params=HumanParams,
    backends=("fit", "import"),
    run=run,
    resolve_backend=resolve_backend,
    summary="fit the body model to keypoints + silhouette, make coloured skinned human Gaussians",
)
