"""Body models: Anny forward vs Anny's own, frames, gradients, skinning fast/slow paths, joints,
parts vocabulary (non-empty, mirrored, round-trip), body.npz I/O, SMPL-X error paths."""

from __future__ import annotations

import math

import fixtures_human
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from stages.base import BackendUnavailable
from stages.core.body import COCO17, GENERIC_JOINTS, WHOLEBODY, BodyParams, load_body_model
from stages.core.body.skinning import (
    blend_quats,
    blend_quats_reference,
    densify,
    lbs,
    lbs_reference,
    sparsify,
)
from stages.core.body.vocabulary import CENTRAL, PARTS, mirror, normalize_part
from stages.core.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quat,
    quat_multiply,
    quat_to_matrix,
)

anny_body = pytest.fixture(scope="session")(fixtures_human.anny)


def test_rotations_match_scipy_and_round_trip():
    torch.manual_seed(0)
    r = torch.randn(50, 3, dtype=torch.float64)
    R = axis_angle_to_matrix(r)
    assert torch.allclose(R, torch.as_tensor(Rotation.from_rotvec(r.numpy()).as_matrix()), atol=1e-10)
    q = matrix_to_quat(R)
    assert torch.allclose(quat_to_matrix(q), R, atol=1e-10)
    assert torch.allclose(axis_angle_to_matrix(matrix_to_axis_angle(R)), R, atol=1e-8)
    q2 = matrix_to_quat(R.flip(0))
    assert torch.allclose(quat_to_matrix(quat_multiply(q, q2)), R @ R.flip(0), atol=1e-10)
    z = torch.zeros(3, requires_grad=True)
    axis_angle_to_matrix(z).sum().backward()
    assert torch.isfinite(z.grad).all()


def test_sparse_lbs_matches_dense_forward_and_gradients():
    torch.manual_seed(1)
    N, J, K = 200, 12, 4
    dense = torch.rand(N, J) ** 4
    w, idx = sparsify(dense, K)
    T = torch.eye(4).repeat(J, 1, 1)
    T[:, :3, :3] = axis_angle_to_matrix(torch.randn(J, 3))
    T[:, :3, 3] = torch.randn(J, 3)
    T.requires_grad_(True)
    pts = torch.randn(N, 3, requires_grad=True)
    a = lbs(pts, densify(w, idx, J), T)
    b = lbs_reference(pts, w, idx, T)
    assert torch.allclose(a, b, atol=1e-5)
    g = torch.randn_like(a)
    ga = torch.autograd.grad((a * g).sum(), (pts, T))
    gb = torch.autograd.grad((b * g).sum(), (pts, T))
    for x, y in zip(ga, gb, strict=True):
        assert torch.allclose(x, y, atol=1e-5)
    from stages.core.body.skinning import bone_quats

    qa, qb = blend_quats(densify(w, idx, J), bone_quats(T)), blend_quats_reference(w, idx, bone_quats(T))
    assert torch.allclose(qa, qb, atol=1e-6)
    ga = torch.autograd.grad((qa * g[:, :1]).sum(), T)[0]
    gb = torch.autograd.grad((qb * g[:, :1]).sum(), T)[0]
    assert torch.allclose(ga, gb, atol=1e-5)


def test_anny_forward_matches_anny_reference(anny_body):
    torch.manual_seed(0)
    p = anny_body.default_params()
    p.pose = 0.3 * torch.randn(anny_body.n_bones, 3)
    p.shape = torch.rand(6)
    out = anny_body.forward(p)
    ref = anny_body.anny_forward_reference(p.pose, p.shape)
    assert (out.vertices - ref).abs().max() < 1e-5


def test_anny_frame_standing_facing_camera(anny_body):
    b = anny_body
    out = b.forward(b.default_params())
    assert out.vertices.shape == (b.n_vertices, 3) and out.joints.shape == (len(b.joint_names), 3)
    assert out.bone_transforms.shape == (b.n_bones, 4, 4) and b.n_bones == 104
    j = lambda n: out.joints[b.joint_index(n)]  # noqa: E731
    assert torch.allclose(j("pelvis"), torch.zeros(3), atol=1e-6)
    assert j("head")[1] < j("neck")[1] < j("pelvis")[1] < j("left_knee")[1] < j("left_ankle")[1]  # y down
    assert j("left_wrist")[0] > 0.3 and j("right_wrist")[0] < -0.3  # person's left at +x
    nose = b.keypoints_coco17(out)[0]
    assert nose[2] < j("head")[2] - 0.05  # faces -z (towards a camera at the origin)
    height = out.vertices[:, 1].max() - out.vertices[:, 1].min()
    assert 1.4 < height < 2.0
    # zero pose = Anny's reference pose, within ~1.5 cm of its bind (rest) pose (fingers)
    assert (out.vertices - out.rest_vertices).norm(dim=1).max() < 0.025


