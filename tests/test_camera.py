"""Camera helpers: look_at / orbit_viewmat follow OpenCV axes; intrinsics from FoV and 35 mm focal."""

from __future__ import annotations

import math

import torch

from stages.core.camera import Camera, look_at, orbit_viewmat


def _project(viewmat, K, p):
    x = viewmat[:3, :3] @ torch.as_tensor(p, dtype=torch.float32) + viewmat[:3, 3]
    uv = K @ (x / x[2])
    return x, uv[:2]


def test_front_orbit_is_the_input_camera():
    vm = orbit_viewmat((0.0, 0.0, 2.0), 2.0, 0.0, 0.0)
    assert torch.allclose(vm, torch.eye(4), atol=1e-6)


def test_look_at_is_a_proper_rotation_with_opencv_axes():
    vm = look_at((0.5, -0.4, -1.0), (0.0, 0.2, 2.0))
    R = vm[:3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6)
    assert abs(float(torch.det(R)) - 1.0) < 1e-5
    cam = Camera.from_fov(100, 100)
    # world +x stays on the right, world +y (down) stays down in the image
    _, c = _project(vm, cam.K, (0.0, 0.2, 2.0))
    _, right = _project(vm, cam.K, (0.3, 0.2, 2.0))
    _, below = _project(vm, cam.K, (0.0, 0.5, 2.0))
    assert right[0] > c[0] and below[1] > c[1]


def test_orbit_elevation_looks_from_above_and_azimuth_goes_around():
    c = (0.0, 0.0, 3.0)
    above = orbit_viewmat(c, 2.0, 30.0, 0.0)
    eye = -above[:3, :3].T @ above[:3, 3]
    assert eye[1] < 0  # above = negative y (world up is -y)
    side = orbit_viewmat(c, 2.0, 0.0, 90.0)
    eye = -side[:3, :3].T @ side[:3, 3]
    assert torch.allclose(eye, torch.tensor([2.0, 0.0, 3.0]), atol=1e-5)
    x, _ = _project(side, Camera.from_fov(64, 64).K, c)
    assert abs(float(x[0])) < 1e-5 and abs(float(x[1])) < 1e-5 and float(x[2]) > 0


def test_intrinsics_from_fov_and_35mm():
    cam = Camera.from_fov(200, 100, 60.0)
    assert math.isclose(cam.fx, 100 / math.tan(math.radians(30)), rel_tol=1e-9)
    assert (cam.cx, cam.cy) == (100, 50)
    cam = Camera.from_focal_35mm(360, 240, 36.0)
    assert math.isclose(cam.fx, 360.0)
    assert math.isclose(cam.scaled(180, 120).fx, 180.0)
