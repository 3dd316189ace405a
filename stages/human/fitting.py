"""Fit a body model to 2D keypoints and a silhouette (paper §3.2, embedded backend).

Objective (camera = OpenCV pinhole from camera.json, world = camera frame):
  robust keypoint reprojection (Geman-McClure on residuals normalized by the person's size,
  confidence weighted; COCO-17 plus, when the file has them, the COCO-WholeBody feet and palms, which
  set the ankles' and wrists' rotations that COCO-17 leaves to the prior) + silhouette soft-IoU of the
  rendered body Gaussians vs the mask (on a crop around the person) + pose prior (L2 on the fitted
  bones, stronger on spine/neck) + hinge priors (elbows/knees bend one way about one axis) + shape
  prior (towards the average body).
Schedule: a standing start (rest pose, average shape, facing the camera or away from it from the
shoulder/hip order, depth from torso lengths), then ``global_steps`` of orientation+translation on
torso keypoints, then ``steps`` of everything, the last ``silhouette_steps`` with the silhouette.
Adam with exponential learning-rate decay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from stages.core.body import (
    BODY_ROWS,
    COCO17,
    FEET_ROWS,
    HAND_ROWS,
    WHOLEBODY,
    BodyModel,
    BodyParams,
    HumanGaussians,
)
from stages.core.camera import Camera
from stages.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

FIT_JOINTS = ("spine1", "spine2", "spine3", "neck", "head", "left_collar", "right_collar", "left_shoulder",
              "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip",
              "left_knee", "right_knee", "left_ankle", "right_ankle")
PRIOR_WEIGHT = {"spine1": 4.0, "spine2": 4.0, "spine3": 4.0, "neck": 3.0, "head": 3.0, "left_collar": 6.0,
                "right_collar": 6.0, "left_wrist": 2.0, "right_wrist": 2.0, "left_ankle": 2.0, "right_ankle": 2.0,
                # arms and legs move a lot: a stiff prior there makes the free global yaw absorb limb motion
                "left_shoulder": 0.3, "right_shoulder": 0.3, "left_hip": 0.3, "right_hip": 0.3}
# (joint, child joint whose direction defines the limb, flexion sign: elbows bend forward = negative angle
#  about n = limb x back; knees bend backward = positive angle)
HINGES = (("left_elbow", "left_wrist", -1.0), ("right_elbow", "right_wrist", -1.0),
          ("left_knee", "left_ankle", 1.0), ("right_knee", "right_ankle", 1.0))
# Canonical pose families the multi-start begins from (per-joint axis-angle, body-frame axes at rest): a
# standing start cannot reach a seated or raised-leg pose, because a limb moving in depth barely changes
# its 2D projection at first order (the fit shortens it by other means and stays there).
POSE_FAMILIES: dict[str, dict[str, tuple[float, float, float]]] = {
    "standing": {},
    "sitting": {"left_hip": (-1.45, 0.0, 0.0), "right_hip": (-1.45, 0.0, 0.0),
                "left_knee": (1.45, 0.0, 0.0), "right_knee": (1.45, 0.0, 0.0)},
    "right_leg_raised": {"right_hip": (-1.0, 0.0, 0.0), "right_knee": (0.9, 0.0, 0.0)},
    "left_leg_raised": {"left_hip": (-1.0, 0.0, 0.0), "left_knee": (0.9, 0.0, 0.0)},
    "arms_forward": {"left_shoulder": (-0.9, 0.0, 0.0), "right_shoulder": (-0.9, 0.0, 0.0)},
    # elbows flexed ~50 deg more about their hinge axes (forearms forward, hands in front of the body)
    "forearms_forward": {"left_elbow": (-0.64, 0.63, 0.0), "right_elbow": (-0.64, -0.63, 0.0)},
}
# caption words that put a family first (the others still compete on the fit energy)
FAMILY_WORDS = {"sitting": ("sit", "seated"),  # not object words: "standing next to a chair" is no hint
                "right_leg_raised": ("right foot", "right leg", "right knee", "feet", "kick", "step on", "stepping"),
                "left_leg_raised": ("left foot", "left leg", "left knee", "feet", "kick", "step on", "stepping"),
                "arms_forward": ("reach", "catch", "point", "push"), "forearms_forward": ("hold", "carry", "hand")}
# joint-limit hinge: a thigh / upper arm may not swing further back than this (body-frame z of its unit
# direction; the person faces -z).  Without it, "thigh back" and "thigh forward" explain the same 2D knee.
# Upper arms: at most ~6 deg back (z <= 0.1).  At 0.4 (24 deg) the fit swung 8 of 12 benchmark upper arms
# back by 0.2-0.5 (GT: -0.97..+0.07), which puts a held object behind where the hands are.  Root-aligned
# wrist + elbow error (4 joints, cm) on the benchmark / on 10 held-out scenes: 39.2 / 28.5 at 0.4,
# 29.2 / 27.4 at 0.1, 28.8 / 28.3 at 0.0 (docs/departures.md "Body fit").
BACKWARD_LIMIT = {("left_hip", "left_knee"): 0.35, ("right_hip", "right_knee"): 0.35,
                  ("left_shoulder", "left_elbow"): 0.1, ("right_shoulder", "right_elbow"): 0.1,
                  ("left_elbow", "left_wrist"): 0.3, ("right_elbow", "right_wrist"): 0.3}
# A limb joint whose distal keypoints are all missing (occluded, dropped) copies its partner's rotation,
# mirrored through the body's sagittal plane: (joint, partner, COCO keypoints that would constrain it).
MIRRORED = (("left_collar", "right_collar", ("left_elbow", "left_wrist")),
            ("right_collar", "left_collar", ("right_elbow", "right_wrist")),
            ("left_shoulder", "right_shoulder", ("left_elbow", "left_wrist")),
            ("right_shoulder", "left_shoulder", ("right_elbow", "right_wrist")),
            ("left_elbow", "right_elbow", ("left_wrist",)), ("right_elbow", "left_elbow", ("right_wrist",)),
            ("left_hip", "right_hip", ("left_knee", "left_ankle")), ("right_hip", "left_hip", ("right_knee", "right_ankle")),
            ("left_knee", "right_knee", ("left_ankle",)), ("right_knee", "left_knee", ("right_ankle",)))
TORSO = [COCO17.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
# The hand points the fit uses: the wrist, the thumb's base and the four knuckles (MCP), which fix the palm's
# orientation whatever the fingers do.  The fingers are not fitted (they keep the start's straight pose), so
# their joints and tips would pull a curled hand's wrist toward the straight-finger explanation.
PALM = [WHOLEBODY.index(f"{s}_{n}") for s in ("left", "right")
        for n in ("hand_wrist", "thumb1", "index1", "middle1", "ring1", "pinky1")]
FACE = [COCO17.index(n) for n in ("nose", "left_eye", "right_eye", "left_ear", "right_ear")]


@dataclass
class FitConfig:
    steps: int = 150  # after the multi-start: pose (+ shape and silhouette for the last silhouette_steps)
    global_steps: int = 25  # per start: orientation + translation on torso keypoints
    probe_steps: int = 40  # per start: + pose
    yaw_starts: tuple[float, ...] = (0.0, -0.6, 0.6)  # radians, relative to the facing estimate
    families: tuple[str, ...] = tuple(POSE_FAMILIES)  # pose families (POSE_FAMILIES) crossed with yaw_starts
    hinted: tuple[str, ...] = ()  # families the caption suggests (families_for_caption): no margin to pay
    family_margin: float = 0.3  # an un-hinted family other than "standing" must beat the energy by this fraction
    limit_weight: float = 5.0  # BACKWARD_LIMIT hinge
    mirror_weight: float = 0.5  # MIRRORED: an unobserved limb joint towards its partner's mirrored rotation
    silhouette_steps: int = 100
    lr: float = 0.03
    lr_decay: float = 0.1  # final lr = lr * lr_decay
    keypoint_weight: float = 1.0
    silhouette_weight: float = 2.0
    pose_prior_weight: float = 3e-3
    hinge_weight: float = 0.05
    shape_prior_weight: float = 2e-3
    upright_weight: float = 0.5  # keeps the body's up axis near the standing start's (pitch/roll), yaw is free
    robust_sigma: float = 0.1  # in units of the person's 2D size
    silhouette_anchors: int = 4000
    silhouette_size: int = 128  # longer side of the silhouette crop render, pixels
    min_confidence: float = 0.1
    face_weight: float = 0.3  # face keypoints are close together: their noise would twist the head/torso
    # per-point weights of the COCO-WholeBody rows: a hand's PALM points together weigh about as much as
    # 3 body keypoints, a foot's 3 as 1.5 (they are close together, like the face's)
    foot_weight: float = 0.5
    hand_weight: float = 0.5
    # hands the caption puts in contact ("left", "right"): after the fit, each one's upper arm flipped in depth
    # (stages.human.limb_flip) is kept when its elbow moves to the body's front by >= front_min_m and, both
    # refitted for front_steps, its fit energy is at most (1 + front_margin) x the unflipped one's (0: no flips)
    front_hands: tuple[str, ...] = ()
    front_margin: float = 0.1
    front_min_m: float = 0.03
    front_steps: int = 60


@dataclass
class FitResult:
    params: BodyParams
    projected: np.ndarray  # (65, 2) fitted WHOLEBODY keypoints in pixels (rows the model lacks: meaningless)
    losses: list[dict] = field(default_factory=list)
    reprojection_px: float = float("nan")  # confidence-weighted mean keypoint error after the fit
    family: str = "standing"  # the pose family (POSE_FAMILIES) of the winning start
    front_flips: list[dict] = field(default_factory=list)  # one record per tried front flip (FitConfig.front_hands)


def project(points: torch.Tensor, camera: Camera) -> torch.Tensor:
    """(P, 3) camera-frame points -> (P, 2) pixels."""
    z = points[:, 2].clamp_min(1e-3)
    return torch.stack([camera.fx * points[:, 0] / z + camera.cx, camera.fy * points[:, 1] / z + camera.cy], 1)


def gmof(r2: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman-McClure robust penalty of squared residuals, scaled to [0, 1): ~ r2 / sigma^2 when small."""
    return r2 / (sigma * sigma + r2)