def test_global_orient_and_transl_are_a_rigid_motion(anny_body):
    b = anny_body
    p = b.default_params()
    p.pose[b.joint_index("left_elbow")] = torch.tensor([-0.8, 0.0, 0.0])
    base = b.forward(p).vertices
    p.global_orient = torch.tensor([0.2, 1.0, -0.3])
    p.transl = torch.tensor([0.5, -0.2, 3.0])
    moved = b.forward(p).vertices
    R = axis_angle_to_matrix(p.global_orient)
    assert torch.allclose(moved, base @ R.T + p.transl, atol=1e-5)


def test_gradients_reach_every_parameter(anny_body):
    p = anny_body.default_params()
    p.shape = torch.full((6,), 0.4)
    p.requires_grad_(True)
    out = anny_body.forward(p)
    (out.vertices[:, 1].mean() + out.joints[:, 0].pow(2).sum() + out.vertices.pow(2).sum()).backward()
    for name, t in p.tensors().items():
        assert t.grad is not None and torch.isfinite(t.grad).all(), name
        assert t.grad.abs().sum() > 0, name
    assert p.pose.grad[0].abs().sum() == 0  # the root row is unused


def test_pose_rotates_about_joint_in_body_axes(anny_body):
    b = anny_body
    p = b.default_params()
    elbow, wrist = b.joint_index("left_elbow"), b.joint_index("left_wrist")
    rest = b.forward(p).joints
    p.pose[elbow] = torch.tensor([math.pi / 2, 0.0, 0.0])  # forearm swings about the body x axis
    posed = b.forward(p).joints
    assert torch.allclose(posed[elbow], rest[elbow], atol=1e-5)
    R = axis_angle_to_matrix(p.pose[elbow])
    expect = rest[elbow] + R @ (rest[wrist] - rest[elbow])
    assert torch.allclose(posed[wrist], expect, atol=1e-4)


def test_joint_names_and_coco(anny_body):
    b = anny_body
    out = b.forward(b.default_params())
    for name in GENERIC_JOINTS:
        assert 0 <= b.joint_index(name) < out.joints.shape[0]
    assert b.joint_index("wrist.L") == b.joint_index("left_wrist")
    with pytest.raises(KeyError):
        b.joint_index("tail")
    tip, wrist = out.joints[b.joint_index("left_index_fingertip")], out.joints[b.joint_index("left_wrist")]
    assert 0.1 < (tip - wrist).norm() < 0.25
    k = b.keypoints_coco17(out)
    assert k.shape == (17, 3) and len(COCO17) == 17
    for i, name in enumerate(COCO17):
        if name.startswith("left_"):
            assert k[i, 0] > 0 and k[COCO17.index("right_" + name[5:]), 0] < 0
    assert (k[COCO17.index("left_knee")] - out.joints[b.joint_index("left_knee")]).norm() < 0.08


def test_wholebody_keypoints_lie_on_their_hand_and_foot(anny_body):
    """65 WHOLEBODY rows: COCO-17 first, then feet and hands on the right part, the same with and without skinning."""
    b = anny_body
    params = b.default_params()
    params.pose[b.joint_index("right_wrist")] = torch.tensor([0.0, 0.0, 0.8])
    out = b.forward(params)
    k = b.keypoints(out)
    assert k.shape == (65, 3) and bool(b.keypoints_defined.all())
    assert torch.equal(k[:17], b.keypoints_coco17(out))
    assert torch.allclose(b.keypoints(b.forward(params, vertices=False)), k, atol=1e-5)
    v = out.vertices
    for side in ("left", "right"):
        hand, foot = v[b.part_vertices(f"{side} hand")], v[b.part_vertices(f"{side} foot")]
        for name in WHOLEBODY[17:]:
            if not name.startswith(side):
                continue
            part = foot if name.endswith(("toe", "heel")) else hand
            assert torch.cdist(k[WHOLEBODY.index(name)][None], part).min() < 0.03, name
        tips = [k[WHOLEBODY.index(f"{side}_{f}4")] for f in ("thumb", "index", "middle", "ring", "pinky")]
        wrist = k[WHOLEBODY.index(f"{side}_hand_wrist")]
        assert all(0.08 < (t - wrist).norm() < 0.25 for t in tips)
        heel, toe = k[WHOLEBODY.index(f"{side}_heel")], k[WHOLEBODY.index(f"{side}_big_toe")]
        assert 0.15 < (toe - heel).norm() < 0.32  # a foot's length
    # the wrist rotation moves the right fingertips and nothing of the left hand
    rest = b.keypoints(b.forward(b.default_params()))
    assert (k[44:] - rest[44:]).norm(dim=1)[4::4].min() > 0.03  # the five tips
    assert torch.allclose(k[23:44], rest[23:44], atol=1e-5)


