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
