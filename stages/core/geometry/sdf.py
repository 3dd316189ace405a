"""Voxel signed distance fields of triangle meshes, sampled with ``grid_sample`` (pure torch).

Sign convention: negative inside, positive outside, metres.

Fast path (used by the optimizer): the SDF on a regular grid is computed from fixed surface
samples (face ids + barycentrics, re-posed with the mesh): the unsigned distance is the distance
to the nearest sample and the sign comes from the k nearest samples' face normals
(inverse-distance-weighted vote of ``(q - p) · n``), checked far from the surface by the samples'
winding number (:func:`sample_winding_number`) where the vote says inside; the k-NN search is scipy's cKDTree on CPU
and a chunked torch ``cdist`` on CUDA (the same neighbours).  The grid is built without autograd;
queries interpolate it trilinearly (``grid_sample``, ``align_corners=True``) and are
differentiable w.r.t. the query points (Jiang et al. 2020: the SDF of one body is sampled at the
other's points).

Slow references (tests compare against them): :func:`exact_sdf` (brute-force point-triangle
distance + generalized winding number sign), :func:`sample_winding_number_reference` and :func:`trilinear_reference` (hand-written
trilinear interpolation instead of ``grid_sample``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

# pairs (grid points x surface samples) per chunk of the nearest-sample search
_CHUNK_PAIRS = 4_000_000


@dataclass
class SurfaceSamples:
    """Fixed sample locations on a mesh: ``faces_idx`` (S,) long, ``bary`` (S, 3) barycentrics."""

    faces_idx: torch.Tensor
    bary: torch.Tensor

    @staticmethod
    def draw(vertices: torch.Tensor, faces: torch.Tensor, n: int, generator: torch.Generator | None = None,
             restrict_faces: torch.Tensor | None = None) -> "SurfaceSamples":
        """``n`` area-weighted samples over the mesh (or over ``restrict_faces`` (F',) long ids)."""
        v = vertices.detach().float()
        cand = restrict_faces if restrict_faces is not None else torch.arange(faces.shape[0])
        tri = v[faces[cand]]
        area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1) * 0.5
        if cand.numel() == 0 or float(area.sum()) <= 0:
            raise ValueError("cannot sample a mesh with zero surface area")
        pick = torch.multinomial(area / area.sum(), n, replacement=True, generator=generator)
        r = torch.rand(n, 2, generator=generator)
        su = r[:, 0].sqrt()
        bary = torch.stack([1 - su, su * (1 - r[:, 1]), su * r[:, 1]], dim=1)
        return SurfaceSamples(faces_idx=cand[pick], bary=bary)

    def area_each(self, vertices: torch.Tensor, faces: torch.Tensor) -> float:
        """The mesh area (m²) each sample stands for (the samples are area-uniform over the whole mesh)."""
        tri = vertices.detach()[faces]
        area = 0.5 * float(torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1).sum())
        return area / max(1, self.faces_idx.shape[0])

    def points_normals(self, vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples on the (posed) mesh: points (S, 3), unit face normals (S, 3)."""
        tri = vertices[faces[self.faces_idx]]  # (S, 3, 3)
        pts = (tri * self.bary.to(tri)[:, :, None]).sum(1)
        n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return pts, n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)


def sdf_from_samples(query: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, k: int = 8,
                     method: str = "auto", winding: tuple[torch.Tensor, torch.Tensor, float] | None = None) -> torch.Tensor:
    """Approximate SDF (Q,) at ``query`` (Q, 3) from surface samples ``points``/``normals`` (S, 3).

    ``method``: "kdtree" (scipy cKDTree k-NN, fast on CPU), "brute" (chunked torch cdist, the
    reference and the CUDA path) or "auto" (kdtree on CPU, brute on CUDA).  Both give the same
    k nearest samples, hence the same values.

    ``winding``: (points (N, 3), unit normals (N, 3), area per sample in m²) — area-uniform samples of the
    *whole* closed mesh.  A query the vote puts inside, farther from the nearest sample than two sample
    spacings, then stays inside only if the samples' winding number (:func:`sample_winding_number`) is
    above 1/2.  Far from the surface the k nearest samples of a thin curled part can all face away from an
    outside point: a hand's fingers made 5 % of a held box "inside" the body, up to 11 cm deep.
    """
    q, p, n = query.detach().float(), points.detach().float(), normals.detach().float()
    k = min(k, p.shape[0])
    if method == "auto":
        method = "brute" if q.is_cuda else "kdtree"
    if method == "kdtree":
        d, idx = _knn_kdtree(q, p, k)
    elif method == "brute":
        d, idx = _knn_brute(q, p, k)
    else:
        raise ValueError(f"unknown SDF method {method!r} (auto, kdtree, brute)")
    side = ((q[:, None, :] - p[idx]) * n[idx]).sum(-1)  # (Q, k) signed offsets along the normals
    inside = (side / d.clamp_min(1e-6)).sum(1) < 0
    if winding is not None:
        wp, wn, area = winding
        far = inside & (d[:, 0] > 2.0 * area**0.5)
        if far.any():
            inside[far] = sample_winding_number(q[far], wp.detach().float(), wn.detach().float(), area) > 0.5
    return torch.where(inside, -d[:, 0], d[:, 0])


def sample_winding_number(query: torch.Tensor, points: torch.Tensor, normals: torch.Tensor, area: float) -> torch.Tensor:
    """Winding number (Q,) at ``query`` (Q, 3) of a closed surface given by area-uniform samples (N, 3) with
    outward unit normals, ``area`` m² each (Barill et al. 2018, the dipole sum without its far-field tree):
    Σ area (p - q)·n / (4π |p - q|³) — about 1 inside, 0 outside, accurate a few sample spacings away.

    Fast path: both dot products as matrix products, about the queries' centre (float32 keeps its digits
    there); :func:`sample_winding_number_reference` is the direct sum."""
    if query.shape[0] == 0:
        return query.new_zeros(0)
    o = query.mean(0)
    q, p = query - o, points - o
    pn, pp = (p * normals).sum(1), (p * p).sum(1)  # (N,)
    out = []
    step = max(1, _CHUNK_PAIRS // max(1, points.shape[0]))
    for i in range(0, q.shape[0], step):
        qi = q[i:i + step]
        d2 = (pp[None] + (qi * qi).sum(1, keepdim=True) - 2.0 * qi @ p.T).clamp_min(1e-12)  # (q, N)
        dot = pn[None] - qi @ normals.T  # (p - q) · n
        out.append((dot * d2.rsqrt() / d2).sum(1) * (area / (4.0 * torch.pi)))
    return torch.cat(out)


def sample_winding_number_reference(query: torch.Tensor, points: torch.Tensor, normals: torch.Tensor,
                                    area: float) -> torch.Tensor:
    """Slow reference of :func:`sample_winding_number`: the direct sum over (Q, N, 3) offsets, in float64."""
    r = points.double()[None] - query.double()[:, None, :]
    return ((r * normals.double()[None]).sum(-1) / r.norm(dim=-1).clamp_min(1e-6) ** 3).sum(1) * (area / (4.0 * torch.pi))


def _knn_brute(q: torch.Tensor, p: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    ds, idxs = [], []
    step = max(1, _CHUNK_PAIRS // max(1, p.shape[0]))
    for i in range(0, q.shape[0], step):
        _, idx = torch.cdist(q[i:i + step], p).topk(k, dim=1, largest=False)  # sorted ascending
        ds.append((q[i:i + step, None, :] - p[idx]).norm(dim=-1))  # exact (cdist's matmul form is not)
        idxs.append(idx)
    return torch.cat(ds), torch.cat(idxs)


def _knn_kdtree(q: torch.Tensor, p: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    from scipy.spatial import cKDTree

    d, idx = cKDTree(p.cpu().numpy()).query(q.cpu().numpy(), k=k)
    d, idx = torch.as_tensor(d, dtype=torch.float32), torch.as_tensor(idx, dtype=torch.long)
    if k == 1:
        d, idx = d[:, None], idx[:, None]
    # recomputed in float32 torch exactly as the brute path does
    d = (q[:, None, :] - p[idx]).norm(dim=-1)
    return d.to(q.device), idx.to(q.device)


@dataclass
class VoxelSDF:
    """SDF values ``grid`` (R, R, R) indexed [z, y, x] over the box ``lo`` .. ``hi`` (3,) (corners = voxel centres)."""

    grid: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor

    @property
    def resolution(self) -> int:
        return int(self.grid.shape[0])

    @property
    def voxel_size(self) -> torch.Tensor:
        return (self.hi - self.lo) / (self.resolution - 1)

    def normalized(self, points: torch.Tensor) -> torch.Tensor:
        """World points (P, 3) -> grid_sample coordinates in [-1, 1] (P, 3) ordered (x, y, z)."""
        return 2.0 * (points - self.lo) / (self.hi - self.lo) - 1.0

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """Trilinearly interpolated SDF (P,) at points (P, 3); differentiable w.r.t. ``points``.

        Points outside the box read the clamped border value (kept >= 0: the box encloses the
        surface with padding, so anything beyond it is outside) plus their distance to the box.
        """
        g = self.normalized(points).to(self.grid.dtype)
        vals = F.grid_sample(self.grid[None, None], g.view(1, -1, 1, 1, 3), mode="bilinear",
                             padding_mode="border", align_corners=True).view(-1)
        beyond = (g.abs() - 1.0).clamp_min(0.0) * (0.5 * (self.hi - self.lo))  # (P, 3) metres past the box
        outside = (beyond > 0).any(dim=1)
        return torch.where(outside, vals.clamp_min(0.0) + beyond.norm(dim=1), vals)

    @staticmethod
    def grid_points(lo: torch.Tensor, hi: torch.Tensor, resolution: int) -> torch.Tensor:
        """Voxel-centre positions (R, R, R, 3) [z, y, x] -> (x, y, z) world coordinates."""
        axes = [torch.linspace(float(lo[i]), float(hi[i]), resolution) for i in range(3)]
        zz, yy, xx = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        return torch.stack([xx, yy, zz], dim=-1)

    @staticmethod
    def from_samples(points: torch.Tensor, normals: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
                     resolution: int = 32, k: int = 8, method: str = "auto",
                     winding: tuple[torch.Tensor, torch.Tensor, float] | None = None) -> "VoxelSDF":
        """Grid SDF over [lo, hi] from surface samples (see :func:`sdf_from_samples`)."""
        lo, hi = lo.detach().float(), hi.detach().float()
        pts = VoxelSDF.grid_points(lo, hi, resolution).to(points.device)
        vals = sdf_from_samples(pts.view(-1, 3), points, normals, k=k, method=method, winding=winding)
        return VoxelSDF(grid=vals.view(resolution, resolution, resolution), lo=lo.to(points.device),
                        hi=hi.to(points.device))

    @staticmethod
    def from_mesh(vertices: torch.Tensor, faces: torch.Tensor, resolution: int = 32, padding: float = 0.05,
                  n_samples: int = 20000, lo: torch.Tensor | None = None, hi: torch.Tensor | None = None,
                  generator: torch.Generator | None = None, method: str = "auto") -> "VoxelSDF":
        """SDF of a mesh over its bounding box grown by ``padding`` (relative to the bbox diagonal),
        or over an explicit box ``lo``/``hi``."""
        v = vertices.detach().float()
        if lo is None or hi is None:
            vlo, vhi = v.min(0).values, v.max(0).values
            pad = padding * float((vhi - vlo).norm())
            lo, hi = vlo - pad, vhi + pad
        samples = SurfaceSamples.draw(v, faces, n_samples, generator)
        pts, nrm = samples.points_normals(v, faces)
        return VoxelSDF.from_samples(pts, nrm, lo, hi, resolution, method=method,
                                     winding=(pts, nrm, samples.area_each(v, faces)))


# ---- slow references ------------------------------------------------------------------------

def point_triangle_distance(points: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Exact distances (P, T) from points (P, 3) to triangles (T, 3, 3): plane distance when the
    projection falls inside, else the nearest of the three edge segments."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = torch.linalg.cross(b - a, c - a)
    n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-20)
    ap = points[:, None, :] - a[None]  # (P, T, 3)
    h = (ap * n[None]).sum(-1)  # (P, T)
    proj = points[:, None, :] - h[..., None] * n[None]

    def inside_edge(u, v):
        return (torch.linalg.cross(v - u, proj - u, dim=-1) * n[None]).sum(-1) >= 0

    inside = inside_edge(a[None], b[None]) & inside_edge(b[None], c[None]) & inside_edge(c[None], a[None])

    def seg(u, v):
        d = v - u
        s = ((points[:, None, :] - u[None]) * d[None]).sum(-1) / (d * d).sum(-1).clamp_min(1e-20)[None]
        closest = u[None] + s.clamp(0, 1)[..., None] * d[None]
        return (points[:, None, :] - closest).norm(dim=-1)

    edge = torch.minimum(torch.minimum(seg(a, b), seg(b, c)), seg(c, a))
    return torch.where(inside, h.abs(), edge)


def winding_number(points: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Generalized winding number (P,) of triangles (T, 3, 3) at points (Van Oosterom–Strackee)."""
    a, b, c = (tri[None, :, i] - points[:, None, :] for i in range(3))
    la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
    det = (a * torch.linalg.cross(b, c, dim=-1)).sum(-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return (2.0 * torch.atan2(det, den)).sum(1) / (4.0 * torch.pi)


def exact_sdf(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """Reference SDF (P,): exact unsigned distance, inside where the winding number > 0.5."""
    tri = vertices.detach().double()[faces]
    out = []
    for i in range(0, points.shape[0], chunk):
        p = points[i:i + chunk].detach().double()
        d = point_triangle_distance(p, tri).min(dim=1).values
        w = winding_number(p, tri)
        out.append(torch.where(w > 0.5, -d, d))
    return torch.cat(out).float()


def trilinear_reference(sdf: VoxelSDF, points: torch.Tensor) -> torch.Tensor:
    """Hand-written trilinear interpolation matching :meth:`VoxelSDF.query` (points inside the box)."""
    r = sdf.resolution
    u = (points - sdf.lo) / (sdf.hi - sdf.lo) * (r - 1)  # (P, 3) continuous voxel coords (x, y, z)
    u = u.clamp(0, r - 1)
    i0 = u.floor().long().clamp(max=r - 2)
    f = u - i0
    out = torch.zeros(points.shape[0], dtype=points.dtype)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                out = out + w * sdf.grid[i0[:, 2] + dz, i0[:, 1] + dy, i0[:, 0] + dx]
    return out
