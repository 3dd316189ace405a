"""The whole pipeline: stage order, the params each stage runs with in ``tehor run``, and per-stage state."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stages.base import Stage, TehorError
from stages.registry import PIPELINE, load_stage
from tehor_cli.manifest import Manifest, params_from_dict, plan_stage
from tehor_cli.workspace import INGEST


def stage_names() -> list[str]:
    return ["ingest", *PIPELINE]


def get_stage(name: str) -> Stage:
    return INGEST if name == "ingest" else load_stage(name)


def replay_params(stage: Stage, manifest: Manifest) -> Any:
    """The params the stage last ran with (so `tehor run` keeps the user's flags), else its defaults."""
    rec = manifest.record(stage.name)
    if rec is not None:
        try:
            return params_from_dict(stage.params, rec.get("params", {}))
        except (TypeError, ValueError):
            pass
    return stage.params()


@dataclass
class StageState:
    name: str
    state: str  # done | stale | failed | not run | outside | unavailable
    detail: str
    backend: str
    seconds: float | None
    outputs: list[str]


def stage_state(name: str, ws: Path, manifest: Manifest) -> StageState:
    try:
        stage = get_stage(name)
    except Exception as e:  # a stage module that cannot be imported
        return StageState(name, "unavailable", f"{type(e).__name__}: {e}", "", None, [])
    rec = manifest.record(name)
    fail = manifest.failures.get(name)
    if rec is None:
        present = [rel for rel in stage.outputs if (ws / rel).is_file()]
        if present and len(present) == len(stage.outputs):
            return StageState(name, "outside", "outputs present, written by another program", "", None, present)
        if fail:
            return StageState(name, "failed", fail.get("error", ""), "", None, [])
        return StageState(name, "not run", "", "", None, [])
    outputs = list(rec.get("outputs", {}))
    try:
        plan = plan_stage(stage, ws, params_from_dict(stage.params, rec.get("params", {})), manifest)
    except TehorError as e:
        return StageState(name, "stale", str(e), rec.get("backend", ""), rec.get("seconds"), outputs)
    if fail and fail.get("time", "") >= rec.get("ended", ""):
        state, detail = "failed", fail.get("error", "")
    elif plan.up_to_date:
        state, detail = "done", rec.get("ended", "")
    else:
        state, detail = "stale", "; ".join(plan.reasons)
    return StageState(name, state, detail, rec.get("backend", ""), rec.get("seconds"), outputs)


def with_overrides(params: Any, **overrides: Any) -> Any:
    """``dataclasses.replace`` for the overrides whose field exists and whose value is not None."""
    names = {f.name for f in dataclasses.fields(params)}
    given = {k: v for k, v in overrides.items() if k in names and v is not None}
    return dataclasses.replace(params, **given) if given else params
