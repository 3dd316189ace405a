"""The optimized state: body parameters, human and object Gaussian attributes, object pose.

Parameter groups (Adam, each with its own learning rate):

* ``object_pose``: 6D rotation, translation (its z held: ``ObjectPose.base_t``) and log-scale of the object
  (stages/optimize/pose.py).
* ``object_depth``: the object's log depth-scale (``ObjectPose.log_depth``), the one channel the image
  cannot see: only the 3D terms (contact, collision, relation prior) move it, at its own rate.
* ``human_pose``: body pose θ (per-bone axis-angle), global orientation, translation, shape β
  (Anny phenotypes, clamped to the model's bounds after each step).
* ``contact_limbs``: the rows of θ of the limbs that carry the caption's contact parts (``BodyModel.limb_bones``:
  a hand's arm from the clavicle to the elbow, a foot's leg), split off ``human_pose`` so L_contact
  can move them at their own rate; empty without contact parts.  :meth:`Scene.body_params` merges them back.
* ``gaussians``: human (canonical offsets, rotations, log-scales, opacity logits, colours) and
  object (canonical means, rotations, log-scales, opacity logits, colours) attributes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from stages.core.body.human_gaussians import HumanGaussians
from stages.core.body.model import BodyModel
from stages.core.body.params import BodyOutput, BodyParams
from stages.core.gaussians import Gaussians, similarity_transform
from stages.optimize.pose import ObjectPose, depth_gate, pose_points

GROUPS = ("object_pose", "object_depth", "human_pose", "contact_limbs", "gaussians")
HUMAN_ATTRS = ("offsets", "quats", "log_scales", "opacity_logits", "rgb")
OBJECT_ATTRS = ("means", "quats", "log_scales", "opacity_logits", "rgb")


@dataclass
class SceneForward:
    """One evaluation: body output, posed human / object Gaussians and object pose (R, t, s).

    ``image_object``: the object Gaussians the renders use, posed with ``log_depth`` detached (same
    values as ``object``).  The image is invariant to ``log_depth`` up to the renderer's filters, and
    Adam would blow those tiny gradients up to full-size steps along the viewing rays; so only the
    3D terms (contact, collision, the relation prior) move the object's depth through it."""

    body: BodyOutput
    human: Gaussians
    object: Gaussians
    R: torch.Tensor
    t: torch.Tensor
    s: torch.Tensor
    log_depth: torch.Tensor | None = None  # () the pose's depth-scale leaf (t and s include it)
    image_object: Gaussians | None = None

    def rendered_object(self) -> Gaussians:
        """The object Gaussians the renders use: ``image_object`` when set, else ``object``."""
        return self.object if self.image_object is None else self.image_object

    def all_gaussians(self) -> tuple[Gaussians, torch.Tensor]:
        """Human then object Gaussians (:meth:`rendered_object`), and their group ids (N,)
        (0 = human, 1 = object)."""
        obj = self.rendered_object()
        groups = torch.cat([torch.zeros(len(self.human), dtype=torch.long),
                            torch.ones(len(obj), dtype=torch.long)]).to(self.human.device)
        return Gaussians.cat([self.human, obj]), groups


