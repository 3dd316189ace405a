"""The pipeline's stages in run order, imported lazily (``import tehor_cli`` stays light)."""

from __future__ import annotations

import importlib

from stages.base import Stage

# name -> "module:attribute" of its Stage declaration
PIPELINE: dict[str, str] = {
    "caption": "stages.caption.stage:STAGE",
    "init-human": "stages.human.stage:STAGE",
    "init-object": "stages.object.stage:STAGE",
    "inpaint-bg": "stages.background.stage:STAGE",
    "optimize": "stages.optimize.stage:STAGE",
    "to-mesh": "stages.mesh.stage:STAGE",
    "evaluate": "stages.evaluate.stage:STAGE",
}


def load_stage(name: str) -> Stage:
    module, attr = PIPELINE[name].split(":")
    return getattr(importlib.import_module(module), attr)
