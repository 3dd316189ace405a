"""The optimization loop: Adam with per-group exponentially decaying learning rates, NaN/Inf
rollback with learning-rate halving, checkpoints + resume, reproducible randomness.

Learning rate of group g at step i (0-based, N steps):
``lr_g(i) = lr_g · scale · decay^(i / (N − 1))`` where ``decay`` is the final/initial ratio and
``scale`` starts at 1 and halves at every rollback.

Randomness (novel views, SDS timesteps and noise) comes from one ``torch.Generator`` seeded with
``seed`` and saved in checkpoints, so a CPU run is bit-reproducible and a resumed run continues
exactly where the interrupted one stopped.
"""

from __future__ import annotations

import copy
import math
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import torch

from stages.base import StageFailed
from stages.core.geometry.collision import DeformingSDF, RigidSDF, collision_loss, object_box
from stages.core.geometry.sdf import VoxelSDF
from stages.core.guidance.base import Guidance, NoGuidance
from stages.core.render import render
from stages.optimize.losses import TERMS, LossWeights, contact_loss, recon_mask, recon_mask_amodal, recon_rgb
from stages.optimize.scene import GROUPS, Scene, SceneForward
from stages.optimize.views import sample_view

CHECKPOINT_VERSION = 4  # 2: object pose has log_depth; 3: log_depth in its own group (object_depth); 4: contact_limbs
# Extra loss terms (tests, the relation prior): fn(loop, fwd, step) -> scalar tensor, or
# (scalar tensor, {column: float}) whose floats are logged in the step's row (losses.csv), by name.
ExtraTerm = Callable[["Optimization", SceneForward, int], torch.Tensor]


def scale_grad(a: float, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The tensors with the same values and their gradients scaled by ``a`` (``a * x + (1 - a) * sg(x)``);
    how L_contact / L_collision act on the object side only (``contact_object_grad``, ``collision_object_grad``)."""
    a = float(a)
    if a == 1.0:
        return tensors
    return tuple(a * x + (1.0 - a) * x.detach() for x in tensors)


@dataclass
class OptimConfig:
    steps: int = 200
    lr_object_pose: float = 1e-2
    lr_object_depth: float = 1e-2  # ObjectPose.log_depth (group object_depth)
    # Adam eps of the object_depth group: gradients well below it move log_depth in proportion to their
    # size, not at Adam's full rate (docs/departures.md "Object depth: its own Adam group")
    object_depth_eps: float = 3e-3
    lr_human_pose: float = 1e-4
    lr_contact_limbs: float = 1e-4  # Scene.limb_pose (group contact_limbs): the contacting limbs' bones
    lr_gaussians: float = 1e-4
    lr_decay: float = 0.1
    weights: LossWeights = field(default_factory=LossWeights)
    tau: float = 0.10
    tau_start: float | None = None  # coarse-to-fine contact threshold (m): see contact_tau()
    tau_anneal: float = 0.5  # share of the steps over which τ goes from tau_start to tau
    # scale of L_contact's gradient on the object (1: the paper's; the value and the gradient on the body
    # are unchanged): how far contact moves the object rather than the body
    contact_object_grad: float = 1.0
    # the same for L_collision: how far collision pushes the object rather than the body
    collision_object_grad: float = 1.0
    # L_mask: "composite" = each group's visible alpha in the front render (the paper's); "amodal" = each
    # group rendered alone, its error ignored on the other's mask (recon_mask_amodal)
    mask_mode: str = "composite"
    sdf_every: int = 10
    sdf_resolution: int = 32
    collision_reduction: str = "mean"
    adam_betas: tuple[float, float] = (0.9, 0.999)
    upper_body_prob: float = 0.5
    novel_size: int = 256
    render_backend: str = "auto"
    seed: int = 0
    max_rollbacks: int = 10

    def contact_tau(self, step: int) -> float:
        """Contact threshold τ at ``step``: ``tau`` (paper: 10 cm) when ``tau_start`` is None, else a
        geometric anneal from ``tau_start`` down to ``tau`` over the first ``tau_anneal`` share of the
        steps, then ``tau``.  A far initial object (> 10 cm from the contacting parts) gets no pull
        from the paper's τ; the wide early τ lets the contact term bring it in first."""
        if self.tau_start is None or self.tau_start <= self.tau or self.tau_anneal <= 0:
            return float(self.tau)
        n = max(1.0, self.tau_anneal * max(1, self.steps - 1))
        f = min(1.0, step / n)
        return float(self.tau_start * (self.tau / self.tau_start) ** f)

    def base_lrs(self) -> dict[str, float]:
        return {"object_pose": self.lr_object_pose, "object_depth": self.lr_object_depth,
                "human_pose": self.lr_human_pose, "contact_limbs": self.lr_contact_limbs,
                "gaussians": self.lr_gaussians}

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Targets:
    """Front-view targets at the optimization resolution: image / background (H, W, 3), masks (H, W)
    in {0, 1}, intrinsics K (3, 3); ``novel_background`` (S, S, 3) behind novel views; the
    holistic prompt and the contacting body parts."""

    image: torch.Tensor
    human_mask: torch.Tensor
    object_mask: torch.Tensor
    background: torch.Tensor
    K: torch.Tensor
    novel_background: torch.Tensor
    prompt: str = ""
    contact_parts: list[str] = field(default_factory=list)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


class Timer:
    """Accumulated wall time per phase (seconds)."""

    def __init__(self):
        self.total: dict[str, float] = defaultdict(float)

    def __call__(self, name: str):
        timer = self

        class _Span:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.total[name] += time.perf_counter() - self.t0

        return _Span()


def _all_finite(tensors) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors)