def families_for_caption(text: str | None, families: tuple[str, ...] = tuple(POSE_FAMILIES)) -> tuple[str, ...]:
    """The subset of ``families`` the caption hints at (FAMILY_WORDS), e.g. "sitting on a chair" -> ("sitting",)."""
    words = (text or "").lower()
    return tuple(f for f in families if any(w in words for w in FAMILY_WORDS.get(f, ())))


def family_pose(body: BodyModel, family: str) -> torch.Tensor:
    """(J, 3) pose of a POSE_FAMILIES entry; KeyError listing the names when unknown."""
    if family not in POSE_FAMILIES:
        raise KeyError(f"unknown pose family {family!r}; choose from {', '.join(POSE_FAMILIES)}")
    pose = body.default_params().pose.clone()
    for joint, aa in POSE_FAMILIES[family].items():
        pose[body.joint_index(joint)] = torch.tensor(aa)
    return pose


def standing_start(body: BodyModel, camera: Camera, kp: np.ndarray, min_conf: float = 0.1) -> BodyParams:
    """Rest pose, average shape, upright, facing the camera (or away), placed to match the keypoints' scale
    (from the COCO-17 rows of ``kp`` (17 or 65, 3))."""
    kp = np.asarray(kp)[BODY_ROWS]
    p = body.default_params()
    rest = body.keypoints_coco17(body.forward(p)).detach().numpy()
    vis = kp[:, 2] > min_conf
    ix = {n: i for i, n in enumerate(COCO17)}
    # facing: the person's left shoulder/hip appears on the image's right when facing the camera
    votes = [kp[ix[f"left_{j}"], 0] - kp[ix[f"right_{j}"], 0] for j in ("shoulder", "hip")
             if vis[ix[f"left_{j}"]] and vis[ix[f"right_{j}"]]]
    away = bool(votes) and float(np.sum(votes)) < 0
    yaw = math.pi if away else 0.0
    pairs = [("left_shoulder", "right_shoulder"), ("left_hip", "right_hip"), ("left_shoulder", "left_hip"),
             ("right_shoulder", "right_hip"), ("left_shoulder", "right_hip"), ("right_shoulder", "left_hip")]
    limbs = [("left_hip", "left_knee"), ("right_hip", "right_knee"), ("left_knee", "left_ankle"),
             ("right_knee", "right_ankle"), ("left_shoulder", "left_elbow"), ("right_shoulder", "right_elbow"),
             ("nose", "left_hip"), ("nose", "right_hip")]
    f = 0.5 * (camera.fx + camera.fy)
    ratios = []
    for group in (pairs, limbs):
        for a, b in group:
            if vis[ix[a]] and vis[ix[b]]:
                l2 = float(np.linalg.norm(kp[ix[a], :2] - kp[ix[b], :2]))
                l3 = float(np.linalg.norm(rest[ix[a]] - rest[ix[b]]))
                if l2 > 2.0:
                    ratios.append(f * l3 / l2)
        if len(ratios) >= 2:
            break
    depth = float(np.median(ratios)) if ratios else 3.0
    depth = float(np.clip(depth, 0.5, 50.0))
    R = torch.tensor([[math.cos(yaw), 0.0, math.sin(yaw)], [0.0, 1.0, 0.0], [-math.sin(yaw), 0.0, math.cos(yaw)]])
    rest_rot = rest @ R.numpy().T
    c2 = kp[vis, :2].mean(0)
    c3 = rest_rot[vis].mean(0)
    x = (c2[0] - camera.cx) * depth / camera.fx - c3[0]
    y = (c2[1] - camera.cy) * depth / camera.fy - c3[1]
    p.global_orient = torch.tensor([0.0, yaw, 0.0])
    p.transl = torch.tensor([x, y, depth], dtype=torch.float32)
    return p


