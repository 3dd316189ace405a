"""The stage interface every tehor stage implements.

A stage is a pure function of files: it reads declared inputs from the workspace and writes
declared outputs into a temporary folder that the runner (``tehor_cli.runner``) moves into the
workspace once the stage succeeded.  Nothing here imports Typer, rich or any heavy optional
library; backends import those lazily inside the function that needs them.

Writing a stage::

    @dataclass
    class CaptionParams:
        backend: str = "manual"          # every params dataclass has a ``backend`` field
        object: str | None = None
        contact_file: Path | None = field(default=None, metadata=FILE)   # hashed as an input

    def run(ctx: StageContext, p: CaptionParams) -> StageResult:
        img = ctx.read_image("input.png")
        ...
        ctx.write_json("caption.json", {...})
        return StageResult(backend="manual", info={...})

    STAGE = Stage(name="caption", version="1", inputs=("input.png",), outputs=("caption.json",),
                  params=CaptionParams, backends=("manual", "openai", "hf"), run=run)

Errors: raise :class:`UsageError` for bad user input (exit 2), :class:`StageFailed` when the work
itself fails (exit 1), :class:`BackendUnavailable` when an optional dependency or weights are
missing (exit 3).  Messages are one line naming the file or flag and what to do.
"""

from __future__ import annotations

import json
import logging
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import numpy as np

# Field metadata marking a params field whose value is a path to a user file: its content hash
# becomes part of the cache key and is recorded in the manifest as an external input.
FILE = {"file": True}


class TehorError(Exception):
    """Base of all user-facing errors: the message is printed as one line, no traceback."""

    exit_code = 1
    hint: str | None = None

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        if hint is not None:
            self.hint = hint


class UsageError(TehorError):
    """Bad flag, bad or missing input file, invalid content (exit code 2)."""

    exit_code = 2


class StageFailed(TehorError):
    """The stage ran but could not produce its outputs (exit code 1)."""

    exit_code = 1


class BackendUnavailable(TehorError):
    """An optional dependency or local weights are missing (exit code 3); ``hint`` says how to get them."""

    exit_code = 3


class MissingInput(UsageError):
    """A declared input file is absent; names the file and the stage or flag that makes it."""


class Progress(Protocol):
    """Progress reporting without a UI dependency (the CLI plugs in rich; tests use :class:`NullProgress`)."""

    def task(self, description: str, total: int | None = None) -> "ProgressTask": ...


class ProgressTask(Protocol):
    def advance(self, n: int = 1, **fields: Any) -> None: ...

    def close(self) -> None: ...


class NullProgress:
    """Progress that only logs the task start (used in tests and non-interactive runs)."""

    def __init__(self, log: logging.Logger | None = None):
        self.log = log or logging.getLogger("tehor")

    def task(self, description: str, total: int | None = None) -> "_NullTask":
        self.log.debug("%s (%s steps)", description, total)
        return _NullTask()


class _NullTask:
    def advance(self, n: int = 1, **fields: Any) -> None:
        pass

    def close(self) -> None:
        pass


# Which command makes each well-known workspace file: used for "missing input" messages.
PRODUCERS: dict[str, str] = {
    "input.png": "tehor caption IMAGE (or tehor run IMAGE)",
    "camera.json": "tehor caption IMAGE (or tehor run IMAGE)",
    "caption.json": "tehor caption",
    "masks/human.png": "tehor init-human (or --mask)",
    "masks/object.png": "tehor init-object (or --mask / --bbox)",
    "human/body.npz": "tehor init-human",
    "human/gaussians.ply": "tehor init-human",
    "human/binding.npz": "tehor init-human",
    "object/gaussians.ply": "tehor init-object",
    "object/pose.json": "tehor init-object",
    "background.png": "tehor inpaint-bg",
    "optimize/body.npz": "tehor optimize",
    "optimize/object_pose.json": "tehor optimize",
    "mesh/human_mesh.obj": "tehor to-mesh",
    "mesh/object_mesh.obj": "tehor to-mesh",
}


