"""``tehor caption IMG|WS [IMG|WS ...]``: object, holistic sentence and contact parts -> caption.json.

Each image is ingested into its workspace (``./<stem>/``, or ``-w`` for a single image), then the
caption stage runs.  A batch reuses one API client / one loaded model and shows ``[i/n]`` progress;
an image whose caption fails is reported and the rest go on (exit 1 at the end); a usage error
(bad flag, bad key) stops the batch at once.
"""

from __future__ import annotations

from pathlib import Path

import typer

from stages.base import StageFailed, UsageError
from tehor_cli.console import info, warn
from tehor_cli.options import (
    Device,
    DryRun,
    Focal,
    Force,
    Fov,
    MaxSize,
    WorkspaceOpt,
    as_path,
    device_choice,
)
from tehor_cli.runner import run_stage
from tehor_cli.workspace import resolve_workspace


def register(app: typer.Typer) -> None:
    @app.command("caption")
    def caption(
        targets: list[Path] = typer.Argument(..., help="images (each creates ./<stem>/) or workspace folders",
                                             show_default=False),
        backend: str = typer.Option("auto", "--backend", "-b",
                                    help="auto|manual|openai|hf (auto: typed fields -> manual, --model DIR -> hf, "
                                         "--base-url/--model NAME -> openai)"),
        object_: str = typer.Option(None, "--object", help="manual: the interacting object, e.g. 'chair'"),
        description: str = typer.Option(None, "--description", help="manual: one sentence, the holistic prompt"),
        contact: str = typer.Option(None, "--contact", help="manual: 'left hand, right hand' or 'none'"),
        from_file: Path = typer.Option(None, "--from", help="manual: JSON/YAML file with object, description, contact"),
        model: str = typer.Option(None, "--model", help="openai: model name (default gpt-4o); hf: local model directory"),
        base_url: str = typer.Option(None, "--base-url", help="openai: OpenAI-compatible endpoint (default https://api.openai.com/v1)"),
        api_key_env: str = typer.Option("OPENAI_API_KEY", "--api-key-env", help="openai: environment variable holding the API key"),
        timeout: float = typer.Option(60.0, "--timeout", help="openai: seconds per request"),
        retries: int = typer.Option(3, "--retries", help="openai: retries on 429/5xx/timeouts (exponential backoff)"),
        max_new_tokens: int = typer.Option(128, "--max-new-tokens", help="hf: answer length limit"),
        relation_matcher: str = typer.Option("auto", "--relation-matcher",
                                             help="auto|rules|embedding|off: how interaction relations are parsed"),
        edit: bool = typer.Option(False, "--edit", help="open the result in $EDITOR for a human fix (validated again)"),
        workspace: Path = WorkspaceOpt,
        force: bool = Force,
        dry_run: bool = DryRun,
        device: str = Device,
        max_size: int = MaxSize,
        focal: float = Focal,
        fov: float = Fov,
    ) -> None:
        """Describe the interaction: object, holistic prompt and contacting body parts (paper §3.2, §S5)."""
        from stages.caption.stage import STAGE, CaptionParams
        if workspace is not None and len(targets) > 1:
            raise UsageError("-w/--workspace names one workspace; give one image with it (a batch uses ./<stem>/)")
        typed = any(v is not None for v in (object_, description, contact))
        if typed and len(targets) > 1:
            raise UsageError("--object/--description/--contact describe one image; caption a batch with --backend openai|hf")
        params = CaptionParams(
            backend=backend, object=object_, description=description, contact=contact, from_file=as_path(from_file),
            model=model, base_url=base_url, api_key_env=api_key_env, timeout=timeout, retries=retries,
            max_new_tokens=max_new_tokens, relation_matcher=relation_matcher, edit=edit,
        )
        dev = device_choice(device)
        failed: list[str] = []
        for i, target in enumerate(targets, 1):
            if len(targets) > 1:
                info(f"[bold][{i}/{len(targets)}][/] {target}")
            ws = resolve_workspace(target, as_path(workspace), max_size=max_size, focal=focal, fov=fov,
                                   force=force, dry_run=dry_run)
            if dry_run and not ws.exists():
                info(f"caption: would run in the new workspace {ws} ({STAGE.backend_for(params, ws)} backend)")
                continue
            try:
                run_stage(STAGE, ws, params, force=force, dry_run=dry_run, device=dev)
            except StageFailed as e:
                if len(targets) == 1:
                    raise
                warn(f"{target}: {e}")
                failed.append(str(target))
        if failed:
            raise StageFailed(f"caption failed for {len(failed)} of {len(targets)} images: {', '.join(failed)}")
