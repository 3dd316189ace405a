"""The loss terms of paper §3.3: L = w_rgb L_rgb + w_mask L_mask + w_appr L_appr + w_contact L_contact
+ w_coll L_collision (+ w_rel L_relation, the text relation prior)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from stages.core.geometry.contact import nearest_distance

TERMS = ("rgb", "mask", "appr", "contact", "collision", "relation")
CONTACT_TAU = 0.10  # metres (paper: τ = 10 cm)


@dataclass
class LossWeights:
    """Term weights.  The paper sums the terms unweighted; its magnitudes depend on the
    implementation, so tehor's defaults were calibrated on the synthetic check
    (tests/test_optimize_synthetic.py): with image-space MSEs (~1e-2) and metric contact (~2e-2 m,
    gradient up to ~1 per metre), an unweighted contact term drags the object into the hand it
    overlaps and the silhouettes cannot pull it back; at 0.01 it only acts where the images are
    ambiguous (depth).  Collision is the per-point mean penetration depth (both ways)."""

    rgb: float = 1.0
    mask: float = 1.0
    appr: float = 1.0
    contact: float = 0.01
    collision: float = 1.0
    relation: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def recon_rgb(rendered: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """MSE between the front-view composite (H, W, 3) and the input image (H, W, 3)."""
    return ((rendered - image) ** 2).mean()


def recon_mask(group_alpha: torch.Tensor, human_mask: torch.Tensor, object_mask: torch.Tensor) -> torch.Tensor:
    """MSE of the rendered human / object silhouettes (2, H, W) vs the masks (H, W) in {0, 1}."""
    return ((group_alpha[0] - human_mask) ** 2).mean() + ((group_alpha[1] - object_mask) ** 2).mean()


def recon_mask_amodal(human_alpha: torch.Tensor, object_alpha: torch.Tensor, human_mask: torch.Tensor,
                      object_mask: torch.Tensor) -> torch.Tensor:
    """Occlusion-aware L_mask (as in PHOSA): each group's silhouette rendered *alone* (H, W) — the other
    group does not hide it — against its mask (H, W) in {0, 1}, its error ignored on the other's mask,
    where the image cannot tell whether it is hidden behind the other.  Normalized by all H·W pixels, as
    :func:`recon_mask`, so the weights are comparable."""
    return (((human_alpha - human_mask) ** 2) * (1.0 - object_mask)).mean() + \
        (((object_alpha - object_mask) ** 2) * (1.0 - human_mask)).mean()


def recon_mask_amodal_reference(human_alpha, object_alpha, human_mask, object_mask) -> torch.Tensor:
    """Slow reference of :func:`recon_mask_amodal`: per-pixel loop over the pixels each term counts."""
    h, w = human_mask.shape
    total = human_alpha.sum() * 0.0
    for i in range(h):
        for j in range(w):
            if object_mask[i, j] < 0.5:
                total = total + (human_alpha[i, j] - human_mask[i, j]) ** 2
            if human_mask[i, j] < 0.5:
                total = total + (object_alpha[i, j] - object_mask[i, j]) ** 2
    return total / (h * w)


def contact_loss(human_points: torch.Tensor, object_points: torch.Tensor, tau: float = CONTACT_TAU) -> torch.Tensor:
    """(1/|V_hc|) Σ d(v_h, V_o) · 1[d < τ]: human points (P, 3) of the contacting parts, object points (Q, 3)."""
    if human_points.shape[0] == 0 or object_points.shape[0] == 0:
        return human_points.sum() * 0.0
    d = nearest_distance(human_points, object_points)
    return (d * (d < tau).to(d.dtype)).sum() / human_points.shape[0]


def contact_loss_reference(human_points: torch.Tensor, object_points: torch.Tensor, tau: float = CONTACT_TAU) -> torch.Tensor:
    """Slow reference of :func:`contact_loss`: dense all-pairs min in torch."""
    if human_points.shape[0] == 0 or object_points.shape[0] == 0:
        return human_points.sum() * 0.0
    d = ((human_points[:, None, :] - object_points[None]) ** 2).sum(-1).clamp_min(0).min(dim=1).values.sqrt()
    return (d * (d < tau).to(d.dtype)).sum() / human_points.shape[0]
