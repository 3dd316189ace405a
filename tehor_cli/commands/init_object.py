"""``tehor init-object WS``: object mask, canonical mesh + Gaussians, and pose (R, t, s)."""

from __future__ import annotations

from pathlib import Path

import typer

from tehor_cli.options import Device, DryRun, Force, WorkspaceArg, as_path, device_choice
from tehor_cli.runner import run_stage
from tehor_cli.workspace import resolve_workspace


def register(app: typer.Typer) -> None:
    @app.command("init-object")
    def init_object(
        workspace: Path = WorkspaceArg,
        mask: Path = typer.Option(None, "--mask", help="object mask image (white = object), same size as input.png"),
        bbox: str = typer.Option(None, "--bbox", help="object box x0,y0,x1,y1 in pixels, refined by GrabCut (human pixels excluded)"),
        dino_model: Path = typer.Option(None, "--dino-model", help="local GroundingDINO folder (transformers) for Grounded-SAM"),
        sam_model: Path = typer.Option(None, "--sam-model", help="local SAM folder (transformers) for Grounded-SAM"),
        prompt: str = typer.Option(None, "--prompt", help="Grounded-SAM text (default: caption.json's object)"),
        mesh: Path = typer.Option(None, "--mesh", help="object mesh OBJ/PLY/GLB/OFF (vertex colours or texture), e.g. InstantMesh output"),
        primitive: str = typer.Option(None, "--primitive", help="box|cylinder|sphere|auto (default auto when no --mesh/--command)"),
        command: str = typer.Option(None, "--command", help='external mesh generator, e.g. "gen {image} {out}"'),
        command_timeout: float = typer.Option(3600.0, "--command-timeout", help="seconds before --command is stopped"),
        size_m: float = typer.Option(None, "--size-m", help="object bbox diagonal in metres (default: category table)"),
        depth_model: Path = typer.Option(None, "--depth-model", help="local ZoeDepth / Depth Anything folder (transformers)"),
        backend: str = typer.Option("auto", "--backend", help="auto|search|depth (depth needs --depth-model)"),
        rotations: int = typer.Option(512, "--rotations", help="rotation candidates in the pose search (>= 64)"),
        refine_steps: int = typer.Option(10, "--refine-steps", help="mask-IoU refinement steps through the renderer"),
        gaussians: int = typer.Option(20000, "--gaussians", help="number of object Gaussians"),
        placement: str = typer.Option("area", "--placement", help="area (surface samples) | vertices (paper)"),
        fit_views: int = typer.Option(0, "--fit-views", help="fit the Gaussians to renders of the mesh from N views (paper: 360; slow on CPU)"),
        fit_size: int = typer.Option(64, "--fit-size", help="render size of the --fit-views views"),
        relation: str = typer.Option("auto", "--relation", help="auto|off: a near relation in the caption (reaching "
                                     "toward, catching) pulls the object's depth toward its body part"),
        seed: int = typer.Option(0, "--seed"),
        force: bool = Force,
        dry_run: bool = DryRun,
        device: str = Device,
    ) -> None:
        """Object mask, canonical shape and Gaussians, and its pose (R, t, s)."""
        from stages.object.stage import STAGE, ObjectParams

        ws = resolve_workspace(workspace)
        params = ObjectParams(
            backend=backend, mask=as_path(mask), bbox=bbox, dino_model=as_path(dino_model), sam_model=as_path(sam_model),
            prompt=prompt, mesh=as_path(mesh), primitive=primitive, command=command, command_timeout_s=command_timeout,
            size_m=size_m, depth_model=as_path(depth_model), rotations=rotations, refine_steps=refine_steps,
            n_gaussians=gaussians, placement=placement, fit_views=fit_views, fit_size=fit_size, relation=relation,
            seed=seed,
        )
        run_stage(STAGE, ws, params, force=force, dry_run=dry_run, device=device_choice(device))
