"""The ground-truth folder that ``tehor evaluate --gt DIR`` reads.

Layout (dataset adapters write it; any tool can)::

    DIR/human_mesh.<obj|ply|glb|...>   GT human surface (world = the input camera frame, metres)
    DIR/object_mesh.<...>              GT object surface
    DIR/human_contact.npy              optional: one bool per GT human vertex
    DIR/meta.json                      optional: {"pelvis": [x, y, z] (GT root joint, for --align root),
                                        "dataset", "sample", "category", "contact": bool, ...}
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.base import UsageError

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")


def _find(gt_dir: Path, stem: str) -> Path | None:
    for suffix in MESH_SUFFIXES:
        p = gt_dir / f"{stem}{suffix}"
        if p.is_file():
            return p
    return None


def gt_files(gt_dir: Path) -> tuple[Path, ...]:
    """The GT files present in ``gt_dir`` (meshes first); UsageError naming what is missing."""
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise UsageError(f"--gt {gt_dir}: not a folder (it must hold human_mesh.* and object_mesh.*)")
    found = []
    for stem in ("human_mesh", "object_mesh"):
        p = _find(gt_dir, stem)
        if p is None:
            raise UsageError(f"--gt {gt_dir}: no {stem}.* ({', '.join(MESH_SUFFIXES)}) in the folder")
        found.append(p)
    for name in ("human_contact.npy", "meta.json"):
        if (gt_dir / name).is_file():
            found.append(gt_dir / name)
    return tuple(found)


@dataclass
class GroundTruth:
    human_v: np.ndarray  # (Vg, 3)
    human_f: np.ndarray  # (Fg, 3)
    object_v: np.ndarray
    object_f: np.ndarray
    contact: np.ndarray | None = None  # (Vg,) bool labels, when given
    meta: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)


def load_gt(files: tuple[Path, ...] | list[Path]) -> GroundTruth:
    """Read the files listed by :func:`gt_files`.  UsageError on unreadable/inconsistent content."""
    from stages.core.geometry import as_vf, load_mesh

    by_name = {Path(p).name: Path(p) for p in files}
    meshes = {}
    for stem in ("human_mesh", "object_mesh"):
        path = next((p for n, p in by_name.items() if n.startswith(stem + ".")), None)
        if path is None:
            raise UsageError(f"GT: no {stem}.* given")
        try:
            meshes[stem] = as_vf(load_mesh(path))
        except ValueError as e:
            raise UsageError(f"GT {e}") from None
    contact = None
    if "human_contact.npy" in by_name:
        path = by_name["human_contact.npy"]
        try:
            contact = np.load(path, allow_pickle=False).reshape(-1).astype(bool)
        except (OSError, ValueError) as e:
            raise UsageError(f"{path}: not a readable .npy of bools ({e})") from None
        n = len(meshes["human_mesh"][0])
        if len(contact) != n:
            raise UsageError(f"{path}: {len(contact)} labels but the GT human mesh has {n} vertices (one bool per vertex)")
    meta = {}
    if "meta.json" in by_name:
        try:
            meta = json.loads(by_name["meta.json"].read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise UsageError(f"{by_name['meta.json']}: not valid JSON ({e})") from None
        if "pelvis" in meta and np.asarray(meta["pelvis"], dtype=float).shape != (3,):
            raise UsageError(f"{by_name['meta.json']}: pelvis must be [x, y, z]")
    return GroundTruth(*meshes["human_mesh"], *meshes["object_mesh"], contact=contact, meta=meta,
                       files={k: str(v) for k, v in by_name.items()})
