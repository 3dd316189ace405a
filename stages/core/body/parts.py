"""Vertex sets of the body-part vocabulary, derived from a model's skinning and segmentation.

Every vertex gets exactly one part (a partition of the mesh): segmentation overrides first
(head, hands, feet where the model ships them), then joint neighbourhoods (shoulder, knee), then
the part of the vertex's dominant bone; the torso is split into chest (front) and back by the
spine, and the buttocks (thigh vertices behind and just below the hip joints) count as hips.
Coordinates are the body frame (x = person's left, y = down, front = -z), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from stages.core.body.vocabulary import CENTRAL, PARTS

# Base labels a bone may carry (besides the vocabulary's own bases): "torso" is split later.
TORSO = "torso"


@dataclass
class PartRig:
    """What the segmentation needs from a model, all in the body frame at rest.

    rest_vertices (V, 3); bone_base[v]: base label of vertex v's dominant bone (a vocabulary base
    or "torso"); bone_side[v]: "left" / "right" / "" ; overrides: part name -> (V,) bool;
    shoulder_joints / knee_joints / hip_joints: {"left": (3,), "right": (3,)}; spine_joints (S, 3).
    """

    rest_vertices: torch.Tensor
    bone_base: list[str]
    bone_side: list[str]
    overrides: dict[str, torch.Tensor]
    shoulder_joints: dict[str, torch.Tensor]
    knee_joints: dict[str, torch.Tensor]
    hip_joints: dict[str, torch.Tensor]
    spine_joints: torch.Tensor
    shoulder_radius: float = 0.075
    knee_radius: float = 0.065


def segment_parts(rig: PartRig) -> torch.Tensor:
    """(V,) int64 index into ``PARTS`` for every vertex."""
    v = rig.rest_vertices.detach().float()
    n = v.shape[0]
    index = {p: i for i, p in enumerate(PARTS)}
    label = torch.full((n,), -1, dtype=torch.int64)
    base = rig.bone_base
    side = rig.bone_side

    def named(b: str, s: str) -> str:
        return f"{s} {b}" if s and b not in CENTRAL else b

    # 1. dominant bone
    spine = rig.spine_joints.detach().float()
    for i in range(n):
        b, s = base[i], side[i]
        if b == TORSO:
            j = int((spine[:, 1] - v[i, 1]).abs().argmin())
            label[i] = index["chest"] if v[i, 2] < spine[j, 2] else index["back"]
        else:
            label[i] = index[named(b, s)]
    # 2. buttocks -> hips
    for s, hip in rig.hip_joints.items():
        thigh = label == index[f"{s} thigh"]
        butt = thigh & (v[:, 2] > hip[2] + 0.02) & (v[:, 1] < hip[1] + 0.10)
        label[butt] = index["hips"]
    # 3. joint neighbourhoods
    for s, j in rig.shoulder_joints.items():
        near = (v - j).norm(dim=1) < rig.shoulder_radius
        ok = near & torch.isin(label, torch.tensor([index[f"{s} upper arm"], index[f"{s} shoulder"], index["chest"],
                                                     index["back"], index["neck"]]))
        ok &= (v[:, 0] * (1 if s == "left" else -1)) > 0
        label[ok] = index[f"{s} shoulder"]
    for s, j in rig.knee_joints.items():
        near = (v - j).norm(dim=1) < rig.knee_radius
        ok = near & torch.isin(label, torch.tensor([index[f"{s} thigh"], index[f"{s} lower leg"]]))
        label[ok] = index[f"{s} knee"]
    # 4. segmentation overrides
    for part, mask in rig.overrides.items():
        label[mask] = index[part]
    return label


def part_sets(labels: torch.Tensor) -> dict[str, torch.Tensor]:
    """Part name -> sorted LongTensor of vertex ids, from per-vertex labels."""
    return {p: torch.nonzero(labels == i).flatten() for i, p in enumerate(PARTS)}
