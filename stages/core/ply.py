"""3D Gaussian Splatting PLY files in the standard layout (opens in common splat viewers).

One ``vertex`` element, binary little endian, float32 properties in this order::

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  f_rest_0 .. f_rest_{3K-1}  opacity  scale_0..2  rot_0..3

``f_dc = (rgb - 0.5) / C0`` (SH degree 0), ``f_rest`` channel-major (``f_rest[c * K + k]`` is
band coefficient k of channel c, as the 3DGS reference code writes it), ``opacity`` is the logit,
``scale_*`` the log-scales, ``rot_*`` the quaternion wxyz.  Normals are written as zeros.

Reading accepts float or double properties in any order plus extra properties (ignored), and
big or little endian binary; ASCII or files missing a required property raise
:class:`PlyFormatError` (a :class:`stages.base.UsageError` and a ``ValueError``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stages.base import UsageError
from stages.core.gaussians import SH_C0, Gaussians

_PLY_TYPES = {
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
    "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1",
    "ushort": "u2", "uint16": "u2", "short": "i2", "int16": "i2",
    "uint": "u4", "uint32": "u4", "int": "i4", "int32": "i4",
}
_BASE = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
_TAIL = ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"] + _TAIL


class PlyFormatError(UsageError, ValueError):
    """The file is not a readable 3DGS PLY (one line naming the file and the problem)."""


def ply_property_names(n_rest_per_channel: int = 0) -> list[str]:
    """The property order written by :func:`write_ply` (K = ``n_rest_per_channel``)."""
    return _BASE + [f"f_rest_{i}" for i in range(3 * n_rest_per_channel)] + _TAIL


def write_ply(path: str | Path, g: Gaussians) -> Path:
    """Write ``g`` (any dtype/device; detached) as a binary little-endian 3DGS PLY."""
    path = Path(path)
    n = len(g)
    k = 0 if g.sh_rest is None else int(g.sh_rest.shape[1])
    names = ply_property_names(k)
    arr = np.zeros(n, dtype=[(name, "<f4") for name in names])

    def np32(t: torch.Tensor) -> np.ndarray:
        return t.detach().to("cpu", torch.float32).numpy()

    means, quats, ls = np32(g.means), np32(g.quats), np32(g.log_scales)
    f_dc = np32((g.rgb - 0.5) / SH_C0)
    for i, axis in enumerate("xyz"):
        arr[axis] = means[:, i]
    for i in range(3):
        arr[f"f_dc_{i}"] = f_dc[:, i]
        arr[f"scale_{i}"] = ls[:, i]
    if k:
        rest = np32(g.sh_rest).transpose(0, 2, 1).reshape(n, 3 * k)  # (N, 3, K) channel-major
        for i in range(3 * k):
            arr[f"f_rest_{i}"] = rest[:, i]
    arr["opacity"] = np32(g.opacity_logits)
    for i in range(4):
        arr[f"rot_{i}"] = quats[:, i]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in names] + ["end_header"]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(arr.tobytes())
    return path


def _parse_header(path: Path, fh) -> tuple[str, int, list[tuple[str, str]], list[tuple[str, int, list]]]:
    """Returns (byte order '<'|'>', vertex count, vertex properties [(name, dtype)], all elements)."""
    if fh.readline().strip() != b"ply":
        raise PlyFormatError(f"{path}: not a PLY file (missing 'ply' magic)")
    fmt = None
    elements: list[tuple[str, int, list]] = []
    while True:
        line = fh.readline()
        if not line:
            raise PlyFormatError(f"{path}: truncated PLY header (no end_header)")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise PlyFormatError(f"{path}: property before any element in the header")
            if words[1] == "list":
                raise PlyFormatError(f"{path}: list property '{words[-1]}' is not supported in a Gaussian PLY")
            if words[1] not in _PLY_TYPES:
                raise PlyFormatError(f"{path}: unknown PLY property type '{words[1]}'")
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise PlyFormatError(f"{path}: PLY format '{fmt}' is not supported; save it as binary (little endian)")
    if not elements or elements[0][0] != "vertex":
        raise PlyFormatError(f"{path}: the first PLY element must be 'vertex'")
    order = "<" if fmt == "binary_little_endian" else ">"
    return order, elements[0][1], elements[0][2], elements


def read_ply(path: str | Path, dtype: torch.dtype = torch.float32, device="cpu") -> Gaussians:
    """Read a 3DGS PLY into :class:`Gaussians` (``sh_rest`` (N, K, 3) when f_rest_* are present)."""
    path = Path(path)
    if not path.is_file():
        raise PlyFormatError(f"{path}: no such PLY file")
    with open(path, "rb") as fh:
        try:
            order, n, props, _ = _parse_header(path, fh)
        except (IndexError, ValueError) as e:
            if isinstance(e, PlyFormatError):
                raise
            raise PlyFormatError(f"{path}: malformed PLY header ({e})") from None
        names = [p[0] for p in props]
        missing = [r for r in _REQUIRED if r not in names]
        if missing:
            raise PlyFormatError(f"{path}: not a 3DGS PLY, missing properties {', '.join(missing)}")
        rec = np.dtype([(name, order + t) for name, t in props])
        data = fh.read(n * rec.itemsize)
        if len(data) < n * rec.itemsize:
            raise PlyFormatError(f"{path}: truncated, expected {n} vertices of {rec.itemsize} bytes")
    arr = np.frombuffer(data, dtype=rec, count=n)

    def col(*cols: str) -> torch.Tensor:
        stacked = np.stack([arr[c].astype(np.float64) for c in cols], -1) if n else np.zeros((0, len(cols)))
        return torch.from_numpy(np.ascontiguousarray(stacked)).to(device=device, dtype=dtype)

    rest_names = sorted((c for c in names if c.startswith("f_rest_")), key=lambda c: int(c.split("_")[-1]))
    if len(rest_names) % 3:
        raise PlyFormatError(f"{path}: {len(rest_names)} f_rest_* properties is not a multiple of 3")
    sh_rest = None
    if rest_names:
        k = len(rest_names) // 3
        sh_rest = col(*rest_names).reshape(n, 3, k).transpose(1, 2).contiguous()
    g = Gaussians(
        means=col("x", "y", "z"),
        quats=col("rot_0", "rot_1", "rot_2", "rot_3"),
        log_scales=col("scale_0", "scale_1", "scale_2"),
        opacity_logits=col("opacity")[:, 0],
        rgb=0.5 + SH_C0 * col("f_dc_0", "f_dc_1", "f_dc_2"),
        sh_rest=sh_rest,
    )
    try:
        g.validate()
    except ValueError as e:
        raise PlyFormatError(f"{path}: {e}") from None
    return g