def test_parts_nonempty_partition_mirrored_and_round_trip(anny_body):
    b = anny_body
    rest = b.rest_vertices().numpy()
    tree = cKDTree(rest)
    labels = b.vertex_parts
    assert labels.min() >= 0 and labels.max() < len(PARTS)
    for part in PARTS:
        ids = b.part_vertices(part)
        assert len(ids) > 20, part
        assert normalize_part(part) == [part]
        if part in CENTRAL:
            continue
        other = set(b.part_vertices(mirror(part)).tolist())
        flipped = rest[ids.numpy()] * np.array([-1.0, 1.0, 1.0])
        _, nn = tree.query(flipped)
        agree = np.mean([int(v) in other for v in nn])
        assert agree > 0.9, (part, agree)
        side = 1 if part.startswith("left") else -1
        assert np.median(rest[ids.numpy(), 0]) * side > 0, part
    assert torch.equal(b.part_vertices("right palm"), b.part_vertices("right hand"))
    assert torch.equal(b.part_vertices("butt"), b.part_vertices("hips"))
    both = b.part_vertices("hands")
    assert len(both) == len(b.part_vertices("left hand")) + len(b.part_vertices("right hand"))
    j = b.forward(b.default_params()).joints
    chest = rest[b.part_vertices("chest").numpy()]
    back = rest[b.part_vertices("back").numpy()]
    assert chest[:, 2].mean() < back[:, 2].mean()  # chest in front (-z)
    head = rest[b.part_vertices("head").numpy()]
    assert head[:, 1].mean() < float(j[b.joint_index("neck"), 1])


def test_body_params_round_trip_and_errors(tmp_path, anny_body):
    p = anny_body.default_params()
    p.pose[5] = torch.tensor([0.1, 0.2, 0.3])
    p.transl = torch.tensor([0.0, 0.1, 2.5])
    path = p.save(tmp_path / "body.npz")
    q = BodyParams.load(path)
    assert q.model == "anny"
    for k, v in p.tensors().items():
        assert torch.equal(v, getattr(q, k)), k
    anny_body.check_params(q)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        BodyParams.load(bad)
    np.savez(tmp_path / "nan.npz", model="anny", pose=np.full((104, 3), np.nan), shape=np.zeros(6),
             global_orient=np.zeros(3), transl=np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        BodyParams.load(tmp_path / "nan.npz")
    q.pose = torch.zeros(10, 3)
    with pytest.raises(ValueError, match="pose"):
        anny_body.check_params(q)


def test_smplx_without_files_is_backend_unavailable(tmp_path):
    with pytest.raises(BackendUnavailable) as e:
        load_body_model("smplx")
    assert e.value.exit_code == 3 and "--smplx-dir" in str(e.value)
    with pytest.raises(BackendUnavailable, match="no such folder"):
        load_body_model("smplx", smplx_dir=tmp_path / "nowhere")
    with pytest.raises(BackendUnavailable, match="SMPLX_NEUTRAL"):
        load_body_model("smplx", smplx_dir=tmp_path)
    with pytest.raises(ValueError, match="unknown body model"):
        load_body_model("smpl")


def test_keypoint_only_forward_matches_full_forward_and_gradients(anny_body):
    b = anny_body
    torch.manual_seed(3)
    p = b.default_params()
    p.pose = 0.2 * torch.randn(b.n_bones, 3)
    p.transl = torch.tensor([0.0, 0.1, 3.0])
    p.requires_grad_(True)
    full, light = b.forward(p), b.forward(p, vertices=False)
    assert light.vertices is None
    assert torch.allclose(b.keypoints_coco17(full), b.keypoints_coco17(light), atol=1e-5)
    assert torch.allclose(full.joints, light.joints, atol=1e-5)
    w = torch.randn(17, 3)
    ga = torch.autograd.grad((b.keypoints_coco17(full) * w).sum(), [p.pose, p.global_orient, p.transl])
    gb = torch.autograd.grad((b.keypoints_coco17(light) * w).sum(), [p.pose, p.global_orient, p.transl])
    for x, y in zip(ga, gb, strict=True):
        assert torch.allclose(x, y, atol=1e-4)
    assert (b.coco_regressor > 0).sum(1).max() <= 64 and torch.allclose(b.coco_regressor.sum(1), torch.ones(17))