class SilhouetteTerm:
    """Soft IoU between the rendered alpha of a coarse set of body Gaussians and the mask, on a crop."""

    def __init__(self, body: BodyModel, camera: Camera, mask: np.ndarray, n_anchors: int, size: int, seed: int = 0):
        import cv2

        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            raise ValueError("empty mask")
        x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
        m = 0.15 * max(x1 - x0, y1 - y0)
        x0, y0 = max(0, int(x0 - m)), max(0, int(y0 - m))
        x1, y1 = min(mask.shape[1], int(x1 + m)), min(mask.shape[0], int(y1 + m))
        s = size / max(x1 - x0, y1 - y0)
        self.width, self.height = max(8, round((x1 - x0) * s)), max(8, round((y1 - y0) * s))
        sx, sy = self.width / (x1 - x0), self.height / (y1 - y0)
        self.K = torch.tensor([[camera.fx * sx, 0.0, (camera.cx - x0) * sx], [0.0, camera.fy * sy, (camera.cy - y0) * sy],
                               [0.0, 0.0, 1.0]])
        crop = mask[y0:y1, x0:x1].astype(np.float32)
        self.target = torch.from_numpy(cv2.resize(crop, (self.width, self.height), interpolation=cv2.INTER_AREA))
        # surface discs as sized by create(): no isotropic blur, which would fatten the silhouette
        self.hg = HumanGaussians.create(body, n=n_anchors, seed=seed, opacity=0.99)

    def alpha(self, params: BodyParams, out=None) -> torch.Tensor:
        from stages.core.render import render

        g = self.hg.posed(params, out)
        return render(g, torch.eye(4), self.K, self.width, self.height).alpha

    def loss(self, params: BodyParams, out=None) -> torch.Tensor:
        a = self.alpha(params, out)
        inter = (a * self.target).sum()
        union = (a + self.target - a * self.target).sum().clamp_min(1e-6)
        return 1.0 - inter / union


