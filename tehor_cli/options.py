"""Options shared by every stage command (use them as defaults in the command's signature)."""

from __future__ import annotations

from pathlib import Path

import typer

Force = typer.Option(False, "--force", help="rerun even when the stage is up to date")
DryRun = typer.Option(False, "--dry-run", help="print whether the stage would run (and why), do nothing")
Device = typer.Option(None, "--device", help="auto|cpu|cuda (default: cuda when available)")
WorkspaceArg = typer.Argument(..., help="the workspace folder (made by `tehor caption IMAGE` or `tehor run IMAGE`)", show_default=False)
ImageOrWorkspaceArg = typer.Argument(..., help="an image (creates ./<stem>/ or -w) or an existing workspace folder", show_default=False)
WorkspaceOpt = typer.Option(None, "-w", "--workspace", help="workspace folder to create for an image (default ./<image stem>/)")
MaxSize = typer.Option(1024, "--max-size", help="cap the image's longer side (pixels) at ingest")
Focal = typer.Option(None, "--focal", help="focal length in pixels of the given image (default: EXIF 35 mm equivalent, else --fov)")
Fov = typer.Option(60.0, "--fov", help="field of view across the longer side when no focal length is known (degrees)")


def device_choice(device: str | None) -> str | None:
    if device in (None, "auto"):
        return None
    if device not in ("cpu", "cuda"):
        from stages.base import UsageError

        raise UsageError(f"--device {device}: choose auto, cpu or cuda")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            from stages.base import BackendUnavailable

            raise BackendUnavailable("--device cuda: no CUDA device is available", hint="use --device cpu")
    return device


def as_path(p: Path | None) -> Path | None:
    return None if p is None else Path(p).expanduser()
