"""Linear blend skinning with sparse per-point bone weights (fast path) and a dense reference.

``transforms`` (J, 4, 4) map canonical (rest) points to posed space.  Sparse weights are
``indices`` (N, K) int64 bone ids with ``weights`` (N, K) that sum to 1 per point (unused slots
have weight 0).  Rotations of Gaussians are skinned by blending the bones' quaternions (sign
aligned to the dominant bone, then normalized): for points driven by one bone this is exactly
that bone's rotation, and it stays a proper rotation where LBS matrices would shear.
"""

from __future__ import annotations

import torch

from stages.core.body.rotations import matrix_to_quat


def blend_transforms(weights: torch.Tensor, indices: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Per-point blended affine transforms: (N, K), (N, K), (J, 4, 4) -> (N, 3, 4)."""
    gathered = transforms[:, :3, :][indices]  # (N, K, 3, 4)
    return (weights[..., None, None] * gathered).sum(1)


def lbs(points: torch.Tensor, weights: torch.Tensor, indices: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Skin (N, 3) canonical points with sparse weights (N, K) / indices (N, K) -> (N, 3) posed."""
    A = blend_transforms(weights, indices, transforms)
    return (A[..., :3] @ points[..., None]).squeeze(-1) + A[..., 3]


def lbs_dense(points: torch.Tensor, dense_weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Reference LBS with dense weights (N, J): (N, 3) -> (N, 3).  Slow but obviously right."""
    A = torch.einsum("nj,jab->nab", dense_weights, transforms[:, :3, :])
    return torch.einsum("nab,nb->na", A[..., :3], points) + A[..., 3]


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


def blend_quats(weights: torch.Tensor, indices: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """Blend bone quaternions (J, 4) per point with sparse weights -> (N, 4) unit wxyz.

    Each bone's quaternion is flipped into the hemisphere of the point's dominant bone (slot of
    largest weight) before the weighted sum, so q and -q blend consistently.
    """
    q = quats[indices]  # (N, K, 4)
    dominant = weights.argmax(1)
    ref = q.gather(1, dominant[:, None, None].expand(-1, 1, 4))  # (N, 1, 4)
    sign = torch.where((q * ref).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q.dtype)
    blended = (weights[..., None] * sign * q).sum(1)
    return blended / blended.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def blend_quats_dense(dense_weights: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """Reference of :func:`blend_quats` with dense weights (N, J) -> (N, 4)."""
    dominant = dense_weights.argmax(1)
    ref = quats[dominant]  # (N, 4)
    sign = torch.where(ref @ quats.T < 0, -1.0, 1.0).to(quats.dtype)  # (N, J)
    blended = (dense_weights * sign) @ quats
    return blended / blended.norm(dim=-1, keepdim=True).clamp_min(1e-12)
