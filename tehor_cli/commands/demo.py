"""``tehor demo [--scenario NAME] [--out DIR]``: the whole method on a synthetic scene with ground truth.

Generates a seeded scene (``stages.synth``), ingests its image into ``OUT/ws``, then runs caption
(manual, from the scene's text), init-human (the scene's noisy keypoints and human mask),
init-object (the object mask and the object's true canonical mesh; its pose comes from the
weight-free search), inpaint-bg, optimize, to-mesh and evaluate with the embedded backends, and
prints the metrics of the initial state (before optimize) next to the final ones.  ``--gt-body``:
init-human imports the scene's ground-truth body instead of fitting it (:func:`with_gt_body`),
which shows what the rest of the pipeline does when the body is right.

:func:`run_pipeline_on_scene` is the reusable driver (``bench/hoi.py`` uses it).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer

from stages.base import UsageError
from tehor_cli.console import info, out

# stage -> fields set from the scene (only fields the stage's params actually have are set)
DEMO_STAGES = ("caption", "init-human", "init-object", "inpaint-bg", "optimize", "to-mesh", "evaluate")
METRICS = (("cd_human_cm", "CD_human (cm) ↓"), ("cd_object_cm", "CD_object (cm) ↓"),
           ("contact_f1", "Contact F1 ↑"), ("collision_pct", "Collision (%) ↓"))


@dataclass
class PipelineRun:
    """What one scene's run gave: per-stage seconds, the metrics before and after optimization."""

    scene_dir: Path
    ws: Path
    seconds: dict[str, float] = field(default_factory=dict)  # a skipped (up to date) stage: as recorded when it ran
    skipped: list[str] = field(default_factory=list)  # the stages that were up to date
    before: dict[str, Any] | None = None
    after: dict[str, Any] | None = None
    eval_json: dict[str, Any] | None = None


def stage_overrides(name: str, scene_dir: Path, caption: dict, optimize_steps: int | None) -> dict[str, Any]:
    """The params the demo gives each stage, by field name (fields a stage lacks are ignored)."""
    if name == "caption":
        contact = ", ".join(caption.get("contact") or []) or "none"
        return {"backend": "manual", "object": caption["object"], "description": caption["description"],
                "contact": contact}
    if name == "init-human":
        return {"keypoints": scene_dir / "keypoints.json", "mask": scene_dir / "masks" / "human.png"}
    if name == "init-object":
        return {"mask": scene_dir / "masks" / "object.png", "mesh": scene_dir / "object_template.obj"}
    if name == "optimize" and optimize_steps:
        return {"steps": optimize_steps}
    if name == "evaluate":
        return {"gt_dir": str(scene_dir / "gt"), "gt_files": _gt_files(scene_dir / "gt")}
    return {}


def with_gt_body(extra: dict[str, dict[str, Any]], scene_dir: Path) -> dict[str, dict[str, Any]]:
    """``extra`` (stage overrides) with init-human importing the scene's ground-truth ``gt/body.npz``
    instead of fitting the body (its other init-human overrides kept)."""
    human = {**extra.get("init-human", {}), "backend": "import", "body_params": Path(scene_dir) / "gt" / "body.npz"}
    return {**extra, "init-human": human}


def _gt_files(gt_dir: Path) -> tuple[Path, ...]:
    from stages.evaluate.gt import gt_files

    return gt_files(gt_dir)


# The demo runs every stage with its defaults (optimize: 80 steps without text guidance, the paper's N = 200
# with it); --steps overrides the optimize steps.
DEMO_DEFAULTS: dict[str, dict[str, Any]] = {"optimize": {}}

# A cheaper setting of every stage for smoke runs (the end-to-end test, `tehor demo --quick`).
QUICK = {
    "init-human": {"starts": 1, "pose_starts": "standing", "global_steps": 10, "probe_steps": 5, "steps": 20,
                   "silhouette_steps": 5, "n_gaussians": 6000},
    "init-object": {"rotations": 128, "refine_steps": 3, "n_gaussians": 4000},
    "optimize": {"steps": 3, "turntable_frames": 4, "renderer": "torch", "resolution": 128},
}


def timed_run(stage, ws: Path, params, force: bool = False) -> tuple[float, bool]:
    """``run_stage`` and (seconds, ran): the wall time it took when the stage ran; for a stage that was up to
    date and skipped, the seconds the manifest recorded when its outputs were made (0 if none)."""
    from tehor_cli.manifest import Manifest
    from tehor_cli.runner import run_stage

    t = time.perf_counter()
    outcome = run_stage(stage, ws, params, force=force)
    if outcome.ran:
        return time.perf_counter() - t, True
    return float((Manifest(ws).record(stage.name) or {}).get("seconds") or 0.0), False


