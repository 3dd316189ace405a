"""The body-model interface shared by Anny and SMPL-X.

A model exposes its canonical mesh (``faces`` (F, 3), rest vertices for a shape), a rig of J
bones with sparse skinning weights (``skin_weights`` / ``skin_indices`` (V, K)), and a
differentiable :meth:`BodyModel.forward` from :class:`BodyParams` to :class:`BodyOutput`.
Subclasses implement :meth:`_canonical` (the shape- and pose-dependent part in the body frame
with the root joint at the origin); global orientation and translation are applied here.
"""

from __future__ import annotations

from functools import cached_property

import torch

from stages.core.body.params import BodyOutput, BodyParams
from stages.core.body.parts import part_sets
from stages.core.body.skinning import densify, lbs
from stages.core.body.vocabulary import PARTS, normalize_part
from stages.core.rotations import axis_angle_to_matrix

# COCO-17 keypoint names in COCO order.
COCO17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)

# Hand keypoints in COCO-WholeBody order: wrist, then per finger from the base to the tip (thumb: CMC, MCP,
# IP, tip; the others: MCP, PIP, DIP, tip).
HAND21 = ("hand_wrist",) + tuple(f"{f}{i}" for f in ("thumb", "index", "middle", "ring", "pinky") for i in range(1, 5))
FEET6 = ("left_big_toe", "left_small_toe", "left_heel", "right_big_toe", "right_small_toe", "right_heel")
# tehor's keypoint layout: COCO-WholeBody without its 68 face points, in its order (body 0-16, feet
# 17-22, left hand 23-43, right hand 44-64).  Files with COCO-17 only leave rows 17-64 at confidence 0.
WHOLEBODY = COCO17 + FEET6 + tuple(f"left_{n}" for n in HAND21) + tuple(f"right_{n}" for n in HAND21)
BODY_ROWS, FEET_ROWS, HAND_ROWS = slice(0, 17), slice(17, 23), slice(23, 65)  # of WHOLEBODY

# Generic joint names every model maps (subclasses fill ``joint_aliases``).
GENERIC_JOINTS = (
    "pelvis", "spine", "spine1", "spine2", "spine3", "neck", "head",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_index_fingertip", "right_index_fingertip",
)


