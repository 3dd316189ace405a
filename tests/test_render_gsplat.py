"""The gsplat backend's argument mapping (gsplat itself needs CUDA; exercised when available)."""

from __future__ import annotations

import math

import pytest
import torch

from stages.base import BackendUnavailable
from stages.core.gaussians import Gaussians
from stages.core.render import render, resolve_backend
from stages.core.render.gsplat_backend import features_from_gsplat, gsplat_arguments, gsplat_available
from stages.core.render.scenes import intrinsics, random_scene

EYE = torch.eye(4, dtype=torch.float64)


def test_folded_3d_filter_and_activations_reproduce_the_render():
    g = random_scene(40, seed=1, log_scale=math.log(0.03))
    f3d = torch.rand(40, dtype=torch.float64) * 4e-4
    K = intrinsics(24, 20)
    args = gsplat_arguments(g, EYE, K, 24, 20, None, 0, f3d, True, 0.01)
    assert args["eps2d"] == pytest.approx(0.1) and args["rasterize_mode"] == "antialiased"
    assert args["viewmats"].shape == (1, 4, 4) and args["Ks"].shape == (1, 3, 3)
    # the same Gaussians, re-expressed from gsplat's arguments, render identically without a 3D filter
    o = args["opacities"]
    folded = Gaussians(args["means"], args["quats"], torch.log(args["scales"]), torch.log(o / (1 - o)), args["colors"])
    a = render(g, EYE, K, 24, 20, filter_3d=f3d, backend="torch")
    b = render(folded, EYE, K, 24, 20, backend="torch")
    assert (a.rgb - b.rgb).abs().max() < 1e-10 and a.alpha.max() > 0.3
    classic = gsplat_arguments(g, EYE, K, 24, 20, None, 0, None, False, 0.01)
    assert classic["eps2d"] == pytest.approx(0.3) and classic["rasterize_mode"] == "classic"


def test_colors_groups_and_output_reassembly():
    g = random_scene(30, seed=2)
    g.sh_rest = 0.1 * torch.randn(30, 3, 3, dtype=torch.float64)
    groups = torch.arange(30) % 2
    args = gsplat_arguments(g, EYE, intrinsics(10, 8), 10, 8, groups, 2, None, True, 0.01)
    assert args["colors"].shape == (30, 5) and args["render_mode"] == "RGB+D" and args["sh_degree"] is None
    assert torch.equal(args["colors"][:, 3:], torch.nn.functional.one_hot(groups, 2).double())
    # gsplat's layout [rgb, groups, D] + alphas -> ours [rgb, D, groups] + transmittance
    H, W = 8, 10
    rgb, grp, dep, alpha = torch.rand(1, H, W, 3), torch.rand(1, H, W, 2), torch.rand(1, H, W, 1), torch.rand(1, H, W, 1)
    feat, T = features_from_gsplat(torch.cat([rgb, grp, dep], -1), alpha, 2)
    assert torch.equal(feat[..., :3], rgb[0]) and torch.equal(feat[..., 3], dep[0, ..., 0])
    assert torch.equal(feat[..., 4:], grp[0]) and torch.allclose(T, 1 - alpha[0, ..., 0])


def test_auto_never_picks_gsplat_on_cpu():
    assert resolve_backend("auto", "cpu", torch.float64) == "torch"
    if not gsplat_available():
        with pytest.raises(BackendUnavailable, match="gsplat"):
            render(random_scene(3), EYE, intrinsics(4, 4), 4, 4, backend="gsplat")


@pytest.mark.skipif(not gsplat_available(), reason="gsplat + CUDA not available")
def test_gsplat_matches_torch_on_cuda():
    g = random_scene(2000, seed=3, dtype=torch.float32, log_scale=math.log(0.02), spread=1.0).to(device="cuda")
    K = intrinsics(64, 48, dtype=torch.float32)
    a = render(g, torch.eye(4), K, 64, 48, backend="torch")
    b = render(g, torch.eye(4), K, 64, 48, backend="gsplat")
    assert (a.rgb - b.rgb).abs().mean() < 2e-3 and (a.alpha - b.alpha).abs().max() < 0.05