def run_pipeline_on_scene(scene_dir: Path, ws: Path, *, optimize_steps: int | None = None, force: bool = False,
                          stages: tuple[str, ...] = DEMO_STAGES,
                          extra: dict[str, dict[str, Any]] | None = None) -> PipelineRun:
    """Run the pipeline on a written scene (``stages.synth.write_scene``) in workspace ``ws``.

    ``extra``: per-stage param overrides applied last (e.g. :data:`QUICK`).
    """
    from stages.synth.metrics import score_final_state, score_initial_state
    from tehor_cli.pipeline import get_stage, with_overrides
    from tehor_cli.workspace import resolve_workspace

    scene_dir = Path(scene_dir).resolve()
    cam = json.loads((scene_dir / "camera.json").read_text())
    caption = json.loads((scene_dir / "caption.json").read_text())
    ws = Path(ws).resolve()
    t0 = time.perf_counter()
    ws = resolve_workspace(scene_dir / "input.png", ws, max_size=max(cam["width"], cam["height"]),
                           focal=float(cam["fx"]), force=force)
    result = PipelineRun(scene_dir=scene_dir, ws=ws, seconds={"ingest": time.perf_counter() - t0})
    for i, name in enumerate(stages):
        try:
            stage = get_stage(name)
        except ImportError as e:
            raise UsageError(f"demo: stage {name} is not available in this installation ({e})") from e
        params = with_overrides(stage.params(), **stage_overrides(name, scene_dir, caption, optimize_steps))
        params = with_overrides(params, **(extra or {}).get(name, {}))
        info(f"[bold][{i + 1}/{len(stages)}][/] {name}")
        result.seconds[name], ran = timed_run(stage, ws, params, force=force)
        if not ran:
            result.skipped.append(name)
        if name == "init-object" and (ws / "human" / "body.npz").is_file():
            result.before = score_initial_state(ws, scene_dir / "gt", template=scene_dir / "object_template.obj")
    if (ws / "mesh" / "human_mesh.obj").is_file() and (ws / "optimize" / "body.npz").is_file():
        result.after = score_final_state(ws, scene_dir / "gt")
    if (ws / "eval.json").is_file():
        result.eval_json = json.loads((ws / "eval.json").read_text())
    (ws / "demo_metrics.json").write_text(json.dumps({"before": result.before, "after": result.after,
                                                      "seconds": result.seconds}, indent=2) + "\n")
    return result


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def print_table(run: PipelineRun, title: str) -> None:
    from rich.table import Table

    table = Table(title=title)
    table.add_column("metric")
    table.add_column("before optim.", justify="right")
    table.add_column("after optim.", justify="right")
    for key, label in METRICS:
        table.add_row(label, _fmt((run.before or {}).get(key)), _fmt((run.after or {}).get(key)))
    out.print(table)
    times = Table(title="time per stage (s)", caption="* up to date, skipped: the time recorded when it ran"
                  if run.skipped else None)
    for name in run.seconds:
        times.add_column(f"*{name}" if name in run.skipped else name, justify="right")
    times.add_row(*[f"{s:.1f}" for s in run.seconds.values()])
    out.print(times)


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo(
        scenario: str = typer.Option("hold-right-hand", "--scenario", help="scene recipe (see --list)"),
        out_dir: Path = typer.Option(Path("demo_out"), "--out", help="folder for the scene and the workspace"),
        seed: int = typer.Option(0, "--seed", help="scene seed"),
        size: int = typer.Option(512, "--size", help="image size (pixels, square)"),
        steps: int = typer.Option(None, "--steps", help="optimize steps (default: the stage's, 80 without text guidance)"),
        quick: bool = typer.Option(False, "--quick", help="cheap settings of every stage (a smoke run, not a result)"),
        gt_body: bool = typer.Option(False, "--gt-body", help="init-human imports the scene's ground-truth body "
                                                               "instead of fitting it (the oracle-body run)"),
        list_scenarios: bool = typer.Option(False, "--list", help="list the scenarios and exit"),
        force: bool = typer.Option(False, "--force", help="regenerate the scene and rerun every stage"),
    ) -> None:
        """Generate a synthetic scene with ground truth, run the whole pipeline on it, print before/after metrics."""
        from stages.synth.recipes import SCENARIOS

        if list_scenarios:
            for name, s in SCENARIOS.items():
                out.print(f"{name:20s} {'contact' if s.contact else 'non-contact':12s} {s.sentence.format(obj='…')}")
            return
        if scenario not in SCENARIOS:
            raise UsageError(f"--scenario {scenario}: unknown; choose one of {', '.join(SCENARIOS)}")
        if not 64 <= size <= 2048:
            raise UsageError(f"--size {size}: must be between 64 and 2048 pixels")
        if steps is not None and steps < 1:
            raise UsageError(f"--steps {steps}: must be at least 1")
        run = demo_scene(scenario, Path(out_dir), seed=seed, size=size, steps=steps, force=force, quick=quick,
                         gt_body=gt_body)
        print_table(run, f"tehor demo — {scenario} (seed {seed}, {size}²{', ground-truth body' if gt_body else ''})")
        info(f"workspace: {run.ws}   ground truth: {run.scene_dir / 'gt'}")


def demo_scene(scenario: str, out_dir: Path, *, seed: int = 0, size: int = 512, steps: int | None = None,
               force: bool = False, quick: bool = False, gt_body: bool = False) -> PipelineRun:
    """Generate (or reuse) the scene in ``out_dir/scene`` and run the pipeline in ``out_dir/ws``."""
    from stages.synth.scene import GENERATOR_VERSION, generate_scene, write_scene

    scene_dir = Path(out_dir) / "scene"
    stamp = scene_dir / "gt" / "scene.json"
    wanted = {"scenario": scenario, "seed": seed, "size": size, "generator_version": GENERATOR_VERSION}
    have = json.loads(stamp.read_text()) if stamp.is_file() else {}
    if force or any(have.get(k) != v for k, v in wanted.items()):
        info(f"[bold][0/{len(DEMO_STAGES)}][/] generating scene {scenario} (seed {seed}, {size}²)")
        t = time.perf_counter()
        write_scene(generate_scene(scenario, seed=seed, size=size), scene_dir)
        info(f"  scene written to {scene_dir} in {time.perf_counter() - t:.1f} s")
    extra = {k: dict(v) for k, v in (QUICK if quick else DEMO_DEFAULTS).items()}
    if steps:
        extra["optimize"]["steps"] = steps
    if gt_body:
        extra = with_gt_body(extra, scene_dir)
    return run_pipeline_on_scene(scene_dir, Path(out_dir) / "ws", optimize_steps=steps, force=force, extra=extra)