class Scene:
    """Leaf tensors for everything the optimizer changes, and the function from them to world Gaussians."""

    def __init__(self, body: BodyModel, params: BodyParams, human: HumanGaussians, object_canonical: Gaussians,
                 R, t, s, object_vertices: torch.Tensor | None = None, object_faces: torch.Tensor | None = None,
                 limb_bones: list[int] | None = None):
        self.body = body
        self.params = params.clone().requires_grad_(True)
        # (L,) bone ids whose pose rows live in ``limb_pose`` (L, 3) (group contact_limbs); their rows of
        # ``params.pose`` are unused (no gradient reaches them)
        self.limb_bones = torch.as_tensor(sorted(limb_bones or []), dtype=torch.long)
        self.limb_pose = self.params.pose.detach()[self.limb_bones].clone().requires_grad_(True)
        self.human = human
        for k in HUMAN_ATTRS:
            setattr(human, k, getattr(human, k).detach().clone().float().requires_grad_(True))
        self.object = object_canonical.map(lambda x: x.detach().clone().float())
        for k in OBJECT_ATTRS:
            setattr(self.object, k, getattr(self.object, k).requires_grad_(True))
        self.pose = ObjectPose(R, t, s).requires_grad_(True)
        self.object_vertices = object_vertices  # canonical mesh (V, 3) for collision, or None
        self.object_faces = object_faces
        self.frozen: set[str] = set()
        self._cache: dict[str, object] = {}

    def freeze(self, groups: set[str]) -> None:
        """Stop gradients for ``groups`` (learning rate 0); frozen human parts are evaluated once and cached."""
        self.frozen = set(groups)
        for g, tensors in self.groups().items():
            for t in tensors:
                t.requires_grad_(g not in self.frozen)
        self._cache.clear()

    # ---- parameters -------------------------------------------------------------------
    def groups(self) -> dict[str, list[torch.Tensor]]:
        p = self.params
        return {
            "object_pose": [self.pose.rot6d, self.pose.t, self.pose.log_s],
            "object_depth": [self.pose.log_depth],
            "human_pose": [p.pose, p.global_orient, p.transl, p.shape],
            "contact_limbs": [self.limb_pose],
            "gaussians": [getattr(self.human, k) for k in HUMAN_ATTRS] + [getattr(self.object, k) for k in OBJECT_ATTRS],
        }

    def named_tensors(self) -> dict[str, torch.Tensor]:
        """Every leaf by a stable name (checkpoints, snapshots)."""
        out = {f"pose.{k}": v for k, v in self.pose.tensors().items()}
        out.update({f"body.{k}": v for k, v in self.params.tensors().items()})
        out["body.limb_pose"] = self.limb_pose
        out.update({f"human.{k}": getattr(self.human, k) for k in HUMAN_ATTRS})
        out.update({f"object.{k}": getattr(self.object, k) for k in OBJECT_ATTRS})
        return out

    def state(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().clone() for k, v in self.named_tensors().items()}

    @torch.no_grad()
    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        """Copy values into the leaves in place (keeps the optimizer's references valid)."""
        for k, v in self.named_tensors().items():
            if k not in state or tuple(state[k].shape) != tuple(v.shape):
                raise KeyError(k)
            v.copy_(state[k])
        self._cache.clear()

    @torch.no_grad()
    def project_constraints(self) -> None:
        """Keep parameters valid after a step: shape within the model's bounds, |log_depth| bounded."""
        self.pose.clamp_()
        bounds = getattr(self.body, "shape_bounds", None)
        if bounds is not None:
            self.params.shape.clamp_(bounds[0], bounds[1])

    # ---- evaluation -------------------------------------------------------------------
    def body_params(self) -> BodyParams:
        """The body parameters the scene poses: ``params`` with the limb rows from ``limb_pose``
        (differentiable w.r.t. both; ``params`` itself when there are no limb bones)."""
        if len(self.limb_bones) == 0:
            return self.params
        p = self.params
        pose = p.pose.index_put((self.limb_bones,), self.limb_pose)
        return BodyParams(p.model, pose, p.shape, p.global_orient, p.transl, extra=p.extra)

    def _body_frozen(self) -> bool:
        return "human_pose" in self.frozen and ("contact_limbs" in self.frozen or len(self.limb_bones) == 0)

    def forward(self) -> SceneForward:
        params = self.body_params()
        if self._body_frozen():
            if "body" not in self._cache:
                with torch.no_grad():
                    self._cache["body"] = self.body.forward(params)
            out = self._cache["body"]
        else:
            out = self.body.forward(params)
        if self._body_frozen() and "gaussians" in self.frozen:
            if "human" not in self._cache:
                with torch.no_grad():
                    self._cache["human"] = self.human.posed(params, out)
            human = self._cache["human"]
        else:
            human = self.human.posed(params, out)
        R, t, s = self.pose.R(), self.pose.world_t(), self.pose.s()
        k = self.pose.log_depth.detach().exp()
        image_object = similarity_transform(self.object, R, self.pose.base_t() * k, self.pose.log_s.exp() * k)
        gate = depth_gate(self.pose.log_depth)  # the same Gaussians, scaled about the camera by 1 with log_depth live
        obj = replace(image_object, means=image_object.means * gate, log_scales=image_object.log_scales + torch.log(gate))
        return SceneForward(out, human, obj, R, t, s, self.pose.log_depth, image_object)

    def object_points(self, fwd: SceneForward) -> torch.Tensor:
        """World object points (Q, 3) for collision: posed mesh vertices, else Gaussian centres."""
        if self.object_vertices is not None:
            return pose_points(self.object_vertices, fwd.R, fwd.t, fwd.s)
        return fwd.object.means
