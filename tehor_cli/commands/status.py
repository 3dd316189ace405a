"""``tehor status WS``: a table of the manifest (stage, state, backend, time, outputs)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from tehor_cli.console import out
from tehor_cli.manifest import Manifest
from tehor_cli.options import WorkspaceArg
from tehor_cli.pipeline import stage_names, stage_state
from tehor_cli.workspace import resolve_workspace

COLOURS = {"done": "green", "stale": "yellow", "failed": "red", "not run": "dim", "outside": "cyan", "unavailable": "red"}


def register(app: typer.Typer) -> None:
    @app.command("status")
    def status(workspace: Path = WorkspaceArg) -> None:
        """Show each stage's state, backend, time and outputs."""
        ws = resolve_workspace(workspace)
        manifest = Manifest(ws)
        table = Table(title=f"tehor workspace {ws}", show_lines=False)
        for col in ("stage", "state", "backend", "time", "outputs", "detail"):
            table.add_column(col, overflow="fold")
        for name in stage_names():
            s = stage_state(name, ws, manifest)
            colour = COLOURS.get(s.state, "white")
            shown = ", ".join(s.outputs[:3]) + (f" (+{len(s.outputs) - 3})" if len(s.outputs) > 3 else "")
            table.add_row(
                name, f"[{colour}]{s.state}[/]", s.backend, "" if s.seconds is None else f"{s.seconds:.1f} s",
                shown, s.detail[:120],
            )
        out.print(table)
