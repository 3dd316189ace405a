"""Skinned human Gaussians (paper §3.1, ExAvatar-style binding to the body surface).

Each of N Gaussians is bound to a point of the canonical body surface (``face_ids`` (N,),
``barycentrics`` (N, 3)) plus a canonical offset (N, 3), and carries a canonical rotation
(N, 4) wxyz, log-scales (N, 3), opacity logit (N,) and colour (N, 3).  Skinning weights
(N, K) / bone ids (N, K) come from the model's per-vertex weights, averaged over mesh neighbours
(a few Laplacian smoothing passes) except on the hands and face, which keep the model's own
weights, then interpolated with the barycentrics.  :meth:`HumanGaussians.posed` follows the
body's shape (anchor points move with the rest surface) and pose (LBS for means, blended bone
rotations for orientations); it is differentiable w.r.t. the body parameters and the attribute
tensors, which are plain tensors the optimizer may set ``requires_grad`` on.

Files: ``human/gaussians.ply`` (canonical Gaussians, standard 3DGS layout: means are the
canonical positions for ``reference_shape``) and ``human/binding.npz`` (face_ids, barycentrics,
skin_weights, skin_indices, reference_shape, model, n_vertices, n_faces, format_version).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from stages.core.body.model import BodyModel
from stages.core.body.params import BodyOutput, BodyParams
from stages.core.body.skinning import (
    blend_quats,
    blend_quats_reference,
    bone_quats,
    densify,
    lbs,
    lbs_reference,
    sparsify,
)
from stages.core.gaussians import Gaussians
from stages.core.rotations import matrix_to_quat, quat_multiply

BINDING_VERSION = 1
DEFAULT_N = 40_000
_SMOOTHED: dict[tuple[int, int], torch.Tensor] = {}  # (id(body), iterations) -> smoothed (V, J) weights
ATTRIBUTES = ("offsets", "quats", "log_scales", "opacity_logits", "rgb")


def smooth_vertex_weights(dense: torch.Tensor, faces: torch.Tensor, fixed: torch.Tensor, iterations: int = 10) -> torch.Tensor:
    """Average dense weights (V, J) over one-ring neighbours ``iterations`` times; ``fixed`` (V,) rows keep theirs."""
    V = dense.shape[0]
    edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = torch.cat([edges, edges.flip(1)])
    loops = torch.arange(V)[:, None].expand(V, 2)
    edges = torch.unique(torch.cat([edges, loops]), dim=0)
    vals = torch.ones(edges.shape[0])
    deg = torch.zeros(V).index_add_(0, edges[:, 0], vals)
    A = torch.sparse_coo_tensor(edges.T, vals / deg[edges[:, 0]], (V, V), check_invariants=False).coalesce()
    w = dense.clone()
    for _ in range(iterations):
        w = torch.where(fixed[:, None], dense, torch.sparse.mm(A, w))
    return w / w.sum(1, keepdim=True).clamp_min(1e-12)


def sample_surface_uniform(vertices: torch.Tensor, faces: torch.Tensor, n: int, face_mask: torch.Tensor | None,
                           seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-uniform surface samples: (face_ids (n,) int64, barycentrics (n, 3))."""
    tri = vertices[faces]
    area = 0.5 * torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1)
    if face_mask is not None:
        area = area * face_mask.to(area.dtype)
    gen = torch.Generator().manual_seed(seed)
    face_ids = torch.multinomial(area.double(), n, replacement=True, generator=gen)
    u = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    su = u[:, 0].sqrt()
    bary = torch.stack([1 - su, su * (1 - u[:, 1]), su * u[:, 1]], 1).float()
    return face_ids, bary


