"""The pure-torch renderer against the dense float64 reference, gradcheck, and edge cases."""

from __future__ import annotations

import math

import pytest
import torch

from stages.core.camera import Camera, look_at
from stages.core.gaussians import Gaussians
from stages.core.render import compute_filter_3d, render
from stages.core.render.reference import reference_render
from stages.core.render.scenes import grads, intrinsics, random_scene, rel_err, requires_grad

EYE = torch.eye(4, dtype=torch.float64)


def _loss_weights(h, w, seed=1):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(h, w, 3, generator=gen, dtype=torch.float64), torch.rand(h, w, generator=gen, dtype=torch.float64)


def _compare_with_reference(g, viewmat, K, w, h, **kw):
    wr, wa = _loss_weights(h, w)
    bg = torch.tensor([0.2, 0.5, 0.7], dtype=torch.float64)
    ga = requires_grad(g)
    out = render(ga, viewmat, K, w, h, background=bg, backend="torch", **kw)
    ((out.rgb * wr).sum() + (out.alpha * wa).sum() + 0.1 * (out.depth * wa).sum()).backward()
    gb = requires_grad(g)
    rgb, alpha, depth = reference_render(gb, viewmat, K, w, h, background=bg, **kw)
    ((rgb * wr).sum() + (alpha * wa).sum() + 0.1 * (depth * wa).sum()).backward()
    assert (out.rgb - rgb).abs().max() < 1e-5
    assert (out.alpha - alpha).abs().max() < 1e-5
    assert (out.depth - depth).abs().max() < 1e-5
    for name, ref in grads(gb).items():
        assert rel_err(grads(ga)[name], ref) < 1e-4, name
    return out


@pytest.mark.parametrize("mip_2d", [True, False])
def test_matches_dense_reference(mip_2d):
    g = random_scene(40, seed=3)
    out = _compare_with_reference(g, EYE, intrinsics(24, 18), 24, 18, mip_2d=mip_2d)
    assert out.alpha.max() > 0.5  # the scene covers the image: the test is not vacuous


def test_matches_reference_with_3d_filter_rotated_camera_non_square():
    g = random_scene(30, seed=5, log_scale=math.log(0.02))
    vm = look_at((0.3, -0.2, 0.0), (0.0, 0.0, 2.5)).double()
    cams = [Camera(30.0, 30.0, 13.0, 8.0, 26, 16, viewmat=vm), Camera(60.0, 60.0, 13.0, 8.0, 26, 16)]
    f3d = compute_filter_3d(g.means, cams)
    assert (f3d > 0).all()
    _compare_with_reference(g, vm, cams[0].K.double(), 26, 16, filter_3d=f3d)


def test_dense_scene_early_termination_matches_reference():
    g = random_scene(200, seed=7, opacity=0.95, log_scale=math.log(0.15), spread=1.5, depth=3.5)
    out = _compare_with_reference(g, EYE, intrinsics(16, 12), 16, 12)
    T = 1 - out.alpha
    assert (T < 1e-3).sum() >= 20 and T.min() >= 1e-4 - 1e-12  # many pixels stopped early, none below 1e-4


def test_gradcheck_float64():
    g = random_scene(4, seed=11, log_scale=math.log(0.15), opacity=0.6)
    K = intrinsics(7, 5)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)

    def f(means, quats, log_scales, logits, rgb):
        out = render(Gaussians(means, quats, log_scales, logits, rgb), EYE, K, 7, 5, background=bg, backend="torch")
        return out.rgb, out.alpha, out.depth

    inputs = tuple(t.clone().requires_grad_(True) for t in g.tensors().values())
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_group_alpha_sums_to_alpha():
    g = random_scene(50, seed=2)
    groups = torch.arange(50) % 3
    out = render(g, EYE, intrinsics(20, 20), 20, 20, groups=groups, n_groups=3, backend="torch")
    assert out.group_alpha.shape == (3, 20, 20)
    assert torch.allclose(out.group_alpha.sum(0), out.alpha, atol=1e-10)
    only0 = render(g.index(groups == 0), EYE, intrinsics(20, 20), 20, 20, backend="torch")
    assert (out.group_alpha[0] > 0).sum() > 0
    assert (out.group_alpha[0] <= only0.alpha + 1e-12).all()  # occlusion by other groups only lowers it


