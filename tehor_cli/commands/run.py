"""``tehor run IMG|WS``: every stage in order, skipping up-to-date ones.

Each stage runs with the params it last ran with in this workspace (so flags given to the single
stage commands are kept), or its defaults.  ``evaluate`` runs only with ``--gt`` or a previous record.
"""

from __future__ import annotations

from pathlib import Path

import typer

from stages.base import UsageError
from tehor_cli.console import info
from tehor_cli.manifest import Manifest
from tehor_cli.options import (
    Device,
    DryRun,
    Focal,
    Force,
    Fov,
    ImageOrWorkspaceArg,
    MaxSize,
    WorkspaceOpt,
    as_path,
    device_choice,
)
from tehor_cli.pipeline import get_stage, replay_params, stage_names, with_overrides
from tehor_cli.runner import run_stage
from tehor_cli.workspace import resolve_workspace


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run(
        target: Path = ImageOrWorkspaceArg,
        workspace: Path = WorkspaceOpt,
        start: str = typer.Option(None, "--from", help="first stage to consider (default: the first)"),
        until: str = typer.Option(None, "--until", help="last stage to run (default: the last)"),
        gt: Path = typer.Option(None, "--gt", help="ground-truth folder for the evaluate stage"),
        force: bool = Force,
        dry_run: bool = DryRun,
        device: str = Device,
        max_size: int = MaxSize,
        focal: float = Focal,
        fov: float = Fov,
    ) -> None:
        """Run all stages in order, skipping the ones that are up to date."""
        names = stage_names()[1:]
        for flag, value in (("--from", start), ("--until", until)):
            if value is not None and value not in names:
                raise UsageError(f"{flag} {value}: unknown stage; choose one of {', '.join(names)}")
        dev = device_choice(device)
        ws = resolve_workspace(target, as_path(workspace), max_size=max_size, focal=focal, fov=fov, force=force, dry_run=dry_run)
        i0 = names.index(start) if start else 0
        i1 = names.index(until) if until else len(names) - 1
        manifest = Manifest(ws) if ws.exists() else None
        for name in names[i0 : i1 + 1]:
            stage = get_stage(name)
            params = replay_params(stage, manifest) if manifest is not None else stage.params()
            if name == "evaluate":
                params = with_overrides(params, gt=as_path(gt))
                if getattr(params, "gt", None) is None:
                    info("[dim]• evaluate: skipped (no --gt ground-truth folder)[/]")
                    continue
            run_stage(stage, ws, params, force=force, dry_run=dry_run, device=dev)
            if not dry_run:
                manifest = Manifest(ws)
