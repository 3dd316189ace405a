"""``tehor inpaint-bg WS``: background.png with human and object removed (OpenCV or diffusers)."""

from __future__ import annotations

from pathlib import Path

import typer

from tehor_cli.options import Device, DryRun, Force, WorkspaceArg, as_path, device_choice
from tehor_cli.runner import run_stage
from tehor_cli.workspace import resolve_workspace


def register(app: typer.Typer) -> None:
    @app.command("inpaint-bg")
    def inpaint_bg(
        workspace: Path = WorkspaceArg,
        model: Path = typer.Option(None, "--model", help="local diffusers inpainting pipeline folder (switches to diffusers)"),
        backend: str = typer.Option("auto", "--backend", help="auto|opencv|diffusers"),
        dilate: int = typer.Option(None, "--dilate", help="mask dilation in pixels (default 1% of the image diagonal)"),
        method: str = typer.Option("telea", "--method", help="opencv: telea|ns"),
        radius: int = typer.Option(5, "--radius", help="opencv inpainting radius"),
        max_side: int = typer.Option(512, "--max-side", help="opencv working resolution (longer side)"),
        prompt: str = typer.Option(None, "--prompt", help="diffusers prompt (default: empty background, no people, no <object>)"),
        negative_prompt: str = typer.Option(None, "--negative-prompt", help="diffusers negative prompt"),
        steps: int = typer.Option(25, "--steps", help="diffusers denoising steps"),
        guidance: float = typer.Option(1.5, "--guidance", help="diffusers classifier-free guidance (paper: 1.5)"),
        size: int = typer.Option(512, "--size", help="diffusers working resolution (longer side)"),
        seed: int = typer.Option(0, "--seed"),
        extras: bool = typer.Option(True, "--extras/--no-extras", help="also write the object-removed and human-removed images"),
        force: bool = Force,
        dry_run: bool = DryRun,
        device: str = Device,
    ) -> None:
        """Background with the human and the object removed."""
        from stages.background.stage import STAGE, BackgroundParams

        ws = resolve_workspace(workspace)
        params = BackgroundParams(
            backend=backend, model=as_path(model), dilate_px=dilate, method=method, radius=radius, max_side=max_side,
            prompt=prompt, negative_prompt=negative_prompt, steps=steps, guidance=guidance, size=size, seed=seed,
            extras=extras,
        )
        run_stage(STAGE, ws, params, force=force, dry_run=dry_run, device=device_choice(device))
