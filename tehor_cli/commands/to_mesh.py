"""``tehor to-mesh WS``: contact-consistent, coloured human and object meshes (paper section 3.4)."""

from __future__ import annotations

from pathlib import Path

import typer

from tehor_cli.options import Device, DryRun, Force, WorkspaceArg, as_path, device_choice
from tehor_cli.runner import run_stage
from tehor_cli.workspace import resolve_workspace


def register(app: typer.Typer) -> None:
    @app.command("to-mesh")
    def to_mesh(
        workspace: Path = WorkspaceArg,
        backend: str = typer.Option("contact-shift", "--backend", help="contact-shift (paper) | direct (no shift)"),
        thresh: float = typer.Option(0.05, "--thresh", help="Gaussians closer than this (m) are in contact"),
        object_radius: float = typer.Option(0.05, "--object-radius", help="reach of the object's local shift (m)"),
        human_radius: float = typer.Option(0.05, "--human-radius", help="reach of the human's local shift (m)"),
        human_shift: float = typer.Option(1.0, "--human-shift", help="fraction of the remaining gap the human closes (0..1)"),
        shift_target: str = typer.Option("gaussians", "--shift-target",
                                         help="gaussians: close the mesh gap down to the Gaussians' gap; zero: glue contact vertices (the paper's words)"),
        max_shift: float = typer.Option(0.15, "--max-shift", help="ignore contact vertices that would move farther (m)"),
        gap: float = typer.Option(0.001, "--gap", help="contact vertices stop this far (m) outside the other surface"),
        max_edge: float = typer.Option(0.015, "--max-edge", help="subdivide the object mesh until no edge is longer (m)"),
        max_faces: int = typer.Option(200_000, "--max-faces", help="... or until it would exceed this many faces"),
        smplx_dir: Path = typer.Option(None, "--smplx-dir", help="SMPL-X model folder (for SMPL-X bodies)"),
        preview_size: int = typer.Option(512, "--preview-size", help="longer side of each preview panel (px)"),
        force: bool = Force, dry_run: bool = DryRun, device: str = Device,
    ) -> None:
        """Posed human + object meshes, contact made consistent, coloured from the Gaussians."""
        from stages.mesh.stage import STAGE, MeshParams

        ws = resolve_workspace(workspace)
        d = as_path(smplx_dir)
        params = MeshParams(backend=backend, thresh=thresh, object_radius=object_radius, human_radius=human_radius,
                            human_shift=human_shift, shift_target=shift_target, max_shift=max_shift, gap=gap, max_edge=max_edge, max_faces=max_faces, smplx_dir=None if d is None else str(d),
                            preview_size=preview_size)
        run_stage(STAGE, ws, params, force=force, dry_run=dry_run, device=device_choice(device))
