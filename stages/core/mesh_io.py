"""Triangle-mesh loading, validation, canonicalization, colours and decimation (trimesh based).

Shared by init-object (user / generated meshes), to-mesh and the synthetic scenes.  Nothing here
imports the stage interface: invalid meshes raise :class:`MeshInvalid` (a ``ValueError``) with a
one-line message; stages turn it into a ``UsageError``.

Canonical object convention (docs/CONTRACTS.md): centred at the bounding-box centre, unit
bounding-box diagonal; the original diagonal is recorded as the mesh's scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")
MAX_FACES = 10_000_000  # beyond this a mesh is refused (decimate it with another tool first)
MAX_FILE_GB = 2.0  # checked before parsing, so a 50M-face file fails fast instead of filling memory
DEFAULT_COLOR = (0.6, 0.6, 0.6)


class MeshInvalid(ValueError):
    """A mesh file that cannot be used; the message is one line naming the file and the problem."""


@dataclass
class CanonicalMesh:
    """A mesh in the canonical frame and how it got there: ``x_canon = (x_orig - center) / scale``.

    ``mesh``: trimesh.Trimesh centred at its bbox centre with unit bbox diagonal.
    ``scale``: the original bbox diagonal (file units).  ``center`` (3,): the original bbox centre.
    """

    mesh: object
    scale: float
    center: np.ndarray


def load_mesh(path: Path, max_faces: int = MAX_FACES):
    """Load OBJ/PLY/GLB/GLTF/OFF/STL as one ``trimesh.Trimesh`` (scene parts merged, visuals kept).

    Validates (faces present, finite, indices in range, not absurdly large) and removes junk
    (degenerate/duplicate faces, unreferenced vertices).  Raises :class:`MeshInvalid`.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshInvalid(f"{path}: mesh file not found")
    size_gb = path.stat().st_size / 1e9
    if size_gb > MAX_FILE_GB:
        raise MeshInvalid(f"{path}: mesh file is {size_gb:.1f} GB (limit {MAX_FILE_GB:.0f} GB); decimate it first (e.g. Blender, meshlab)")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshInvalid(f"{path}: unsupported mesh format {path.suffix!r}; use one of {', '.join(MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as e:  # trimesh raises many exception types on corrupt files
        raise MeshInvalid(f"{path}: cannot read mesh ({type(e).__name__}: {e})".splitlines()[0]) from None
    mesh = _as_single_mesh(loaded, path)
    return validate_mesh(mesh, name=str(path), max_faces=max_faces)


def _as_single_mesh(loaded, path: Path):
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
        if not geoms:
            raise MeshInvalid(f"{path}: the file holds no triangle mesh (no faces)")
        if len(geoms) == 1:
            return geoms[0]
        return _concatenate_keep_color(geoms)
    if isinstance(loaded, trimesh.Trimesh):
        return loaded
    raise MeshInvalid(f"{path}: the file holds a {type(loaded).__name__}, not a triangle mesh (no faces)")


def _concatenate_keep_color(geoms):
    """Merge scene parts; textures are baked to vertex colours so that colours survive the merge."""
    import trimesh

    parts = []
    for g in geoms:
        colors = vertex_colors(g)
        g = trimesh.Trimesh(vertices=g.vertices, faces=g.faces, process=False)
        g.visual = trimesh.visual.ColorVisuals(g, vertex_colors=_to_rgba8(colors if colors is not None else None, len(g.vertices)))
        parts.append(g)
    return trimesh.util.concatenate(parts)


def validate_mesh(mesh, name: str = "mesh", max_faces: int = MAX_FACES):
    """Check a ``trimesh.Trimesh`` and clean it in place-safe fashion; returns the cleaned mesh."""
    faces = np.asarray(mesh.faces)
    verts = np.asarray(mesh.vertices)
    if faces.ndim != 2 or len(faces) == 0:
        raise MeshInvalid(f"{name}: mesh has no faces (a point cloud?); give a triangle mesh")
    if len(faces) > max_faces:
        raise MeshInvalid(f"{name}: mesh has {len(faces):,} faces (limit {max_faces:,}); decimate it first (e.g. Blender, meshlab)")
    if faces.shape[1] != 3:
        raise MeshInvalid(f"{name}: faces have {faces.shape[1]} corners; triangulate the mesh first")
    if not np.isfinite(verts).all():
        raise MeshInvalid(f"{name}: vertex positions contain NaN or Inf")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise MeshInvalid(f"{name}: face indices out of range (mesh has {len(verts)} vertices)")
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = area > 1e-12 * max(float(np.ptp(verts, axis=0).max()) ** 2, 1e-30)
    # duplicate faces (same vertex set) are junk too
    sorted_faces = np.sort(faces, axis=1)
    _, first = np.unique(sorted_faces, axis=0, return_index=True)
    unique_mask = np.zeros(len(faces), bool)
    unique_mask[first] = True
    keep &= unique_mask
    if not keep.any():
        raise MeshInvalid(f"{name}: every face is degenerate (zero area); the mesh has no surface")
    if not keep.all():
        mesh = mesh.copy()
        mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    extent = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))
    if not extent > 0:
        raise MeshInvalid(f"{name}: mesh has zero size")
    return mesh


