"""Object pose file, rotation helpers, rasterizer vs a slow reference, and the synthetic pose-init check."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from stages.core.gaussians import similarity_transform
from stages.core.mesh_io import vertex_colors
from stages.core.rotations import matrix_to_quat as torch_matrix_to_quat
from stages.object.fixture import jittered_box, make_object_scene
from stages.object.masks import grabcut_mask
from stages.object.object_gaussians import mesh_to_gaussians
from stages.object.pose import (
    PoseFileError,
    apply_pose,
    axis_angle_to_matrix,
    load_object_pose,
    matrix_to_quat,
    quat_to_matrix,
    random_rotations,
    rotation_error_deg,
    save_object_pose,
    uniform_rotations,
)
from stages.object.pose_init import make_search_view, search_pose, solve_placement
from stages.object.pose_refine import (
    axis_angle_to_matrix_t,
    refine_pose_iou,
)
from stages.object.raster import mask_iou, project, render_mesh, silhouette


def test_pose_file_round_trip(tmp_path):
    R = random_rotations(1, seed=3)[0]
    t = np.array([0.1, -0.2, 2.5])
    path = save_object_pose(tmp_path / "pose.json", torch.tensor(R), t, 0.7, source="test")
    data = json.loads(path.read_text())
    assert data["convention"] == "x_world = s * R @ x_canon + t" and data["source"] == "test"
    R2, t2, s2 = load_object_pose(path)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t)
    assert s2 == 0.7
    np.testing.assert_allclose(apply_pose(np.eye(3), R2, t2, s2), 0.7 * R.T + t)


def test_pose_file_errors(tmp_path):
    p = tmp_path / "pose.json"
    with pytest.raises(PoseFileError, match="not found"):
        load_object_pose(p)
    p.write_text("{")
    with pytest.raises(PoseFileError, match="JSON"):
        load_object_pose(p)
    p.write_text(json.dumps({"R": np.eye(3).tolist(), "t": [0, 0, 1]}))
    with pytest.raises(PoseFileError, match="needs R"):
        load_object_pose(p)
    p.write_text(json.dumps({"R": (2 * np.eye(3)).tolist(), "t": [0, 0, 1], "s": 1}))
    with pytest.raises(PoseFileError, match="rotation"):
        load_object_pose(p)
    p.write_text(json.dumps({"R": np.diag([1, 1, -1]).tolist(), "t": [0, 0, 1], "s": 1}))
    with pytest.raises(PoseFileError, match="det"):
        load_object_pose(p)
    with pytest.raises(PoseFileError, match="> 0"):
        save_object_pose(p, np.eye(3), np.zeros(3), 0.0)


def test_rotation_helpers_agree_with_scipy():
    from scipy.spatial.transform import Rotation

    v = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(axis_angle_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-10)
    R = Rotation.from_rotvec(v).as_matrix()
    q = matrix_to_quat(R)
    q_ref = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    q_ref *= np.sign(q_ref[:, :1])
    np.testing.assert_allclose(q, q_ref, atol=1e-10)
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-10)
    assert rotation_error_deg(R[0], R[0]) < 1e-5
    flip = axis_angle_to_matrix(np.array([0, np.pi, 0]))
    assert abs(rotation_error_deg(R[0] @ flip, R[0]) - 180) < 1e-4
    assert rotation_error_deg(R[0] @ flip, R[0], symmetries=[flip]) < 1e-4


def test_torch_rotation_fast_paths_match_reference_forward_and_gradients():
    v = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64, requires_grad=True)
    np.testing.assert_allclose(axis_angle_to_matrix_t(v).detach().numpy(), axis_angle_to_matrix(v.detach().numpy()), atol=1e-12)
    assert torch.autograd.gradcheck(axis_angle_to_matrix_t, (v,))
    # at zero the gradient of R w.r.t. v is the cross-product generator
    z = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    (J,) = torch.autograd.functional.jacobian(axis_angle_to_matrix_t, (z,))
    np.testing.assert_allclose(J[0, 1, 2].item(), -1.0, atol=1e-6)  # d R01 / d v2 = -1
    R = axis_angle_to_matrix(np.array([0.3, -0.2, 0.5]))
    np.testing.assert_allclose(torch_matrix_to_quat(torch.tensor(R)).numpy(), matrix_to_quat(R), atol=1e-12)


def test_uniform_rotations_cover_so3():
    probes = random_rotations(500, seed=1)

    def nearest(cands):
        tr = np.einsum("nij,mij->nm", probes, cands)
        return np.degrees(np.arccos(np.clip((tr.max(1) - 1) / 2, -1, 1)))

    spiral, rand = nearest(uniform_rotations(512)), nearest(random_rotations(512, seed=5))
    # super-Fibonacci covers SO(3) more evenly than random draws: worst gap well below random's
    assert spiral.max() < 30 and spiral.max() < 0.8 * rand.max() and spiral.mean() < rand.mean()


def _slow_silhouette(verts_cam, faces, K, w, h):
    """Reference: pixel centre inside a projected triangle (barycentric sign test), all pixels x all faces."""
    uv = project(verts_cam, K)
    ys, xs = np.mgrid[0:h, 0:w]
    P = np.stack([xs + 0.5, ys + 0.5], -1).reshape(-1, 2)
    inside = np.zeros(len(P), bool)
    for f in faces:
        a, b, c = uv[f]
        d = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(d) < 1e-12:
            continue
        l1 = ((b[1] - c[1]) * (P[:, 0] - c[0]) + (c[0] - b[0]) * (P[:, 1] - c[1])) / d
        l2 = ((c[1] - a[1]) * (P[:, 0] - c[0]) + (a[0] - c[0]) * (P[:, 1] - c[1])) / d
        inside |= (l1 >= 0) & (l2 >= 0) & (1 - l1 - l2 >= 0)
    return inside.reshape(h, w)


def test_rasterizer_matches_slow_reference():
    sc = make_object_scene(5, size=64)
    cam = sc.s * np.asarray(sc.mesh.vertices) @ sc.R.T + sc.t
    faces = np.asarray(sc.mesh.faces)
    fast = silhouette(cam, faces, sc.K, 64, 64)
    slow = _slow_silhouette(cam, faces, sc.K, 64, 64)
    assert slow.sum() > 50
    # cv2 also fills the pixels its edges pass through: fast = slow + at most a 1-pixel rim
    import cv2

    rim = cv2.dilate(slow.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert (slow & ~fast).sum() == 0 and (fast & ~rim).sum() == 0
    r = render_mesh(cam, faces, sc.K, 64, 64, vertex_colors=vertex_colors(sc.mesh))
    assert mask_iou(r.alpha, fast) > 0.97
    assert np.isfinite(r.depth[r.alpha]).all() and np.isinf(r.depth[~r.alpha]).all()
    assert (np.abs(r.depth[r.alpha] - sc.t[2]) < sc.s).all()


def test_solve_placement_recovers_the_true_translation():
    sc = make_object_scene(7)
    view = make_search_view(sc.mask, sc.K)
    t, s = solve_placement(np.asarray(sc.mesh.vertices), sc.R, view.K, view.box, s=sc.s)
    assert abs(s - sc.s) < 1e-12
    assert np.abs(t - sc.t).max() < 0.05 * sc.t[2]
    t2, s2 = solve_placement(np.asarray(sc.mesh.vertices), sc.R, view.K, view.box, depth=sc.t[2])
    assert abs(s2 - sc.s) < 0.05 * sc.s and abs(t2[2] - sc.t[2]) < 1e-12


def _pose_case(seed: int):
    sc = make_object_scene(seed)
    mask = grabcut_mask(sc.image, jittered_box(sc.mask, 0.10, seed + 100), seed=seed)
    v, f = np.asarray(sc.mesh.vertices), np.asarray(sc.mesh.faces)
    est = search_pose(v, f, mask, sc.K, size_m=sc.s, image=sc.image, colors=vertex_colors(sc.mesh), n_rotations=512)
    g = mesh_to_gaussians(sc.mesh, n=3000, seed=seed)
    R, t, s, _ = refine_pose_iou(g, est.R, est.t, est.s, mask, sc.K, steps=10, mesh=(v, f))
    sil = silhouette(s * v @ R.T + t, f, sc.K, sc.mask.shape[1], sc.mask.shape[0])
    return rotation_error_deg(R, sc.R), mask_iou(sil, sc.mask), mask_iou(mask, sc.mask)


def _check_cases(seeds):
    rows = [_pose_case(s) for s in seeds]
    rot = np.array([r[0] for r in rows])
    pose_iou = np.array([r[1] for r in rows])
    grab_iou = np.array([r[2] for r in rows])
    assert (rot < 30).mean() >= 0.8, f"rotation errors {np.round(rot, 1)}"
    assert (grab_iou > 0.8).all(), f"GrabCut IoU {np.round(grab_iou, 3)}"
    assert (pose_iou[rot < 30] > 0.8).all(), f"posed silhouette IoU {np.round(pose_iou, 3)}"


def test_pose_init_on_synthetic_fixture():
    """Issue check: true mesh, 10% bbox jitter -> rotation error < 30 deg in >= 80% of seeded cases, IoU > 0.8.

    The fixture mesh has no rotational symmetry, so errors are plain geodesic angles.
    """
    _check_cases(range(6))


@pytest.mark.slow
def test_pose_init_on_synthetic_fixture_many_seeds():
    _check_cases(range(6, 46))


def test_refining_more_finalists_never_scores_below_refining_fewer():
    """search_pose hill-climbs the best N_REFINE (12) finalists; until session 14 it refined 5.  The best refined
    score over a superset of starts (each refined with the same seed) can only be higher or equal."""
    from stages.object.pose_init import N_REFINE
    from stages.object.primitives import primitive_mesh

    box = primitive_mesh("box", (0.116, 0.106, 0.176))  # canonical: centred, unit diagonal
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    for seed in (3, 11):
        sc = make_object_scene(seed, size=64, mesh=box, s=0.3)
        few = search_pose(v, f, sc.mask, sc.K, size_m=0.3, n_rotations=256, n_refine=5)
        more = search_pose(v, f, sc.mask, sc.K, size_m=0.3, n_rotations=256)
        assert N_REFINE > 5 and more.score >= few.score - 1e-12


def test_posed_gaussians_follow_the_pose_and_refinement_never_worsens():
    sc = make_object_scene(4, size=96)
    g = mesh_to_gaussians(sc.mesh, n=1500)
    R, t, s = (torch.tensor(x, dtype=torch.float32) for x in (sc.R, sc.t, sc.s))
    pg = similarity_transform(g, R, t, s)
    np.testing.assert_allclose(pg.means.numpy(), (sc.s * g.means.double().numpy() @ sc.R.T + sc.t), atol=1e-5)
    np.testing.assert_allclose(pg.log_scales.numpy(), g.log_scales.numpy() + np.log(sc.s), atol=1e-6)
    # posed quaternion rotates the local frame: R_world = R @ R_local
    from stages.core.rotations import quat_to_matrix as quat_to_rotmat

    np.testing.assert_allclose(quat_to_rotmat(pg.quats).numpy(), (R @ quat_to_rotmat(g.quats)).numpy(), atol=1e-5)
    # start from a perturbed pose: the result's exact IoU is >= the start's
    v, f = np.asarray(sc.mesh.vertices), np.asarray(sc.mesh.faces)
    R0 = axis_angle_to_matrix(np.array([0.0, 0.0, 0.12])) @ sc.R
    t0 = sc.t + np.array([0.02, 0.0, 0.0])
    R1, t1, s1, info = refine_pose_iou(g, R0, t0, sc.s, sc.mask, sc.K, steps=8, mesh=(v, f))
    assert info["iou_after"] >= info["iou_before"] or not info["accepted"]
    sil = lambda R_, t_, s_: silhouette(s_ * v @ R_.T + t_, f, sc.K, 96, 96)  # noqa: E731
    assert mask_iou(sil(R1, t1, s1), sc.mask) >= mask_iou(sil(R0, t0, sc.s), sc.mask) - 1e-9


def test_occluded_pixels_are_left_out_of_the_iou():
    a = np.zeros((10, 10), bool)
    a[2:8, 2:8] = True
    visible = a.copy()
    visible[:, 5:] = False  # the right half is hidden by the human
    human = np.zeros_like(a)
    human[:, 5:] = True
    assert mask_iou(a, visible) < 0.6
    assert mask_iou(a, visible, ignore=human & ~visible) == 1.0
