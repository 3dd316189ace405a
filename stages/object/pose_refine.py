"""Pose refinement through the project's differentiable Gaussian renderer: maximise soft mask IoU.

The object Gaussians are posed by (R, t, s) (``x = s R x_c + t``; rotations compose on the
quaternions, scales add log s), rendered in a low-resolution crop around the mask, and a few Adam
steps update a rotation-vector delta, the translation and log s.  The exact rasterized silhouette
IoU decides whether the refined pose replaces the start (it never makes the pose worse).
"""

from __future__ import annotations

import numpy as np
import torch

from stages.core.gaussians import Gaussians, similarity_transform

REFINE_SIZE = 96
MAX_GAUSSIANS = 4000
REFINE_GAUSSIANS = 3000  # what init-object builds for refinement (tuned on the fixture: see bench/object_pose.py)


def axis_angle_to_matrix_t(v: torch.Tensor) -> torch.Tensor:
    """Rotation vector (3,) -> (3, 3), differentiable (safe at 0)."""
    theta2 = (v * v).sum()
    theta = torch.sqrt(theta2 + 1e-12)
    k = torch.stack([
        torch.stack([v.new_zeros(()), -v[2], v[1]]),
        torch.stack([v[2], v.new_zeros(()), -v[0]]),
        torch.stack([-v[1], v[0], v.new_zeros(())]),
    ])
    a = torch.sin(theta) / theta
    b = (1 - torch.cos(theta)) / (theta2 + 1e-12)
    return torch.eye(3, dtype=v.dtype) + a * k + b * (k @ k)


def soft_iou(alpha: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Soft IoU of alpha (H, W) in [0, 1] with a {0, 1} mask; ``weight`` (H, W) zeroes ignored pixels."""
    if weight is not None:
        alpha, mask = alpha * weight, mask * weight
    inter = (alpha * mask).sum()
    return inter / (alpha.sum() + mask.sum() - inter).clamp_min(1e-6)


def refine_pose_iou(g: Gaussians, R: np.ndarray, t: np.ndarray, s: float, mask: np.ndarray, K: np.ndarray, *,
                    steps: int = 10, lr: float = 0.002, fix_depth: bool = False, seed: int = 0,
                    backend: str = "auto", mesh: tuple[np.ndarray, np.ndarray] | None = None,
                    ignore: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """A few Adam steps on (rotation delta, t, log s) maximising soft IoU of the rendered alpha with ``mask``.

    g: canonical Gaussians; R (3, 3), t (3,), s: start pose; mask (H, W) bool; K (3, 3).
    fix_depth keeps t_z (a depth from the human / a depth map is trusted; the size adapts); otherwise
    the metric size s is kept and the depth adapts.
    mesh: (vertices (V, 3) canonical, faces (F, 3)) to judge the result by exact silhouette IoU.
    ignore (H, W) bool: pixels left out of the IoU (where the human may occlude the object).
    Returns (R, t, s, info) — the start pose when refinement did not raise that IoU.
    """
    from stages.core.render import render
    from stages.object.pose_init import make_search_view

    view = make_search_view(mask, K, size=REFINE_SIZE, margin=0.3, ignore=ignore)
    weight = None if view.ignore is None else torch.tensor(~view.ignore, dtype=torch.float32)
    Kc = torch.tensor(view.K, dtype=torch.float32)
    target = torch.tensor(view.mask, dtype=torch.float32)
    g = g.detach()
    if len(g) > MAX_GAUSSIANS:  # keep it cheap: widen the survivors by the lost density
        idx = torch.from_numpy(np.random.default_rng(seed).choice(len(g), MAX_GAUSSIANS, replace=False))
        widen = 0.5 * float(np.log(len(g) / MAX_GAUSSIANS)) * torch.tensor([1.0, 1.0, 0.0])
        g = g.index(idx)
        g = Gaussians(g.means, g.quats, g.log_scales + widen, g.opacity_logits, g.rgb)
    R0 = torch.tensor(R, dtype=torch.float32)
    omega = torch.zeros(3, requires_grad=True)
    dt = torch.zeros(3, requires_grad=True)
    dlogs = torch.zeros((), requires_grad=True)
    t0 = torch.tensor(t, dtype=torch.float32)
    z0 = float(t[2])
    opt = torch.optim.Adam([omega, dt] + ([dlogs] if fix_depth else []), lr=lr)
    viewmat = torch.eye(4)
    h, w = view.mask.shape
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        Rk = axis_angle_to_matrix_t(omega) @ R0
        delta = dt * z0 if not fix_depth else torch.cat([dt[:2] * z0, dt.new_zeros(1)])
        tk = t0 + delta
        sk = float(s) * torch.exp(dlogs)  # dlogs stays 0 unless the depth is fixed
        out = render(similarity_transform(g, Rk, tk, sk), viewmat, Kc, w, h, backend=backend)
        loss = 1.0 - soft_iou(out.alpha, target, weight)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    with torch.no_grad():
        R_new = (axis_angle_to_matrix_t(omega) @ R0).double().numpy()
        delta = dt * z0 if not fix_depth else torch.cat([dt[:2] * z0, dt.new_zeros(1)])
        t_new = (t0 + delta).double().numpy()
        s_new = float(s) * float(torch.exp(dlogs))
    # re-orthonormalize (float32 drift)
    U, _, Vt = np.linalg.svd(R_new)
    R_new = U @ Vt
    info = {"steps": steps, "loss_first": round(losses[0], 4) if losses else None,
            "loss_last": round(losses[-1], 4) if losses else None, "accepted": True}
    if mesh is not None:
        before = exact_iou(mesh[0], mesh[1], R, t, s, K, mask, ignore)
        after = exact_iou(mesh[0], mesh[1], R_new, t_new, s_new, K, mask, ignore)
        info.update({"iou_before": round(before, 4), "iou_after": round(after, 4), "accepted": after > before})
        if after <= before:
            return np.asarray(R), np.asarray(t), float(s), info
    return R_new, t_new, s_new, info


def exact_iou(mesh_verts: np.ndarray, faces: np.ndarray, R, t, s, K, mask, ignore=None) -> float:
    """Rasterized silhouette IoU of the posed mesh with ``mask`` (``ignore`` pixels left out)."""
    from stages.object.raster import mask_iou, silhouette

    h, w = mask.shape
    return mask_iou(silhouette(s * mesh_verts @ np.asarray(R).T + t, faces, K, w, h), mask, ignore)