def canonicalize(mesh) -> CanonicalMesh:
    """Centre at the bbox centre and scale to unit bbox diagonal (visuals kept)."""
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = verts.min(0), verts.max(0)
    center = 0.5 * (lo + hi)
    scale = float(np.linalg.norm(hi - lo))
    out = mesh.copy()
    out.vertices = (verts - center) / scale
    return CanonicalMesh(mesh=out, scale=scale, center=center)


def is_textured(mesh) -> bool:
    vis = getattr(mesh, "visual", None)
    return (
        vis is not None
        and getattr(vis, "kind", None) == "texture"
        and getattr(vis, "uv", None) is not None
        and _texture_image(mesh) is not None
    )


def _texture_image(mesh) -> np.ndarray | None:
    """The base-colour texture as float32 (H, W, 3) in [0, 1], or None."""
    mat = getattr(mesh.visual, "material", None)
    if mat is None:
        return None
    img = getattr(mat, "baseColorTexture", None)
    if img is None:
        img = getattr(mat, "image", None)
    if img is None:
        return None
    a = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    return a


def sample_texture(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup.  tex (H, W, 3), uv (N, 2) with v up (OBJ/glTF via trimesh) -> (N, 3)."""
    h, w = tex.shape[:2]
    u = np.mod(uv[:, 0], 1.0) * (w - 1)
    v = (1.0 - np.mod(uv[:, 1], 1.0)) * (h - 1)
    x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    return (
        tex[y0, x0] * (1 - fx) * (1 - fy)
        + tex[y0, x1] * fx * (1 - fy)
        + tex[y1, x0] * (1 - fx) * fy
        + tex[y1, x1] * fx * fy
    )


def vertex_colors(mesh) -> np.ndarray | None:
    """Per-vertex RGB (V, 3) float32 in [0, 1] from vertex colours, face colours or the texture; None if uncoloured."""
    vis = getattr(mesh, "visual", None)
    if vis is None:
        return None
    if is_textured(mesh):
        return sample_texture(_texture_image(mesh), np.asarray(vis.uv, dtype=np.float64)).astype(np.float32)
    if getattr(vis, "kind", None) == "vertex":
        return np.asarray(vis.vertex_colors, dtype=np.float32)[:, :3] / 255.0
    if getattr(vis, "kind", None) == "face":
        fc = np.asarray(vis.face_colors, dtype=np.float32)[:, :3] / 255.0
        acc = np.zeros((len(mesh.vertices), 3), np.float64)
        cnt = np.zeros(len(mesh.vertices), np.float64)
        for k in range(3):
            np.add.at(acc, mesh.faces[:, k], fc)
            np.add.at(cnt, mesh.faces[:, k], 1.0)
        return (acc / np.maximum(cnt, 1)[:, None]).astype(np.float32)
    return None


def surface_colors(mesh, face_index: np.ndarray, bary: np.ndarray) -> np.ndarray | None:
    """Colour at surface points given by face index (N,) and barycentric weights (N, 3); None if uncoloured."""
    faces = np.asarray(mesh.faces)[face_index]
    if is_textured(mesh):
        uv = np.asarray(mesh.visual.uv, dtype=np.float64)
        uv_pts = np.einsum("nk,nkj->nj", bary, uv[faces])
        return sample_texture(_texture_image(mesh), uv_pts).astype(np.float32)
    vc = vertex_colors(mesh)
    if vc is None:
        return None
    return np.einsum("nk,nkj->nj", bary, vc[faces]).astype(np.float32)


def sample_surface(mesh, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform surface samples: points (n, 3), face_index (n,), barycentrics (n, 3)."""
    rng = np.random.default_rng(seed)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face_index = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    bary = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], axis=1)
    points = np.einsum("nk,nkj->nj", bary, tri[face_index])
    return points, face_index, bary