class HumanGaussians:
    """N Gaussians bound to a body model's surface (see the module docstring)."""

    def __init__(self, body: BodyModel, face_ids, barycentrics, skin_weights, skin_indices, offsets, quats,
                 log_scales, opacity_logits, rgb, reference_shape=None, sh_rest=None):
        self.body = body
        self.face_ids = face_ids.long()
        self.barycentrics = barycentrics.float()
        self.skin_weights = skin_weights.float()
        self.skin_indices = skin_indices.long()
        self.offsets = offsets
        self.quats = quats
        self.log_scales = log_scales
        self.opacity_logits = opacity_logits
        self.rgb = rgb
        self.sh_rest = sh_rest
        self.reference_shape = (body.default_shape.clone() if reference_shape is None else reference_shape.detach().float())

    def __len__(self) -> int:
        return int(self.face_ids.shape[0])

    # ---- construction -----------------------------------------------------------------
    @classmethod
    def create(cls, body: BodyModel, n: int = DEFAULT_N, shape: torch.Tensor | None = None, seed: int = 0,
               smooth_iterations: int = 10, k: int = 8, opacity: float = 0.95, color=(0.5, 0.5, 0.5)) -> "HumanGaussians":
        """Sample ``n`` anchors on the canonical surface (for ``shape``), with disc-shaped Gaussians
        tangent to the surface whose size matches the sample spacing."""
        shape = body.default_shape.clone() if shape is None else shape.detach().float()
        rest = body.rest_vertices(shape).detach()
        faces = body.faces
        face_ids, bary = sample_surface_uniform(rest, faces, n, body.sample_face_mask, seed)
        weights, indices = bind_weights(body, face_ids, bary, smooth_iterations, k)

        tri = rest[faces[face_ids]]
        e1 = tri[:, 1] - tri[:, 0]
        normal = torch.linalg.cross(e1, tri[:, 2] - tri[:, 0])
        normal = normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-12)
        t1 = e1 / e1.norm(dim=1, keepdim=True).clamp_min(1e-12)
        t2 = torch.linalg.cross(normal, t1)
        quats = matrix_to_quat(torch.stack([t1, t2, normal], 2))  # local z = surface normal

        tri_all = rest[faces]
        area = 0.5 * torch.linalg.cross(tri_all[:, 1] - tri_all[:, 0], tri_all[:, 2] - tri_all[:, 0]).norm(dim=1)
        total = float((area * body.sample_face_mask.float()).sum())
        spacing = math.sqrt(total / n)
        log_scales = torch.log(torch.tensor([0.6 * spacing, 0.6 * spacing, 0.1 * spacing])).expand(n, 3).clone()
        return cls(body, face_ids, bary, weights, indices,
                   offsets=torch.zeros(n, 3), quats=quats, log_scales=log_scales,
                   opacity_logits=torch.full((n,), math.log(opacity / (1 - opacity))),
                   rgb=torch.tensor(color, dtype=torch.float32).expand(n, 3).clone(), reference_shape=shape)

    @classmethod
    def bind(cls, body: BodyModel, canonical: Gaussians, shape: torch.Tensor | None = None,
             smooth_iterations: int = 10, k: int = 8) -> "HumanGaussians":
        """Bind existing canonical Gaussians (body frame, rest pose, ``shape``) to their closest surface points."""
        from stages.core.geometry import closest_on_mesh

        shape = body.default_shape.clone() if shape is None else shape.detach().float()
        rest = body.rest_vertices(shape).detach()
        faces = body.faces
        means = canonical.means.detach().float()
        hit = closest_on_mesh(means.numpy(), (rest.numpy(), faces.numpy()))
        face_ids = torch.as_tensor(np.asarray(hit.face), dtype=torch.int64)
        point = torch.as_tensor(np.asarray(hit.point), dtype=torch.float32)
        bary = barycentric(point, rest[faces[face_ids]])
        weights, indices = bind_weights(body, face_ids, bary, smooth_iterations, k)
        surface = (bary[:, :, None] * rest[faces[face_ids]]).sum(1)
        return cls(body, face_ids, bary, weights, indices, offsets=means - surface, quats=canonical.quats.detach().clone(),
                   log_scales=canonical.log_scales.detach().clone(), opacity_logits=canonical.opacity_logits.detach().clone(),
                   rgb=canonical.rgb.detach().clone(), reference_shape=shape,
                   sh_rest=None if canonical.sh_rest is None else canonical.sh_rest.detach().clone())

    # ---- evaluation --------------------------------------------------------------------
    def attributes(self) -> dict[str, torch.Tensor]:
        """The optimizable attribute tensors by name (offsets, quats, log_scales, opacity_logits, rgb)."""
        return {k: getattr(self, k) for k in ATTRIBUTES}

    def surface_points(self, rest_vertices: torch.Tensor) -> torch.Tensor:
        """Anchor points (N, 3) on a canonical surface (V, 3)."""
        tri = rest_vertices[self.body.faces[self.face_ids]]  # (N, 3, 3)
        return (self.barycentrics[:, :, None] * tri).sum(1)

    def canonical(self, shape: torch.Tensor | None = None) -> Gaussians:
        """Gaussians in the canonical space (rest pose, body frame, root at origin) for ``shape``."""
        rest = self.body.rest_vertices(self.reference_shape if shape is None else shape)
        return Gaussians(self.surface_points(rest) + self.offsets, self.quats, self.log_scales, self.opacity_logits,
                         self.rgb, self.sh_rest)

    @property
    def dense_weights(self) -> torch.Tensor:
        """(N, J) dense skinning weights, cached while ``skin_weights`` / ``skin_indices`` are unchanged."""
        key = (id(self.skin_weights), id(self.skin_indices))
        if getattr(self, "_dense_key", None) != key:
            self._dense = densify(self.skin_weights, self.skin_indices, self.body.n_bones)
            self._dominant = self.skin_indices.gather(1, self.skin_weights.argmax(1, keepdim=True))[:, 0]
            self._dense_key = key
        return self._dense

    def posed(self, params: BodyParams, out: BodyOutput | None = None) -> Gaussians:
        """World-space Gaussians for ``params`` (pass ``out = body.forward(params)`` to reuse it)."""
        out = self.body.forward(params) if out is None else out
        x = self.surface_points(out.rest_vertices) + self.offsets
        dense = self.dense_weights
        means = lbs(x, dense, out.bone_transforms)
        q = blend_quats(dense, bone_quats(out.bone_transforms), self._dominant)
        quats = quat_multiply(q, self.quats / self.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12))
        return Gaussians(means, quats, self.log_scales, self.opacity_logits, self.rgb, self.sh_rest)

    def posed_reference(self, params: BodyParams) -> Gaussians:
        """Slow reference of :meth:`posed` from the sparse weights, per point (for tests)."""
        out = self.body.forward(params)
        x = self.surface_points(out.rest_vertices) + self.offsets
        means = lbs_reference(x, self.skin_weights, self.skin_indices, out.bone_transforms)
        q = blend_quats_reference(self.skin_weights, self.skin_indices, bone_quats(out.bone_transforms))
        quats = quat_multiply(q, self.quats / self.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12))
        return Gaussians(means, quats, self.log_scales, self.opacity_logits, self.rgb, self.sh_rest)

    def anchor_vertices(self) -> torch.Tensor:
        """(N,) the vertex of each anchor's face with the largest barycentric weight."""
        return self.body.faces[self.face_ids].gather(1, self.barycentrics.argmax(1, keepdim=True))[:, 0]

    def part_mask(self, parts: list[str] | str) -> torch.Tensor:
        """(N,) bool: anchors on any of the vocabulary ``parts`` (free text is normalized)."""
        parts = [parts] if isinstance(parts, str) else list(parts)
        return self.body.parts_mask(parts)[self.anchor_vertices()]

    # ---- files -------------------------------------------------------------------------
    def save(self, ply_path: Path, binding_path: Path) -> None:
        """Write the canonical Gaussians PLY (means at ``reference_shape``) and ``binding.npz``."""
        from stages.core.ply import write_ply

        with torch.no_grad():
            write_ply(ply_path, self.canonical().detach())
        with open(binding_path, "wb") as fh:
            np.savez(
                fh, format_version=np.array(BINDING_VERSION), model=np.array(self.body.name),
                face_ids=self.face_ids.numpy().astype(np.int32), barycentrics=self.barycentrics.numpy().astype(np.float32),
                skin_weights=self.skin_weights.numpy().astype(np.float32),
                skin_indices=self.skin_indices.numpy().astype(np.int16),
                reference_shape=self.reference_shape.numpy().astype(np.float32),
                n_vertices=np.array(self.body.n_vertices), n_faces=np.array(int(self.body.faces.shape[0])),
            )

    @classmethod
    def load(cls, ply_path: Path, binding_path: Path, body: BodyModel) -> "HumanGaussians":
        """Read ``gaussians.ply`` + ``binding.npz``; ValueError naming the file when they do not match ``body``."""
        from stages.core.ply import read_ply

        g = read_ply(ply_path)
        try:
            with np.load(binding_path, allow_pickle=False) as z:
                b = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise ValueError(f"{binding_path}: not a readable binding.npz ({e})") from e
        need = ("model", "face_ids", "barycentrics", "skin_weights", "skin_indices", "reference_shape", "n_vertices")
        missing = [k for k in need if k not in b]
        if missing:
            raise ValueError(f"{binding_path}: binding.npz lacks {', '.join(missing)}")
        if str(b["model"]) != body.name or int(b["n_vertices"]) != body.n_vertices:
            raise ValueError(f"{binding_path}: bound to model {str(b['model'])!r} with {int(b['n_vertices'])} vertices, "
                             f"not {body.name!r} with {body.n_vertices}")
        n = int(b["face_ids"].shape[0])
        if n != len(g):
            raise ValueError(f"{binding_path}: {n} anchors but {ply_path} holds {len(g)} Gaussians")
        hg = cls(body, torch.as_tensor(b["face_ids"]).long(), torch.as_tensor(b["barycentrics"]),
                 torch.as_tensor(b["skin_weights"]), torch.as_tensor(b["skin_indices"].astype(np.int64)),
                 offsets=torch.zeros(n, 3), quats=g.quats, log_scales=g.log_scales, opacity_logits=g.opacity_logits,
                 rgb=g.rgb, reference_shape=torch.as_tensor(b["reference_shape"]), sh_rest=g.sh_rest)
        with torch.no_grad():
            hg.offsets = g.means - hg.surface_points(body.rest_vertices(hg.reference_shape))
        return hg


def barycentric(p: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Barycentric coordinates (N, 3) of points p (N, 3) w.r.t. triangles tri (N, 3, 3) (projected, clamped)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = (d00 * d11 - d01 * d01).clamp_min(1e-20)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = torch.stack([1 - v - w, v, w], 1).clamp_min(0)
    return bary / bary.sum(1, keepdim=True).clamp_min(1e-12)


def bind_weights(body: BodyModel, face_ids: torch.Tensor, bary: torch.Tensor, smooth_iterations: int = 10,
                 k: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor skinning weights (N, K) and bone ids (N, K): smoothed vertex weights (hands/face kept) interpolated."""
    key = (id(body), smooth_iterations)
    smooth = _SMOOTHED.get(key)
    if smooth is None:
        dense = densify(body.skin_weights, body.skin_indices, body.n_bones)
        smooth = _SMOOTHED[key] = smooth_vertex_weights(dense, body.faces, body.rigid_weight_vertices, smooth_iterations)
    corner = body.faces[face_ids]  # (N, 3)
    anchor = (bary[:, :, None] * smooth[corner]).sum(1)  # (N, J)
    return sparsify(anchor, k)
