"""Mesh loading / validation / canonicalization, primitives, decimation and mesh -> Gaussians."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from stages.core.mesh_io import (
    MeshInvalid,
    canonicalize,
    cluster_decimate,
    load_mesh,
    save_mesh,
    vertex_colors,
    with_vertex_colors,
)
from stages.object.object_gaussians import frames_from_normals, mesh_to_gaussians
from stages.object.primitives import kind_for_object, primitive_mesh, size_for_object


def _colored_box(color=(1.0, 0.0, 0.0)):
    box = trimesh.creation.box(extents=[2.0, 1.0, 0.5])
    box.apply_translation([3.0, -1.0, 5.0])
    return with_vertex_colors(box, np.tile(np.asarray(color), (len(box.vertices), 1)))


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb", ".off"])
def test_load_formats_keep_geometry_and_color(tmp_path, suffix):
    box = _colored_box((0.2, 0.4, 0.8))
    path = tmp_path / f"box{suffix}"
    save_mesh(box, path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 12
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), [2.0, 1.0, 0.5], atol=1e-5)
    if suffix != ".off":  # OFF stores no colours through trimesh
        np.testing.assert_allclose(vertex_colors(mesh).mean(0), [0.2, 0.4, 0.8], atol=0.01)


def test_textured_glb_colours_come_from_the_texture(tmp_path):
    from PIL import Image

    plane = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], faces=[[0, 1, 2], [0, 2, 3]], process=False)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = [255, 0, 0]  # left half red (u < 0.5)
    tex[:, 4:] = [0, 0, 255]  # right half blue
    uv = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    plane.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    path = tmp_path / "plane.glb"
    plane.export(str(path))
    mesh = load_mesh(path)
    col = vertex_colors(mesh)
    xs = np.asarray(mesh.vertices)[:, 0]
    assert (col[xs < 0.5, 0] > 0.9).all() and (col[xs > 0.5, 2] > 0.9).all()


def test_invalid_meshes_get_one_line_errors(tmp_path):
    pts = tmp_path / "points.ply"
    trimesh.PointCloud(np.random.rand(10, 3)).export(str(pts))
    with pytest.raises(MeshInvalid, match="no faces"):
        load_mesh(pts)
    nan = tmp_path / "nan.obj"
    nan.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    with pytest.raises(MeshInvalid, match="NaN"):
        load_mesh(nan)
    flat = tmp_path / "degenerate.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 2 3\n")
    with pytest.raises(MeshInvalid, match="degenerate"):
        load_mesh(flat)
    junk = tmp_path / "junk.obj"
    junk.write_bytes(b"\x00\xff garbage \x01")
    with pytest.raises(MeshInvalid):
        load_mesh(junk)
    (tmp_path / "x.txt").write_text("v 0 0 0\n")
    with pytest.raises(MeshInvalid, match="unsupported"):
        load_mesh(tmp_path / "x.txt")
    big = trimesh.creation.icosphere(subdivisions=3)
    save_mesh(big, tmp_path / "big.obj")
    with pytest.raises(MeshInvalid, match="limit"):
        load_mesh(tmp_path / "big.obj", max_faces=100)


def test_junk_faces_are_removed():
    box = trimesh.creation.box()
    faces = np.concatenate([box.faces, box.faces[:3], [[0, 0, 1]]])  # duplicates + a degenerate face
    from stages.core.mesh_io import validate_mesh

    clean = validate_mesh(trimesh.Trimesh(box.vertices, faces, process=False))
    assert len(clean.faces) == 12


def test_canonicalize_centres_and_records_scale():
    box = _colored_box()
    c = canonicalize(box)
    v = np.asarray(c.mesh.vertices)
    np.testing.assert_allclose(0.5 * (v.min(0) + v.max(0)), 0, atol=1e-9)
    assert abs(np.linalg.norm(np.ptp(v, axis=0)) - 1) < 1e-9
    assert abs(c.scale - np.linalg.norm([2.0, 1.0, 0.5])) < 1e-9
    np.testing.assert_allclose(c.center, [3.0, -1.0, 5.0], atol=1e-9)
    assert vertex_colors(c.mesh) is not None


@pytest.mark.parametrize("kind", ["box", "cylinder", "sphere"])
def test_primitives_are_canonical_and_follow_the_aspect(kind):
    m = primitive_mesh(kind, aspect=2.0)
    v = np.asarray(m.vertices)
    ext = np.ptp(v, axis=0)
    assert abs(np.linalg.norm(ext) - 1) < 1e-6
    np.testing.assert_allclose(0.5 * (v.min(0) + v.max(0)), 0, atol=1e-6)
    if kind == "sphere":
        np.testing.assert_allclose(ext, ext[0], rtol=1e-3)
    else:
        assert abs(ext[1] / ext[0] - 2.0) < 1e-3 and abs(ext[2] / ext[0] - 1.0) < 1e-3
    assert m.is_watertight


def test_auto_primitive_table():
    assert kind_for_object("ball") == "sphere"
    assert kind_for_object("a soccer ball") == "sphere"
    assert kind_for_object("bottles") == "cylinder"
    assert kind_for_object("red cup") == "cylinder"
    assert kind_for_object("chair") == "box"
    assert kind_for_object("unknownium") == "box"
    assert size_for_object("chair") > size_for_object("cup")


def test_cluster_decimate_reduces_faces_and_keeps_shape():
    sphere = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
    sphere = with_vertex_colors(sphere, np.tile([0.1, 0.5, 0.9], (len(sphere.vertices), 1)))
    small = cluster_decimate(sphere, 1000)
    assert 100 < len(small.faces) <= 1000
    r = np.linalg.norm(small.vertices, axis=1)
    assert np.abs(r - 1).max() < 0.1
    np.testing.assert_allclose(vertex_colors(small).mean(0), [0.1, 0.5, 0.9], atol=0.01)


def test_mesh_to_gaussians_on_surface_thin_along_normal_and_coloured():
    m = primitive_mesh("sphere", sections=48)
    m = with_vertex_colors(m, np.where(np.asarray(m.vertices)[:, :1] > 0, [1.0, 0, 0], [0, 0, 1.0]))
    g = mesh_to_gaussians(m, n=3000, seed=1)
    assert len(g) == 3000
    g.validate()
    r = g.means.norm(dim=1)
    assert (r - 0.5 / 3 ** 0.5).abs().max() < 0.01  # unit bbox diagonal: radius 1 / (2 sqrt 3)
    scales = g.log_scales.exp()
    assert (scales[:, 2] < 0.2 * scales[:, 0]).all()
    # the Gaussian's third axis is the radial direction (sphere normal)
    from stages.core.rotations import quat_to_matrix as quat_to_rotmat  # the renderer's convention

    Rm = quat_to_rotmat(g.quats)
    cos = (Rm[:, :, 2] * (g.means / r[:, None])).sum(1).abs()
    assert (cos > 0.95).float().mean() > 0.98
    right = g.means[:, 0] > 0.05
    assert (g.rgb[right, 0] > 0.9).all() and (g.rgb[~right & (g.means[:, 0] < -0.05), 2] > 0.9).all()


def test_vertex_placement_uses_mesh_vertices():
    m = primitive_mesh("cylinder")
    g = mesh_to_gaussians(m, placement="vertices")
    torch.testing.assert_close(g.means, torch.as_tensor(np.asarray(m.vertices), dtype=torch.float32))


def test_frames_from_normals_are_rotations():
    n = np.random.default_rng(0).normal(size=(50, 3))
    F = frames_from_normals(n)
    np.testing.assert_allclose(np.einsum("nij,nik->njk", F, F), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(F), 1, atol=1e-9)
    np.testing.assert_allclose(F[:, :, 2], n / np.linalg.norm(n, axis=1, keepdims=True), atol=1e-9)


def test_uncoloured_mesh_takes_colours_from_the_image():
    from stages.object.fixture import make_object_scene

    sc = make_object_scene(2)
    gray = with_vertex_colors(sc.mesh, np.full((len(sc.mesh.vertices), 3), 0.6))
    g = mesh_to_gaussians(gray, n=2000, image=sc.image, K=sc.K, pose=(sc.R, sc.t, sc.s), mask=sc.mask)
    # colours now vary like the object's faces in the image, not uniform gray
    assert float(g.rgb.std(0).max()) > 0.1
    truth = mesh_to_gaussians(sc.mesh, n=2000)  # same samples (same seed), true colours
    cam = sc.s * g.means.double().numpy() @ sc.R.T + sc.t
    facing = cam[:, 2] < np.median(cam[:, 2])  # nearer half is mostly visible
    err = (g.rgb[facing] - truth.rgb[facing]).abs().mean()
    assert float(err) < 0.15


def test_fitting_gaussians_to_mesh_views_recovers_colours():
    from stages.object.fixture import asymmetric_mesh
    from stages.object.object_gaussians import fit_gaussians_to_mesh, view_directions

    d = view_directions(100)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-12)
    assert np.abs(d.mean(0)).max() < 0.02  # evenly spread
    m = asymmetric_mesh()
    truth = mesh_to_gaussians(m, n=1200)
    gray = truth.map(lambda x: x.clone())
    gray.rgb[:] = 0.5
    fit, losses = fit_gaussians_to_mesh(gray, m, n_views=12, steps=24, size=32, lr=0.05)
    assert np.mean(losses[-4:]) < 0.6 * np.mean(losses[:4])
    assert float((fit.rgb - truth.rgb).abs().mean()) < 0.6 * float((gray.rgb - truth.rgb).abs().mean())
    torch.testing.assert_close(fit.means, truth.means)


@pytest.mark.parametrize("kind, aspect, n", [("box", 2.0, 8), ("box", (1.0, 2.0, 3.0), 4), ("box", (1.0, 1.0, 1.0), 24),
                                             ("cylinder", 1.5, 72)])
def test_primitive_symmetries_map_the_shape_onto_itself(kind, aspect, n):
    from scipy.spatial import cKDTree

    from stages.object.primitives import primitive_symmetries

    m = primitive_mesh(kind, aspect, sections=36)
    v = np.asarray(m.vertices)
    group = primitive_symmetries(kind, aspect, n_continuous=36)
    assert len(group) == n
    tree = cKDTree(v)
    for S in group:
        assert abs(np.linalg.det(S) - 1) < 1e-9
        d, _ = tree.query(v @ S.T)
        assert d.max() < 1e-6
