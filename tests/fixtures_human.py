"""Shared fixtures for body / human tests: one Anny build per session, a posed synthetic person.

In a test module: ``anny_body = pytest.fixture(scope="session")(fixtures_human.anny)``.
"""

from __future__ import annotations

import math

import torch


def anny():
    """The Anny body model (cached per process by load_body_model)."""
    from stages.core.body import load_body_model

    return load_body_model("anny")


def known_pose(body, seed: int = 0, yaw_deg: float = 10.0, shape_noise: float = 0.0):
    """A natural non-rest pose (arms raised/bent, a step, a turn of ``yaw_deg``) 3.2 m in front of the camera,
    average shape unless ``shape_noise`` > 0 (monocular keypoints cannot tell size from distance)."""
    p = body.default_params()
    ix = body.joint_index
    pose = p.pose.clone()
    # body frame: x = left, y = down, front = -z.  Mostly in the image plane (monocular keypoints cannot
    # tell a limb swung towards the camera from one swung away), elbows/knees bent the anatomical way.
    pose[ix("left_shoulder")] = torch.tensor([0.0, 0.0, -0.6])  # raise the left arm sideways
    pose[ix("right_shoulder")] = torch.tensor([-0.2, 0.0, 0.5])
    pose[ix("left_elbow")] = torch.tensor([-0.35, 0.0, 0.0])  # elbows bend forward (-x)
    pose[ix("right_elbow")] = torch.tensor([-0.5, 0.0, 0.0])
    pose[ix("left_hip")] = torch.tensor([-0.1, 0.0, -0.2])  # legs apart
    pose[ix("right_hip")] = torch.tensor([0.0, 0.0, 0.15])
    pose[ix("left_knee")] = torch.tensor([0.25, 0.0, 0.0])  # knees bend backward (+x)
    pose[ix("spine2")] = torch.tensor([0.0, 0.0, 0.08])
    pose[ix("neck")] = torch.tensor([0.1, 0.15, 0.0])
    gen = torch.Generator().manual_seed(seed)
    p.pose = pose
    if shape_noise:
        p.shape = (p.shape + shape_noise * torch.randn(6, generator=gen)).clamp(0.05, 0.95)
    p.global_orient = torch.tensor([0.0, math.radians(yaw_deg), 0.0])
    p.transl = torch.tensor([0.1, 0.0, 3.2])
    return p


def synthetic_person(body, width: int = 360, height: int = 480, noise_px: float = 3.0, seed: int = 0, n: int = 20000,
                     yaw_deg: float = 10.0):
    """Render a known pose with the project renderer.

    Returns dict(image (H, W, 3) float32, mask (H, W) bool, keypoints (17, 3) px + confidence with
    ``noise_px`` Gaussian noise, camera (Camera), params (the true BodyParams)).
    """
    import numpy as np

    from stages.core.body import HumanGaussians
    from stages.core.camera import Camera
    from stages.core.render import render

    p = known_pose(body, seed, yaw_deg)
    cam = Camera.from_fov(width, height, 50.0)
    hg = HumanGaussians.create(body, n=n, seed=seed + 11)
    # colour by part so that the image has structure: a shirt, trousers, skin
    rgb = torch.full((len(hg), 3), 0.85)
    rgb[hg.part_mask(["chest", "back", "left shoulder", "right shoulder", "left upper arm", "right upper arm"])] = \
        torch.tensor([0.2, 0.3, 0.8])
    rgb[hg.part_mask(["hips", "left thigh", "right thigh", "left knee", "right knee", "left lower leg",
                      "right lower leg"])] = torch.tensor([0.3, 0.25, 0.2])
    hg.rgb = rgb
    with torch.no_grad():
        g = hg.posed(p)
        out = render(g, torch.eye(4), cam.K, cam.width, cam.height, background=torch.tensor([0.9, 0.9, 0.85]))
        kp3 = body.keypoints_coco17(body.forward(p))
    z = kp3[:, 2]
    uv = torch.stack([cam.fx * kp3[:, 0] / z + cam.cx, cam.fy * kp3[:, 1] / z + cam.cy], 1)
    gen = torch.Generator().manual_seed(seed + 5)
    uv = uv + noise_px * torch.randn(uv.shape, generator=gen)
    kp = np.concatenate([uv.numpy(), np.ones((17, 1), np.float32)], 1).astype(np.float32)
    return {"image": out.rgb.numpy().astype(np.float32), "mask": out.alpha.numpy() > 0.5, "keypoints": kp,
            "camera": cam, "params": p}


SMPLX_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15, 20, 25, 26, 20,
                 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38, 21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53]


def fake_smplx_model(folder, seed: int = 0, n_vertices: int = 10475):
    """Write a random-weight SMPL-X model file (the real layout, made-up numbers) as folder/SMPLX_NEUTRAL.npz.

    Joints sit on a stick figure so that the rig is plausible; vertices scatter around the joints and
    are skinned to their nearest joints.  Good for testing loading and the forward pass against the
    smplx package's own, not for looking at.
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    J = len(SMPLX_PARENTS)
    joints = np.zeros((J, 3))
    for j in range(1, J):
        joints[j] = joints[SMPLX_PARENTS[j]] + rng.normal(0, 0.08, 3) + np.array([0.0, 0.05, 0.0])
    owner = rng.integers(0, J, n_vertices)
    v = joints[owner] + rng.normal(0, 0.03, (n_vertices, 3))
    weights = np.zeros((n_vertices, J))
    weights[np.arange(n_vertices), owner] = 0.7
    weights[np.arange(n_vertices), [SMPLX_PARENTS[o] if o > 0 else 0 for o in owner]] += 0.3
    reg = np.zeros((J, n_vertices))
    for j in range(J):
        ids = np.nonzero(owner == j)[0][:20]
        reg[j, ids] = 1.0 / len(ids)
    faces = rng.integers(0, n_vertices, (4000, 3))
    data = dict(
        v_template=v, f=faces.astype(np.int64), J_regressor=reg, weights=weights,
        kintree_table=np.stack([np.array([2**32 - 1] + SMPLX_PARENTS[1:]), np.arange(J)]).astype(np.int64),
        shapedirs=rng.normal(0, 0.01, (n_vertices, 3, 20)), posedirs=rng.normal(0, 0.002, (n_vertices, 3, 486)),
        hands_componentsl=np.eye(45), hands_componentsr=np.eye(45), hands_meanl=np.zeros(45), hands_meanr=np.zeros(45),
        lmk_faces_idx=np.arange(51), lmk_bary_coords=np.full((51, 3), 1 / 3),
    )
    np.savez(folder / "SMPLX_NEUTRAL.npz", **data)
    return folder
