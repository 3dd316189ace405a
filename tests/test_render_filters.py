"""Mip-Splatting filters: the 3D smoothing filter from the sampling rate, the 2D Mip filter's energy."""

from __future__ import annotations

import math

import torch

from stages.core.camera import Camera
from stages.core.gaussians import Gaussians
from stages.core.render import compute_filter_3d, render
from stages.core.render.project import project


def test_filter_3d_uses_the_highest_sampling_rate_and_covers_unseen():
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0], [50.0, 0.0, 2.0], [0.0, 0.0, -3.0]], dtype=torch.float64)
    near_cam = Camera(100.0, 100.0, 32.0, 32.0, 64, 64)  # identity viewmat
    far_cam = Camera(100.0, 100.0, 32.0, 32.0, 64, 64, viewmat=torch.tensor(
        [[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 3.0], [0, 0, 0, 1]], dtype=torch.float64))  # 3 m further back
    f = compute_filter_3d(means, [far_cam, near_cam])
    assert math.isclose(float(f[0]), 0.2 * (2.0 / 100.0) ** 2, rel_tol=1e-9)  # nearest view wins
    assert math.isclose(float(f[1]), 0.2 * (4.0 / 100.0) ** 2, rel_tol=1e-9)
    # seen by nobody (off-screen / behind both) -> the largest filter among the seen ones
    assert float(f[2]) == float(f[3]) == float(f[:2].max())
    wide = Camera(200.0, 200.0, 32.0, 32.0, 64, 64)  # a higher focal length samples more finely
    assert float(compute_filter_3d(means[:1], [wide])[0]) < float(f[0])


def _single(sigma_px: float, opacity: float, f: float = 100.0):
    s = sigma_px * 2.0 / f  # metres at 2 m depth
    return Gaussians(
        means=torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64),
        log_scales=torch.full((1, 3), math.log(s), dtype=torch.float64),
        opacity_logits=torch.tensor([math.log(opacity / (1 - opacity))], dtype=torch.float64),
        rgb=torch.ones(1, 3, dtype=torch.float64),
    )


def test_mip_2d_filter_preserves_the_energy_of_sub_pixel_gaussians():
    K = torch.tensor([[100.0, 0, 16.5], [0, 100.0, 16.5], [0, 0, 1]], dtype=torch.float64)  # mean on a pixel centre
    for sigma in (0.15, 0.3, 0.7, 1.5):
        g = _single(sigma, 0.3)
        mip = render(g, torch.eye(4, dtype=torch.float64), K, 32, 32, backend="torch", mip_2d=True)
        dil = render(g, torch.eye(4, dtype=torch.float64), K, 32, 32, backend="torch", mip_2d=False)
        sp = project(g, torch.eye(4, dtype=torch.float64), K, 32, 32, mip_2d=True)
        o_c = float(sp.opacities[0])
        true_energy = 2 * math.pi * 0.3 * sigma**2  # integral of opacity * Gaussian over the plane
        expected = true_energy * (1 - 1 / (255 * o_c))  # minus the mass below the 1/255 cut
        if sigma > 0.5:  # sampled finely enough that the pixel sum approximates the integral
            assert abs(float(mip.alpha.sum()) - expected) < 0.03 * expected, sigma
        if sigma < 0.5:  # 3DGS's dilation inflates tiny Gaussians (aliasing/brightening), Mip does not
            assert float(dil.alpha.sum()) > 1.5 * float(mip.alpha.sum())