def producer_of(rel: str) -> str:
    if rel in PRODUCERS:
        return PRODUCERS[rel]
    if rel.startswith("object/mesh"):
        return "tehor init-object"
    return "the stage that writes it"


@dataclass
class StageContext:
    """What a running stage sees.

    ``ws``: the workspace folder (read inputs here).  ``out``: a temporary folder inside the
    workspace; write every output at its workspace-relative path under it.  ``log`` writes to
    ``logs/<stage>.log`` (and the console with --verbose).
    """

    ws: Path
    out: Path
    stage: str = "stage"
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("tehor"))
    progress: Progress = field(default_factory=NullProgress)
    device: str = "cpu"
    verbose: bool = False

    # ---- inputs -------------------------------------------------------------------------
    def has(self, rel: str) -> bool:
        return (self.ws / rel).is_file()

    def input(self, rel: str) -> Path:
        """Path of a workspace input; raises :class:`MissingInput` naming its producer."""
        path = self.ws / rel
        if not path.is_file():
            raise MissingInput(f"{self.stage}: missing {rel} in {self.ws} — run `{producer_of(rel)}` first")
        return path

    def read_json(self, rel: str) -> Any:
        path = self.input(rel)
        try:
            return json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise UsageError(f"{path}: not valid JSON ({e}); fix or delete it and rerun `{producer_of(rel)}`")

    def read_image(self, rel: str) -> np.ndarray:
        """An RGB workspace image as float32 HxWx3 in [0, 1]."""
        from stages.core.imageio import read_rgb

        return read_rgb(self.input(rel))

    def read_mask(self, rel: str) -> np.ndarray:
        """A mask as bool HxW (any non-zero pixel is inside)."""
        from stages.core.imageio import read_mask

        return read_mask(self.input(rel))

    # ---- outputs ------------------------------------------------------------------------
    def output(self, rel: str) -> Path:
        """Where to write output ``rel`` (parent folders are created)."""
        path = self.out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def write_json(self, rel: str, data: Any) -> Path:
        path = self.output(rel)
        path.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
        return path

    def write_image(self, rel: str, img: np.ndarray) -> Path:
        from stages.core.imageio import write_rgb

        return write_rgb(self.output(rel), img)

    def write_mask(self, rel: str, mask: np.ndarray) -> Path:
        from stages.core.imageio import write_mask

        return write_mask(self.output(rel), mask)

    @contextmanager
    def task(self, description: str, total: int | None = None) -> Iterator[ProgressTask]:
        t = self.progress.task(description, total)
        try:
            yield t
        finally:
            t.close()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


@dataclass
class StageResult:
    """What a stage reports back: the backend it actually used and free-form info for the manifest."""

    backend: str
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    """A stage declaration.

    ``inputs``: workspace files that must exist.  ``optional_inputs``: used when present (still
    hashed into the cache key).  ``outputs``: files the stage must write; anything else it
    writes under ``ctx.out`` is moved in and recorded too.  ``params``: a dataclass type with a
    ``backend`` field.  ``resolve_backend(params, ws) -> str`` turns "auto" into a concrete
    backend before the cache key is computed (default: ``params.backend``).
    ``dynamic_inputs(params, ws) -> list[str]``: extra workspace inputs that depend on params.
    """

    name: str
    version: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    params: type
    backends: tuple[str, ...]
    run: Callable[[StageContext, Any], StageResult]
    optional_inputs: tuple[str, ...] = ()
    resolve_backend: Callable[[Any, Path], str] | None = None
    dynamic_inputs: Callable[[Any, Path], list[str]] | None = None
    summary: str = ""

    def backend_for(self, params: Any, ws: Path) -> str:
        if self.resolve_backend is not None:
            return self.resolve_backend(params, ws)
        return getattr(params, "backend", self.backends[0] if self.backends else "default")
