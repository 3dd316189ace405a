"""``tehor optimize WS``: text-guided joint optimization of the human and the object (paper §3.3, §S6.2)."""

from __future__ import annotations

from pathlib import Path

import typer

from tehor_cli.options import Device, DryRun, Force, WorkspaceArg, as_path, device_choice
from tehor_cli.runner import run_stage
from tehor_cli.workspace import resolve_workspace


def register(app: typer.Typer) -> None:
    @app.command("optimize")
    def optimize(
        workspace: Path = WorkspaceArg,
        guidance: str = typer.Option("auto", "--guidance", help="auto | sds | clip | none (text guidance of L_appr)"),
        sd_model: str = typer.Option(None, "--sd-model", help="Stable Diffusion folder (diffusers layout) or cached hub id "
                                     "(default stabilityai/stable-diffusion-2-1-base when cached)"),
        clip_model: Path = typer.Option(None, "--clip-model", help="CLIP model folder for --guidance clip"),
        steps: int = typer.Option(None, "--steps", help="optimization steps N (default: 200, the paper's, with text "
                                  "guidance; 80 without it)"),
        lr_object_pose: float = typer.Option(1e-2, "--lr-object-pose", help="Adam lr of the object R, t, s"),
        lr_object_depth: float = typer.Option(1e-2, "--lr-object-depth",
                                              help="Adam lr of the object's depth along its viewing rays (log scale)"),
        lr_human_pose: float = typer.Option(1e-4, "--lr-human-pose", help="Adam lr of body pose/shape/orient/transl"),
        lr_contact_limbs: float = typer.Option(3e-3, "--lr-contact-limbs",
                                               help="Adam lr of the joints of the limbs that carry the caption's contact "
                                               "parts (a hand: clavicle to elbow); 0 holds them"),
        lr_gaussians: float = typer.Option(1e-4, "--lr-gaussians", help="Adam lr of the Gaussian attributes"),
        lr_decay: float = typer.Option(0.1, "--lr-decay", help="final/initial lr ratio of the exponential decay"),
        paper_lrs: bool = typer.Option(False, "--paper-lrs", help="use the paper's lrs (1e-2, 1e-4, 1e-4; object depth 1e-2; contact limbs 1e-4)"),
        w_rgb: float = typer.Option(1.0, "--w-rgb", help="weight of the front-view RGB MSE"),
        w_mask: float = typer.Option(1.0, "--w-mask", help="weight of the silhouette MSE"),
        w_appr: float = typer.Option(1.0, "--w-appr", help="weight of L_appr (SDS / CLIP)"),
        w_contact: float = typer.Option(0.01, "--w-contact", help="weight of L_contact (metres; see LossWeights)"),
        w_collision: float = typer.Option(1.0, "--w-collision", help="weight of L_collision (mean penetration depth, m)"),
        w_relation: float = typer.Option(1.0, "--w-relation", help="weight of L_relation (captions without contact parts)"),
        w_relation_contact: float = typer.Option(0.1, "--w-relation-contact",
                                                 help="weight of L_relation when the caption names contact parts"),
        lr_object_pose_noncontact: float = typer.Option(None, "--lr-object-pose-noncontact",
                                                        help="object pose lr for captions without contact parts "
                                                        "(default: --lr-object-pose)"),
        relation: str = typer.Option("auto", "--relation", help="off | auto | on: text relation prior from caption.json "
                                     "(auto: on when the caption has relations, parsed on the fly if needed)"),
        relation_dof: str = typer.Option("depth", "--relation-dof",
                                         help="what L_relation moves: depth (the object along its viewing rays only) | full"),
        relation_depth_prior: float = typer.Option(0.1, "--relation-depth-prior",
                                                   help="weight of log_depth^2 in L_relation (keeps the init depth unless the text disagrees clearly)"),
        tau: float = typer.Option(0.10, "--tau", help="contact threshold τ (m; paper 0.10), the final one with --tau-start"),
        tau_start: float = typer.Option(None, "--tau-start", help="coarse-to-fine: initial contact τ (m), annealed to "
                                        "--tau (default: off, the paper's fixed τ)"),
        tau_anneal: float = typer.Option(0.5, "--tau-anneal", help="share of the steps over which τ anneals"),
        contact_object_grad: float = typer.Option(None, "--contact-object-grad",
                                                  help="scale of L_contact's gradient on the object, >= 0 (default: 0.03 "
                                                  "when init-object set the depth from the human contact, else 1)"),
        collision_object_grad: float = typer.Option(None, "--collision-object-grad",
                                                    help="scale of L_collision's gradient on the object, >= 0 (default: "
                                                    "0.1 when init-object set the depth from the human contact, else 1)"),
        mask_mode: str = typer.Option("composite", "--mask-mode",
                                      help="L_mask: composite (each group's visible alpha) | amodal (each group "
                                      "rendered alone, its error ignored on the other's mask)"),
        guidance_scale: float = typer.Option(15.0, "--guidance-scale", help="classifier-free guidance scale (SDS)"),
        t_min: float = typer.Option(0.02, "--t-min", help="smallest SDS noise level (fraction of T)"),
        t_max: float = typer.Option(0.98, "--t-max", help="largest SDS noise level (fraction of T)"),
        grad_clip: float = typer.Option(1.0, "--grad-clip", help="max L2 norm of the SDS latent gradient"),
        upper_body_prob: float = typer.Option(0.5, "--upper-body-prob", help="share of upper-body novel views"),
        resolution: int = typer.Option(None, "--resolution", help="front-view longer side (default 256 CPU, 512 CUDA)"),
        renderer: str = typer.Option("auto", "--renderer", help="auto | cpu | torch | gsplat"),
        seed: int = typer.Option(0, "--seed", help="random seed (views, SDS noise); CPU runs are bit-reproducible"),
        sdf_every: int = typer.Option(10, "--sdf-every", help="rebuild the posed human's SDF every K steps"),
        checkpoint_every: int = typer.Option(50, "--checkpoint-every", help="save a resume checkpoint every K steps (0: off)"),
        resume: bool = typer.Option(False, "--resume", help="continue from the last checkpoint of this workspace"),
        smplx_dir: Path = typer.Option(None, "--smplx-dir", help="SMPL-X model folder (for SMPL-X bodies)"),
        turntable_frames: int = typer.Option(24, "--turntable-frames", help="frames of turntable.gif"),
        force: bool = Force, dry_run: bool = DryRun, device: str = Device,
    ) -> None:
        """Optimize human pose/shape, object pose and both Gaussian sets: recon + appearance + contact + collision."""
        from stages.optimize.stage import STAGE, OptimizeParams

        ws = resolve_workspace(workspace)
        clip = as_path(clip_model)
        smplx = as_path(smplx_dir)
        params = OptimizeParams(
            backend=guidance, sd_model=sd_model, clip_model=None if clip is None else str(clip), steps=steps,
            lr_object_pose=lr_object_pose, lr_object_depth=lr_object_depth, lr_human_pose=lr_human_pose,
            lr_contact_limbs=lr_contact_limbs, lr_gaussians=lr_gaussians, lr_decay=lr_decay,
            paper_lrs=paper_lrs, w_rgb=w_rgb, w_mask=w_mask, w_appr=w_appr, w_contact=w_contact,
            w_collision=w_collision, w_relation=w_relation, relation=relation, relation_dof=relation_dof, relation_depth_prior=relation_depth_prior,
            w_relation_contact=w_relation_contact, lr_object_pose_noncontact=lr_object_pose_noncontact, tau=tau,
            tau_start=tau_start, tau_anneal=tau_anneal, contact_object_grad=contact_object_grad,
            collision_object_grad=collision_object_grad,
            mask_mode=mask_mode, guidance_scale=guidance_scale, t_min=t_min, t_max=t_max, grad_clip=grad_clip,
            upper_body_prob=upper_body_prob, resolution=resolution, renderer=renderer, seed=seed,
            sdf_every=sdf_every, checkpoint_every=checkpoint_every, resume=resume,
            smplx_dir=None if smplx is None else str(smplx), turntable_frames=turntable_frames,
        )
        run_stage(STAGE, ws, params, force=force, dry_run=dry_run, device=device_choice(device))
