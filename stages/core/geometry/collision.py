"""Both-ways interpenetration penalty through voxel SDFs (Jiang et al. 2020 style).

``L_collision = Σ_{h ∈ human points} max(0, −SDF_object(h)) + Σ_{o ∈ object points} max(0, −SDF_human(o))``
(metres; sums of penetration depths).  Each SDF is a grid without autograd (built by
:mod:`stages.core.geometry.sdf`); the penalty itself is pure torch (``grid_sample``) and
is differentiable w.r.t. the *query* points, so the first term moves the human (and, through the
similarity transform, the object pose) and the second moves the object.

* The object is rigid: its SDF is built once in the canonical frame and queried under the pose
  ``x_world = s R x_c + t`` as ``SDF_world(x) = s · SDF_c(Rᵀ (x − t) / s)`` (exact for similarity).
* The human deforms: :class:`DeformingSDF` keeps fixed surface samples and rebuilds the grid
  only over the region where the object is (its posed bbox grown by a margin), whenever asked
  (the optimizer rebuilds every few steps as the pose changes).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from stages.core.geometry.sdf import SurfaceSamples, VoxelSDF


def penetration_depth(sdf_values: torch.Tensor) -> torch.Tensor:
    """Depth inside (P,) >= 0 from SDF values (negative inside)."""
    return torch.relu(-sdf_values)


@dataclass
class RigidSDF:
    """A rigid mesh's SDF in its canonical frame, queried in world space under (R, t, s)."""

    canonical: VoxelSDF

    @staticmethod
    def from_mesh(vertices: torch.Tensor, faces: torch.Tensor, resolution: int = 48, n_samples: int = 30000,
                  generator: torch.Generator | None = None) -> "RigidSDF":
        return RigidSDF(VoxelSDF.from_mesh(vertices, faces, resolution=resolution, padding=0.1,
                                           n_samples=n_samples, generator=generator))

    def query(self, points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """World SDF (P,) at points (P, 3); differentiable w.r.t. points, R (3, 3), t (3,), s ()."""
        local = (points - t) @ R / s
        return s * self.canonical.query(local)


class DeformingSDF:
    """SDF of a deforming mesh (the posed human), rebuilt over a box of interest."""

    def __init__(self, rest_vertices: torch.Tensor, faces: torch.Tensor, n_samples: int = 40000,
                 resolution: int = 32, margin: float = 0.1, generator: torch.Generator | None = None):
        self.faces = faces
        self.samples = SurfaceSamples.draw(rest_vertices, faces, n_samples, generator)
        self.resolution, self.margin = resolution, margin

    def build(self, vertices: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> VoxelSDF | None:
        """Grid over the box [lo, hi] ∩ (mesh bbox + margin); None when they do not overlap."""
        v = vertices.detach().float()
        vlo, vhi = v.min(0).values - self.margin, v.max(0).values + self.margin
        lo, hi = torch.maximum(lo.detach().float(), vlo), torch.minimum(hi.detach().float(), vhi)
        if (hi <= lo).any():
            return None
        pts, nrm = self.samples.points_normals(v, self.faces)
        reach = max(self.margin, 0.5 * float((hi - lo).norm()))
        near = ((pts >= lo - reach) & (pts <= hi + reach)).all(dim=1)
        if int(near.sum()) < 4:
            return None
        return VoxelSDF.from_samples(pts[near], nrm[near], lo, hi, self.resolution,
                                     winding=(pts, nrm, self.samples.area_each(v, self.faces)))


@dataclass
class CollisionTerms:
    """``loss`` scalar; per-point depths (metres) of human points in the object and object points in the human."""

    loss: torch.Tensor
    human_in_object: torch.Tensor
    object_in_human: torch.Tensor

    @property
    def human_inside_fraction(self) -> float:
        return float((self.human_in_object > 0).float().mean()) if self.human_in_object.numel() else 0.0


def collision_loss(human_points: torch.Tensor, object_points: torch.Tensor, object_sdf: RigidSDF,
                   R: torch.Tensor, t: torch.Tensor, s: torch.Tensor, human_sdf: VoxelSDF | None,
                   reduction: str = "sum") -> CollisionTerms:
    """Both-ways penetration penalty.  human_points (P, 3), object_points (Q, 3) in world space;
    ``human_sdf`` the current posed-human grid (None: that direction is skipped).
    ``reduction``: "sum" (Jiang et al.: total depth) or "mean" (depth averaged over each point set,
    so the term's scale does not grow with the number of points)."""
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    h_in_o = penetration_depth(object_sdf.query(human_points, R, t, s))
    if human_sdf is not None:
        o_in_h = penetration_depth(human_sdf.query(object_points))
    else:
        o_in_h = object_points.new_zeros(object_points.shape[0])
    reduce = torch.sum if reduction == "sum" else (lambda x: x.mean() if x.numel() else x.sum())
    return CollisionTerms(loss=reduce(h_in_o) + reduce(o_in_h), human_in_object=h_in_o, object_in_human=o_in_h)


def object_box(object_points: torch.Tensor, margin: float = 0.03) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis-aligned box (lo, hi) around posed object points grown by ``margin`` metres."""
    p = object_points.detach()
    return p.min(0).values - margin, p.max(0).values + margin