def _hinge_axes(body: BodyModel) -> list[tuple[int, torch.Tensor, float]]:
    j = body.forward(body.default_params()).joints.detach()
    out = []
    for joint, child, sign in HINGES:
        d = j[body.joint_index(child)] - j[body.joint_index(joint)]
        n = torch.linalg.cross(d, torch.tensor([0.0, 0.0, 1.0]))
        out.append((body.joint_index(joint), n / n.norm().clamp_min(1e-9), sign))
    return out


def fit_body(body: BodyModel, camera: Camera, keypoints: np.ndarray, mask: np.ndarray | None = None,
             config: FitConfig | None = None, start: BodyParams | None = None, task=None, log=None) -> FitResult:
    """Fit ``body`` to ``keypoints`` (17 COCO or 65 WHOLEBODY rows, 3) px + confidence and an optional bool
    mask (H, W)."""
    from stages.human.keypoints_io import pad_keypoints

    cfg = config or FitConfig()
    kp = pad_keypoints(np.asarray(keypoints, dtype=np.float32))
    conf = torch.from_numpy(np.where(kp[:, 2] > cfg.min_confidence, kp[:, 2], 0.0).astype(np.float32))
    row_weight = torch.ones(len(WHOLEBODY))
    row_weight[FACE] = cfg.face_weight
    row_weight[FEET_ROWS] = cfg.foot_weight
    row_weight[HAND_ROWS] = 0.0
    row_weight[PALM] = cfg.hand_weight
    conf = conf * row_weight * body.keypoints_defined.float()  # 0: rows the model places no point for
    target = torch.from_numpy(kp[:, :2])
    vis = conf > 0
    span = target[vis].max(0).values - target[vis].min(0).values
    scale = float(span.norm().clamp_min(10.0))
    p0 = start.clone() if start is not None else standing_start(body, camera, kp, cfg.min_confidence)

    fit_rows = torch.tensor([body.joint_index(n) for n in FIT_JOINTS])
    prior_w = torch.tensor([PRIOR_WEIGHT.get(n, 1.0) for n in FIT_JOINTS])
    hinges = _hinge_axes(body)
    row_of = {int(r): i for i, r in enumerate(fit_rows)}
    bounded = body.shape_bounds is not None
    lo, hi = body.shape_bounds if bounded else (None, None)

    def raw_shape(shape: torch.Tensor, eps: float) -> torch.Tensor:
        """The optimizer's unbounded variable for ``shape`` (S,): the logit of its place between the bounds,
        clamped to [eps, 1 - eps] (the shape itself for a model without bounds); ``params_of`` inverts it."""
        if not bounded:
            return shape.clone()
        unit = ((shape - lo) / (hi - lo)).clamp(eps, 1 - eps)
        return torch.log(unit / (1 - unit))

    shape_raw0 = raw_shape(p0.shape, 1e-3)

    up0 = axis_angle_to_matrix(p0.global_orient)[:, 1]
    sil = None
    if mask is not None and cfg.silhouette_steps > 0 and cfg.silhouette_weight > 0 and mask.any():
        sil = SilhouetteTerm(body, camera, mask, cfg.silhouette_anchors, cfg.silhouette_size)

    def observed(names) -> bool:
        return any(bool(vis[COCO17.index(n)]) for n in names)

    # (row of the joint, row of its partner) in st["pose"], for joints no keypoint constrains
    mirror_rows = [(row_of[body.joint_index(j)], row_of[body.joint_index(q)]) for j, q, kps in MIRRORED
                   if not observed(kps) and observed(next(k for a, b, k in MIRRORED if a == q))]
    sagittal = torch.tensor([1.0, -1.0, -1.0])  # axis-angle of a rotation mirrored through the x = 0 plane
    limit_pairs = [(body.joint_index(a), body.joint_index(b), z) for (a, b), z in BACKWARD_LIMIT.items()]

    def state_of(params: BodyParams) -> dict[str, torch.Tensor]:
        """The optimizer state of (detached) ``params``; the inverse of ``params_of``."""
        return {"go": params.global_orient.clone().requires_grad_(True), "tr": params.transl.clone().requires_grad_(True),
                "pose": params.pose[fit_rows].clone().requires_grad_(True),
                "shape": raw_shape(params.shape, 1e-6).requires_grad_(True)}

    def new_state(yaw_offset: float, family: str | None = None) -> dict[str, torch.Tensor]:
        R = axis_angle_to_matrix(torch.tensor([0.0, yaw_offset, 0.0])) @ axis_angle_to_matrix(p0.global_orient)
        pose = p0.pose if family is None or start is not None else family_pose(body, family)
        return {"go": matrix_to_axis_angle(R).requires_grad_(True), "tr": p0.transl.clone().requires_grad_(True),
                "pose": pose[fit_rows].clone().requires_grad_(True), "shape": shape_raw0.clone().requires_grad_(True)}

    def limit_loss(st, out) -> torch.Tensor:
        """Thighs / upper arms swung back past BACKWARD_LIMIT (body frame: rotate world joints back by R^T)."""
        R = axis_angle_to_matrix(st["go"])
        loss = torch.zeros(())
        for a, b, zmax in limit_pairs:
            d = R.T @ (out.joints[b] - out.joints[a])
            loss = loss + torch.relu(d[2] / d.norm().clamp_min(1e-6) - zmax) ** 2
        return loss

    def params_of(st, with_shape: bool = True) -> BodyParams:
        pose = p0.pose.clone().index_put((fit_rows,), st["pose"])
        raw = st["shape"] if with_shape else st["shape"].detach()  # a constant shape lets the body reuse its rest model
        shape = lo + (hi - lo) * torch.sigmoid(raw) if bounded else raw
        return BodyParams(body.name, pose=pose, shape=shape, global_orient=st["go"], transl=st["tr"], extra=dict(p0.extra))

    def keypoint_loss(out, rows=None):
        proj = project(body.keypoints(out), camera)
        r2 = ((proj - target) ** 2).sum(1) / scale**2
        w = conf if rows is None else conf * torch.zeros(len(WHOLEBODY)).index_fill_(0, torch.tensor(rows), 1.0)
        # normalized by the body rows' weight alone: feet and hands add to the COCO-17 term without diluting
        # it, so the body's balance against the priors is the same with or without them
        return (w * gmof(r2, cfg.robust_sigma)).sum() / w[BODY_ROWS].sum().clamp_min(1e-6)

    def objective(st, with_pose: bool, with_shape: bool, with_sil: bool) -> tuple[torch.Tensor, dict]:
        params = params_of(st, with_shape)
        out = body.forward(params, vertices=False)  # keypoints + rig only; the silhouette uses the Gaussians
        kl = keypoint_loss(out, None if with_pose or vis[TORSO].sum() < 3 else TORSO)
        total = cfg.keypoint_weight * kl
        rec = {"keypoints": float(kl.detach())}
        if with_pose:
            pose_sub = st["pose"]
            pp = (prior_w[:, None] * pose_sub**2).sum()
            hl = torch.zeros(())
            for row, n, sign in hinges:
                r = pose_sub[row_of[row]] if row in row_of else params.pose[row]
                along = (r * n).sum()
                hl = hl + ((r - along * n) ** 2).sum() + 10.0 * torch.relu(-sign * along) ** 2
            sp = ((st["shape"] - shape_raw0) ** 2).sum()
            up = ((axis_angle_to_matrix(st["go"])[:, 1] - up0) ** 2).sum()
            lim = limit_loss(st, out)
            mir = torch.zeros(())
            for r, q in mirror_rows:  # the partner is detached: the observed limb is not pulled
                mir = mir + ((pose_sub[r] - sagittal * pose_sub[q].detach()) ** 2).sum()
            total = (total + cfg.pose_prior_weight * pp + cfg.hinge_weight * hl + cfg.shape_prior_weight * sp
                     + cfg.upright_weight * up + cfg.limit_weight * lim + cfg.mirror_weight * mir)
            rec.update(pose_prior=float(pp.detach()), hinge=float(hl.detach()), shape_prior=float(sp.detach()),
                       upright=float(up.detach()), limit=float(lim.detach()), mirror=float(mir.detach()))
            if with_sil and sil is not None:
                sl = sil.loss(params, out)
                total = total + cfg.silhouette_weight * sl
                rec["silhouette"] = float(sl.detach())
        rec["total"] = float(total.detach())
        return total, rec

    def energy(st) -> float:
        """The fit energy that compares states (starts, front flips): pose priors and silhouette included."""
        with torch.no_grad():
            return float(objective(st, True, False, True)[0])

    losses: list[dict] = []

    def run(st, n_steps: int, names: tuple[str, ...], with_pose: bool, with_sil: bool = False, phase: str = ""):
        if n_steps <= 0:
            return
        opt = torch.optim.Adam([st[k] for k in names], lr=cfg.lr)
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, cfg.lr_decay ** (1.0 / max(1, n_steps)))
        for _ in range(n_steps):
            opt.zero_grad()
            total, rec = objective(st, with_pose, "shape" in names, with_sil)
            total.backward()
            opt.step()
            sched.step()
            rec["phase"] = phase
            losses.append(rec)
            if task is not None:
                task.advance(1, loss=rec["total"])

    # multi-start over pose families x yaw (monocular keypoints leave limb depth and the yaw's sign
    # ambiguous), keep the lowest fit energy
    families = cfg.families if start is None else cfg.families[:1]
    best, best_loss = None, float("inf")
    k = 0
    for family in families or ("standing",):
        for off in cfg.yaw_starts:
            st = new_state(off, family)
            run(st, cfg.global_steps, ("go", "tr"), with_pose=False, phase=f"start{k}-global")
            run(st, cfg.probe_steps, ("go", "tr", "pose"), with_pose=True, phase=f"start{k}-pose")
            loss = energy(st)  # the silhouette helps tell the yaw's sign apart
            if log is not None:
                log.debug("start %d (%s, yaw %+.2f): energy %.4f", k, family, off, loss)
            if family != "standing" and family not in cfg.hinted:
                loss *= 1.0 + cfg.family_margin  # prefer the plain standing start unless clearly better
            if loss < best_loss:
                best, best_loss, best_family = st, loss, family
            k += 1
    n_sil = min(cfg.silhouette_steps, cfg.steps) if sil is not None else 0
    run(best, cfg.steps - n_sil, ("go", "tr", "pose"), with_pose=True, phase="pose")
    run(best, n_sil, ("go", "tr", "pose", "shape"), with_pose=True, with_sil=True, phase="pose+shape+silhouette")

    # a hand in contact: its upper arm in front of the body, when the fit allows it (stages.human.limb_flip).
    # The flipped arm and the unflipped one are refitted alike and their energies compared; a rejected flip
    # leaves the fit exactly as it was.
    flips: list[dict] = []
    for side in cfg.front_hands if cfg.front_margin > 0 else ():
        from stages.human.limb_flip import front_flip

        current = params_of(best).detach().clone()
        flipped = front_flip(body, current, side)
        if flipped is None or flipped[1] < cfg.front_min_m:
            flips.append({"side": side, "kept": False, "why": "no flip moves the elbow to the front"})
            continue
        energies, n0 = [], len(losses)
        for tag, start in (("unflipped", current), ("flipped", flipped[0])):
            st = state_of(start)
            run(st, cfg.front_steps, ("go", "tr", "pose", "shape"), with_pose=True, with_sil=sil is not None,
                phase=f"front-{side}-{tag}")
            energies.append(energy(st))
        kept = energies[1] <= (1.0 + cfg.front_margin) * energies[0]
        flips.append({"side": side, "elbow_forward_m": round(flipped[1], 4), "energy": round(energies[0], 6),
                      "energy_flipped": round(energies[1], 6), "kept": kept})
        if log is not None:
            log.info("front flip of the %s arm (elbow %.0f cm forward): energy %.5f vs %.5f, %s", side,
                     100 * flipped[1], energies[1], energies[0], "kept" if kept else "rejected")
        del losses[n0: n0 + cfg.front_steps if kept else None]  # losses[-1] stays the returned state's
        if kept:
            best = st

    def params_now() -> BodyParams:
        return params_of(best)

    with torch.no_grad():
        final = params_now().detach().clone()
        out = body.forward(final)
        proj = project(body.keypoints(out), camera)
        err = ((proj - target).norm(dim=1) * conf).sum() / conf.sum()
    if log is not None:
        log.info("body fit: %d steps, mean keypoint error %.1f px", len(losses), float(err))
    return FitResult(params=final, projected=proj.numpy(), losses=losses, reprojection_px=float(err),
                     family=best_family, front_flips=flips)
