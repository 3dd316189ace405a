"""Geometry: closed-form metric checks, fast vs reference paths, cross-checks against point-cloud-utils."""

from __future__ import annotations

import math

import numpy as np
import point_cloud_utils as pcu
import pytest
import torch
import trimesh

from stages.core.geometry import (
    Similarity,
    chamfer_cm,
    chamfer_report,
    closest_on_mesh,
    closest_point_on_triangles,
    contact_f1,
    contact_vertices,
    icp_similarity,
    inside_fraction,
    nearest_distance,
    sample_surface,
    similarity_procrustes,
    transfer_contact,
    winding_number,
    winding_number_numpy,
)


def random_blob(seed: int, subdiv: int = 2) -> trimesh.Trimesh:
    """A closed, star-shaped random mesh (a bumpy icosphere)."""
    rng = np.random.default_rng(seed)
    m = trimesh.creation.icosphere(subdivisions=subdiv)
    r = 1.0 + 0.3 * rng.random(len(m.vertices))
    return trimesh.Trimesh(m.vertices * r[:, None] * 0.5 + rng.normal(size=3) * 0.1, m.faces, process=False)


# ---- closed forms ---------------------------------------------------------------------------
def test_concentric_spheres_cd_is_twice_the_radius_gap():
    inner = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    outer = trimesh.creation.icosphere(subdivisions=5, radius=0.6)
    rep = chamfer_report(inner, outer, n=10000, seed=0)
    # same seed -> the samples correspond radially; each directed mean is the 10 cm gap
    assert rep["a_to_b_cm"] == pytest.approx(10.0, abs=0.05)
    assert rep["b_to_a_cm"] == pytest.approx(10.0, abs=0.05)
    assert rep["cd_cm"] == pytest.approx(20.0, abs=0.1)
    assert chamfer_report(inner, outer, mode="surface")["cd_cm"] == pytest.approx(20.0, abs=0.1)


@pytest.mark.parametrize("d", [0.01, 0.2])
def test_plate_and_its_copy_along_the_normal(d):
    plate = trimesh.creation.box(extents=(1.0, 1.0, 1e-9))
    plate = trimesh.Trimesh(plate.vertices, plate.faces[np.abs(plate.face_normals[:, 2]) > 0.5])  # top+bottom
    moved = plate.copy()
    moved.apply_translation((0, 0, d))
    assert chamfer_cm(plate, moved, n=5000, seed=3) == pytest.approx(200.0 * d, rel=1e-6)


def test_identical_meshes_have_zero_cd_and_cd_is_symmetric():
    a, b = random_blob(1), random_blob(2)
    assert chamfer_cm(a, a) == pytest.approx(0.0, abs=1e-9)
    assert chamfer_cm(a, b, n=2000) == pytest.approx(chamfer_cm(b, a, n=2000), rel=1e-9)


def test_cube_inside_bigger_cube_collides_fully():
    small = trimesh.creation.box(extents=(0.2, 0.2, 0.2)).subdivide().subdivide()
    big = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    assert inside_fraction(small.vertices, big) == 1.0
    assert inside_fraction(big.vertices + 0.01 * big.vertex_normals, small) == 0.0


def test_open_box_winding_number_is_the_solid_angle_fraction():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    keep = box.face_normals[:, 2] < 0.5  # drop the +z face (2 triangles): an open box
    open_box = trimesh.Trimesh(box.vertices, box.faces[keep], process=False)
    assert not open_box.is_watertight
    w = winding_number(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.0, 0.45]]), open_box, prefilter=False)
    # from the centre each face covers 1/6 of the sphere: 5 faces -> 5/6
    assert float(w[0]) == pytest.approx(5.0 / 6.0, abs=1e-9)
    assert abs(float(w[1])) < 0.1
    assert float(w[2]) > 0.5  # still "inside" near the opening
    assert inside_fraction(np.zeros((1, 3)), open_box) == 1.0