def test_behind_camera_and_off_screen_are_culled():
    g = random_scene(20, seed=4)
    behind = g.map(lambda t: t.clone())
    behind.means[:, 2] = -behind.means[:, 2]
    side = g.map(lambda t: t.clone())
    side.means[:, 0] += 50.0
    bg = torch.tensor([0.3, 0.3, 0.3], dtype=torch.float64)
    for scene in (behind, side):
        out = render(scene, EYE, intrinsics(16, 16), 16, 16, background=bg, backend="torch")
        assert out.n_visible == 0
        assert torch.equal(out.rgb, bg.expand(16, 16, 3))
        assert out.alpha.abs().max() == 0 and out.depth.abs().max() == 0


def test_straddling_near_plane_is_finite():
    g = random_scene(5, seed=6, log_scale=math.log(0.3), spread=0.1, depth=0.05)
    g = requires_grad(g)
    out = render(g, EYE, intrinsics(16, 12), 16, 12, near=0.01, backend="torch")
    assert out.n_visible > 0 and out.alpha.max() > 0.1
    (out.rgb.sum() + out.depth.sum()).backward()
    for name, gr in grads(g).items():
        assert torch.isfinite(gr).all(), name


def test_degenerate_scales_finite_values_and_grads():
    g = random_scene(10, seed=8)
    g.log_scales[:5] = -40.0
    g.log_scales[5:, 0] = -40.0  # flat discs
    g = requires_grad(g)
    out = render(g, EYE, intrinsics(16, 16), 16, 16, backend="torch")
    (out.rgb.sum() + out.alpha.sum()).backward()
    assert torch.isfinite(out.rgb).all() and out.alpha.max() > 0
    for name, gr in grads(g).items():
        assert torch.isfinite(gr).all(), name


def test_all_transparent_and_empty_give_background_and_backprop():
    bg = torch.tensor([0.9, 0.1, 0.4], dtype=torch.float64)
    clear = random_scene(10, seed=9)
    clear.opacity_logits[:] = -30.0
    for scene in (clear, Gaussians.empty(dtype=torch.float64)):
        scene = requires_grad(scene)
        out = render(scene, EYE, intrinsics(8, 6), 8, 6, background=bg, backend="torch")
        assert torch.equal(out.rgb, bg.expand(6, 8, 3)) and out.alpha.abs().max() == 0
        if out.rgb.requires_grad:
            out.rgb.sum().backward()


def test_one_pixel_image():
    g = random_scene(20, seed=10, log_scale=math.log(0.2))
    _compare_with_reference(g, EYE, intrinsics(1, 1, fov_deg=30), 1, 1)


def test_background_image_and_sh_view_dependence():
    g = random_scene(20, seed=12)
    bg = torch.rand(10, 12, 3, dtype=torch.float64)
    out = render(g, EYE, intrinsics(12, 10), 12, 10, background=bg, backend="torch")
    assert torch.allclose(out.rgb[out.alpha == 0], bg[out.alpha == 0])
    g.sh_rest = torch.zeros(20, 3, 3, dtype=torch.float64)
    same = render(g, EYE, intrinsics(12, 10), 12, 10, background=bg, backend="torch")
    assert torch.allclose(same.rgb, out.rgb)
    g.sh_rest[:, 1, :] = 0.5  # degree-1 z band: brighter seen along +z
    brighter = render(g, EYE, intrinsics(12, 10), 12, 10, background=bg, backend="torch")
    assert (brighter.rgb - out.rgb)[out.alpha > 0.05].min() > 0


@pytest.mark.parametrize("field", ["means", "quats", "log_scales", "opacity_logits", "rgb"])
def test_nan_rejected(field):
    g = random_scene(5, seed=1)
    getattr(g, field).view(-1)[0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        render(g, EYE, intrinsics(8, 8), 8, 8, backend="torch")


def test_bad_arguments_rejected():
    g = random_scene(5, seed=1)
    with pytest.raises(ValueError, match="backend"):
        render(g, EYE, intrinsics(8, 8), 8, 8, backend="vulkan")
    with pytest.raises(ValueError, match="background"):
        render(g, EYE, intrinsics(8, 8), 8, 8, background=torch.zeros(4))
    with pytest.raises(ValueError, match="groups"):
        render(g, EYE, intrinsics(8, 8), 8, 8, groups=torch.full((5,), 3), n_groups=2)
    with pytest.raises(ValueError, match="viewmat"):
        render(g, torch.full((4, 4), float("nan")), intrinsics(8, 8), 8, 8)


def test_float32_matches_float64():
    g = random_scene(300, seed=13, log_scale=math.log(0.03))
    K = intrinsics(40, 30)
    a = render(g, EYE, K, 40, 30, backend="torch")
    b = render(g.to(dtype=torch.float32), EYE.float(), K.float(), 40, 30, backend="torch")
    assert (a.rgb - b.rgb.double()).abs().max() < 1e-4