class Optimization:
    """One run of the HOI optimization over a :class:`Scene` (see the module docstring)."""

    def __init__(self, scene: Scene, targets: Targets, config: OptimConfig, guidance: Guidance | None = None,
                 extra_terms: dict[str, ExtraTerm] | None = None, log=None):
        self.scene, self.targets, self.config = scene, targets, config
        n = int(config.novel_size)
        if tuple(targets.novel_background.shape[:2]) != (n, n):  # the backdrop of novel views, (S, S, 3)
            bg = targets.novel_background.permute(2, 0, 1)[None]
            targets.novel_background = torch.nn.functional.interpolate(bg, size=(n, n), mode="bilinear",
                                                                       align_corners=False)[0].permute(1, 2, 0)
        self.guidance = guidance or NoGuidance()
        self.extra_terms = dict(extra_terms or {})
        self.log = log
        scene.freeze({g for g, lr in config.base_lrs().items() if lr == 0})
        groups = scene.groups()
        eps = {"object_depth": config.object_depth_eps}
        self.opt = torch.optim.Adam([{"params": groups[g], "lr": config.base_lrs()[g], "name": g,
                                      **({"eps": eps[g]} if g in eps else {})} for g in GROUPS],
                                    betas=tuple(config.adam_betas))
        self.generator = torch.Generator().manual_seed(int(config.seed))
        self.step_index = 0
        self.lr_scale = 1.0
        self.history: list[dict[str, float]] = []
        self.events: list[dict[str, Any]] = []
        self.timer = Timer()
        self.contact_mask = (scene.human.part_mask(targets.contact_parts) if targets.contact_parts
                             else torch.zeros(len(scene.human), dtype=torch.bool))
        self.object_sdf: RigidSDF | None = None
        if scene.object_vertices is not None and scene.object_faces is not None and config.weights.collision > 0:
            self.object_sdf = RigidSDF.from_mesh(scene.object_vertices, scene.object_faces,
                                                 generator=torch.Generator().manual_seed(int(config.seed)))
        self.human_sdf_builder: DeformingSDF | None = None
        if config.weights.collision > 0:
            rest = scene.body.forward(scene.body_params().detach()).vertices.detach()
            self.human_sdf_builder = DeformingSDF(rest, scene.body.faces, resolution=config.sdf_resolution,
                                                  generator=torch.Generator().manual_seed(int(config.seed) + 1))
        self.human_sdf: VoxelSDF | None = None
        self.human_sdf_step = -1
        self._consecutive_rollbacks = 0
        self._good = self._snapshot()

    # ---- state --------------------------------------------------------------------------
    def _snapshot(self) -> dict[str, Any]:
        return {"state": self.scene.state(), "opt": copy.deepcopy(self.opt.state_dict()), "step": self.step_index,
                "generator": self.generator.get_state(), "human_sdf": self._sdf_state()}

    def _restore(self, snap: dict[str, Any]) -> None:
        self.scene.load_state(snap["state"])
        self.opt.load_state_dict(copy.deepcopy(snap["opt"]))
        self.step_index = snap["step"]
        self._set_sdf_state(snap["human_sdf"])

    def _sdf_state(self):
        if self.human_sdf is None:
            return None
        return {"grid": self.human_sdf.grid.clone(), "lo": self.human_sdf.lo.clone(), "hi": self.human_sdf.hi.clone(),
                "step": self.human_sdf_step}

    def _set_sdf_state(self, st) -> None:
        if st is None:
            self.human_sdf, self.human_sdf_step = None, -1
        else:
            self.human_sdf, self.human_sdf_step = VoxelSDF(st["grid"], st["lo"], st["hi"]), st["step"]

    def checkpoint(self) -> dict[str, Any]:
        """Everything needed to continue bit-exactly from the last completed step."""
        good = self._good
        return {"version": CHECKPOINT_VERSION, "step": good["step"], "state": good["state"], "opt": good["opt"],
                "generator": good["generator"], "human_sdf": good["human_sdf"], "lr_scale": self.lr_scale,
                "history": list(self.history[: good["step"]]), "events": list(self.events),
                "config": self.config.as_dict()}

    def load_checkpoint(self, ck: dict[str, Any]) -> None:
        if ck.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint version {ck.get('version')} (expected {CHECKPOINT_VERSION})")
        self._restore(ck)
        self.generator.set_state(ck["generator"])
        self.lr_scale = float(ck["lr_scale"])
        self.history = list(ck["history"])
        self.events = list(ck["events"])
        self._good = self._snapshot()

    # ---- learning rates -----------------------------------------------------------------
    def learning_rates(self, step: int) -> dict[str, float]:
        n = max(1, self.config.steps - 1)
        f = self.lr_scale * self.config.lr_decay ** (min(step, n) / n)
        return {g: lr * f for g, lr in self.config.base_lrs().items()}

    # ---- losses -------------------------------------------------------------------------
    def _render_front(self, fwd: SceneForward):
        g, groups = fwd.all_gaussians()
        t = self.targets
        return render(g, torch.eye(4), t.K, t.width, t.height, background=t.background, groups=groups, n_groups=2,
                      backend=self.config.render_backend)

    def _render_alone(self, g) -> torch.Tensor:
        """Alpha (H, W) of one group's Gaussians rendered without the other (nothing hides them)."""
        t = self.targets
        return render(g, torch.eye(4), t.K, t.width, t.height, backend=self.config.render_backend).alpha

    def _mask_term(self, fwd: SceneForward, front) -> torch.Tensor:
        t = self.targets
        if self.config.mask_mode == "amodal":
            with self.timer("render"):
                human_alpha, object_alpha = self._render_alone(fwd.human), self._render_alone(fwd.rendered_object())
            with self.timer("losses"):
                return recon_mask_amodal(human_alpha, object_alpha, t.human_mask, t.object_mask)
        with self.timer("losses"):
            return recon_mask(front.group_alpha, t.human_mask, t.object_mask)

    def losses(self, fwd: SceneForward, step: int) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        """Unweighted loss terms (scalars) and diagnostics for one step."""
        w, t, info = self.config.weights, self.targets, {}
        zero = fwd.human.means.sum() * 0.0
        terms: dict[str, torch.Tensor] = {k: zero for k in TERMS}
        if w.rgb > 0 or w.mask > 0:
            with self.timer("render"):
                front = self._render_front(fwd)
            with self.timer("losses"):
                terms["rgb"] = recon_rgb(front.rgb, t.image)
            terms["mask"] = self._mask_term(fwd, front)
        if w.appr > 0 and not isinstance(self.guidance, NoGuidance):
            with self.timer("render"):
                spine = fwd.body.joints[self.scene.body.joint_index("spine")]
                center = torch.cat([fwd.human.means, fwd.object.means]).detach()
                center = 0.5 * (center.min(0).values + center.max(0).values)
                view = sample_view(center, spine, self.config.novel_size, self.generator, self.config.upper_body_prob)
                g, _ = fwd.all_gaussians()
                novel = render(g, view.viewmat, view.K, view.width, view.height, background=t.novel_background,
                               backend=self.config.render_backend)
            with self.timer("guidance"):
                out = self.guidance(novel.rgb, self.generator)
                terms["appr"] = out.loss
                info.update({f"appr_{k}": v for k, v in out.info.items()})
                info["view_kind"] = 1.0 if view.kind == "upper" else 0.0
        with self.timer("losses"):
            if w.contact > 0 and bool(self.contact_mask.any()):
                tau = self.config.contact_tau(step)
                (obj,) = scale_grad(self.config.contact_object_grad, fwd.object.means)
                terms["contact"] = contact_loss(fwd.human.means[self.contact_mask], obj, tau)
                info["tau"] = tau
            if w.collision > 0 and self.human_sdf_builder is not None:
                obj_pts = self.scene.object_points(fwd)
                if self.human_sdf is None or step - self.human_sdf_step >= self.config.sdf_every:
                    with self.timer("sdf"):
                        self.human_sdf = self.human_sdf_builder.build(fwd.body.vertices, *object_box(obj_pts))
                        self.human_sdf_step = step
                obj_pts, R, t_o, s_o = scale_grad(self.config.collision_object_grad, obj_pts, fwd.R, fwd.t, fwd.s)
                if self.object_sdf is not None:
                    coll = collision_loss(fwd.body.vertices, obj_pts, self.object_sdf, R, t_o, s_o, self.human_sdf,
                                          self.config.collision_reduction)
                    terms["collision"] = coll.loss
                    info["human_inside_frac"] = coll.human_inside_fraction
                elif self.human_sdf is not None:
                    depth = torch.relu(-self.human_sdf.query(obj_pts))
                    terms["collision"] = depth.sum() if self.config.collision_reduction == "sum" else depth.mean()
            for name, fn in self.extra_terms.items():
                value = fn(self, fwd, step)
                if isinstance(value, tuple):  # (scalar, {diagnostic name: float}) -> logged columns
                    value, diag = value
                    info.update(diag)
                terms[name] = value
        return terms, info

    def total(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        w = self.config.weights.as_dict()
        return sum(w.get(k, 1.0) * v for k, v in terms.items())

    # ---- stepping -----------------------------------------------------------------------
    def _rollback(self, step: int, reason: str) -> None:
        self._restore(self._good)
        self.lr_scale *= 0.5
        self.events.append({"step": step, "event": "rollback", "reason": reason, "lr_scale": self.lr_scale})
        if self.log is not None:
            self.log.warning("optimize: step %d: %s -> rolled back to step %d, learning rates halved (x%.3g)",
                             step, reason, self._good["step"], self.lr_scale)
        self._consecutive_rollbacks += 1
        if self._consecutive_rollbacks > self.config.max_rollbacks:
            raise StageFailed(f"optimize: {self._consecutive_rollbacks} consecutive non-finite steps (last: {reason}); "
                              "lower the learning rates or check the inputs")

    def step(self) -> dict[str, float]:
        """Run step ``self.step_index``; returns its log row (loss terms weighted-free, total, lrs, time)."""
        i = self.step_index
        t0 = time.perf_counter()
        lrs = self.learning_rates(i)
        for group in self.opt.param_groups:
            group["lr"] = lrs[group["name"]]
        self.opt.zero_grad(set_to_none=True)
        with self.timer("body"):
            fwd = self.scene.forward()
        terms, info = self.losses(fwd, i)
        total = self.total(terms)
        row: dict[str, float] = {"step": float(i), **{k: float(v.detach()) for k, v in terms.items()},
                                 "total": float(total.detach()), **{f"lr_{g}": lr for g, lr in lrs.items()}, **info}
        ok, reason = bool(torch.isfinite(total)), "non-finite loss"
        if ok:
            with self.timer("backward"):
                total.backward()
            params = [p for g in self.opt.param_groups for p in g["params"]]
            ok, reason = _all_finite(p.grad for p in params if p.grad is not None), "non-finite gradient"
            if ok:
                with self.timer("optimizer"):
                    self.opt.step()
                    self.scene.project_constraints()
                ok, reason = _all_finite(params), "non-finite parameters after the step"
        row["rollback"] = 0.0 if ok else 1.0
        row["seconds"] = time.perf_counter() - t0
        if ok:
            self.step_index = i + 1
            self._consecutive_rollbacks = 0
            self._good = self._snapshot()
        else:
            self._rollback(i, reason)
            # the failed step is skipped, not retried (the next one draws new randomness)
            self.step_index = i + 1
            self._good["step"] = self.step_index
            self._good["generator"] = self.generator.get_state()
        self.history.append(row)
        return row

    def run(self, on_step: Callable[[dict[str, float]], None] | None = None,
            on_checkpoint: Callable[[dict[str, Any]], None] | None = None, checkpoint_every: int = 0) -> None:
        """Steps until ``config.steps``.  Ctrl-C restores the last completed step, calls
        ``on_checkpoint`` and re-raises KeyboardInterrupt."""
        try:
            while self.step_index < self.config.steps:
                row = self.step()
                if on_step is not None:
                    on_step(row)
                if checkpoint_every and on_checkpoint is not None and self.step_index % checkpoint_every == 0 \
                        and self.step_index < self.config.steps:
                    on_checkpoint(self.checkpoint())
        except KeyboardInterrupt:
            self._restore(self._good)
            del self.history[self._good["step"]:]
            if on_checkpoint is not None:
                on_checkpoint(self.checkpoint())
            raise

    def phase_seconds(self) -> dict[str, float]:
        return dict(self.timer.total)


def finite_or_nan(x: float) -> float:
    return x if math.isfinite(x) else float("nan")