def test_procrustes_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(200, 3))
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = R * np.sign(np.linalg.det(R))
    T = Similarity(1.7, R, np.array([0.3, -2.0, 5.0]))
    est = similarity_procrustes(src, T.apply(src))
    assert est.s == pytest.approx(1.7, rel=1e-9)
    np.testing.assert_allclose(est.R, R, atol=1e-9)
    np.testing.assert_allclose(est.t, T.t, atol=1e-9)
    rigid = similarity_procrustes(src, T.apply(src), allow_scale=False)
    assert rigid.s == 1.0


def test_icp_recovers_a_small_similarity_without_correspondences():
    blob = random_blob(4, subdiv=3)
    pts = sample_surface(blob, 3000, seed=0)[0]
    ang = math.radians(8)
    R = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]])
    T = Similarity(1.1, R, np.array([0.05, 0.02, -0.03]))
    target = T.apply(sample_surface(blob, 3000, seed=1)[0])  # other samples: no correspondences
    est = icp_similarity(pts, target)
    assert est.s == pytest.approx(1.1, abs=0.01)
    np.testing.assert_allclose(est.R, R, atol=0.01)


# ---- nearest-surface distance ---------------------------------------------------------------
def test_closest_point_on_triangle_regions():
    a, b, c = (torch.tensor(x, dtype=torch.float64) for x in ([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]))
    cases = {
        (0.2, 0.2, 1.0): (0.2, 0.2, 0.0),  # face
        (-1.0, -1.0, 0.0): (0.0, 0.0, 0.0),  # vertex a
        (2.0, -0.5, 0.0): (1.0, 0.0, 0.0),  # vertex b
        (0.5, -1.0, 0.3): (0.5, 0.0, 0.0),  # edge ab
        (-1.0, 0.5, 0.0): (0.0, 0.5, 0.0),  # edge ac
        (1.0, 1.0, 0.0): (0.5, 0.5, 0.0),  # edge bc
    }
    for p, q in cases.items():
        got = closest_point_on_triangles(torch.tensor(p, dtype=torch.float64), a, b, c)
        np.testing.assert_allclose(got.numpy(), q, atol=1e-12)


def test_closest_point_numpy_twin_matches_torch():
    from stages.core.geometry.nearest import closest_point_on_triangles_np

    rng = np.random.default_rng(0)
    p, a, b, c = (rng.normal(size=(5000, 3)) for _ in range(4))
    b[:100] = a[:100]  # degenerate: segments
    c[100:200] = a[100:200] = b[100:200]  # and points
    ref = closest_point_on_triangles(*(torch.from_numpy(x) for x in (p, a, b, c))).numpy()
    np.testing.assert_allclose(closest_point_on_triangles_np(p, a, b, c), ref, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_mesh_distance_fast_matches_reference_and_pcu(seed):
    mesh = random_blob(seed, subdiv=3)
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.normal(size=(300, 3)) * 0.6, rng.normal(size=(50, 3)) * 5.0])
    fast = closest_on_mesh(pts, mesh, method="kdtree")
    ref = closest_on_mesh(pts, mesh, method="brute")
    np.testing.assert_allclose(fast.distance, ref.distance, atol=1e-12)
    d_pcu, _, _ = pcu.closest_points_on_mesh(pts.astype(np.float64), mesh.vertices.astype(np.float64),
                                            mesh.faces.astype(np.int64))
    np.testing.assert_allclose(fast.distance, d_pcu, atol=1e-9)


def test_mesh_distance_fast_matches_reference_with_mixed_face_sizes():
    """Dense small faces beside a few large ones: the ball query uses the largest face radius, the per-face
    radius prunes the candidates; the result must stay exact."""
    dense = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    big = trimesh.Trimesh([[0.5, -1.0, -1.0], [0.5, 1.0, -1.0], [0.5, 0.0, 1.0]], [[0, 1, 2]], process=False)
    mesh = trimesh.util.concatenate([dense, big])
    pts = np.random.default_rng(3).normal(size=(800, 3)) * 0.5
    for cap in (None, 0.1):
        fast = closest_on_mesh(pts, mesh, method="kdtree", max_distance=cap).distance
        ref = closest_on_mesh(pts, mesh, method="brute").distance
        near = ref <= (cap if cap is not None else np.inf)
        np.testing.assert_allclose(fast[near], ref[near], atol=1e-12)


