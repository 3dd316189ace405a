"""Body models (Anny default, SMPL-X with user files), skinned human Gaussians and the body-part vocabulary.

    from stages.core.body import load_body_model, BodyParams
    body = load_body_model("anny")            # built once per process
    out = body.forward(body.default_params())  # BodyOutput: vertices, joints, bone_transforms, rest_vertices

See ``params.py`` for the pose parameterization and docs/CONTRACTS.md (Body) for the interface.
"""

from __future__ import annotations

from pathlib import Path

from stages.core.body.model import (
    BODY_ROWS,
    COCO17,
    FEET_ROWS,
    GENERIC_JOINTS,
    HAND_ROWS,
    WHOLEBODY,
    BodyModel,
)
from stages.core.body.params import BodyOutput, BodyParams

_MODELS: dict[tuple[str, str | None], BodyModel] = {}

MODEL_NAMES = ("anny", "smplx")


def load_body_model(name: str = "anny", smplx_dir: Path | str | None = None, gender: str = "neutral") -> BodyModel:
    """The body model ``name`` ("anny" or "smplx"), built once per process and cached.

    SMPL-X needs ``smplx_dir`` (a folder holding SMPLX_NEUTRAL.npz/.pkl or smplx/SMPLX_*.npz) and the
    ``smplx`` package; raises :class:`stages.base.BackendUnavailable` when either is missing.
    """
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown body model {name!r}; choose one of {', '.join(MODEL_NAMES)}")
    key = (name, None if name == "anny" else f"{Path(smplx_dir).resolve() if smplx_dir else None}:{gender}")
    if key not in _MODELS:
        if name == "anny":
            from stages.core.body.anny_model import AnnyBody

            _MODELS[key] = AnnyBody()
        else:
            from stages.core.body.smplx_model import SmplxBody

            _MODELS[key] = SmplxBody(smplx_dir, gender=gender)
    return _MODELS[key]


def __getattr__(name: str):
    if name == "HumanGaussians":
        from stages.core.body.human_gaussians import HumanGaussians

        return HumanGaussians
    raise AttributeError(name)


__all__ = ["load_body_model", "BodyModel", "BodyParams", "BodyOutput", "HumanGaussians", "COCO17", "WHOLEBODY", "BODY_ROWS", "FEET_ROWS", "HAND_ROWS", "GENERIC_JOINTS",
           "MODEL_NAMES"]
