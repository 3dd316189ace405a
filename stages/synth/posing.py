"""Solve a recipe's aims into per-bone rotations of the rig (rest-frame, parent-relative).

The Anny rig's ``local-ref`` pose parameterization composes as
``R_world[b] = R_world[parent(b)] @ delta[b]`` with every ``delta`` expressed in the rest frame's
axes (verified numerically in tests/test_synth_posing.py against the model's own forward pass).
Aiming bone ``b`` at direction ``d`` then means ``delta[b] = R_world[parent]^T @ align(rest_dir(b), d)``,
where ``align`` is the smallest rotation taking one unit vector onto another.
"""

from __future__ import annotations

import numpy as np

from stages.synth.recipes import LIMBS


def align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking direction ``a`` (3,) onto ``b`` (3,)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: rotate pi about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        return rotvec_to_matrix(np.pi * axis / np.linalg.norm(axis))
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def rotvec_to_matrix(v) -> np.ndarray:
    """Rodrigues: axis-angle (3,) radians -> (3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) -> axis-angle (3,) radians (robust near 0 and pi)."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    th = float(np.arccos(c))
    if th < 1e-8:
        return np.zeros(3)
    if th > np.pi - 1e-5:
        M = (R + np.eye(3)) / 2
        k = np.sqrt(np.clip(np.diag(M), 0, None))
        i = int(np.argmax(k))
        k = M[:, i] / np.sqrt(M[i, i])
        return th * k / np.linalg.norm(k)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(th))
    return th * w


def solve_pose(
    bone_labels: list[str],
    parents: np.ndarray,
    rest_heads: np.ndarray,
    aims: dict[str, tuple[float, float, float]],
    extra_rotations_deg: dict[str, tuple[float, float, float]] | None = None,
) -> dict[str, np.ndarray]:
    """Per-bone delta rotations {bone label: (3, 3)} for the bones a recipe touches.

    bone_labels (J,), parents (J,) int (parent index, -1 for the root; parents precede children),
    rest_heads (J, 3) bone head positions in the rest frame; ``aims`` maps :data:`LIMBS` names
    to target directions; ``extra_rotations_deg`` maps bone labels to axis-angle in degrees.
    """
    index = {n: i for i, n in enumerate(bone_labels)}
    deltas: dict[int, np.ndarray] = {}
    for name, rot in (extra_rotations_deg or {}).items():
        if name not in index:
            raise ValueError(f"extra rotation for unknown bone {name!r}")
        deltas[index[name]] = rotvec_to_matrix(np.radians(rot))
    aim_by_bone: dict[int, tuple[int, np.ndarray]] = {}
    for limb, direction in aims.items():
        if limb not in LIMBS:
            raise ValueError(f"unknown limb {limb!r}; known: {', '.join(LIMBS)}")
        bone, tip = LIMBS[limb]
        aim_by_bone[index[bone]] = (index[tip], np.asarray(direction, dtype=np.float64))
    world = [np.eye(3)] * len(bone_labels)
    for b in range(len(bone_labels)):
        p = int(parents[b])
        Rp = world[p] if p >= 0 else np.eye(3)
        if b in aim_by_bone:
            tip, d = aim_by_bone[b]
            rest_dir = rest_heads[tip] - rest_heads[b]
            deltas[b] = Rp.T @ align(rest_dir, d)
        world[b] = Rp @ deltas.get(b, np.eye(3))
    return {bone_labels[b]: R for b, R in deltas.items()}


def body_axis(body, out, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), unit direction (3,)) of a body axis in ``out`` (a BodyOutput): ``"gaze"`` = the head
    joint and the head bone's front; ``"point right|left"`` = the shoulder -> index fingertip line.
    The same definitions as the relation prior (stages.core.guidance.relations.relation_geometry)."""
    from stages.core.guidance.relations import BODY_FRONT

    J = out.joints.detach().double().numpy()
    if what == "gaze":
        R = out.bone_transforms[body.joint_index("head"), :3, :3].detach().double().numpy()
        return J[body.joint_index("head")], R @ np.asarray(BODY_FRONT)
    if what in ("point right", "point left"):
        side = what.split()[1]
        origin = J[body.joint_index(f"{side}_shoulder")]
        d = J[body.joint_index(f"{side}_index_fingertip")] - origin
        return origin, d / np.linalg.norm(d)
    raise ValueError(f"unknown body axis {what!r}: gaze, point right, point left")


def aim_at_point(body, params, bone: str, what: str, target: np.ndarray, iters: int = 6) -> float:
    """Rotate ``bone`` (in place in ``params.pose``) until :func:`body_axis` ``what`` points at ``target`` (3,)
    (body frame, zero global orientation).  Returns the remaining angle (degrees).

    ``R_world[b] = R_world[parent] @ delta[b]`` (module doc): turning the bone's world rotation by ``A``
    is ``delta[b] <- R_world[parent]^T A R_world[parent] delta[b]``; the axis origin moves a little with
    the bone, hence a few fixed-point iterations."""
    import torch

    b = body.bone_names.index(bone)
    parent = int(body.bone_parents[b])
    target = np.asarray(target, np.float64)
    for _ in range(iters + 1):
        with torch.no_grad():
            out = body.forward(params)
        origin, d = body_axis(body, out, what)
        want = target - origin
        angle = float(np.degrees(np.arccos(np.clip(d @ want / np.linalg.norm(want), -1.0, 1.0))))
        if angle < 0.05:
            break
        Rp = out.bone_transforms[parent, :3, :3].double().numpy() if parent >= 0 else np.eye(3)
        delta = rotvec_to_matrix(params.pose[b].double().numpy())
        new = Rp.T @ align(d, want) @ Rp @ delta
        pose = params.pose.clone()
        pose[b] = torch.as_tensor(matrix_to_rotvec(new), dtype=pose.dtype)
        params.pose = pose
    return angle