def test_closest_on_mesh_max_distance_is_exact_below_it():
    mesh = random_blob(0, subdiv=4)
    pts = np.random.default_rng(2).normal(size=(2000, 3)) * 0.8
    ref = pcu.closest_points_on_mesh(pts, mesh.vertices.astype(np.float64), mesh.faces.astype(np.int64))[0]
    capped = closest_on_mesh(pts, mesh, max_distance=0.05).distance
    near = ref <= 0.05
    assert near.sum() > 20 and (~near).sum() > 20
    np.testing.assert_allclose(capped[near], ref[near], atol=1e-9)
    assert (capped[~near] > 0.05).all()


def test_nearest_distance_gradients_fast_vs_reference():
    mesh = random_blob(3)
    pts = torch.tensor(np.random.default_rng(0).normal(size=(64, 3)) * 0.7, requires_grad=True)
    d_fast = nearest_distance(pts, mesh, method="kdtree")
    (g_fast,) = torch.autograd.grad(d_fast.sum(), pts)
    d_ref = nearest_distance(pts, mesh, method="brute")
    (g_ref,) = torch.autograd.grad(d_ref.sum(), pts)
    torch.testing.assert_close(d_fast, d_ref)
    torch.testing.assert_close(g_fast, g_ref)
    # the gradient is the unit vector away from the closest point: finite differences agree
    eps = 1e-6
    for i in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[i] = eps
        fd = (nearest_distance(pts.detach() + e, mesh) - nearest_distance(pts.detach() - e, mesh)) / (2 * eps)
        torch.testing.assert_close(g_fast[:, i], fd, atol=1e-5, rtol=1e-4)


def test_nearest_distance_point_cloud_matches_cdist_with_gradients():
    rng = np.random.default_rng(0)
    pts = torch.tensor(rng.normal(size=(500, 3)), requires_grad=True)
    cloud = torch.tensor(rng.normal(size=(300, 3)), requires_grad=True)
    d = nearest_distance(pts, cloud)
    ref = torch.cdist(pts, cloud).min(dim=1).values  # slow reference with autograd through min
    torch.testing.assert_close(d, ref)
    g = torch.autograd.grad(d.sum(), (pts, cloud))
    g_ref = torch.autograd.grad(ref.sum(), (pts, cloud))
    torch.testing.assert_close(g[0], g_ref[0])
    torch.testing.assert_close(g[1], g_ref[1])


def test_nearest_distance_mesh_vertices_get_gradients():
    mesh = random_blob(5)
    verts = torch.tensor(mesh.vertices, requires_grad=True)
    pts = torch.tensor(np.random.default_rng(1).normal(size=(40, 3)))
    d = nearest_distance(pts, (verts, torch.as_tensor(mesh.faces)))
    (g,) = torch.autograd.grad(d.sum(), verts)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    # moving the whole mesh by e along x changes each distance by -grad_p . e
    torch.testing.assert_close(g.sum(0), -torch.autograd.grad(nearest_distance(pts.requires_grad_(), mesh).sum(), pts)[0].sum(0))


def test_nearest_distance_zero_distance_has_finite_gradient():
    cloud = torch.zeros(1, 3)
    pts = torch.zeros(2, 3, requires_grad=True)
    d = nearest_distance(pts, cloud)
    (g,) = torch.autograd.grad(d.sum(), pts)
    assert torch.isfinite(g).all()


def test_nearest_distance_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        nearest_distance(torch.zeros(4, 2), torch.zeros(3, 3))


