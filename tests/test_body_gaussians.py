"""Skinned human Gaussians: sampling, binding weights, posed vs dense reference (values and
gradients), following pose and shape, part masks, gaussians.ply + binding.npz round trip."""

from __future__ import annotations

import fixtures_human
import pytest
import torch
from fixtures_human import known_pose

from stages.core.body import HumanGaussians
from stages.core.body.skinning import densify

anny_body = pytest.fixture(scope="session")(fixtures_human.anny)


@pytest.fixture(scope="module")
def hg(anny_body):
    return HumanGaussians.create(anny_body, n=6000, seed=3)


def test_create_samples_the_visible_surface(anny_body, hg):
    assert len(hg) == 6000
    assert hg.body.sample_face_mask[hg.face_ids].all()  # no anchors in mouth/eye cavities
    assert torch.allclose(hg.barycentrics.sum(1), torch.ones(6000), atol=1e-5)
    assert (hg.barycentrics >= 0).all()
    assert torch.allclose(hg.skin_weights.sum(1), torch.ones(6000), atol=1e-5)
    g = hg.canonical()
    g.validate()
    rest = anny_body.rest_vertices()
    assert torch.cdist(g.means, rest).min(1).values.max() < 0.03


def test_hand_and_face_anchors_keep_model_weights(anny_body, hg):
    body = anny_body
    dense_v = densify(body.skin_weights, body.skin_indices, body.n_bones)
    corner = body.faces[hg.face_ids]
    rigid = body.rigid_weight_vertices[corner].all(1)
    assert rigid.sum() > 100
    raw = (hg.barycentrics[rigid, :, None] * dense_v[corner[rigid]]).sum(1)
    mine = densify(hg.skin_weights[rigid], hg.skin_indices[rigid], body.n_bones)
    # kept (top-8 truncation aside) where every corner is a hand/face vertex
    assert (raw - mine).abs().max() < 0.05
    # elsewhere the weights are smoothed: some anchors differ from the raw interpolation
    soft = ~body.rigid_weight_vertices[corner].any(1)
    raw_s = (hg.barycentrics[soft, :, None] * dense_v[corner[soft]]).sum(1)
    mine_s = densify(hg.skin_weights[soft], hg.skin_indices[soft], body.n_bones)
    assert (raw_s - mine_s).abs().max() > 0.1


def test_posed_matches_dense_reference_and_gradients(anny_body, hg):
    p = known_pose(anny_body)
    p.requires_grad_(True)
    for name, t in hg.attributes().items():
        setattr(hg, name, t.detach().clone().requires_grad_(True))
    a = hg.posed(p)
    b = hg.posed_reference(p)
    assert torch.allclose(a.means, b.means, atol=1e-5)
    assert torch.allclose(a.quats, b.quats, atol=1e-5)
    wm, wq = torch.randn_like(a.means), torch.randn_like(a.quats)
    leaves = [p.pose, p.shape, p.global_orient, p.transl, hg.offsets, hg.quats]
    ga = torch.autograd.grad((a.means * wm).sum() + (a.quats * wq).sum(), leaves)
    gb = torch.autograd.grad((b.means * wm).sum() + (b.quats * wq).sum(), leaves)
    for x, y in zip(ga, gb, strict=True):
        assert torch.isfinite(x).all() and x.abs().sum() > 0
        assert torch.allclose(x, y, atol=1e-3, rtol=1e-4)
    for name in ("offsets", "quats"):
        setattr(hg, name, getattr(hg, name).detach())


def test_posed_follows_the_posed_mesh(anny_body, hg):
    p = known_pose(anny_body)
    out = anny_body.forward(p)
    g = hg.posed(p, out)
    d = torch.cdist(g.means, out.vertices).min(1).values
    assert d.median() < 0.01 and d.max() < 0.05
    hand = hg.part_mask("left hand")
    wrist = out.joints[anny_body.joint_index("left_wrist")]
    assert (g.means[hand] - wrist).norm(dim=1).max() < 0.25
    # rigidly skinned anchors rotate with their bone
    R = out.bone_transforms[anny_body.joint_index("head"), :3, :3]
    from stages.core.rotations import quat_to_matrix

    head_only = (hg.skin_weights[:, 0] > 0.999) & (hg.skin_indices[:, 0] == anny_body.joint_index("head"))
    assert head_only.sum() > 10
    assert torch.allclose(quat_to_matrix(g.quats[head_only]), R @ quat_to_matrix(hg.quats[head_only]), atol=1e-4)


def test_part_mask(anny_body, hg):
    left, right = hg.part_mask(["left hand"]), hg.part_mask("right palm")
    assert left.sum() > 50 and right.sum() > 50 and not (left & right).any()
    assert (hg.part_mask(["left hand", "right hand"]) == (left | right)).all()
    assert hg.part_mask([]).sum() == 0


def test_save_load_round_trip(tmp_path, anny_body, hg):
    hg.rgb = torch.rand(len(hg), 3)
    hg.offsets = 0.001 * torch.randn(len(hg), 3)
    hg.save(tmp_path / "gaussians.ply", tmp_path / "binding.npz")
    back = HumanGaussians.load(tmp_path / "gaussians.ply", tmp_path / "binding.npz", anny_body)
    p = known_pose(anny_body)
    a, b = hg.posed(p), back.posed(p)
    for name, t in a.tensors().items():
        assert torch.allclose(t, getattr(b, name), atol=1e-5), name
    with pytest.raises(ValueError, match="anchors"):
        small = HumanGaussians.create(anny_body, n=10)
        small.save(tmp_path / "s.ply", tmp_path / "s.npz")
        HumanGaussians.load(tmp_path / "gaussians.ply", tmp_path / "s.npz", anny_body)


def test_bind_existing_gaussians_recovers_binding(anny_body, hg):
    canon = hg.canonical()
    bound = HumanGaussians.bind(anny_body, canon.detach())
    p = known_pose(anny_body)
    assert (bound.posed(p).means - hg.posed(p).means).norm(dim=1).median() < 0.005
