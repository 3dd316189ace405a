"""``tehor init-human WS``: fit the body to keypoints + silhouette, make coloured skinned human Gaussians."""

from __future__ import annotations

from pathlib import Path

import typer

from tehor_cli.options import Device, DryRun, Force, WorkspaceArg, as_path, device_choice
from tehor_cli.runner import run_stage
from tehor_cli.workspace import resolve_workspace


def register(app: typer.Typer) -> None:
    @app.command("init-human")
    def init_human(
        workspace: Path = WorkspaceArg,
        mask: Path = typer.Option(None, "--mask", help="human mask image (white = person); default: MediaPipe if "
                                                        "installed, else the fitted body's silhouette"),
        keypoints: Path = typer.Option(None, "--keypoints", help="2D keypoints JSON: COCO-17, COCO-WholeBody "
                                                                  "or OpenPose (feet and hands are fitted when present; "
                                                                  "default: MediaPipe pose if installed)"),
        smplx_dir: Path = typer.Option(None, "--smplx-dir", help="folder with your SMPL-X model files "
                                                                  "(SMPLX_NEUTRAL.npz): use SMPL-X instead of Anny"),
        smplx_params: Path = typer.Option(None, "--smplx-params", help="import SMPL-X parameters (Multi-HMR / "
                                                                        "Open3DHOI .npz/.json/.pkl): skips the fit"),
        body_params: Path = typer.Option(None, "--body-params", help="import a body in tehor's body.npz format (another "
                                                                      "workspace's human/ or optimize/body.npz, a "
                                                                      "dataset's ground truth): skips the fit"),
        gaussians: Path = typer.Option(None, "--gaussians", help="import canonical Gaussians (3DGS PLY, rest pose: "
                                                                  "SMPL-X's own frame with --smplx-dir, like LHM; "
                                                                  "else tehor's body frame): skips the colouring"),
        body_model: str = typer.Option("auto", "--body-model", help="auto|anny|smplx (auto: smplx with --smplx-dir)"),
        n_gaussians: int = typer.Option(40_000, "--n-gaussians", help="number of human Gaussians"),
        steps: int = typer.Option(150, "--steps", help="fitting steps after the multi-start"),
        silhouette_steps: int = typer.Option(100, "--silhouette-steps", help="last steps that also fit the silhouette "
                                                                            "and the shape (0: keypoints only)"),
        starts: int = typer.Option(3, "--starts", help="yaw multi-start count (monocular keypoints leave the turn's "
                                                       "sign ambiguous; the best start is kept)"),
        pose_starts: str = typer.Option("auto", "--pose-starts", help="pose families tried at every yaw start: auto "
                                        "(standing, sitting, right/left_leg_raised, arms_forward, forearms_forward; "
                                        "caption.json's text favours matching ones) or a comma list"),
        front_margin: float = typer.Option(0.1, "--front-margin", help="a hand caption.json puts in contact may have "
                                           "its upper arm flipped in depth to the body's front (monocular keypoints "
                                           "cannot tell the two apart) for up to this fraction more fit energy; "
                                           "0 turns the flip off"),
        backend: str = typer.Option("auto", "--backend", help="auto|fit|import (auto: import with --smplx-params "
                                                              "or --body-params)"),
        seed: int = typer.Option(0, "--seed", help="random seed (anchor sampling)"),
        force: bool = Force, dry_run: bool = DryRun, device: str = Device,
    ) -> None:
        """Fit the body (Anny, or SMPL-X with --smplx-dir) and make the human Gaussians (paper §3.2)."""
        from stages.human.stage import STAGE, HumanParams

        ws = resolve_workspace(workspace)
        d = as_path(smplx_dir)
        params = HumanParams(backend=backend, mask=as_path(mask), keypoints=as_path(keypoints),
                             smplx_params=as_path(smplx_params),
                             body_params=as_path(body_params), gaussians=as_path(gaussians),
                             smplx_dir=None if d is None else str(d), body_model=body_model, n_gaussians=n_gaussians,
                             steps=steps, silhouette_steps=silhouette_steps, starts=starts, pose_starts=pose_starts,
                             front_margin=front_margin, seed=seed)
        run_stage(STAGE, ws, params, force=force, dry_run=dry_run, device=device_choice(device))