# ---- Chamfer and winding cross-checks -------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chamfer_matches_point_cloud_utils(seed):
    a, b = random_blob(seed), random_blob(seed + 10)
    rep = chamfer_report(a, b, n=3000, seed=seed)
    pa = sample_surface(a, 3000, seed)[0]
    pb = sample_surface(b, 3000, seed)[0]
    assert rep["cd_cm"] == pytest.approx(100.0 * pcu.chamfer_distance(pa, pb), rel=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_winding_torch_numpy_and_pcu_agree(seed):
    mesh = random_blob(seed, subdiv=3)
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1.0, 1.0, size=(800, 3))
    w_fast = winding_number(pts, mesh).numpy()
    w_ref = winding_number_numpy(pts, mesh)
    w_nopre = winding_number(pts, mesh, prefilter=False).numpy()
    np.testing.assert_allclose(w_nopre, w_ref, atol=1e-10)
    box = np.all((pts >= mesh.vertices.min(0)) & (pts <= mesh.vertices.max(0)), axis=1)
    np.testing.assert_allclose(w_fast[box], w_ref[box], atol=1e-10)
    np.testing.assert_array_equal(w_fast > 0.5, w_ref > 0.5)
    np.testing.assert_allclose(winding_number_numpy(pts, mesh, prefilter=True), w_fast, atol=1e-10)
    # closed mesh: integer winding numbers away from the surface; pcu's fast (approximate)
    # winding number agrees on inside/outside (it returns w itself, despite its docstring)
    d = closest_on_mesh(pts, mesh).distance
    far = d > 0.02
    np.testing.assert_allclose(w_ref[far], np.round(w_ref[far]), atol=1e-6)
    s = pcu.triangle_soup_fast_winding_number(mesh.vertices, mesh.faces.astype(np.int64), pts)
    np.testing.assert_array_equal((w_ref > 0.5)[far], (np.asarray(s) > 0.5)[far])


def test_winding_gradient_fast_matches_reference():
    mesh = random_blob(2)
    pts = torch.tensor(np.random.default_rng(3).uniform(-0.4, 0.4, size=(50, 3)), requires_grad=True)
    (g1,) = torch.autograd.grad(winding_number(pts, mesh).sum(), pts)
    (g2,) = torch.autograd.grad(winding_number(pts, mesh, prefilter=False).sum(), pts)
    torch.testing.assert_close(g1, g2)


# ---- contact --------------------------------------------------------------------------------
def test_contact_vertices_and_f1_closed_forms():
    obj = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    human = np.array([[0.0, 0.0, 0.54], [0.0, 0.0, 0.56], [2.0, 0.0, 0.0], [0.51, 0.0, 0.0]])
    np.testing.assert_array_equal(contact_vertices(human, obj, thresh=0.05), [True, False, False, True])
    gt = np.array([True, True, False, False])
    pred = np.array([True, False, True, False])
    r = contact_f1(pred, gt)
    assert (r["precision"], r["recall"], r["f1"]) == (0.5, 0.5, 0.5)
    assert contact_f1(np.zeros(4, bool), gt)["f1"] == 0.0
    none = np.zeros(4, bool)
    assert contact_f1(none, none, no_contact="skip")["f1"] is None
    assert contact_f1(none, none, no_contact="score")["f1"] == 1.0
    assert contact_f1(pred, none, no_contact="score")["f1"] == 0.0
    with pytest.raises(ValueError, match="policy"):
        contact_f1(pred, gt, no_contact="bogus")


def test_transfer_contact_between_topologies():
    coarse = trimesh.creation.icosphere(subdivisions=2)
    fine = trimesh.creation.icosphere(subdivisions=4)
    labels = coarse.vertices[:, 2] > 0.3
    moved = transfer_contact(fine.vertices, coarse, labels)
    truth = fine.vertices[:, 2] > 0.3
    assert (moved == truth).mean() > 0.95
    np.testing.assert_array_equal(transfer_contact(coarse.vertices, coarse, labels), labels)
