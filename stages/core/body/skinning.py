"""Linear blend skinning: a dense-matmul fast path and a per-point sparse reference.

``transforms`` (J, 4, 4) map canonical (rest) points to posed space.  Weights are stored sparse
(``weights`` (N, K) summing to 1, bone ``indices`` (N, K) int64; unused slots weigh 0) and
densified once (:func:`densify`, (N, J)) for the fast path: one (N, J) x (J, 12) matrix product
blends the transforms (on CPU this is ~15x faster forward+backward than gathering K transforms per
point, whose backward is a scatter).  Rotations of Gaussians are skinned by blending the bones'
quaternions (sign aligned to the point's dominant bone, then normalized): for points driven by one
bone this is exactly that bone's rotation, and it stays a proper rotation where LBS matrices shear.
"""

from __future__ import annotations

import torch

from stages.core.rotations import matrix_to_quat


def blend_transforms(dense_weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Per-point blended affine transforms: (N, J), (J, 4, 4) -> (N, 3, 4)."""
    J = transforms.shape[0]
    return (dense_weights @ transforms[:, :3, :].reshape(J, 12)).reshape(-1, 3, 4)


def lbs(points: torch.Tensor, dense_weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Skin (N, 3) canonical points with dense weights (N, J) -> (N, 3) posed (fast path)."""
    A = blend_transforms(dense_weights, transforms)
    return (A[..., :3] * points[:, None, :]).sum(-1) + A[..., 3]


def lbs_reference(points: torch.Tensor, weights: torch.Tensor, indices: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Reference LBS from sparse weights: sum_k w_k (R_k p + t_k), one slot at a time."""
    out = torch.zeros_like(points)
    for k in range(weights.shape[1]):
        T = transforms[indices[:, k]]  # (N, 4, 4)
        out = out + weights[:, k, None] * ((T[:, :3, :3] @ points[:, :, None]).squeeze(-1) + T[:, :3, 3])
    return out


def densify(weights: torch.Tensor, indices: torch.Tensor, n_bones: int) -> torch.Tensor:
    """Sparse (N, K) weights/indices -> dense (N, J)."""
    dense = torch.zeros(weights.shape[0], n_bones, dtype=weights.dtype, device=weights.device)
    return dense.scatter_add(1, indices, weights)


def sparsify(dense: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense (N, J) weights -> the K largest per row, renormalized: (weights (N, K), indices (N, K) int64)."""
    k = min(k, dense.shape[1])
    w, idx = dense.topk(k, dim=1)
    w = w.clamp_min(0)
    w = w / w.sum(1, keepdim=True).clamp_min(1e-12)
    return w, idx


def bone_quats(transforms: torch.Tensor) -> torch.Tensor:
    """Rotation part of each bone transform as a wxyz quaternion: (J, 4, 4) -> (J, 4)."""
    return matrix_to_quat(transforms[:, :3, :3])


def blend_quats(dense_weights: torch.Tensor, quats: torch.Tensor, dominant: torch.Tensor | None = None) -> torch.Tensor:
    """Blend bone quaternions (J, 4) per point with dense weights (N, J) -> (N, 4) unit wxyz (fast path).

    Each bone's quaternion is flipped into the hemisphere of the point's dominant bone (``dominant``
    (N,) bone ids, default the argmax weight) before the weighted sum, so q and -q blend consistently.
    """
    if dominant is None:
        dominant = dense_weights.argmax(1)
    ref = quats[dominant]  # (N, 4)
    sign = torch.where(ref @ quats.T < 0, -1.0, 1.0).to(quats.dtype)  # (N, J)
    blended = (dense_weights * sign) @ quats
    return blended / blended.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def blend_quats_reference(weights: torch.Tensor, indices: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """Reference of :func:`blend_quats` from sparse weights, gathering each point's K quaternions."""
    q = quats[indices]  # (N, K, 4)
    dominant = weights.argmax(1)
    ref = q.gather(1, dominant[:, None, None].expand(-1, 1, 4))  # (N, 1, 4)
    sign = torch.where((q * ref).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q.dtype)
    blended = (weights[..., None] * sign * q).sum(1)
    return blended / blended.norm(dim=-1, keepdim=True).clamp_min(1e-12)
