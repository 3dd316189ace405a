"""The ``cpu`` backend: tiled C++/OpenMP compositing (``csrc/raster.cpp``) with a hand-written backward.

The C++ source is compiled on first use with ``torch.utils.cpp_extension.load`` into
``$TEHOR_CACHE_DIR/torch_extensions`` (default ``~/.cache/tehor/torch_extensions``) and called
through ctypes on contiguous float32 buffers (no torch headers, so the build takes seconds).
The build is keyed by the CPU's instruction-set flags because it uses ``-march=native``.
Projection stays in torch (autograd); only compositing and its backward are C++.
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
from stages.core.render.project import Splats, pixel_ranges

_SRC = Path(__file__).with_name("csrc") / "raster.cpp"
_CFLAGS = ["-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-std=c++17"]
_LOCK = threading.Lock()
_LIB: ctypes.CDLL | None = None
_ERROR: str | None = None
_WARNED = False

_p = ctypes.c_void_p
_i = ctypes.c_int
_SIGNATURES = {
    "tehor_count_tiles": (ctypes.c_int64, [_i, _p, _i, _i, _p]),
    "tehor_fill_tiles": (None, [_i, _p, _p, _i, _i, _p, _p]),
    "tehor_forward": (None, [_i, _i, _i, _p, _p, _p, _p, _p, _p, _p, _p, _p, _p, _i]),
    "tehor_backward": (None, [_i, _i, _i] + [_p] * 15 + [_i]),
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
    name = f"tehor_raster_cpu_{_cpu_signature()}"
    build_dir = extension_dir() / name
    build_dir.mkdir(parents=True, exist_ok=True)
    path = load(
        name=name,
        sources=[str(_SRC)],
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
    def forward(ctx, means2d, conics, opacities, features, rects, order, width, height):
        lib = load_extension()
        means2d, conics, opacities, features = (t.detach().contiguous().float() for t in (means2d, conics, opacities, features))
        M, C = features.shape
        n_tiles = ((width + 15) // 16) * ((height + 15) // 16)
        offsets = torch.empty(n_tiles + 1, dtype=torch.int64)
        total = lib.tehor_count_tiles(M, _ptr(rects), width, height, _ptr(offsets))
        lists = torch.empty(max(total, 1), dtype=torch.int32)
        lib.tehor_fill_tiles(M, _ptr(rects), _ptr(order), width, height, _ptr(offsets), _ptr(lists))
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
        return g_means2d, g_conics, g_opac, g_feats, None, None, None, None


def composite_cpu(splats: Splats, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Same contract as :func:`stages.core.render.raster_torch.composite_torch` (float32, CPU)."""
    lo, hi = pixel_ranges(splats, width, height)
    rects = torch.cat([lo, hi], 1).to(torch.int32).contiguous()
    order = torch.argsort(splats.depths, stable=True).contiguous()
    return _CompositeCPU.apply(splats.means2d, splats.conics, splats.opacities, splats.features, rects, order, width, height)
