"""Run one stage against a workspace: cache decision, lock, temporary output folder, atomic move, manifest.

Order of a run: lock -> plan (skip when up to date) -> stage.run() writes into
``ws/.tehor-tmp-<stage>-<random>/`` -> declared outputs checked -> files renamed into place ->
outputs the previous run made but this one did not are removed -> manifest written last.  A crash
before the rename leaves the previous outputs and manifest untouched; a crash during the (short)
rename sequence leaves outputs whose hashes no longer match the manifest, so the stage reruns.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stages.base import Stage, StageContext, StageFailed, StageResult, TehorError
from tehor_cli import __version__
from tehor_cli.console import STATE, RichProgress, info
from tehor_cli.hashing import file_sha256
from tehor_cli.lock import WorkspaceLock
from tehor_cli.manifest import Manifest, Plan, plan_stage

TMP_PREFIX = ".tehor-tmp-"


@dataclass
class RunOutcome:
    stage: str
    ran: bool
    plan: Plan
    seconds: float = 0.0
    result: StageResult | None = None


def stage_logger(ws: Path, stage: str) -> tuple[logging.Logger, logging.Handler]:
    """A logger writing ``logs/<stage>.log`` (overwritten per run); INFO also to the console with --verbose."""
    (ws / "logs").mkdir(exist_ok=True)
    log = logging.getLogger(f"tehor.{stage}.{id(ws)}")
    log.setLevel(logging.DEBUG)
    log.propagate = False
    for h in list(log.handlers):
        log.removeHandler(h)
    fh = logging.FileHandler(ws / "logs" / f"{stage}.log", mode="w")
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(fh)
    if STATE["verbose"]:
        sh = logging.StreamHandler(sys.stderr)
        sh.setFormatter(logging.Formatter(f"  [{stage}] %(message)s"))
        sh.setLevel(logging.INFO)
        log.addHandler(sh)
    return log, fh


def clean_stale_temp(ws: Path) -> None:
    """Remove temporary output folders left by crashed runs (we hold the lock, so none is live)."""
    for p in ws.glob(TMP_PREFIX + "*"):
        shutil.rmtree(p, ignore_errors=True)


def device_default() -> str:
    try:
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    except Exception:  # pragma: no cover
        return "cpu"


def run_stage(
    stage: Stage,
    workspace: Path,
    params: Any,
    *,
    force: bool = False,
    dry_run: bool = False,
    device: str | None = None,
) -> RunOutcome:
    """Run ``stage`` on ``workspace`` with ``params`` unless it is up to date.  Raises TehorError subclasses."""
    ws = Path(workspace).resolve()
    if not ws.is_dir():
        from stages.base import UsageError

        raise UsageError(f"workspace {ws} does not exist; create one with `tehor caption IMAGE` or `tehor run IMAGE`")
    if dry_run:
        plan = plan_stage(stage, ws, params, Manifest(ws), force=force)
        info(plan.describe())
        return RunOutcome(stage.name, ran=False, plan=plan)

    lock = WorkspaceLock(ws)
    with lock:
        if lock.stale_report:
            info(f"[yellow]note:[/] {lock.stale_report}")
        manifest = Manifest(ws)
        plan = plan_stage(stage, ws, params, manifest, force=force)
        if plan.up_to_date:
            info(f"[dim]• {stage.name}: up to date, skipped[/]")
            return RunOutcome(stage.name, ran=False, plan=plan)
        clean_stale_temp(ws)
        tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{stage.name}-", dir=ws))
        log, handler = stage_logger(ws, stage.name)
        log.info("tehor %s, stage %s v%s, backend %s", __version__, stage.name, stage.version, plan.backend)
        log.info("command: %s", " ".join(sys.argv))
        log.info("reasons: %s", "; ".join(plan.reasons))
        started = time.time()
        t0 = time.perf_counter()
        info(f"[bold cyan]▶ {stage.name}[/] ({plan.backend})")
        try:
            from stages.core.determinism import deterministic_on_cpu

            with RichProgress(log) as progress:
                ctx = StageContext(
                    ws=ws, out=tmp, stage=stage.name, log=log, progress=progress,
                    device=device or device_default(), verbose=STATE["verbose"],
                )
                with deterministic_on_cpu(ctx.device):  # bit-reproducible CPU runs (stages.core.determinism)
                    result = stage.run(ctx, params)
            if not isinstance(result, StageResult):
                result = StageResult(backend=plan.backend)
            missing = [rel for rel in stage.outputs if not (tmp / rel).is_file()]
            if missing:
                raise StageFailed(f"{stage.name} did not write {', '.join(missing)} (a bug in the stage or its backend)")
            outputs = _commit_outputs(ws, tmp, manifest.record(stage.name))
        except BaseException as e:
            shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(e, TehorError):
                log.error("failed: %s", e)
            else:
                log.exception("failed: %s", e)
            manifest.failures[stage.name] = {
                "error": str(e) or type(e).__name__,
                "type": type(e).__name__,
                "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime()),
                "command": sys.argv,
            }
            manifest.save()
            log.removeHandler(handler)
            handler.close()
            raise
        seconds = time.perf_counter() - t0
        manifest.stages[stage.name] = {
            "stage": stage.name,
            "version": stage.version,
            "backend": plan.backend,
            "params": plan.params,
            "inputs": plan.inputs,
            "outputs": outputs,
            "key": plan.key,
            "status": "done",
            "command": sys.argv,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
            "ended": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime()),
            "seconds": round(seconds, 3),
            "tehor_version": __version__,
            "info": result.info,
        }
        if result.backend and result.backend != plan.backend:
            manifest.stages[stage.name]["backend_used"] = result.backend
        manifest.failures.pop(stage.name, None)
        manifest.save()
        shutil.rmtree(tmp, ignore_errors=True)
        log.info("done in %.2f s; outputs: %s", seconds, ", ".join(outputs))
        log.removeHandler(handler)
        handler.close()
        info(f"[green]✓ {stage.name}[/] {seconds:.1f} s → {_short_list(outputs)}")
        return RunOutcome(stage.name, ran=True, plan=plan, seconds=seconds, result=result)


def _commit_outputs(ws: Path, tmp: Path, previous: dict | None) -> dict[str, str]:
    """Hash every file under ``tmp``, rename it into ``ws``, remove the previous run's leftovers."""
    files = sorted(p for p in tmp.rglob("*") if p.is_file())
    outputs: dict[str, str] = {}
    for p in files:
        outputs[p.relative_to(tmp).as_posix()] = file_sha256(p)
    for rel in outputs:
        dst = ws / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp / rel, dst)
    if previous:
        for rel in previous.get("outputs", {}):
            if rel not in outputs:
                (ws / rel).unlink(missing_ok=True)
    return outputs


def _short_list(rels: dict[str, str] | list[str], n: int = 4) -> str:
    rels = list(rels)
    head = ", ".join(rels[:n])
    return head + (f" (+{len(rels) - n} more)" if len(rels) > n else "")
