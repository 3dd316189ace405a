"""The ``cpu`` backend: fused C++ projection (``csrc/project.cpp``) and tiled C++/OpenMP compositing
(``csrc/raster.cpp``), both with hand-written backward passes.

The C++ source is compiled on first use with ``torch.utils.cpp_extension.load`` into
``$TEHOR_CACHE_DIR/torch_extensions`` (default ``~/.cache/tehor/torch_extensions``) and called
through ctypes on contiguous float32 buffers (no torch headers, so the build takes seconds).
The build is keyed by the CPU's instruction-set flags (it uses ``-march=native``) and a hash of the
sources, so checkouts at different versions sharing one cache never rebuild each other's library.
Colours (SH) and the depth feature stay in torch; the torch backend (``project.py``,
``raster_torch.py``) is the reference every kernel is tested against.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import sys
import threading
import warnings
from pathlib import Path

import torch

from stages.base import BackendUnavailable
from stages.core.gaussians import Gaussians
from stages.core.render.project import Splats, eval_sh_colors

_SRCS = [Path(__file__).with_name("csrc") / "raster.cpp", Path(__file__).with_name("csrc") / "project.cpp"]
_CFLAGS = ["-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-std=c++17"]
_LOCK = threading.Lock()
_LIB: ctypes.CDLL | None = None
_ERROR: str | None = None
_WARNED = False

_p = ctypes.c_void_p
_i = ctypes.c_int
_SIGNATURES = {
    "tehor_bin_count": (ctypes.c_int64, [_i, _p, _p, _p, _i, _i, _p, _p]),
    "tehor_bin_fill": (None, [_i, _p, _p, _i, _i, _p, _p]),
    "tehor_forward": (None, [_i, _i, _i, _p, _p, _p, _p, _p, _p, _p, _p, _p, _p, _i]),
    "tehor_backward": (None, [_i, _i, _i] + [_p] * 15 + [_i]),
    "tehor_project_forward": (None, [_i] + [_p] * 7 + [_i, _i, ctypes.c_float, _i] + [_p] * 6 + [_i]),
    "tehor_project_backward": (None, [_i] + [_p] * 7 + [_i, _i, ctypes.c_float, _i] + [_p] * 7 + [_i]),
}


def extension_dir() -> Path:
    root = os.environ.get("TEHOR_CACHE_DIR") or str(Path.home() / ".cache" / "tehor")
    return Path(root) / "torch_extensions"


def _cpu_signature() -> str:
    try:
        flags = next(ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags"))
    except (OSError, StopIteration):
        flags = os.uname().machine
    return hashlib.sha1(flags.encode()).hexdigest()[:10]


def _ensure_ninja_on_path() -> None:
    if shutil.which("ninja"):
        return
    candidates = [os.path.dirname(sys.executable)]
    try:
        import ninja  # the PyPI package ships the binary

        candidates.insert(0, ninja.BIN_DIR)
    except (ImportError, AttributeError):
        pass
    for d in candidates:
        if os.path.isfile(os.path.join(d, "ninja")):
            os.environ["PATH"] = d + os.pathsep + os.environ.get("PATH", "")
            return


def _build() -> ctypes.CDLL:
    from torch.utils.cpp_extension import load

    _ensure_ninja_on_path()
    src_hash = hashlib.sha1(b"".join(p.read_bytes() for p in _SRCS) + " ".join(_CFLAGS).encode()).hexdigest()[:8]
    name = f"tehor_raster_cpu_{_cpu_signature()}_{src_hash}"  # one build per CPU type and source version
    build_dir = extension_dir() / name
    build_dir.mkdir(parents=True, exist_ok=True)
    path = load(
        name=name,
        sources=[str(p) for p in _SRCS],
        extra_cflags=_CFLAGS,
        extra_ldflags=["-fopenmp"],
        build_directory=str(build_dir),
        is_python_module=False,
        verbose=False,
    )
    lib = ctypes.CDLL(str(path))
    for fn, (res, args) in _SIGNATURES.items():
        getattr(lib, fn).restype = res
        getattr(lib, fn).argtypes = args
    return lib


def load_extension() -> ctypes.CDLL:
    """The compiled library (built on first call); raises BackendUnavailable with the reason if it cannot be built."""
    global _LIB, _ERROR
    with _LOCK:
        if _LIB is None and _ERROR is None:
            try:
                _LIB = _build()
            except Exception as e:  # compiler missing, build error, ninja missing...
                msg = str(e).strip().splitlines()
                _ERROR = f"{type(e).__name__}: {msg[-1] if msg else ''}"
        if _LIB is None:
            raise BackendUnavailable(
                f"the 'cpu' render backend could not be built ({_ERROR})",
                hint="install a C++ compiler with OpenMP (e.g. apt-get install g++) and ninja, or use backend='torch'",
            )
        return _LIB


def cpu_extension_available(warn: bool = False) -> bool:
    """True when the extension builds (builds it on first call); with ``warn``, one warning on failure."""
    global _WARNED
    try:
        load_extension()
        return True
    except BackendUnavailable as e:
        if warn and not _WARNED:
            _WARNED = True
            warnings.warn(f"{e} ({e.hint}); falling back to the slower 'torch' backend", RuntimeWarning, stacklevel=3)
        return False


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


class _CompositeCPU(torch.autograd.Function):
    """(means2d (M,2), conics (M,3), opacities (M,), features (M,C)) -> (feat (H,W,C), T (H,W))."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, extents, visible, depths, width, height):
        lib = load_extension()
        means2d, conics, opacities, features, extents, depths = (
            t.detach().contiguous().float() for t in (means2d, conics, opacities, features, extents, depths)
        )
        visible = visible.contiguous().to(torch.uint8)
        M, C = features.shape
        n_tiles = ((width + 15) // 16) * ((height + 15) // 16)
        offsets = torch.empty(n_tiles + 1, dtype=torch.int64)
        rects = torch.empty(M, 4, dtype=torch.int32)
        total = lib.tehor_bin_count(M, _ptr(means2d), _ptr(extents), _ptr(visible), width, height, _ptr(rects), _ptr(offsets))
        lists = torch.empty(max(total, 1), dtype=torch.int32)
        lib.tehor_bin_fill(M, _ptr(rects), _ptr(depths), width, height, _ptr(offsets), _ptr(lists))
        feat = torch.empty(height * width, C, dtype=torch.float32)
        T = torch.empty(height * width, dtype=torch.float32)
        ncon = torch.empty(height * width, dtype=torch.int32)
        lib.tehor_forward(
            width, height, C, _ptr(means2d), _ptr(conics), _ptr(opacities), _ptr(features), _ptr(rects),
            _ptr(offsets), _ptr(lists), _ptr(feat), _ptr(T), _ptr(ncon), torch.get_num_threads(),
        )
        ctx.save_for_backward(means2d, conics, opacities, features, rects, offsets, lists, T, ncon)
        ctx.size = (width, height)
        return feat.view(height, width, C), T.view(height, width)

    @staticmethod
    def backward(ctx, grad_feat, grad_T):
        lib = load_extension()
        means2d, conics, opacities, features, rects, offsets, lists, T, ncon = ctx.saved_tensors
        width, height = ctx.size
        M, C = features.shape
        grad_feat = torch.zeros(height * width, C) if grad_feat is None else grad_feat.contiguous().float()
        grad_T = torch.zeros(height * width) if grad_T is None else grad_T.contiguous().float()
        g_means2d, g_conics = torch.zeros(M, 2), torch.zeros(M, 3)
        g_opac, g_feats = torch.zeros(M), torch.zeros(M, C)
        lib.tehor_backward(
            width, height, C, _ptr(means2d), _ptr(conics), _ptr(opacities), _ptr(features), _ptr(rects),
            _ptr(offsets), _ptr(lists), _ptr(T), _ptr(ncon), _ptr(grad_feat), _ptr(grad_T),
            _ptr(g_means2d), _ptr(g_conics), _ptr(g_opac), _ptr(g_feats), torch.get_num_threads(),
        )
        return g_means2d, g_conics, g_opac, g_feats, None, None, None, None, None


def composite_cpu(splats: Splats, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Same contract as :func:`stages.core.render.raster_torch.composite_torch` (float32, CPU)."""
    return _CompositeCPU.apply(
        splats.means2d, splats.conics, splats.opacities, splats.features, splats.extents, splats.visible,
        splats.depths, width, height,
    )


class _ProjectCPU(torch.autograd.Function):
    """(means, quats, log_scales, logits) -> means2d (N,2), conics (N,3), opacities (N,) [+ no-grad
    depths (N,), extents (N,2), visible (N,) bool]; see ``project.project`` for the model."""

    @staticmethod
    def forward(ctx, means, quats, log_scales, logits, filter_3d, viewmat, K, width, height, near, mip_2d):
        lib = load_extension()
        ins = [t.detach().contiguous().float() for t in (means, quats, log_scales, logits)]
        f3d = None if filter_3d is None else filter_3d.detach().contiguous().float()
        cam = (viewmat.detach().contiguous().float(), K.detach().contiguous().float())
        N = ins[0].shape[0]
        means2d, conics, opac = torch.empty(N, 2), torch.empty(N, 3), torch.empty(N)
        depth, ext, vis = torch.empty(N), torch.empty(N, 2), torch.empty(N, dtype=torch.uint8)
        args = [N, *(_ptr(t) for t in ins), _ptr(f3d) if f3d is not None else None, _ptr(cam[0]), _ptr(cam[1]),
                width, height, near, int(mip_2d)]
        lib.tehor_project_forward(*args, *(_ptr(t) for t in (means2d, conics, opac, depth, ext, vis)),
                                  torch.get_num_threads())
        ctx.save_for_backward(*ins, *cam, *([f3d] if f3d is not None else []))
        ctx.meta = (width, height, near, mip_2d, f3d is not None)
        vis = vis.bool()
        ctx.mark_non_differentiable(depth, ext, vis)
        return means2d, conics, opac, depth, ext, vis

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_opac, _g_depth, _g_ext, _g_vis):
        lib = load_extension()
        width, height, near, mip_2d, has_f3d = ctx.meta
        saved = ctx.saved_tensors
        ins, cam = saved[:4], saved[4:6]
        f3d = saved[6] if has_f3d else None
        N = ins[0].shape[0]
        grads_in = [torch.zeros(s) if gr is None else gr.contiguous().float()
                    for gr, s in ((g_means2d, (N, 2)), (g_conics, (N, 3)), (g_opac, (N,)))]
        outs = [torch.empty(N, 3), torch.empty(N, 4), torch.empty(N, 3), torch.empty(N)]
        lib.tehor_project_backward(
            N, *(_ptr(t) for t in ins), _ptr(f3d) if f3d is not None else None, _ptr(cam[0]), _ptr(cam[1]),
            width, height, near, int(mip_2d), *(_ptr(t) for t in grads_in), *(_ptr(t) for t in outs),
            torch.get_num_threads(),
        )
        return (*outs, None, None, None, None, None, None, None)


def project_cpu(g: Gaussians, viewmat, K, width, height, groups=None, n_groups=0, filter_3d=None, mip_2d=True,
                near=0.01) -> Splats:
    """Same contract and values as :func:`stages.core.render.project.project` (float32 CPU)."""
    means2d, conics, opac, depth, ext, vis = _ProjectCPU.apply(
        g.means, g.quats, g.log_scales, g.opacity_logits, filter_3d, viewmat, K, width, height, float(near), mip_2d
    )
    viewmat = viewmat.to(torch.float32)
    Rw, tw = viewmat[:3, :3], viewmat[:3, 3]
    z = g.means @ Rw[2] + tw[2]
    z = torch.where(z > near, z, torch.ones_like(z))
    if g.sh_rest is not None and g.sh_rest.shape[1] > 0:
        dirs = g.means + Rw.T @ tw  # means - camera centre
        color = eval_sh_colors(g.rgb, g.sh_rest, dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12))
    else:
        color = g.rgb.clamp_min(0.0)
    feats = [color, z[:, None]]
    if n_groups > 0:
        feats.append(torch.nn.functional.one_hot(groups.long(), n_groups).to(torch.float32))
    return Splats(visible=vis, means2d=means2d, conics=conics, opacities=opac, depths=depth,
                  features=torch.cat(feats, -1), extents=ext)
