"""SMPL-X as a :class:`BodyModel`, from the user's own model files (never bundled or downloaded).

Needs the ``smplx`` package (imported lazily, only for loading the model file and its vertex-id
tables) and a folder holding ``SMPLX_NEUTRAL.npz`` (or ``.pkl``, or the same under ``smplx/``).
The forward pass is implemented here in torch (shape + expression blend shapes, pose correctives,
rigid chain, LBS), in the body frame: SMPL-X is Y-up facing +Z, so body = diag(1, -1, -1) @ smplx
with the pelvis joint at the origin.  Pose rows are SMPL-X's 55 joints (row 0 unused).
"""

from __future__ import annotations

from pathlib import Path

import torch

from stages.base import BackendUnavailable
from stages.core.body.model import COCO17, BodyModel, rigid
from stages.core.body.params import BodyParams
from stages.core.body.parts import TORSO, PartRig, segment_parts
from stages.core.body.skinning import sparsify
from stages.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

SMPLX_TO_BODY = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
SMPLX_HINT = ("register at https://smpl-x.is.tue.mpg.de, download the SMPL-X model files and pass "
              "--smplx-dir FOLDER (holding SMPLX_NEUTRAL.npz); `pip install smplx` for the loader")

_BASES = {
    "pelvis": ("hips", ""), "spine1": (TORSO, ""), "spine2": (TORSO, ""), "spine3": (TORSO, ""), "neck": ("neck", ""),
    "head": ("head", ""), "jaw": ("head", ""), "left_eye_smplhf": ("head", ""), "right_eye_smplhf": ("head", ""),
}
for _s in ("left", "right"):
    _BASES.update({f"{_s}_hip": ("thigh", _s), f"{_s}_knee": ("lower leg", _s), f"{_s}_ankle": ("foot", _s),
                   f"{_s}_foot": ("foot", _s), f"{_s}_collar": ("shoulder", _s), f"{_s}_shoulder": ("upper arm", _s),
                   f"{_s}_elbow": ("forearm", _s), f"{_s}_wrist": ("hand", _s)})


def find_smplx_file(smplx_dir: Path | str | None, gender: str = "neutral") -> Path:
    """The model file under ``smplx_dir``; BackendUnavailable (exit 3) naming what is missing."""
    if smplx_dir is None:
        raise BackendUnavailable("the SMPL-X body model needs --smplx-dir (no model files are bundled)", hint=SMPLX_HINT)
    root = Path(smplx_dir)
    if root.is_file():
        return root
    if not root.is_dir():
        raise BackendUnavailable(f"--smplx-dir {root}: no such folder", hint=SMPLX_HINT)
    stem = f"SMPLX_{gender.upper()}"
    for cand in (root / f"{stem}.npz", root / f"{stem}.pkl", root / "smplx" / f"{stem}.npz", root / "smplx" / f"{stem}.pkl"):
        if cand.is_file():
            return cand
    raise BackendUnavailable(f"--smplx-dir {root}: no {stem}.npz or {stem}.pkl found (also looked in {root / 'smplx'})",
                             hint=SMPLX_HINT)


