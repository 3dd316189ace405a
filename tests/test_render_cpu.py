"""The compiled ``cpu`` backend against the ``torch`` reference backend (forward and every gradient)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stages.core.gaussians import Gaussians
from stages.core.render import render, resolve_backend
from stages.core.render.raster_cpu import cpu_extension_available
from stages.core.render.scenes import grads, intrinsics, random_scene, rel_err, requires_grad

pytestmark = pytest.mark.skipif(not cpu_extension_available(), reason="C++ compiler with OpenMP not available")
EYE = torch.eye(4)


def _render_both(g, W, H, n_groups=2, **kw):
    K = intrinsics(W, H, dtype=torch.float32)
    groups = torch.arange(len(g)) % max(n_groups, 1)
    gen = torch.Generator().manual_seed(0)
    wr, wa, wg = torch.rand(H, W, 3, generator=gen), torch.rand(H, W, generator=gen), torch.rand(n_groups, H, W, generator=gen)
    res = {}
    for be in ("torch", "cpu"):
        ga = requires_grad(g)
        out = render(ga, EYE, K, W, H, background=torch.tensor([0.1, 0.2, 0.3]), groups=groups, n_groups=n_groups,
                     backend=be, **kw)
        loss = (out.rgb * wr).sum() + (out.alpha * wa).sum() + 0.1 * (out.depth * out.alpha * wa).sum()
        (loss + (out.group_alpha * wg).sum()).backward()
        res[be] = (out, grads(ga))
    return res["torch"], res["cpu"]


def _assert_same(ref, fast, grad_tol=1e-4):
    (a, ga), (b, gb) = ref, fast
    assert b.backend == "cpu" and a.backend == "torch"
    for k in ("rgb", "alpha", "group_alpha"):
        assert (getattr(a, k) - getattr(b, k)).abs().max() < 1e-5, k
    assert ((a.depth - b.depth).abs() / a.depth.clamp_min(1.0)).max() < 2e-5  # depth/alpha: float32 relative
    for k in ga:
        assert rel_err(gb[k], ga[k]) < grad_tol, k


@pytest.mark.parametrize("mip_2d", [True, False])
def test_cpu_matches_torch_small(mip_2d):
    g = random_scene(300, seed=1, dtype=torch.float32, log_scale=math.log(0.04), spread=1.0)
    ref, fast = _render_both(g, 45, 37, mip_2d=mip_2d)  # non-square, partial tiles
    assert ref[0].alpha.max() > 0.5
    _assert_same(ref, fast)


def test_cpu_matches_torch_5k_with_early_termination():
    g = random_scene(5000, seed=2, dtype=torch.float32, log_scale=math.log(0.02), spread=1.0, opacity=0.9)
    ref, fast = _render_both(g, 96, 80)
    assert (ref[0].alpha > 0.999).sum() > 100
    _assert_same(ref, fast)


@pytest.mark.slow
def test_cpu_matches_torch_60k():
    g = random_scene(60000, seed=3, dtype=torch.float32, log_scale=math.log(0.01), spread=1.0, opacity=0.8)
    g.log_scales = g.log_scales * 0 + math.log(0.01) + 0.2 * torch.randn(60000, 3, generator=torch.Generator().manual_seed(0))
    ref, fast = _render_both(g, 256, 256)
    _assert_same(ref, fast)


def test_cpu_projection_matches_torch_projection():
    from stages.core.camera import Camera, look_at
    from stages.core.render import compute_filter_3d
    from stages.core.render.project import project
    from stages.core.render.raster_cpu import project_cpu

    g = random_scene(3000, seed=5, dtype=torch.float32, log_scale=math.log(0.03), spread=3.0)  # some beyond the FoV clamp
    g.means[:40, 2] = 0.005  # in front of the camera but behind the near plane
    g.log_scales[40:60] = -30.0  # degenerate
    vm = look_at((0.4, -0.3, 0.2), (0.0, 0.1, 2.5))
    cam = Camera(70.0, 64.0, 30.0, 21.0, 61, 43, viewmat=vm)
    f3d = compute_filter_3d(g.means, [cam, Camera(100.0, 100.0, 30.0, 21.0, 61, 43)])
    for mip in (True, False):
        for filt in (None, f3d):
            ga, gb = requires_grad(g), requires_grad(g)
            a = project(ga, vm, cam.K, 61, 43, filter_3d=filt, mip_2d=mip)
            b = project_cpu(gb, vm, cam.K, 61, 43, filter_3d=filt, mip_2d=mip)
            assert torch.equal(a.visible, b.visible) and 0 < int(a.visible.sum()) < 3000
            v = a.visible
            for k in ("means2d", "conics", "opacities", "depths", "extents", "features"):
                x, y = getattr(a, k)[v], getattr(b, k)[v]
                assert ((x - y).abs() / (y.abs() + 1.0)).max() < 1e-5, k
            gen = torch.Generator().manual_seed(2)
            ws = [torch.randn(t.shape, generator=gen) * v.view(-1, *([1] * (t.dim() - 1))) for t in (a.means2d, a.conics, a.opacities, a.features)]
            for s in (a, b):
                sum((t * w).sum() for t, w in zip((s.means2d, s.conics, s.opacities, s.features), ws, strict=True)).backward()
            for k, ref in grads(ga).items():
                assert rel_err(grads(gb)[k], ref) < 1e-4, (k, mip, filt is None)


def test_cpu_edge_cases():
    # 1x1 image, empty input, all behind the camera, degenerate scales
    g = random_scene(50, seed=4, dtype=torch.float32, log_scale=math.log(0.2), spread=1.0)
    _assert_same(*_render_both(g, 1, 1))
    empty = Gaussians.empty()
    a = render(empty, EYE, intrinsics(9, 7, dtype=torch.float32), 9, 7, background=torch.ones(3), backend="cpu")
    assert torch.equal(a.rgb, torch.ones(7, 9, 3)) and a.backend == "cpu"
    behind = g.map(lambda t: t.clone())
    behind.means[:, 2] *= -1
    b = render(behind, EYE, intrinsics(9, 7, dtype=torch.float32), 9, 7, backend="cpu")
    assert b.n_visible == 0 and b.alpha.abs().max() == 0
    flat = g.map(lambda t: t.clone())
    flat.log_scales[:, 1] = -40.0
    _assert_same(*_render_both(flat, 20, 18))


def test_cpu_rejects_float64():
    g = random_scene(5, seed=1)
    with pytest.raises(ValueError, match="float32"):
        render(g, EYE.double(), intrinsics(8, 8), 8, 8, backend="cpu")


def test_auto_picks_cpu_for_float32_and_torch_for_float64():
    assert resolve_backend("auto", "cpu", torch.float32) == "cpu"
    assert resolve_backend("auto", "cpu", torch.float64) == "torch"


def test_auto_falls_back_to_torch_with_one_warning_when_build_fails(tmp_path):
    code = (
        "import warnings, torch\n"
        "from stages.core.render import render\n"
        "from stages.core.render.scenes import random_scene, intrinsics\n"
        "g = random_scene(5, dtype=torch.float32)\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    outs = [render(g, torch.eye(4), intrinsics(8, 8, dtype=torch.float32), 8, 8) for _ in range(3)]\n"
        "print([o.backend for o in outs], sum('falling back' in str(x.message) for x in w))\n"
    )
    env = dict(os.environ, TEHOR_CACHE_DIR=str(tmp_path), CXX="/nonexistent/c++")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "['torch', 'torch', 'torch'] 1"


def test_explicit_cpu_backend_without_compiler_is_backend_unavailable(tmp_path):
    code = (
        "import torch\n"
        "from stages.base import BackendUnavailable\n"
        "from stages.core.render import render\n"
        "from stages.core.render.scenes import random_scene, intrinsics\n"
        "try:\n"
        "    render(random_scene(5, dtype=torch.float32), torch.eye(4), intrinsics(8, 8, dtype=torch.float32), 8, 8, backend='cpu')\n"
        "except BackendUnavailable as e:\n"
        "    print('unavailable', e.exit_code, 'g++' in e.hint)\n"
    )
    env = dict(os.environ, TEHOR_CACHE_DIR=str(tmp_path), CXX="/nonexistent/c++")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=120)
    assert out.stdout.strip().splitlines()[-1] == "unavailable 3 True", out.stderr[-2000:]


def test_cpu_more_edge_cases_match_torch():
    near = random_scene(6, seed=6, dtype=torch.float32, log_scale=math.log(0.3), spread=0.1, depth=0.05)
    _assert_same(*_render_both(near, 16, 12))  # straddling the near plane: huge footprints
    side = random_scene(40, seed=7, dtype=torch.float32, log_scale=math.log(0.05), spread=1.0)
    side.means[:20, 0] += 1.5  # partly and fully off-screen
    _assert_same(*_render_both(side, 23, 31))
    clear = random_scene(30, seed=8, dtype=torch.float32)
    clear.opacity_logits[:] = -30.0
    ref, fast = _render_both(clear, 12, 9)
    assert fast[0].alpha.abs().max() == 0 and fast[0].n_visible == 0
    _assert_same(ref, fast)


def test_cpu_rejects_nan_and_inf_like_torch():
    g = random_scene(5, seed=1, dtype=torch.float32)
    g.rgb[2, 1] = float("inf")
    with pytest.raises(ValueError, match="rgb contains NaN or Inf"):
        render(g, EYE, intrinsics(8, 8, dtype=torch.float32), 8, 8, backend="cpu")


def test_viewmat_gradient_with_cpu_backend_matches_torch():
    from stages.core.camera import look_at

    g = random_scene(200, seed=9, dtype=torch.float32, log_scale=math.log(0.04), spread=1.0)
    base = look_at((0.1, -0.1, 0.0), (0.0, 0.0, 2.5))
    res = {}
    for be in ("torch", "cpu"):
        vm = base.clone().requires_grad_(True)
        out = render(g, vm, intrinsics(30, 24, dtype=torch.float32), 30, 24, backend=be)
        (out.rgb * torch.linspace(0, 1, 30)[None, :, None]).sum().backward()
        res[be] = vm.grad
    assert res["torch"].abs().max() > 0 and rel_err(res["cpu"], res["torch"]) < 1e-4


def test_cpu_with_sh_and_3d_filter_matches_torch():
    from stages.core.camera import Camera
    from stages.core.render import compute_filter_3d

    g = random_scene(400, seed=10, dtype=torch.float32, log_scale=math.log(0.03), spread=1.0)
    g.sh_rest = 0.2 * torch.randn(400, 8, 3, generator=torch.Generator().manual_seed(1))
    f3d = compute_filter_3d(g.means, [Camera(60.0, 60.0, 20.0, 16.0, 40, 32)])
    ref, fast = _render_both(g, 40, 32, filter_3d=f3d)
    _assert_same(ref, fast)
    assert ref[1]["sh_rest"].abs().max() > 0


def test_binning_fills_every_counted_slot_even_for_footprints_between_pixel_centres():
    from stages.core.render.raster_cpu import _ptr, load_extension

    lib = load_extension()
    # splat 0: footprint (9.9, 10.1) holds no pixel centre (9.5 and 10.5); splat 1: a normal one; 2: culled
    means2d = torch.tensor([[10.0, 10.0], [20.0, 5.0], [3.0, 3.0]])
    extents = torch.tensor([[0.1, 0.1], [2.0, 2.0], [1.0, 1.0]])
    visible = torch.tensor([1, 1, 0], dtype=torch.uint8)
    depths = torch.tensor([1.0, 2.0, 3.0])
    W, H = 40, 24
    offsets = torch.empty(((W + 15) // 16) * ((H + 15) // 16) + 1, dtype=torch.int64)
    rects = torch.empty(3, 4, dtype=torch.int32)
    total = lib.tehor_bin_count(3, _ptr(means2d), _ptr(extents), _ptr(visible), W, H, _ptr(rects), _ptr(offsets))
    lists = torch.full((max(total, 1),), -7, dtype=torch.int32)
    lib.tehor_bin_fill(3, _ptr(rects), _ptr(depths), W, H, _ptr(offsets), _ptr(lists))
    assert total == 1 and lists.tolist() == [1]
    assert rects[0].tolist() == [0, 0, -1, -1] and rects[1].tolist() == [18, 3, 21, 6]


@pytest.mark.parametrize("seed", range(12))
def test_cpu_matches_float64_torch_on_random_mixed_scenes(seed):
    """Fuzz: tiny (sub-pixel, between pixel centres), huge, elongated, faint (near 1/255) and dense
    splats mixed, against the torch backend in float64 (for ill-conditioned covariances float32
    torch itself is off by ~1e-4; the C++ projection computes in double).  A splat whose alpha lies
    within float32 rounding of the 1/255 cut (or a pixel whose T is at the 1e-4 stop) may flip in
    or out, which changes that pixel by up to ~1/255; so 99.9 % of pixels must agree to 1e-5."""
    gen = torch.Generator().manual_seed(100 + seed)
    n = int(torch.randint(1, 400, (1,), generator=gen))
    W, H = (int(v) for v in torch.randint(1, 50, (2,), generator=gen))
    g = random_scene(n, seed=seed, dtype=torch.float32, log_scale=math.log(0.02), spread=1.2)
    g.log_scales = g.log_scales + 1.2 * torch.randn(n, 3, generator=gen)  # sub-pixel .. image-sized
    g.opacity_logits = 4.0 * torch.randn(n, generator=gen)  # includes alphas just around 1/255
    K = intrinsics(W, H, dtype=torch.float64)
    groups = torch.arange(n) % 2
    wr, wa = torch.rand(H, W, 3, generator=gen, dtype=torch.float64), torch.rand(H, W, generator=gen, dtype=torch.float64)
    res = {}
    for be, dtype in (("torch", torch.float64), ("cpu", torch.float32)):
        ga = requires_grad(g.to(dtype=dtype))
        out = render(ga, torch.eye(4, dtype=dtype), K.to(dtype), W, H, background=torch.tensor([0.1, 0.2, 0.3], dtype=dtype),
                     groups=groups, n_groups=2, backend=be, mip_2d=bool(seed % 2))
        loss = (out.rgb * wr.to(dtype)).sum() + (out.alpha * wa.to(dtype)).sum() + (out.group_alpha[1] * wa.to(dtype)).sum()
        loss.backward()
        res[be] = (out, grads(ga))
    (a, ga), (b, gb) = res["torch"], res["cpu"]
    assert b.backend == "cpu"
    for k in ("rgb", "alpha", "group_alpha"):
        diff = (getattr(a, k) - getattr(b, k).double()).abs().detach().flatten()
        assert torch.quantile(diff, 0.999) < 1e-5 and diff.max() < 5e-3, k
    for k in ga:
        assert rel_err(gb[k].double(), ga[k]) < 1e-4, k


def test_cpu_backward_is_bitwise_the_same_for_any_thread_count():
    """The per-(tile, splat) gradients are summed in list order, not with atomics: a run's gradients (and so a
    whole optimization) do not depend on the thread count or on which thread took which tile."""
    g = random_scene(4000, seed=7, dtype=torch.float32, log_scale=math.log(0.05), spread=1.0, opacity=0.7)
    K = intrinsics(96, 96, dtype=torch.float32)
    w = torch.rand(96, 96, 3, generator=torch.Generator().manual_seed(1))
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2, 3, 2):
            torch.set_num_threads(n)
            ga = requires_grad(g)
            out = render(ga, EYE, K, 96, 96, background=torch.tensor([0.1, 0.2, 0.3]), backend="cpu")
            ((out.rgb * w).sum() + out.alpha.sum()).backward()
            results.append(grads(ga))
    finally:
        torch.set_num_threads(threads)
    for other in results[1:]:
        for k, v in results[0].items():
            assert torch.equal(v, other[k]), k
