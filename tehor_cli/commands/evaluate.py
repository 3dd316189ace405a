"""``tehor evaluate WS --gt DIR`` (metrics -> WS/eval.json) and ``tehor evaluate --summary WS...`` (a table)."""

from __future__ import annotations

from pathlib import Path

import typer

from tehor_cli.options import Device, DryRun, Force, as_path, device_choice


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.4g}"


def _summary(workspaces: list[Path], by: str | None, csv: Path | None) -> None:
    from rich.table import Table

    from stages.evaluate.summary import summarize, write_csv
    from tehor_cli.console import out, warn

    s = summarize(workspaces, by=by)
    table = Table(title=f"tehor evaluate: {sum(len(v) for v in s.groups.values())} evaluated, {len(s.failures)} failed"
                  + (f", by {by}" if by else ""))
    for col in ("group", "metric", "mean", "median", "count", "null"):
        table.add_column(col, justify="left" if col in ("group", "metric") else "right")
    for r in s.rows:
        table.add_row(r["group"], r["metric"], _fmt(r["mean"]), _fmt(r["median"]), str(r["count"]), str(r["n_null"]))
    out.print(table)
    for name, values in s.conventions.items():
        if len(values) > 1:
            warn(f"samples mix {name} conventions: {' / '.join(values)}")
    if s.failures:
        out.print(f"[bold red]{len(s.failures)} failed[/] (not in the table):")
        for ws, reason in s.failures:
            out.print(f"  {ws}: {reason}", soft_wrap=True, markup=False)
    if csv is not None:
        write_csv(s, csv)
        out.print(f"wrote {csv}")


def register(app: typer.Typer) -> None:
    @app.command("evaluate")
    def evaluate(
        workspaces: list[Path] = typer.Argument(..., help="the workspace (or, with --summary, several)", show_default=False),
        gt: Path = typer.Option(None, "--gt", help="GT folder: human_mesh.*, object_mesh.*, [human_contact.npy, meta.json] "
                                "(default WS/gt when present)"),
        align: str = typer.Option("root", "--align", help="root (pelvis translation, the paper) | procrustes "
                                  "(similarity on human+object, CHORE/BEHAVE) | none"),
        gaussians: bool = typer.Option(False, "--gaussians", help="score the Gaussian centres (the paper's dagger rows)"),
        samples: int = typer.Option(10000, "--samples", help="surface samples per mesh for the Chamfer distance"),
        seed: int = typer.Option(0, "--seed", help="sampling seed"),
        contact_thresh: float = typer.Option(0.05, "--contact-thresh", help="contact distance (m)"),
        no_contact: str = typer.Option("skip", "--no-contact", help="GT without contact: skip (F1 null) | score "
                                       "(1 if nothing predicted, else 0)"),
        cd_mode: str = typer.Option("points", "--cd-mode", help="points (sample-to-sample) | surface (samples to surface)"),
        clip_model: Path = typer.Option(None, "--clip-model", help="local CLIP folder: CLIPScore on 4 renders"),
        vqa_model: Path = typer.Option(None, "--vqa-model", help="local InstructBLIP/BLIP-2 folder: VQAScore on 4 renders"),
        text: str = typer.Option(None, "--text", help="description for CLIP/VQA (default: caption.json holistic)"),
        summary: bool = typer.Option(False, "--summary", help="print a table over the given workspaces' eval.json"),
        by: str = typer.Option(None, "--by", help="with --summary: group by a field (contact, meta.category, ...)"),
        csv: Path = typer.Option(None, "--csv", help="with --summary: also write the table as CSV"),
        import_dataset: str = typer.Option(None, "--import", help="open3dhoi | behave: create WS (with WS/gt) from "
                                           "the dataset sample given by --sample, then stop"),
        sample: Path = typer.Option(None, "--sample", help="with --import: the dataset sample / frame folder"),
        smplx_dir: Path = typer.Option(None, "--smplx-dir", help="with --import open3dhoi: SMPL-X model folder"),
        kinect: str = typer.Option("k1", "--kinect", help="with --import behave: which Kinect's image (k0..k3)"),
        calib: Path = typer.Option(None, "--calib", help="with --import behave: JSON {R, t} k1 -> that Kinect"),
        intrinsics: Path = typer.Option(None, "--intrinsics", help="with --import behave: JSON {fx, fy, cx, cy}"),
        force: bool = Force, dry_run: bool = DryRun, device: str = Device,
    ) -> None:
        """Score a reconstruction against GT meshes (CD, contact F1, collision), or summarize many."""
        from stages.base import UsageError

        if summary:
            _summary([Path(w) for w in workspaces], by, as_path(csv))
            return
        if import_dataset is not None:
            _import(import_dataset, workspaces, sample, smplx_dir, kinect, calib, intrinsics, force)
            return
        if by is not None or csv is not None:
            raise UsageError("--by and --csv only go with --summary")
        if len(workspaces) != 1:
            raise UsageError(f"evaluate takes one workspace (got {len(workspaces)}); use --summary for several")
        from stages.evaluate.gt import gt_files
        from stages.evaluate.stage import STAGE, EvalParams
        from tehor_cli.runner import run_stage
        from tehor_cli.workspace import resolve_workspace

        ws = resolve_workspace(workspaces[0])
        gt_dir = as_path(gt)
        if gt_dir is None and (ws / "gt").is_dir():
            gt_dir = ws / "gt"
        files = tuple(str(f) for f in gt_files(gt_dir)) if gt_dir is not None else ()
        params = EvalParams(
            gt=None if gt_dir is None else str(gt_dir), gt_files=files, align=align, samples=samples, seed=seed,
            contact_thresh=contact_thresh, no_contact=no_contact, cd_mode=cd_mode, gaussians=gaussians,
            clip_model=None if clip_model is None else str(as_path(clip_model)),
            vqa_model=None if vqa_model is None else str(as_path(vqa_model)), text=text,
        )
        outcome = run_stage(STAGE, ws, params, force=force, dry_run=dry_run, device=device_choice(device))
        if outcome.ran or (ws / "eval.json").is_file():
            _print_result(ws / "eval.json")


def _import(dataset, workspaces, sample, smplx_dir, kinect, calib, intrinsics, force) -> None:
    from stages.base import UsageError
    from stages.evaluate.datasets import import_sample
    from tehor_cli.console import out

    if len(workspaces) != 1 or sample is None:
        raise UsageError("--import needs one workspace folder to create and --sample DIR")
    ws = import_sample(dataset, as_path(sample), as_path(workspaces[0]), force=force,
                       smplx_dir=None if smplx_dir is None else str(as_path(smplx_dir)), kinect=kinect,
                       calib=as_path(calib), intrinsics=as_path(intrinsics))
    out.print(f"created {ws} (GT in {ws / 'gt'}); run the pipeline, then `tehor evaluate {ws}`")


def _print_result(path: Path) -> None:
    import json

    from tehor_cli.console import out

    if not path.is_file():
        return
    r = json.loads(path.read_text())
    keys = ("cd_human_cm", "cd_object_cm", "contact_precision", "contact_recall", "contact_f1", "collision")
    shown = "  ".join(f"{k}={_fmt(r.get(k))}" for k in keys if k in r)
    ta = r.get("text_alignment") or {}
    shown += "".join(f"  {k}={_fmt(ta.get(k))}" for k in ("clipscore", "vqascore") if k in ta)
    out.print(shown)
