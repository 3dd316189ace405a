"""Anny (NAVER, Apache-2.0 code, CC0 MakeHuman assets) as a :class:`BodyModel`.

The Anny model (default rig and topology, 104 bones, 13718 vertices, triangles) is built once per
process through ``anny.Anny(...)`` (its data cache lives in $ANNY_CACHE_DIR) and used in float32.
Anny works in a Z-up frame facing -Y; we convert to the body frame (x = left, y = down, facing
-z) with ``ANNY_TO_BODY`` and centre the root joint at the origin.  Pose deltas are passed to
Anny's forward kinematics in its "local-ref" parameterization (rotation about each bone's head
in world-aligned axes), after rotating the axis-angle vectors into Anny's axes.
"""

from __future__ import annotations

import re

import torch

from stages.core.body.model import COCO17, BodyModel, rigid
from stages.core.body.parts import TORSO, PartRig, segment_parts
from stages.core.rotations import axis_angle_to_matrix

# body = ANNY_TO_BODY @ anny  (x' = x, y' = -z, z' = y): proper rotation.
ANNY_TO_BODY = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")

# The average adult in Anny's own calibration (anny/data/shape_calibration/{boys,girls}.pth), the body
# every fit starts from and is pulled back to.  Anny's age is not linear in years: 0.415 = 11, 0.67 = 16,
# 0.77 = 18, 0.83 = 64 years, so the middle value 0.5 is a 13-year-old; 0.8 is about 41.  Height: the mean
# of the calibrated height distributions at their last (adult) anchor, 0.391 (boys) and 0.347 (girls).
# Gender, muscle, weight and proportions stay at the middle of their range.  This body is 1.69 m tall;
# all-0.5 (the default until session 11) is 1.63 m with a 13-year-old's proportions (docs/departures.md).
ADULT_SHAPE = (0.5, 0.8, 0.5, 0.5, 0.37, 0.5)

JOINT_ALIASES = {
    "pelvis": "root", "spine": "spine03", "spine1": "spine04", "spine2": "spine03", "spine3": "spine01",
    "neck": "neck01", "head": "head",
    **{f"{s}_{j}": f"{b}.{S}" for s, S in (("left", "L"), ("right", "R"))
       for j, b in (("hip", "upperleg01"), ("knee", "lowerleg01"), ("ankle", "foot"), ("shoulder", "upperarm01"),
                    ("elbow", "lowerarm01"), ("wrist", "wrist"), ("collar", "clavicle"))},
}

_BONE_BASES = [
    (r"^(root|pelvis\.[LR]|spine05)$", "hips"),
    (r"^spine0[1-4]$", TORSO),
    (r"^(clavicle|shoulder01)\.", "shoulder"),
    (r"^upperarm0", "upper arm"),
    (r"^(lowerarm0|wrist\.)", "forearm"),
    (r"^(finger|metacarpal)", "hand"),
    (r"^upperleg0", "thigh"),
    (r"^lowerleg0", "lower leg"),
    (r"^(foot|toe)", "foot"),
    (r"^(neck0|head$|eye\.)", "neck"),  # head-bone vertices outside the head segmentation: neck
]

_HEAD_SEGMENTS = ["head", "eye_cavity.R", "eye_cavity.L", "mouth_cavity", "eye_front.L", "eye_back.L",
                  "eye_front.R", "eye_back.R", "tongue"]
_HIDDEN_SEGMENTS = ["eye_cavity.R", "eye_cavity.L", "mouth_cavity", "eye_back.L", "eye_back.R", "tongue"]


def bone_base(name: str) -> tuple[str, str]:
    """(base part, side) of an Anny bone, e.g. 'lowerarm02.L' -> ('forearm', 'left')."""
    side = "left" if name.endswith(".L") else "right" if name.endswith(".R") else ""
    for pattern, base in _BONE_BASES:
        if re.search(pattern, name):
            return base, side
    raise KeyError(name)