def rigid(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(3, 3), (3,) -> (4, 4) homogeneous transform."""
    top = torch.cat([R, t[:, None]], 1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=R.dtype, device=R.device)
    return torch.cat([top, bottom], 0)


class BodyModel:
    """Base class.  Attributes set by subclasses:

    name: "anny" | "smplx"; faces (F, 3) int64; bone_names (J); bone_parents (J) (root: -1);
    skin_weights (V, K) float32, skin_indices (V, K) int64; landmark_names (E) with
    landmark_vertices (E,) int64 (surface joints appended after the bones in ``joints``);
    joint_aliases: generic name -> bone or landmark name; coco_regressor (17, V) float32;
    wholebody_joints: WHOLEBODY name (rows 17-64) -> bone or landmark name, for the ones the model has;
    shape_dim: S; default_shape (S,); shape_bounds: (lo, hi) or None;
    rigid_weight_vertices (V,) bool — hands and face, whose weights Gaussians keep unsmoothed;
    sample_face_mask (F,) bool — faces on the visible surface (no mouth/eye cavities).
    """

    name: str
    faces: torch.Tensor
    bone_names: list[str]
    bone_parents: list[int]
    skin_weights: torch.Tensor
    skin_indices: torch.Tensor
    landmark_names: list[str]
    landmark_vertices: torch.Tensor
    joint_aliases: dict[str, str]
    coco_regressor: torch.Tensor
    wholebody_joints: dict[str, str]
    shape_dim: int
    default_shape: torch.Tensor
    shape_bounds: tuple[float, float] | None = None
    rigid_weight_vertices: torch.Tensor
    sample_face_mask: torch.Tensor

    # ---- to implement --------------------------------------------------------------------
    def _canonical(self, pose: torch.Tensor, shape: torch.Tensor, extra: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Return transforms (J, 4, 4) canonical -> body-frame posed (root at origin),
        rest_vertices (V, 3) canonical, skin_vertices (V, 3) (rest + pose correctives, skinned),
        rest_joints (J, 3) canonical bone heads."""
        raise NotImplementedError

    def _part_labels(self) -> torch.Tensor:
        """(V,) int64 index into PARTS."""
        raise NotImplementedError

    # ---- shared ---------------------------------------------------------------------------
    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    @property
    def n_vertices(self) -> int:
        return int(self.skin_weights.shape[0])

    @property
    def joint_names(self) -> list[str]:
        """Names of the rows of ``BodyOutput.joints``: the bones, then the surface landmarks."""
        return list(self.bone_names) + list(self.landmark_names)

    def default_params(self) -> BodyParams:
        """Rest pose (zero pose), average shape, identity orientation, root joint at the origin."""
        return BodyParams(
            model=self.name,
            pose=torch.zeros(self.n_bones, 3),
            shape=self.default_shape.clone(),
            global_orient=torch.zeros(3),
            transl=torch.zeros(3),
            extra=self.default_extra(),
        )

    def default_extra(self) -> dict[str, torch.Tensor]:
        return {}

    def check_params(self, params: BodyParams) -> None:
        """Raise ValueError when ``params`` do not fit this model."""
        if params.model != self.name:
            raise ValueError(f"body parameters are for model {params.model!r}, not {self.name!r}")
        if tuple(params.pose.shape) != (self.n_bones, 3):
            raise ValueError(f"pose has shape {tuple(params.pose.shape)}, expected ({self.n_bones}, 3) for {self.name}")
        if tuple(params.shape.shape) != (self.shape_dim,):
            raise ValueError(f"shape has shape {tuple(params.shape.shape)}, expected ({self.shape_dim},) for {self.name}")

    def rest_vertices(self, shape: torch.Tensor | None = None) -> torch.Tensor:
        """Canonical (rest pose, body frame, root at origin) vertices (V, 3) for ``shape``."""
        p = self.default_params()
        if shape is not None:
            p.shape = shape
        return self._canonical(p.pose, p.shape, p.extra)["rest_vertices"]

    def forward(self, params: BodyParams, vertices: bool = True) -> BodyOutput:
        """Pose the body (differentiable w.r.t. every tensor of ``params``).

        ``vertices=False``: skin only the vertices the joints' landmarks and COCO-17 keypoints need
        (for keypoint-only fitting); ``out.vertices`` is then None.
        """
        c = self._canonical(params.pose, params.shape, params.extra)
        G = rigid(axis_angle_to_matrix(params.global_orient), params.transl)
        T = G @ c["transforms"]
        heads = (T[:, :3, :3] @ c["rest_joints"][:, :, None]).squeeze(-1) + T[:, :3, 3]
        if vertices:
            verts = lbs(c["skin_vertices"], self.dense_skin_weights, T)
            landmarks, coco = verts[self.landmark_vertices], self.coco_regressor @ verts
        else:
            ids, weights = self._keypoint_support
            sub = lbs(c["skin_vertices"][ids], self.dense_skin_weights[ids], T)
            verts, landmarks, coco = None, sub[: len(self.landmark_vertices)], weights @ sub
        joints = torch.cat([heads, landmarks], 0)
        return BodyOutput(vertices=verts, joints=joints, bone_transforms=T, rest_vertices=c["rest_vertices"], coco17=coco)

    @cached_property
    def _keypoint_support(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertex ids (landmarks first, then the COCO regressor's non-zero columns) and the regressor on them."""
        support = torch.nonzero(self.coco_regressor.abs().sum(0) > 0).flatten()
        ids = torch.cat([self.landmark_vertices, support])
        weights = torch.cat([torch.zeros(17, len(self.landmark_vertices)), self.coco_regressor[:, support]], 1)
        return ids, weights

    __call__ = forward

    @cached_property
    def dense_skin_weights(self) -> torch.Tensor:
        """(V, J) dense skinning weights (for the matmul LBS fast path)."""
        return densify(self.skin_weights, self.skin_indices, self.n_bones)

    def joint_index(self, name: str) -> int:
        """Row of ``BodyOutput.joints`` for a generic name ("left_wrist") or a model bone name."""
        target = self.joint_aliases.get(name, name)
        names = self.joint_names
        if target not in names:
            raise KeyError(f"{self.name} has no joint {name!r}; generic names: {', '.join(GENERIC_JOINTS)}")
        return names.index(target)

    def keypoints_coco17(self, out: BodyOutput) -> torch.Tensor:
        """COCO-17 keypoints (17, 3) in world space, regressed from the posed vertices."""
        return out.coco17 if out.coco17 is not None else self.coco_regressor @ out.vertices

    @cached_property
    def _wholebody_rows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows of ``joints`` for WHOLEBODY[17:] (48,) int64, 0 where undefined; defined (65,) bool)."""
        names = self.joint_names
        extra = [self.wholebody_joints.get(n) for n in WHOLEBODY[len(COCO17):]]
        rows = torch.tensor([names.index(j) if j is not None else 0 for j in extra], dtype=torch.int64)
        defined = torch.tensor([True] * len(COCO17) + [j is not None for j in extra])
        return rows, defined

    @property
    def keypoints_defined(self) -> torch.Tensor:
        """(65,) bool: the WHOLEBODY keypoints this model places (COCO-17 always)."""
        return self._wholebody_rows[1]

    def keypoints(self, out: BodyOutput) -> torch.Tensor:
        """WHOLEBODY keypoints (65, 3) in world space: COCO-17 regressed from the vertices, then feet and
        hands from bone heads (finger joints) and surface landmarks (tips, toes, heels); rows the model
        does not place (``keypoints_defined`` False) are zeros."""
        rows, defined = self._wholebody_rows
        extra = out.joints[rows] * defined[len(COCO17):, None].to(out.joints.dtype)
        return torch.cat([self.keypoints_coco17(out), extra], 0)

    @cached_property
    def vertex_parts(self) -> torch.Tensor:
        """(V,) int64 index into ``vocabulary.PARTS`` (every vertex has one part)."""
        return self._part_labels()

    @cached_property
    def _part_sets(self) -> dict[str, torch.Tensor]:
        return part_sets(self.vertex_parts)

    def part_vertices(self, part: str) -> torch.Tensor:
        """LongTensor of vertex ids of a vocabulary part; free text is normalized ("L palm" -> left hand),
        a sided part without side ("hand") gives both sides."""
        names = [part] if part in PARTS else normalize_part(part)
        if not names:
            return torch.zeros(0, dtype=torch.int64)
        ids = [self._part_sets[n] for n in names]
        return torch.unique(torch.cat(ids))

    def limb_bones(self, parts: list[str]) -> list[int]:
        """Bone ids (ascending) of the limbs that carry ``parts``: the ancestors of the bones dominating the
        parts' vertices, less those bones themselves, the bones below them and the trunk (the bones of the head's
        vertices and their ancestors).  A hand gives its arm from the clavicle to the elbow, not the wrist or the fingers
        (turning those re-shapes the hand around the object); a foot its leg; a thigh its hip bone; parts
        the trunk carries (the hips, a shoulder) none."""
        dominant = self.skin_indices.gather(1, self.skin_weights.argmax(1, keepdim=True))[:, 0]

        def with_ancestors(bones: set[int]) -> set[int]:
            out: set[int] = set()
            for b in bones:
                while b >= 0 and b not in out:
                    out.add(b)
                    b = self.bone_parents[b]
            return out

        own = {b for p in parts for b in torch.unique(dominant[self.part_vertices(p)]).tolist()}
        trunk = with_ancestors(set(torch.unique(dominant[self.part_vertices("head")]).tolist()))
        # the carriers are the ancestors of the parts' top bones (those with no part bone above them); a bone
        # below a part bone (a toe joint without vertices of its own) is inside the part and carries nothing
        tops = {b for b in own if not with_ancestors({self.bone_parents[b]}) & own}
        return sorted(with_ancestors({self.bone_parents[b] for b in tops}) - trunk)

    def parts_mask(self, parts: list[str]) -> torch.Tensor:
        """(V,) bool: vertices in any of ``parts``."""
        mask = torch.zeros(self.n_vertices, dtype=torch.bool)
        for p in parts:
            mask[self.part_vertices(p)] = True
        return mask
