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


def known_pose(body, seed: int = 0):
    """A natural non-rest pose (arms raised/bent, a step, a slight turn) 3 m in front of the camera."""
    p = body.default_params()
    ix = body.joint_index
    pose = p.pose.clone()
    # body frame: x = left, y = down, front = -z.  Rotations about +z raise the left arm outwards.
    pose[ix("left_shoulder")] = torch.tensor([0.0, 0.0, -0.5])
    pose[ix("right_shoulder")] = torch.tensor([-0.3, 0.0, 0.4])
    pose[ix("left_elbow")] = torch.tensor([-0.6, 0.0, 0.0])
    pose[ix("right_elbow")] = torch.tensor([-0.9, 0.0, 0.0])
    pose[ix("left_hip")] = torch.tensor([0.35, 0.0, 0.0])
    pose[ix("left_knee")] = torch.tensor([-0.5, 0.0, 0.0])
    pose[ix("right_hip")] = torch.tensor([-0.15, 0.0, 0.05])
    pose[ix("neck")] = torch.tensor([0.1, 0.15, 0.0])
    gen = torch.Generator().manual_seed(seed)
    p.pose = pose
    p.shape = torch.tensor([0.3, 0.55, 0.6, 0.45, 0.6, 0.5]) + 0.05 * torch.randn(6, generator=gen)
    p.global_orient = torch.tensor([0.0, math.radians(20.0), 0.0])
    p.transl = torch.tensor([0.1, 0.0, 3.2])
    return p