class AnnyBody(BodyModel):
    name = "anny"
    shape_dim = len(PHENOTYPES)
    shape_bounds = (0.0, 1.0)

    def __init__(self):
        try:
            import anny
            from anny.face_segmentation import get_face_segmentation_mask
        except ImportError as e:  # anny is a core dependency; say so clearly if it is broken
            from stages.base import BackendUnavailable

            raise BackendUnavailable(f"the Anny body model cannot be imported ({e})", hint="pip install anny==0.6.2")
        m = anny.Anny(skinning_method="lbs").to(torch.float32)
        m.requires_grad_(False)
        if list(m.phenotype_labels) != list(PHENOTYPES):
            raise RuntimeError(f"unexpected Anny phenotypes {m.phenotype_labels}")
        self._anny = m
        self.faces = m.faces.to(torch.int64)
        self.bone_names = list(m.bone_labels)
        self.bone_parents = [int(p) for p in m.bone_parents]
        self.skin_weights = m.vertex_bone_weights.float().contiguous()
        self.skin_indices = m.vertex_bone_indices.long().contiguous()
        self.default_shape = torch.tensor(ADULT_SHAPE)
        self._C = ANNY_TO_BODY.clone()
        self._C4 = rigid(self._C, torch.zeros(3))
        self.joint_aliases = dict(JOINT_ALIASES)

        regressor = anny.KeypointsRegressor.coco(m)
        rows = [regressor.labels.index(k) for k in COCO17]
        # Anny's COCO regressor spreads some keypoints (ears) over thousands of vertices; its 64 largest
        # weights per keypoint (renormalized) place every keypoint within 0.2 mm of the full regression
        # and let keypoint-only fitting skin ~1k vertices instead of 13718.
        full = regressor.regression_weights[rows].float()
        w, idx = full.topk(64, dim=1)
        self.coco_regressor = torch.zeros_like(full).scatter_(1, idx, w / w.sum(1, keepdim=True)).contiguous()

        seg = {lab: get_face_segmentation_mask(m, [lab]) for lab in _HEAD_SEGMENTS + ["hand.L", "hand.R", "foot.L", "foot.R"]}
        self._segment_vertices = {
            "head": self._face_vertices(torch.stack([seg[s] for s in _HEAD_SEGMENTS]).any(0)),
            "left hand": self._face_vertices(seg["hand.L"]),
            "right hand": self._face_vertices(seg["hand.R"]),
            "left foot": self._face_vertices(seg["foot.L"]),
            "right foot": self._face_vertices(seg["foot.R"]),
        }
        self.sample_face_mask = ~torch.stack([seg[s] for s in _HIDDEN_SEGMENTS]).any(0)
        self.rigid_weight_vertices = (self._segment_vertices["head"] | self._segment_vertices["left hand"]
                                      | self._segment_vertices["right hand"])

        c = self._canonical(torch.zeros(self.n_bones, 3), self.default_shape, {})
        self._rest_default = c
        dominant = self.skin_indices.gather(1, self.skin_weights.argmax(1, keepdim=True))[:, 0]
        self._dominant_bone = dominant
        self.landmark_names, ids = [], []
        rest_v, rest_j = c["rest_vertices"], c["rest_joints"]
        for side, S in (("left", "L"), ("right", "R")):
            # tips: the vertex of the distal bone farthest from its head (fingers, big / small toe)
            tips = [(f"{side}_{f}_fingertip", f"finger{i}-3.{S}")
                    for i, f in enumerate(("thumb", "index", "middle", "ring", "pinky"), 1)]
            for name, bone in tips + [(f"{side}_big_toe", f"toe1-2.{S}"), (f"{side}_small_toe", f"toe5-3.{S}")]:
                b = self.bone_names.index(bone)
                cand = torch.nonzero(dominant == b).flatten()
                self.landmark_names.append(name)
                ids.append(int(cand[(rest_v[cand] - rest_j[b]).norm(dim=1).argmax()]))
            # heel: the foot bone's vertex furthest back and down (body frame: y down, the person faces -z)
            cand = torch.nonzero(dominant == self.bone_names.index(f"foot.{S}")).flatten()
            self.landmark_names.append(f"{side}_heel")
            ids.append(int(cand[(rest_v[cand, 1] + rest_v[cand, 2]).argmax()]))
        self.landmark_vertices = torch.tensor(ids, dtype=torch.int64)
        for name in self.landmark_names:
            self.joint_aliases.setdefault(name, name)
        self.wholebody_joints = {}
        for side, S in (("left", "L"), ("right", "R")):
            self.wholebody_joints.update({f"{side}_big_toe": f"{side}_big_toe", f"{side}_small_toe": f"{side}_small_toe",
                                          f"{side}_heel": f"{side}_heel", f"{side}_hand_wrist": f"wrist.{S}"})
            for i, f in enumerate(("thumb", "index", "middle", "ring", "pinky"), 1):
                for k in (1, 2, 3):
                    self.wholebody_joints[f"{side}_{f}{k}"] = f"finger{i}-{k}.{S}"
                self.wholebody_joints[f"{side}_{f}4"] = f"{side}_{f}_fingertip"

    def _face_vertices(self, face_mask: torch.Tensor) -> torch.Tensor:
        mask = torch.zeros(int(self._anny.template_vertices.shape[0]), dtype=torch.bool)
        mask[self.faces[face_mask].flatten()] = True
        return mask

    def _canonical(self, pose, shape, extra):
        m = self._anny
        dtype = torch.float32
        empty = torch.zeros(1, 0, dtype=dtype)
        rest = None
        constant = not (shape.requires_grad and torch.is_grad_enabled())
        cached = getattr(self, "_rest_cache", None)
        if constant and cached is not None and torch.equal(cached[0], shape.detach().to(dtype)):
            rest = cached[1]  # same constant shape as last call: reuse the (costly) rest model
        if rest is None:
            coeffs = m._get_phenotype_blendshape_coefficients(shape.to(dtype)[None], empty, empty)
            rest = m.get_rest_model(coeffs)
            if constant:
                self._rest_cache = (shape.detach().to(dtype).clone(), {k: v.detach() for k, v in rest.items()})
        C = self._C
        rot = axis_angle_to_matrix(pose[1:] @ C)  # body-frame axis-angle -> Anny axes: r_anny = C^T r
        J = self.n_bones
        deltas = torch.zeros(1, J, 4, 4, dtype=dtype)
        deltas[0, 0] = torch.eye(4)
        deltas[0, 1:, :3, :3] = rot
        deltas[0, 1:, 3, 3] = 1.0
        T_anny, _ = m.get_bone_transforms(deltas, rest["rest_bone_poses"])
        h0 = rest["rest_bone_heads"][0, 0]
        A = rigid(C.T, h0)  # canonical -> Anny rest
        transforms = self._C4 @ T_anny[0] @ A
        rest_vertices = (rest["rest_vertices"][0] - h0) @ C.T
        rest_joints = (rest["rest_bone_heads"][0] - h0) @ C.T
        return {"transforms": transforms, "rest_vertices": rest_vertices, "skin_vertices": rest_vertices,
                "rest_joints": rest_joints}

    def anny_forward_reference(self, pose: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
        """Posed vertices (V, 3) in the body frame through Anny's own forward (test reference)."""
        m = self._anny
        C = self._C
        rot = axis_angle_to_matrix(pose[1:] @ C)
        deltas = torch.eye(4).repeat(1, self.n_bones, 1, 1)
        deltas[0, 1:, :3, :3] = rot
        out = m(pose_parameters=deltas, phenotype_kwargs=shape[None].float())
        return out["vertices"][0] @ C.T

    def _part_labels(self) -> torch.Tensor:
        rest = self._rest_default
        bases = [bone_base(self.bone_names[int(b)]) for b in self._dominant_bone]
        j = rest["rest_joints"]
        ix = self.joint_index
        sides = ("left", "right")
        rig = PartRig(
            rest_vertices=rest["rest_vertices"],
            bone_base=[b for b, _ in bases],
            bone_side=[s for _, s in bases],
            overrides={p: self._segment_vertices[p] for p in ("head", "left hand", "right hand", "left foot", "right foot")},
            shoulder_joints={s: j[ix(f"{s}_shoulder")] for s in sides},
            knee_joints={s: j[ix(f"{s}_knee")] for s in sides},
            hip_joints={s: j[ix(f"{s}_hip")] for s in sides},
            spine_joints=j[[self.bone_names.index(f"spine0{i}") for i in range(1, 5)]],
        )
        return segment_parts(rig)