class SmplxBody(BodyModel):
    name = "smplx"
    shape_bounds = None

    def __init__(self, smplx_dir: Path | str | None, gender: str = "neutral", num_betas: int = 10, num_expression: int = 10):
        path = find_smplx_file(smplx_dir, gender)
        try:
            import smplx
            from smplx.joint_names import JOINT_NAMES
            from smplx.vertex_ids import vertex_ids
        except ImportError as e:
            raise BackendUnavailable(f"the SMPL-X body model needs the smplx package ({e})", hint="pip install smplx")
        try:
            m = smplx.SMPLX(str(path), gender=gender, ext=path.suffix[1:], use_pca=False, flat_hand_mean=True,
                            num_betas=num_betas, num_expression_coeffs=num_expression, use_face_contour=False)
        except Exception as e:  # corrupt or foreign file: a clear one-liner, not a traceback
            raise BackendUnavailable(f"{path}: cannot load as an SMPL-X model ({type(e).__name__}: {e})", hint=SMPLX_HINT)
        self._path = path
        self.v_template = m.v_template.detach().float()
        self.shapedirs = m.shapedirs.detach().float()  # (V, 3, B)
        self.expr_dirs = m.expr_dirs.detach().float()  # (V, 3, E)
        self.posedirs = m.posedirs.detach().float()  # (P, V * 3)
        self.J_regressor = m.J_regressor.detach().float()  # (55, V)
        self.faces = torch.as_tensor(m.faces.astype("int64"))
        n = int(self.J_regressor.shape[0])
        self.bone_parents = [int(p) for p in m.parents.tolist()]
        self.bone_parents[0] = -1
        self.bone_names = list(JOINT_NAMES[:n])
        dense = m.lbs_weights.detach().float()
        k = int((dense > 0).sum(1).max())
        self.skin_weights, self.skin_indices = sparsify(dense, k)
        self.shape_dim = int(self.shapedirs.shape[-1])
        self.default_shape = torch.zeros(self.shape_dim)
        self.n_expression = int(self.expr_dirs.shape[-1])
        self._C = SMPLX_TO_BODY.clone()
        self._C4 = rigid(self._C, torch.zeros(3))

        ids = vertex_ids["smplx"]
        V = self.v_template.shape[0]
        # surface landmarks: fingertips, big / small toes, heels (smplx's vertex ids, as its own joint set uses)
        tips = {f"{side}_{f}_fingertip": f"{side[0]}{f}" for side in ("left", "right")
                for f in ("thumb", "index", "middle", "ring", "pinky")}
        feet = {f"{side}_{k}": f"{side[0].upper()}{v}" for side in ("left", "right")
                for k, v in (("big_toe", "BigToe"), ("small_toe", "SmallToe"), ("heel", "Heel"))}
        self.landmark_names = list(tips) + list(feet)
        self.landmark_vertices = torch.tensor([ids[v] for v in list(tips.values()) + list(feet.values())], dtype=torch.int64)
        self.wholebody_joints = {k: k for k in feet}
        for side in ("left", "right"):
            self.wholebody_joints[f"{side}_hand_wrist"] = f"{side}_wrist"
            for f in ("thumb", "index", "middle", "ring", "pinky"):
                for k in (1, 2, 3):
                    self.wholebody_joints[f"{side}_{f}{k}"] = f"{side}_{f}{k}"
                self.wholebody_joints[f"{side}_{f}4"] = f"{side}_{f}_fingertip"
        self.joint_aliases = {"spine": "spine2", "left_collar": "left_collar", "right_collar": "right_collar"}
        reg = torch.zeros(len(COCO17), V)
        face_ids = {"nose": "nose", "left_eye": "leye", "right_eye": "reye", "left_ear": "lear", "right_ear": "rear"}
        for i, name in enumerate(COCO17):
            if name in face_ids:
                reg[i, ids[face_ids[name]]] = 1.0
            else:
                reg[i] = self.J_regressor[self.bone_names.index(name)]
        self.coco_regressor = reg
        dominant = dense.argmax(1)
        self._dominant = dominant
        base = [_BASES.get(self.bone_names[int(b)], ("hand", "left" if "left" in self.bone_names[int(b)] else "right"))
                for b in dominant]
        self._bases = base
        head_or_hand = torch.tensor([b in ("head", "hand") for b, _ in base])
        self.rigid_weight_vertices = head_or_hand
        self.sample_face_mask = torch.ones(self.faces.shape[0], dtype=torch.bool)

    def default_extra(self):
        return {"expression": torch.zeros(self.n_expression)}

    def _shaped(self, shape, extra):
        expr = extra.get("expression", torch.zeros(self.n_expression))
        v = self.v_template + torch.einsum("vcb,b->vc", self.shapedirs, shape) + torch.einsum("vce,e->vc", self.expr_dirs, expr)
        return v, self.J_regressor @ v

    def _canonical(self, pose, shape, extra):
        C = self._C
        v_shaped, J = self._shaped(shape, extra)
        n = self.n_bones
        full = torch.cat([torch.zeros(1, 3, dtype=pose.dtype), pose[1:] @ C], 0)  # C symmetric: r_smplx = C r
        R = axis_angle_to_matrix(full)  # (55, 3, 3)
        eye = torch.eye(3)
        feat = (R[1:] - eye).reshape(-1)
        v_posed = v_shaped + (feat @ self.posedirs).reshape(-1, 3)
        # rigid chain: G_j = G_parent [R_j | J_j - J_parent]; transforms A_j = G_j [I | -J_j]
        G = [None] * n
        for j in range(n):
            p = self.bone_parents[j]
            local = rigid(R[j], J[j] - (J[p] if p >= 0 else torch.zeros(3)))
            G[j] = local if p < 0 else G[p] @ local
        G = torch.stack(G)
        A = G.clone()
        A[:, :3, 3] = G[:, :3, 3] - (G[:, :3, :3] @ J[:, :, None]).squeeze(-1)
        j0 = J[0]
        back = rigid(C.T, j0)  # canonical -> SMPL-X rest
        recentre = rigid(torch.eye(3), -j0)  # posed SMPL-X keeps the pelvis at J0; the body frame has it at the origin
        transforms = self._C4 @ recentre @ A @ back
        return {"transforms": transforms, "rest_vertices": (v_shaped - j0) @ C.T,
                "skin_vertices": (v_posed - j0) @ C.T, "rest_joints": (J - j0) @ C.T}

    def native_to_canonical(self, points: torch.Tensor, shape: torch.Tensor | None = None) -> torch.Tensor:
        """(P, 3) points in SMPL-X's own rest frame (Y-up, pelvis not at the origin) -> body frame."""
        shape = self.default_shape if shape is None else shape
        _, J = self._shaped(shape, self.default_extra())
        return (points - J[0]) @ self._C.T

    def _part_labels(self):
        rest = self.rest_vertices()
        J = (self.J_regressor @ (rest))
        ix = self.bone_names.index
        sides = ("left", "right")
        rig = PartRig(
            rest_vertices=rest, bone_base=[b for b, _ in self._bases], bone_side=[s for _, s in self._bases],
            overrides={}, shoulder_joints={s: J[ix(f"{s}_shoulder")] for s in sides},
            knee_joints={s: J[ix(f"{s}_knee")] for s in sides}, hip_joints={s: J[ix(f"{s}_hip")] for s in sides},
            spine_joints=J[[ix("spine1"), ix("spine2"), ix("spine3")]],
        )
        return segment_parts(rig)

    def params_from_smplx(self, d: dict) -> BodyParams:
        """BodyParams from SMPL-X parameters in the camera frame (Multi-HMR / Open3DHOI style: global_orient,
        body_pose (21, 3), betas, transl, optional left/right_hand_pose (15, 3), jaw_pose, leye/reye_pose,
        expression).  The SMPL-X world is taken to be the OpenCV camera frame, as those tools output."""

        def get(key, size):
            v = d.get(key)
            if v is None:
                return torch.zeros(size)
            return torch.as_tensor(v, dtype=torch.float32).reshape(-1)[:size] if size else torch.as_tensor(v)

        C = self._C
        rows = torch.zeros(self.n_bones, 3)
        rows[1:22] = get("body_pose", 63).reshape(21, 3)
        if self.n_bones >= 55:
            rows[22] = get("jaw_pose", 3)
            rows[23] = get("leye_pose", 3)
            rows[24] = get("reye_pose", 3)
            rows[25:40] = get("left_hand_pose", 45).reshape(15, 3)
            rows[40:55] = get("right_hand_pose", 45).reshape(15, 3)
        betas = torch.zeros(self.shape_dim)
        b = get("betas", 0).reshape(-1).float()
        betas[: min(len(b), self.shape_dim)] = b[: self.shape_dim]
        expr = torch.zeros(self.n_expression)
        e = get("expression", 0).reshape(-1).float() if d.get("expression") is not None else torch.zeros(0)
        expr[: min(len(e), self.n_expression)] = e[: self.n_expression]
        _, J = self._shaped(betas, {"expression": expr})
        R_o = axis_angle_to_matrix(get("global_orient", 3))
        # v_world = R_o (v - J0) + J0 + transl = (R_o C) (C (v - J0)) + (J0 + transl)
        return BodyParams(model=self.name, pose=rows @ C, shape=betas, global_orient=matrix_to_axis_angle(R_o @ C),
                          transl=J[0] + get("transl", 3), extra={"expression": expr})
