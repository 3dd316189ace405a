"""Where the object's shape comes from: a user mesh, an external generator command, or a primitive.

Every path ends in a validated, canonical (centred, unit bbox diagonal) ``trimesh.Trimesh``.
"""

from __future__ import annotations

import shlex
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.core.mesh_io import MESH_SUFFIXES, CanonicalMesh, canonicalize, load_mesh
from stages.object.primitives import PRIMITIVE_KINDS, kind_for_object, primitive_mesh


class ShapeError(ValueError):
    """Bad shape flags or a generator that failed; ``usage`` tells user error from generator failure."""

    def __init__(self, message: str, usage: bool = True):
        super().__init__(message)
        self.usage = usage


@dataclass
class ShapeResult:
    """canonical: the canonical mesh + its recorded scale; source: 'mesh:<file>' | 'command' | 'primitive:<kind>'."""

    canonical: CanonicalMesh
    source: str


def shape_from_primitive(kind: str, object_word: str | None, mask_aspect: float) -> ShapeResult:
    """``--primitive box|cylinder|sphere|auto`` sized from the mask aspect (height / width)."""
    if kind == "auto":
        kind = kind_for_object(object_word)
    if kind not in PRIMITIVE_KINDS:
        raise ShapeError(f"--primitive {kind}: choose box, cylinder, sphere or auto")
    mesh = primitive_mesh(kind, mask_aspect)
    return ShapeResult(CanonicalMesh(mesh=mesh, scale=1.0, center=np.zeros(3)), f"primitive:{kind}")


def shape_from_file(path: Path) -> ShapeResult:
    from stages.core.mesh_io import MeshInvalid

    try:
        mesh = load_mesh(path)
    except MeshInvalid as e:
        raise ShapeError(f"--mesh {e}") from None
    return ShapeResult(canonicalize(mesh), f"mesh:{Path(path).name}")


def run_generator(command: str, image_path: Path, out_dir: Path, timeout_s: float = 3600.0, log=None) -> ShapeResult:
    """Run ``--command "…{image}…{out}…"``: ``{image}`` = the object image (white background),
    ``{out}`` = the mesh path it must write (``…/generated.obj``; any supported suffix with the
    same stem is accepted), ``{out_dir}`` = its folder.  Runs through the shell."""
    from stages.core.mesh_io import MeshInvalid

    if "{out}" not in command and "{out_dir}" not in command:
        raise ShapeError('--command must contain {out} (the mesh file to write), e.g. --command "gen {image} {out}"')
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / "generated.obj"
    try:
        line = command.format(image=shlex.quote(str(image_path)), out=shlex.quote(str(out)), out_dir=shlex.quote(str(out_dir)))
    except (KeyError, IndexError, ValueError) as e:
        raise ShapeError(f"--command: bad placeholder ({e}); use {{image}}, {{out}} and {{out_dir}} only") from None
    if log is not None:
        log.info("object generator: %s", line)
    try:
        proc = subprocess.run(line, shell=True, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise ShapeError(f"--command timed out after {timeout_s:.0f} s: {command}", usage=False) from None
    if log is not None and (proc.stdout or proc.stderr):
        log.info("generator stdout:\n%s\ngenerator stderr:\n%s", proc.stdout[-4000:], proc.stderr[-4000:])
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or proc.stdout.strip().splitlines() or [""])[-1][:200]
        raise ShapeError(f"--command exited with status {proc.returncode}: {last}", usage=False)
    found = [p for p in sorted(out_dir.glob("generated.*")) if p.suffix.lower() in MESH_SUFFIXES]
    if not found:
        raise ShapeError(f"--command finished but wrote no mesh at {out} (or generated.glb/.ply/.off)", usage=False)
    try:
        mesh = load_mesh(found[0])
    except MeshInvalid as e:
        raise ShapeError(f"--command produced an unusable mesh: {e}", usage=False) from None
    return ShapeResult(canonicalize(mesh), "command")


def object_image(image: np.ndarray, mask: np.ndarray, margin: float = 0.15, size: int = 512) -> np.ndarray:
    """The object on a white background, cropped square around its mask and resized (InstantMesh-style input)."""
    import cv2

    ys, xs = np.nonzero(mask)
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    side = int(max(x1 - x0, y1 - y0) * (1 + 2 * margin)) + 1
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    canvas = np.ones((side, side, 3), np.float32)
    white = np.where(mask[..., None], image, 1.0).astype(np.float32)
    sx0, sy0 = int(round(cx - side / 2)), int(round(cy - side / 2))
    h, w = mask.shape
    ix0, iy0, ix1, iy1 = max(sx0, 0), max(sy0, 0), min(sx0 + side, w), min(sy0 + side, h)
    canvas[iy0 - sy0:iy1 - sy0, ix0 - sx0:ix1 - sx0] = white[iy0:iy1, ix0:ix1]
    return cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA)
