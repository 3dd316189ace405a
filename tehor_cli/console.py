"""Console output: one rich Console for messages (stderr), rich progress bars behind the stage Progress protocol."""

from __future__ import annotations

import logging
import time
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

console = Console(stderr=True, highlight=False, soft_wrap=True)
out = Console(highlight=False)  # stdout: tables and results

STATE = {"verbose": False, "quiet": False}


def info(msg: str) -> None:
    if not STATE["quiet"]:
        console.print(msg)


def warn(msg: str) -> None:
    console.print(f"[yellow]warning:[/] {msg}")


class RichProgress:
    """Implements ``stages.base.Progress`` with rich bars (interactive) and periodic log lines (always)."""

    def __init__(self, log: logging.Logger):
        self.log = log
        self._progress: Progress | None = None

    def __enter__(self) -> "RichProgress":
        self._progress = Progress(
            TextColumn("  [bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[status]}"),
            console=console,
            transient=True,
            disable=STATE["quiet"] or not console.is_terminal,
        )
        self._progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)
            self._progress = None

    def task(self, description: str, total: int | None = None) -> "_RichTask":
        return _RichTask(self, description, total)


class _RichTask:
    def __init__(self, owner: RichProgress, description: str, total: int | None):
        self.owner = owner
        self.description = description
        self.total = total
        self.done = 0
        self.t0 = time.perf_counter()
        self._next_log = 0.1
        self.id = owner._progress.add_task(description, total=total, status="") if owner._progress else None
        owner.log.info("%s: started (%s steps)", description, total if total is not None else "?")

    def advance(self, n: int = 1, **fields: Any) -> None:
        self.done += n
        status = " ".join(f"{k}={_fmt(v)}" for k, v in fields.items())
        if self.owner._progress is not None and self.id is not None:
            self.owner._progress.update(self.id, advance=n, status=status)
        if self.total and self.done / self.total >= self._next_log:
            self._next_log += 0.1
            self.owner.log.info("%s: %d/%d %s", self.description, self.done, self.total, status)

    def close(self) -> None:
        if self.owner._progress is not None and self.id is not None:
            self.owner._progress.remove_task(self.id)
        self.owner.log.info("%s: done in %.1f s", self.description, time.perf_counter() - self.t0)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
