"""`tehor to-mesh`: posed, contact-consistent, coloured human and object meshes (paper section 3.4).

Reads ``optimize/body.npz`` (the human), ``optimize/object_pose.json`` + ``object/mesh.obj|glb``
(the object, ``x_world = s R x_canon + t``) and, when present, the posed Gaussians
``optimize/human.ply`` / ``optimize/object.ply`` (contact regions and vertex colours).  Writes
``mesh/human_mesh.obj``, ``mesh/object_mesh.obj`` (vertex colours, world frame, metres; the human
keeps the body model's vertex order), ``mesh/scene.glb``, ``mesh/preview.png`` (front view from the
input camera | side view) and ``mesh/mesh_info.json`` (pelvis, body model, what the shift did).

Backends: ``contact-shift`` (the paper) and ``direct`` (no shift; the ablation of table S-g2m).
Without Gaussians the contact regions come from the meshes' own vertices.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.base import BackendUnavailable, Stage, StageContext, StageFailed, StageResult, UsageError
from stages.mesh.contact_shift import ShiftParams, contact_consistent_shift

OBJECT_MESH_NAMES = ("object/mesh.obj", "object/mesh.glb", "object/mesh.ply")
HUMAN_DEFAULT_RGB = (0.75, 0.62, 0.55)


@dataclass
class MeshParams:
    backend: str = "contact-shift"  # contact-shift | direct
    thresh: float = 0.05  # Gaussians closer than this (m) are in contact (paper: 5 cm)
    object_radius: float = 0.05  # how far the object's local shift reaches (m, along the surface)
    human_radius: float = 0.05  # how far the human's local shift reaches (m)
    human_shift: float = 1.0  # fraction of the remaining gap closed by moving the human (0: object only)
    shift_target: str = "gaussians"  # gaussians: close the mesh gap down to the Gaussians' gap | zero: glue (paper's words)
    max_shift: float = 0.15  # contact handles that would move farther than this (m) are ignored
    gap: float = 0.001  # contact vertices stop this far (m) outside the other surface (0 = exactly on it)
    max_edge: float = 0.015  # contact-shift: the object mesh is subdivided until no edge is longer (m)
    max_faces: int = 200_000  # ... or until one more 1-to-4 round would exceed this many object faces
    smplx_dir: str | None = None  # SMPL-X model folder when optimize/body.npz is an SMPL-X body
    preview_size: int = 512  # longer side of each preview panel (pixels)


def object_mesh_input(ws: Path) -> str:
    for rel in OBJECT_MESH_NAMES:
        if (ws / rel).is_file():
            return rel
    return OBJECT_MESH_NAMES[0]


def _dynamic_inputs(p: MeshParams, ws: Path) -> list[str]:
    return [object_mesh_input(ws)]


def _check(p: MeshParams) -> None:
    if p.backend not in STAGE.backends:
        raise UsageError(f"to-mesh: unknown backend {p.backend!r}; choose {' | '.join(STAGE.backends)}")
    for name in ("thresh", "object_radius", "human_radius", "max_shift"):
        if not getattr(p, name) > 0:
            raise UsageError(f"to-mesh: --{name.replace('_', '-')} must be > 0 (got {getattr(p, name)})")
    if not 0.0 <= p.gap < p.thresh:
        raise UsageError(f"to-mesh: --gap must be in [0, --thresh) (got {p.gap})")
    if p.shift_target not in ("gaussians", "zero"):
        raise UsageError(f"to-mesh: --shift-target must be gaussians or zero (got {p.shift_target!r})")
    if not 0.0 <= p.human_shift <= 1.0:
        raise UsageError(f"to-mesh: --human-shift must be in [0, 1] (got {p.human_shift})")
    if not p.max_edge > 0:
        raise UsageError(f"to-mesh: --max-edge must be > 0 (got {p.max_edge})")
    if p.max_faces < 1:
        raise UsageError(f"to-mesh: --max-faces must be >= 1 (got {p.max_faces})")
    if p.preview_size < 16:
        raise UsageError(f"to-mesh: --preview-size must be >= 16 (got {p.preview_size})")


def posed_human(ctx: StageContext, smplx_dir: str | None):
    """(vertices (V,3) float64, faces (F,3) int64, pelvis (3,), body model name) from optimize/body.npz."""
    import torch

    from stages.core.body import BodyParams, load_body_model

    path = ctx.input("optimize/body.npz")
    try:
        params = BodyParams.load(path)
    except ValueError as e:
        raise UsageError(f"{e}; rerun `tehor optimize`") from None
    if params.model == "smplx" and not smplx_dir:
        raise BackendUnavailable(f"{path} is an SMPL-X body: to-mesh needs the SMPL-X model files",
                                 hint="pass --smplx-dir DIR (a folder with SMPLX_NEUTRAL.npz)")
    try:
        body = load_body_model(params.model, smplx_dir=smplx_dir)
        body.check_params(params)
    except ValueError as e:
        raise UsageError(f"{path}: {e}") from None
    with torch.no_grad():
        out = body.forward(params)
    verts = out.vertices.double().cpu().numpy()
    pelvis = out.joints[body.joint_index("pelvis")].double().cpu().numpy()
    return verts, body.faces.cpu().numpy().astype(np.int64), pelvis, params.model


def posed_object(ctx: StageContext):
    """(trimesh.Trimesh in world space with its canonical colours or None) from object mesh + optimized pose."""
    from stages.core.mesh_io import MeshInvalid, load_mesh, vertex_colors
    from stages.object.pose import PoseFileError, apply_pose, load_object_pose

    rel = object_mesh_input(ctx.ws)
    try:
        mesh = load_mesh(ctx.input(rel))
    except MeshInvalid as e:
        raise UsageError(f"{e}; rerun `tehor init-object`") from None
    try:
        R, t, s = load_object_pose(ctx.input("optimize/object_pose.json"))
    except PoseFileError as e:
        raise UsageError(f"{e}; rerun `tehor optimize`") from None
    colors = vertex_colors(mesh)
    verts = apply_pose(np.asarray(mesh.vertices, np.float64), R, t, s)
    return verts, np.asarray(mesh.faces, np.int64), colors


def _gaussians(ctx: StageContext, rel: str):
    from stages.mesh.colors import read_gaussian_points

    if not ctx.has(rel):
        return None
    try:
        return read_gaussian_points(ctx.ws / rel)
    except ValueError as e:
        raise UsageError(f"{e}; rerun `tehor optimize`") from None


def _refine_object(ov: np.ndarray, of: np.ndarray, colors: np.ndarray | None, p: MeshParams, info: dict):
    """Subdivide the posed object (V,3)/(F,3) so the shift's handles are local (see stages.mesh.subdivide).
    The first V vertices stay the canonical ones, in order; colours (V,3) are interpolated."""
    from stages.mesh.subdivide import longest_edge, subdivide_to_edge

    before = longest_edge(ov, of)
    ref = subdivide_to_edge(ov, of, p.max_edge, p.max_faces, attributes=colors)
    info["object_refine"] = {"rounds": ref.rounds, "faces_before": int(len(of)), "faces_after": int(len(ref.faces)),
                             "max_edge_before_m": before, "max_edge_after_m": ref.max_edge}
    return ref.vertices, ref.faces, ref.attributes


def run(ctx: StageContext, p: MeshParams) -> StageResult:
    import trimesh

    from stages.core.camera import Camera
    from stages.core.mesh_io import save_mesh, with_vertex_colors
    from stages.mesh.colors import colors_from_gaussians
    from stages.mesh.preview import render_preview

    _check(p)
    hv, hf, pelvis, model = posed_human(ctx, p.smplx_dir)
    ov, of, o_mesh_colors = posed_object(ctx)
    hg, og = _gaussians(ctx, "optimize/human.ply"), _gaussians(ctx, "optimize/object.ply")
    source = "gaussians" if hg is not None and og is not None else "mesh vertices"
    h_pts = hg.means if hg is not None else hv
    o_pts = og.means if og is not None else ov
    info = {"body_model": model, "contact_source": source, "backend": p.backend, "thresh_m": p.thresh}
    if p.backend == "contact-shift":
        ov, of, o_mesh_colors = _refine_object(ov, of, o_mesh_colors, p, info)
        with ctx.task("contact-consistent shift"):
            res = contact_consistent_shift(
                hv, hf, ov, of, h_pts, o_pts,
                ShiftParams(thresh=p.thresh, object_radius=p.object_radius, human_radius=p.human_radius,
                            human_shift=p.human_shift, max_shift=p.max_shift, gap=p.gap, target=p.shift_target),
            )
        hv2, ov2 = res.human_vertices, res.object_vertices
        info["shift"] = res.info
        ctx.log.info("contact shift: %s", res.info)
    else:
        hv2, ov2 = hv, ov
    if not (np.isfinite(hv2).all() and np.isfinite(ov2).all()):
        raise StageFailed("to-mesh: the contact shift produced non-finite vertices (report this with the workspace)")

    hc = colors_from_gaussians(hv2, hg) if hg is not None else np.tile(HUMAN_DEFAULT_RGB, (len(hv2), 1))
    if og is not None:
        oc = colors_from_gaussians(ov2, og)
    else:
        oc = o_mesh_colors if o_mesh_colors is not None else np.full((len(ov2), 3), 0.6)
    human = with_vertex_colors(trimesh.Trimesh(hv2, hf, process=False), hc)
    obj = with_vertex_colors(trimesh.Trimesh(ov2, of, process=False), oc)
    save_mesh(human, ctx.output("mesh/human_mesh.obj"))
    save_mesh(obj, ctx.output("mesh/object_mesh.obj"))
    scene = trimesh.Scene()
    scene.add_geometry(human, geom_name="human", node_name="human")
    scene.add_geometry(obj, geom_name="object", node_name="object")
    ctx.output("mesh/scene.glb").write_bytes(scene.export(file_type="glb"))

    camera = Camera.load(ctx.ws / "camera.json") if ctx.has("camera.json") else None
    with ctx.task("preview"):
        ctx.write_image("mesh/preview.png", render_preview(hv2, hf, hc, ov2, of, oc, camera, p.preview_size))
    info |= {"pelvis": pelvis.tolist(), "human_vertices": int(len(hv2)), "object_vertices": int(len(ov2)),
             "frame": "world = input camera (OpenCV), metres"}
    ctx.write_json("mesh/mesh_info.json", info)
    return StageResult(backend=p.backend, info={k: v for k, v in info.items() if k != "pelvis"})


STAGE = Stage(
    name="to-mesh",
    version="5",  # 5: handles inside the other mesh are moved out whatever the Gaussians' gap
    inputs=("optimize/body.npz", "optimize/object_pose.json"),
    optional_inputs=("optimize/human.ply", "optimize/object.ply", "camera.json"),
    outputs=("mesh/human_mesh.obj", "mesh/object_mesh.obj", "mesh/scene.glb", "mesh/preview.png", "mesh/mesh_info.json"),
    params=MeshParams,
    backends=("contact-shift", "direct"),
    run=run,
    dynamic_inputs=_dynamic_inputs,
    summary="contact-consistent coloured human + object meshes (paper 3.4)",
)
