"""The object pose (R, t, s) file and rotation helpers.

``object/pose.json`` (and ``optimize/object_pose.json``) hold
``{"R": 3x3, "t": [3], "s": float, "convention": "x_world = s * R @ x_canon + t"}`` where
``x_canon`` is a point of the canonical object (centred, unit bbox diagonal), so ``s`` is the
object's bbox diagonal in metres.  World = the input camera frame (OpenCV axes, metres).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

POSE_CONVENTION = "x_world = s * R @ x_canon + t"


class PoseFileError(ValueError):
    """pose.json missing fields or holding a non-rotation; one-line message naming the file."""


def save_object_pose(path: Path, R, t, s, **extra) -> Path:
    """Write pose.json.  R (3, 3) rotation, t (3,) metres, s > 0 (bbox diagonal, metres); tensors or arrays.

    ``extra`` keys (e.g. ``source``, ``iou``) are stored alongside.
    """
    R = _as_np(R).reshape(3, 3)
    t = _as_np(t).reshape(3)
    s = float(_as_np(s).reshape(()))
    _check_pose(R, t, s, str(path))
    data = {"R": R.tolist(), "t": t.tolist(), "s": s, "convention": POSE_CONVENTION, **extra}
    path = Path(path)
    path.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    return path


def read_object_pose(path: Path) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """Read pose.json -> (R (3, 3) float64, t (3,) float64, s float, the whole record: ``depth_source``,
    ``source``, ... as written).  Raises :class:`PoseFileError`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise PoseFileError(f"{path}: pose file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PoseFileError(f"{path}: not valid JSON ({e})") from None
    try:
        R = np.asarray(data["R"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(data["t"], dtype=np.float64).reshape(3)
        s = float(data["s"])
    except (KeyError, TypeError, ValueError) as e:
        raise PoseFileError(f"{path}: needs R (3x3), t (3) and s (number) ({type(e).__name__}: {e})") from None
    _check_pose(R, t, s, str(path))
    return R, t, s, data


def load_object_pose(path: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """Read pose.json -> (R (3, 3) float64, t (3,) float64, s float).  Raises :class:`PoseFileError`."""
    return read_object_pose(path)[:3]


def depth_source(record: dict) -> str | None:
    """A pose record's ``depth_source`` (init-object's, e.g. "human contact + floor"), or None without one."""
    value = record.get("depth_source")
    return value if isinstance(value, str) else None


def _check_pose(R: np.ndarray, t: np.ndarray, s: float, name: str) -> None:
    if not (np.isfinite(R).all() and np.isfinite(t).all() and math.isfinite(s)):
        raise PoseFileError(f"{name}: pose contains NaN or Inf")
    if not s > 0:
        raise PoseFileError(f"{name}: scale s must be > 0 (got {s})")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise PoseFileError(f"{name}: R is not a rotation matrix (orthonormal, det +1)")


def apply_pose(points, R, t, s):
    """Canonical points (N, 3) -> world (N, 3): ``s * points @ R.T + t`` (numpy or torch alike)."""
    return s * points @ R.T + t


def rotation_error_deg(R_est, R_true, symmetries: list[np.ndarray] | None = None) -> float:
    """Geodesic angle between rotations in degrees, minimised over the object's symmetry group.

    ``symmetries``: canonical-frame rotations S with ``mesh == S @ mesh`` (identity is always
    included), so the error is ``min_S angle(R_est, R_true @ S)``.
    """
    R_est, R_true = _as_np(R_est), _as_np(R_true)
    group = [np.eye(3)] + [np.asarray(S, np.float64) for S in (symmetries or [])]
    best = 180.0
    for S in group:
        d = R_est.T @ (R_true @ S)
        c = np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0)
        best = min(best, math.degrees(math.acos(c)))
    return best


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions wxyz (..., 4) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) -> matrices (..., 3, 3) (Rodrigues)."""
    v = np.asarray(v, np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(angle > 1e-12, v / np.maximum(angle, 1e-300), np.array([1.0, 0.0, 0.0]))
    q = np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)
    return quat_to_matrix(q)


def uniform_rotations(n: int) -> np.ndarray:
    """``n`` deterministic, near-uniformly spread rotations (n, 3, 3): super-Fibonacci spirals (Alexa 2022)."""
    phi = math.sqrt(2.0)
    psi = 1.533751168755204288118041
    i = np.arange(n, dtype=np.float64)
    s = i + 0.5
    r = np.sqrt(s / n)
    R = np.sqrt(1.0 - s / n)
    alpha = 2.0 * math.pi * s / phi
    beta = 2.0 * math.pi * s / psi
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], axis=1)
    return quat_to_matrix(q)


def random_rotations(n: int, seed: int = 0) -> np.ndarray:
    """``n`` rotations drawn uniformly from SO(3) (n, 3, 3)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return quat_to_matrix(q)


def _as_np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions wxyz (..., 4) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = diag.argmax(axis=1)
    q = np.zeros((len(m), 4))
    for i in range(len(m)):
        a = m[i]
        if k[i] == 0:
            r = math.sqrt(max(1.0 + tr[i], 1e-300)) * 2
            q[i] = [0.25 * r, (a[2, 1] - a[1, 2]) / r, (a[0, 2] - a[2, 0]) / r, (a[1, 0] - a[0, 1]) / r]
        elif k[i] == 1:
            r = math.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 1e-300)) * 2
            q[i] = [(a[2, 1] - a[1, 2]) / r, 0.25 * r, (a[0, 1] + a[1, 0]) / r, (a[0, 2] + a[2, 0]) / r]
        elif k[i] == 2:
            r = math.sqrt(max(1.0 + a[1, 1] - a[0, 0] - a[2, 2], 1e-300)) * 2
            q[i] = [(a[0, 2] - a[2, 0]) / r, (a[0, 1] + a[1, 0]) / r, 0.25 * r, (a[1, 2] + a[2, 1]) / r]
        else:
            r = math.sqrt(max(1.0 + a[2, 2] - a[0, 0] - a[1, 1], 1e-300)) * 2
            q[i] = [(a[1, 0] - a[0, 1]) / r, (a[0, 2] + a[2, 0]) / r, (a[1, 2] + a[2, 1]) / r, 0.25 * r]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))