def cluster_decimate(mesh, target_faces: int):
    """Vertex-clustering decimation to at most about ``target_faces`` faces (colours averaged per cluster).

    Coarse but robust for any input (non-manifold included); used for silhouettes and search,
    never for the exported mesh.  Returns a new ``trimesh.Trimesh`` with vertex colours if the
    input had colours.
    """
    import trimesh

    faces = np.asarray(mesh.faces)
    if len(faces) <= target_faces:
        return mesh
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    colors = vertex_colors(mesh)
    extent = float(np.ptp(verts, axis=0).max())
    cells = max(4, int(np.sqrt(target_faces / 2.0)))  # a closed surface in a c^3 grid has ~ 2 c^2 faces per ...
    for _ in range(12):
        cell = extent / cells
        key = np.floor((verts - verts.min(0)) / cell).astype(np.int64)
        _, cluster, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        cluster = cluster.reshape(-1)
        new_faces = cluster[faces]
        ok = (new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2]) & (new_faces[:, 0] != new_faces[:, 2])
        new_faces = np.unique(np.sort(new_faces[ok], axis=1), axis=0) if ok.any() else new_faces[:0]
        if len(new_faces) <= target_faces or cells <= 4:
            break
        cells = int(cells * 0.8)
    # keep the original orientation of the surviving faces
    new_faces = cluster[faces][ok]
    new_faces = new_faces[np.unique(np.sort(new_faces, axis=1), axis=0, return_index=True)[1]]
    n_clusters = int(counts.shape[0])
    new_verts = np.zeros((n_clusters, 3))
    np.add.at(new_verts, cluster, verts)
    new_verts /= counts[:, None]
    out = trimesh.Trimesh(vertices=new_verts, faces=new_faces, process=False)
    if colors is not None:
        new_col = np.zeros((n_clusters, 3))
        np.add.at(new_col, cluster, colors)
        new_col /= counts[:, None]
        out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=_to_rgba8(new_col, n_clusters))
    out.remove_unreferenced_vertices()
    return out


def _to_rgba8(colors: np.ndarray | None, n: int) -> np.ndarray:
    if colors is None:
        colors = np.tile(np.asarray(DEFAULT_COLOR, np.float32), (n, 1))
    rgb = np.clip(np.asarray(colors, np.float32)[:, :3] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.concatenate([rgb, np.full((n, 1), 255, np.uint8)], axis=1)


def with_vertex_colors(mesh, colors: np.ndarray):
    """A copy of ``mesh`` with per-vertex colours (V, 3) in [0, 1] (replaces any texture)."""
    import trimesh

    out = trimesh.Trimesh(vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces), process=False)
    out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=_to_rgba8(colors, len(out.vertices)))
    return out


def save_mesh(mesh, path: Path) -> Path:
    """Write OBJ (vertex colours as ``v x y z r g b``), PLY, or GLB (textures kept)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".obj":
        data = mesh.export(file_type="obj", include_texture=False, include_color=True, include_normals=False)
        path.write_text(data if isinstance(data, str) else data.decode())
    elif suffix in (".glb", ".ply", ".off", ".stl"):
        mesh.export(str(path), file_type=suffix[1:])
    else:
        raise MeshInvalid(f"{path}: cannot write mesh format {suffix!r}")
    return path
