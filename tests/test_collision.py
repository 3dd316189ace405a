"""Voxel SDF (fast vs exact/analytic references) and the both-ways collision penalty."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from stages.core.geometry.collision import DeformingSDF, RigidSDF, collision_loss, object_box
from stages.core.geometry.sdf import (
    SurfaceSamples,
    VoxelSDF,
    exact_sdf,
    sample_winding_number,
    sample_winding_number_reference,
    sdf_from_samples,
    trilinear_reference,
)


def _mesh(m: trimesh.Trimesh) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces, dtype=torch.long)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_exact_reference_matches_analytic_sphere():
    v, f = _mesh(trimesh.creation.icosphere(subdivisions=2, radius=0.5))
    p = torch.rand(200, 3, generator=_gen()) * 1.6 - 0.8
    ex = exact_sdf(p, v, f)
    analytic = p.norm(dim=1) - 0.5
    assert (ex - analytic).abs().max() < 0.02  # polyhedral sphere vs true sphere


@pytest.mark.parametrize("shape", ["sphere", "torus", "box"])
def test_sample_grid_sdf_matches_exact(shape):
    m = {"sphere": trimesh.creation.icosphere(subdivisions=3, radius=0.4),
         "torus": trimesh.creation.torus(0.3, 0.1),
         "box": trimesh.creation.box((0.5, 0.3, 0.2))}[shape]
    v, f = _mesh(m)
    sdf = VoxelSDF.from_mesh(v, f, resolution=24, n_samples=20000, generator=_gen())
    idx = torch.randperm(24**3, generator=_gen(1))[:600]
    pts = VoxelSDF.grid_points(sdf.lo, sdf.hi, 24).view(-1, 3)[idx]
    ex = exact_sdf(pts, v, f)
    got = sdf.grid.view(-1)[idx]
    assert (got - ex).abs().max() < 0.015
    assert (torch.sign(got) != torch.sign(ex))[ex.abs() > 0.01].sum() == 0


def test_kdtree_and_brute_knn_agree():
    v, f = _mesh(trimesh.creation.torus(0.3, 0.1))
    pts, nrm = SurfaceSamples.draw(v, f, 3000, _gen()).points_normals(v, f)
    q = torch.rand(2000, 3, generator=_gen(2)) - 0.5
    a = sdf_from_samples(q, pts, nrm, method="kdtree")
    b = sdf_from_samples(q, pts, nrm, method="brute")
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_grid_sample_query_matches_trilinear_reference_forward_and_grad():
    v, f = _mesh(trimesh.creation.torus(0.3, 0.1))
    sdf = VoxelSDF.from_mesh(v, f, resolution=20, n_samples=5000, generator=_gen())
    q = (torch.rand(500, 3, generator=_gen(3)) * 0.98 + 0.01) * (sdf.hi - sdf.lo) + sdf.lo
    q1, q2 = q.clone().requires_grad_(True), q.clone().requires_grad_(True)
    fast, ref = sdf.query(q1), trilinear_reference(sdf, q2)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)
    (fast ** 2).sum().backward()
    (ref ** 2).sum().backward()
    torch.testing.assert_close(q1.grad, q2.grad, atol=1e-4, rtol=1e-3)
    # far outside the box: positive
    assert (sdf.query(torch.tensor([[5.0, 5.0, 5.0]])) >= 0).all()


def test_sdf_gradient_points_outwards_on_a_sphere():
    v, f = _mesh(trimesh.creation.icosphere(subdivisions=3, radius=0.4))
    sdf = VoxelSDF.from_mesh(v, f, resolution=32, n_samples=20000, generator=_gen())
    d = torch.nn.functional.normalize(torch.randn(100, 3, generator=_gen(4)), dim=1)
    p = (0.25 * d).requires_grad_(True)
    vals = sdf.query(p)
    assert (vals - (0.25 - 0.4)).abs().max() < 0.02
    vals.sum().backward()
    cos = torch.nn.functional.cosine_similarity(p.grad, d, dim=1)
    assert cos.min() > 0.9


def _rot(axis, deg):
    a = torch.tensor(axis, dtype=torch.float32)
    a = a / a.norm()
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(deg)
    return torch.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def test_rigid_sdf_under_similarity_pose():
    v, f = _mesh(trimesh.creation.box((0.6, 0.4, 0.2)))
    rig = RigidSDF.from_mesh(v, f, resolution=32, n_samples=20000, generator=_gen())
    R, t, s = _rot((1, 2, 3), 40), torch.tensor([0.2, -0.1, 1.5]), torch.tensor(0.5)
    world_v = s * v @ R.T + t
    p = torch.rand(300, 3, generator=_gen(5)) * 0.3 - 0.15 + t
    got = rig.query(p, R, t, s)
    ex = exact_sdf(p, world_v, f)
    local = (p - t) @ R / s
    in_box = ((local > rig.canonical.lo) & (local < rig.canonical.hi)).all(dim=1)
    assert in_box.sum() > 50
    assert (got - ex)[in_box].abs().max() < 0.01
    assert (got[~in_box] > 0).all() and (ex[~in_box] > 0).all()
    # gradients reach the pose
    tt = t.clone().requires_grad_(True)
    rig.query(p[in_box], R, tt, s).sum().backward()
    assert torch.isfinite(tt.grad).all() and tt.grad.norm() > 0


def test_collision_loss_separates_overlapping_shapes():
    hv, hf = _mesh(trimesh.creation.icosphere(subdivisions=3, radius=0.3))  # "human"
    ov, of = _mesh(trimesh.creation.box((0.3, 0.3, 0.3)))  # canonical object
    rig = RigidSDF.from_mesh(ov, of, resolution=32, generator=_gen())
    human = DeformingSDF(hv, hf, n_samples=20000, resolution=24, generator=_gen(1))
    R, s = torch.eye(3), torch.tensor(1.0)
    t = torch.tensor([0.35, 0.0, 0.0], requires_grad=True)  # box overlaps the sphere by ~10 cm
    first = None
    for _ in range(60):
        obj_pts = ov @ R.T * s + t
        hsdf = human.build(hv, *object_box(obj_pts))
        terms = collision_loss(hv, obj_pts, rig, R, t, s, hsdf)
        if first is None:
            first = terms
        if float(terms.loss.detach()) == 0:
            break
        (grad,) = torch.autograd.grad(terms.loss, t)
        with torch.no_grad():  # normalized gradient descent, 5 mm steps
            t -= 0.005 * grad / grad.norm()
    assert float(first.loss.detach()) > 0 and first.human_inside_fraction > 0 and float(first.object_in_human.sum()) > 0
    assert float(terms.loss.detach()) < 1e-3 * float(first.loss.detach())
    assert float(t[0].detach()) > 0.44  # pushed out along +x (sphere radius 0.3 + half box 0.15)
    assert abs(float(t[1].detach())) < 0.02 and abs(float(t[2].detach())) < 0.02


def test_deforming_sdf_region_matches_full_grid_and_skips_disjoint_boxes():
    hv, hf = _mesh(trimesh.creation.icosphere(subdivisions=3, radius=0.3))
    human = DeformingSDF(hv, hf, n_samples=20000, resolution=16, generator=_gen())
    lo, hi = torch.tensor([0.1, -0.1, -0.1]), torch.tensor([0.4, 0.1, 0.1])
    region = human.build(hv, lo, hi)
    q = torch.rand(200, 3, generator=_gen(6)) * (hi - lo) + lo
    assert (region.query(q) - (q.norm(dim=1) - 0.3)).abs().max() < 0.02
    moved = hv + torch.tensor([0.05, 0.0, 0.0])  # rebuilt for a new pose
    assert (human.build(moved, lo, hi).query(q) - ((q - torch.tensor([0.05, 0, 0])).norm(dim=1) - 0.3)).abs().max() < 0.02
    assert human.build(hv, torch.tensor([2.0, 2.0, 2.0]), torch.tensor([3.0, 3.0, 3.0])) is None


def test_sample_winding_number_matches_reference_and_tells_inside_from_outside():
    v, f = _mesh(trimesh.creation.icosphere(subdivisions=3, radius=0.3))
    v = v + torch.tensor([0.1, -0.2, 3.0])  # camera-frame distances: float32 needs the re-centring
    samples = SurfaceSamples.draw(v, f, 20000, _gen(1))
    pts, nrm = samples.points_normals(v, f)
    area = samples.area_each(v, f)
    q = torch.tensor([0.1, -0.2, 3.0]) + 0.6 * (torch.rand(600, 3, generator=_gen(2)) - 0.5)
    r = (q - torch.tensor([0.1, -0.2, 3.0])).norm(dim=1)
    far = (r - 0.3).abs() > 0.03  # a few sample spacings (~0.4 cm) off the surface
    w, ref = sample_winding_number(q, pts, nrm, area), sample_winding_number_reference(q, pts, nrm, area)
    assert float((w.double() - ref)[far].abs().max()) < 1e-4
    assert torch.equal(w[far] > 0.5, r[far] < 0.3)
    assert float((w[r < 0.2] - 1.0).abs().max()) < 0.05 and float(w[r > 0.4].abs().max()) < 0.05


@pytest.fixture(scope="module")
def held_box():
    """A synthetic person holding a box in the right hand (stages.synth), the body posed, points on the box."""
    from fixtures_human import anny

    from stages.core.geometry.sampling import sample_surface
    from stages.synth.scene import generate_scene

    body = anny()
    s = generate_scene("hold-right-hand", seed=2, size=64)  # a scene whose sample draws show the phantoms
    with torch.no_grad():
        verts = body.forward(s.body_params).vertices
    box = torch.tensor(sample_surface(s.object_mesh, n=5000, seed=0)[0], dtype=torch.float32)
    return body, verts, box


def test_fingers_do_not_make_a_held_box_deep_inside_the_body(held_box):
    """The k-NN normal vote alone put up to 12 % of the box 'inside' the body, up to 14-16 cm deep,
    for some sample draws (the curled fingers' nearest samples face away from the box's far side): optimize
    then threw the box 30 cm behind the hand.  The winding-number check leaves only contact-depth penetrations."""
    body, verts, box = held_box
    worst_old = 0.0
    for seed in range(1, 9):
        b = DeformingSDF(verts, body.faces, resolution=32, generator=_gen(seed))
        pts, nrm = b.samples.points_normals(verts, body.faces)
        old = sdf_from_samples(box, pts, nrm)
        new = sdf_from_samples(box, pts, nrm, winding=(pts, nrm, b.samples.area_each(verts, body.faces)))
        worst_old = max(worst_old, float((-old).clamp_min(0).max()))
        assert int((new < 0).sum()) <= 10 and float((-new).clamp_min(0).max()) < 0.02
        assert torch.equal(new.abs(), old.abs())  # only signs change
        grid = b.build(verts, *object_box(box))
        assert float((-grid.query(box)).clamp_min(0).max()) < 0.02  # the optimizer's grid too
    assert worst_old > 0.1  # the draws include the failure the check is for (16 cm on this scene)
