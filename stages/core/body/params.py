"""Body parameters (what the optimizer changes) and body-model outputs.

Pose parameterization (both models): ``pose`` (J, 3) holds one axis-angle rotation per bone,
applied at the bone's head on top of the rest pose, expressed in the *body frame* axes at rest
(x = the person's left, y = down, z = from the person's back to their front is -z; i.e. a person
with zero global orientation stands upright facing a camera at the origin looking along +z).
Row 0 (the root bone) is ignored: the root's rotation is ``global_orient`` (3,) axis-angle about
the root joint (pelvis), and ``transl`` (3,) is the world position of the root joint.
``shape`` is model-specific: Anny's six phenotype values in [0, 1] (gender, age, muscle, weight,
height, proportions; 0.5 = average), SMPL-X's betas.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

FORMAT_VERSION = 1
POSE_PARAMETERIZATION = "per-bone axis-angle, body-frame axes at rest, root row unused (v1)"


@dataclass
class BodyParams:
    """pose (J, 3), shape (S,), global_orient (3,), transl (3,) float32 tensors; ``extra`` model-specific tensors."""

    model: str
    pose: torch.Tensor
    shape: torch.Tensor
    global_orient: torch.Tensor
    transl: torch.Tensor
    extra: dict[str, torch.Tensor] = field(default_factory=dict)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"pose": self.pose, "shape": self.shape, "global_orient": self.global_orient, "transl": self.transl}

    def clone(self) -> "BodyParams":
        return BodyParams(
            self.model,
            **{k: v.detach().clone() for k, v in self.tensors().items()},
            extra={k: v.detach().clone() for k, v in self.extra.items()},
        )

    def detach(self) -> "BodyParams":
        return BodyParams(self.model, **{k: v.detach() for k, v in self.tensors().items()},
                          extra={k: v.detach() for k, v in self.extra.items()})

    def requires_grad_(self, flag: bool = True) -> "BodyParams":
        """Make every tensor (extra included) a leaf that requires grad; returns self."""
        for f in ("pose", "shape", "global_orient", "transl"):
            setattr(self, f, getattr(self, f).detach().clone().requires_grad_(flag))
        self.extra = {k: v.detach().clone().requires_grad_(flag) for k, v in self.extra.items()}
        return self

    def to(self, device=None, dtype=None) -> "BodyParams":
        return BodyParams(self.model, **{k: v.to(device=device, dtype=dtype) for k, v in self.tensors().items()},
                          extra={k: v.to(device=device, dtype=dtype) for k, v in self.extra.items()})

    def save(self, path: Path) -> Path:
        """Write ``body.npz`` (keys: model, pose, shape, global_orient, transl, format_version,
        pose_parameterization, and ``extra_<name>`` for model-specific tensors)."""
        arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.tensors().items()}
        arrays.update({f"extra_{k}": v.detach().cpu().numpy().astype(np.float32) for k, v in self.extra.items()})
        with open(path, "wb") as fh:
            np.savez(fh, model=np.array(self.model), format_version=np.array(FORMAT_VERSION),
                     pose_parameterization=np.array(POSE_PARAMETERIZATION), **arrays)
        return Path(path)

    @staticmethod
    def load(path: Path) -> "BodyParams":
        """Read a ``body.npz``; raises ValueError naming the problem when the file is not one."""
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: not a readable body.npz ({e})") from e
        missing = [k for k in ("model", "pose", "shape", "global_orient", "transl") if k not in data]
        if missing:
            raise ValueError(f"{path}: body.npz lacks {', '.join(missing)}")
        version = int(data.get("format_version", 1))
        if version > FORMAT_VERSION:
            raise ValueError(f"{path}: body.npz format_version {version} is newer than this tehor ({FORMAT_VERSION})")
        t = {k: torch.as_tensor(data[k], dtype=torch.float32) for k in ("pose", "shape", "global_orient", "transl")}
        if t["pose"].ndim != 2 or t["pose"].shape[1] != 3 or t["global_orient"].shape != (3,) or t["transl"].shape != (3,):
            raise ValueError(f"{path}: body.npz has pose {tuple(t['pose'].shape)}, global_orient "
                             f"{tuple(t['global_orient'].shape)}, transl {tuple(t['transl'].shape)}; expected (J,3), (3,), (3,)")
        for k, v in t.items():
            if not torch.isfinite(v).all():
                raise ValueError(f"{path}: body.npz {k} contains NaN or Inf")
        extra = {k[6:]: torch.as_tensor(v, dtype=torch.float32) for k, v in data.items() if k.startswith("extra_")}
        return BodyParams(model=str(data["model"]), extra=extra, **t)


@dataclass
class BodyOutput:
    """A posed body.

    vertices (V, 3) world; joints (J + E, 3) world — the J bone heads then E surface landmarks
    (``body.joint_names``); bone_transforms (J, 4, 4) canonical -> world (skinning transforms);
    rest_vertices (V, 3) canonical (rest pose, this shape, body frame, root joint at the origin);
    coco17 (17, 3) world COCO-17 keypoints.  ``body.forward(params, vertices=False)`` skips skinning
    the mesh (``vertices`` is then None) and skins only the keypoint regressor's support.
    """

    vertices: torch.Tensor | None
    joints: torch.Tensor
    bone_transforms: torch.Tensor
    rest_vertices: torch.Tensor
    coco17: torch.Tensor | None = None

    def __iter__(self):
        return iter(getattr(self, f.name) for f in fields(self))

    def detach(self) -> "BodyOutput":
        """The same posed body with every tensor detached (None fields stay None)."""
        return BodyOutput(*(None if v is None else v.detach() for v in self))
