"""Workspaces: one folder per image.  Image ingest (the ``ingest`` stage) and workspace resolution.

Ingest normalizes the user's image to ``input.png`` (EXIF orientation applied; RGBA composited on
white; gray, palette and 16-bit converted to 8-bit RGB; longer side capped at ``--max-size``) and
writes ``camera.json``.  Focal length, in order of precedence:
  1. ``--focal PX`` — pixels of the given image (scaled along with any resize),
  2. the EXIF 35 mm-equivalent focal length (``FocalLengthIn35mmFilm``), 36 mm across the longer side,
  3. a ``--fov`` field of view across the longer side (default 60°).
The principal point is the image centre.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from stages.base import FILE, Stage, StageContext, StageResult, UsageError
from stages.core.camera import DEFAULT_FOV_DEG, Camera

DEFAULT_MAX_SIZE = 1024
DEFAULT_MAX_PIXELS = 200_000_000
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".gif", ".ppm", ".pgm"}


@dataclass
class IngestParams:
    backend: str = "pillow"
    source: Path | None = field(default=None, metadata=FILE)
    max_size: int = DEFAULT_MAX_SIZE
    focal: float | None = None
    fov: float = DEFAULT_FOV_DEG
    max_pixels: int = DEFAULT_MAX_PIXELS


def open_image(path: Path, max_pixels: int = DEFAULT_MAX_PIXELS):
    """Open and fully decode an image with PIL, turning every failure into a one-line UsageError."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.exists():
        raise UsageError(f"{path}: no such file")
    if path.is_dir():
        raise UsageError(f"{path}: is a folder, expected an image file")
    if path.stat().st_size == 0:
        raise UsageError(f"{path}: file is empty (0 bytes); give a PNG or JPEG image")
    old = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # we apply our own limit, on the header, before decoding
    try:
        try:
            im = Image.open(path)
        except UnidentifiedImageError:
            raise UsageError(f"{path}: not an image (PIL cannot identify it); give a PNG or JPEG image") from None
        w, h = im.size
        if w <= 0 or h <= 0:
            raise UsageError(f"{path}: image has zero size ({w}x{h})")
        if w * h > max_pixels:
            raise UsageError(
                f"{path}: image is too large ({w}x{h} = {w * h / 1e6:.0f} MP > {max_pixels / 1e6:.0f} MP); "
                "downscale it first or pass --max-pixels"
            )
        try:
            im.load()
        except (OSError, SyntaxError, ValueError) as e:
            raise UsageError(f"{path}: corrupt or truncated image ({e})") from None
        return im
    finally:
        Image.MAX_IMAGE_PIXELS = old


def exif_focal_35mm(im) -> float | None:
    try:
        exif = im.getexif()
        value = exif.get_ifd(0x8769).get(0xA405) or exif.get(0xA405)
        value = float(value) if value else None
        return value if value and value > 0 else None
    except Exception:
        return None


def run_ingest(ctx: StageContext, p: IngestParams) -> StageResult:
    from PIL import Image, ImageOps

    from stages.core.imageio import pil_to_rgb, write_rgb

    if p.source is None:
        raise UsageError("ingest: no image given")
    if p.max_size < 16:
        raise UsageError(f"--max-size {p.max_size}: must be at least 16 pixels")
    im = open_image(p.source, p.max_pixels)
    focal_35 = exif_focal_35mm(im)
    im = ImageOps.exif_transpose(im)
    w0, h0 = im.size
    rgb = pil_to_rgb(im)
    scale = min(1.0, p.max_size / max(w0, h0))
    if scale < 1.0:
        w, h = max(1, round(w0 * scale)), max(1, round(h0 * scale))
        rgb = pil_to_rgb(Image.fromarray((rgb * 255 + 0.5).astype("uint8")).resize((w, h), Image.LANCZOS))
    h, w = rgb.shape[:2]
    if p.focal is not None:
        if p.focal <= 0:
            raise UsageError(f"--focal {p.focal}: must be a positive focal length in pixels")
        f = p.focal * (w / w0)
        cam, source = Camera(f, f, w / 2, h / 2, w, h), "--focal"
    elif focal_35 is not None:
        cam, source = Camera.from_focal_35mm(w, h, focal_35), f"exif 35mm-equivalent {focal_35:g} mm"
    else:
        if not 1.0 <= p.fov <= 170.0:
            raise UsageError(f"--fov {p.fov}: must be between 1 and 170 degrees")
        cam, source = Camera.from_fov(w, h, p.fov), f"default {p.fov:g}° field of view"
    write_rgb(ctx.output("input.png"), rgb)
    ctx.write_json("camera.json", {**cam.to_dict(), "source": source})
    ctx.log.info("ingested %s (%dx%d -> %dx%d), focal %.1f px from %s", p.source, w0, h0, w, h, cam.fx, source)
    return StageResult(backend="pillow", info={"source": str(p.source), "original_size": [w0, h0], "focal_source": source})


INGEST = Stage(
    name="ingest",
    version="1",
    inputs=(),
    outputs=("input.png", "camera.json"),
    params=IngestParams,
    backends=("pillow",),
    run=run_ingest,
    summary="normalize the image and write the camera",
)


def is_workspace(path: Path) -> bool:
    return path.is_dir() and ((path / "manifest.json").exists() or (path / "input.png").exists())


def resolve_workspace(
    target: Path,
    workspace: Path | None = None,
    *,
    max_size: int = DEFAULT_MAX_SIZE,
    focal: float | None = None,
    fov: float = DEFAULT_FOV_DEG,
    force: bool = False,
    dry_run: bool = False,
) -> Path:
    """``target`` is a workspace folder (returned as is) or an image (ingested into ``workspace``,
    default ``./<image stem>/``).  Raises UsageError with what to do otherwise."""
    from tehor_cli.runner import run_stage

    target = Path(target)
    if target.is_dir():
        if workspace is not None and Path(workspace).resolve() != target.resolve():
            raise UsageError(f"{target} is a workspace folder; -w/--workspace is only for images")
        if not is_workspace(target):
            raise UsageError(f"{target} is not a tehor workspace (no input.png); pass an image to create one")
        return target
    if not target.exists():
        raise UsageError(f"{target}: no such file or workspace")
    ws = Path(workspace) if workspace is not None else Path.cwd() / target.stem
    if ws.exists() and not ws.is_dir():
        raise UsageError(f"workspace {ws} exists and is not a folder; choose another with -w")
    if ws.exists() and any(ws.iterdir()) and not is_workspace(ws):
        raise UsageError(f"{ws} exists, is not empty and is not a tehor workspace; choose another with -w")
    if dry_run and not ws.exists():
        open_image(target)  # still validate
        from tehor_cli.console import info

        info(f"ingest: would create workspace {ws} from {target}")
        return ws
    created = not ws.exists()
    ws.mkdir(parents=True, exist_ok=True)
    params = IngestParams(source=target.resolve(), max_size=max_size, focal=focal, fov=fov)
    try:
        run_stage(INGEST, ws, params, force=force, dry_run=dry_run)
    except UsageError:
        if created:
            _remove_fresh(ws)
        raise
    return ws


def _remove_fresh(ws: Path) -> None:
    """Remove a workspace folder that ingest itself just created and that holds nothing of value."""
    import shutil

    try:
        data = json.loads((ws / "manifest.json").read_text()) if (ws / "manifest.json").exists() else {}
    except ValueError:
        return
    if not data.get("stages"):
        shutil.rmtree(ws, ignore_errors=True)
