"""Projection of 3D Gaussians to screen-space splats (shared by every rasterization backend).

Everything here is plain differentiable PyTorch, so gradients reach means, quaternions, scales,
opacities and colours through autograd; the backends only rasterize the resulting 2D splats.

Conventions (match gsplat): OpenCV camera, ``viewmat`` world-to-camera (4, 4), ``K`` (3, 3)
intrinsics in pixels, pixel (row i, column j) has its centre at image coordinates (j + 0.5, i + 0.5).

Anti-aliasing follows Mip-Splatting (Yu et al., CVPR 2024):

* 3D smoothing filter: a per-Gaussian isotropic variance ``filter_3d`` (see
  :func:`stages.core.render.filters.compute_filter_3d`) is added to the 3D covariance,
  ``Sigma3 + f I``, and the opacity is scaled by ``sqrt(det(S^2) / det(S^2 + f I))``.
* 2D Mip filter (``mip_2d=True``): ``MIP_2D_VARIANCE`` = 0.1 px^2 is added to the screen-space
  covariance and the opacity is scaled by ``sqrt(max(det Sigma2 / det(Sigma2 + 0.1 I), 2.5e-5))``.
  With ``mip_2d=False`` the classic 3DGS dilation of 0.3 px^2 is added without compensation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from stages.core.gaussians import Gaussians

MIP_2D_VARIANCE = 0.1  # px^2, Mip-Splatting's 2D Mip filter
DILATION_3DGS = 0.3  # px^2, classic 3DGS screen-space dilation (used when mip_2d=False)
ALPHA_MIN = 1.0 / 255.0  # splats weaker than this at a pixel are skipped
ALPHA_MAX = 0.99  # per-splat alpha clamp
T_MIN = 1e-4  # transmittance early stop
EXTENT_MARGIN = 1e-3  # px added to the exact alpha >= 1/255 footprint (float safety)

# Real spherical-harmonics constants (same as 3DGS / gsplat).
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


@dataclass
class Splats:
    """M visible screen-space splats, in the input's dtype/device.

    index (M,) long: which input Gaussian each splat is.  means2d (M, 2) pixels; conics (M, 3)
    the inverse 2D covariance ``(a, b, c)`` = ``[[a, b], [b, c]]``; opacities (M,) in (0, 1] after
    filter compensation; depths (M,) camera z; features (M, C) composited channels
    (rgb, depth, group one-hots); extents (M, 2) half-size in pixels of the box outside which the
    splat's alpha is < 1/255 (no gradient).
    """

    index: torch.Tensor
    means2d: torch.Tensor
    conics: torch.Tensor
    opacities: torch.Tensor
    depths: torch.Tensor
    features: torch.Tensor
    extents: torch.Tensor

    def __len__(self) -> int:
        return int(self.index.shape[0])


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz (any norm) -> (N, 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def eval_sh_colors(rgb: torch.Tensor, sh_rest: torch.Tensor | None, dirs: torch.Tensor) -> torch.Tensor:
    """View-dependent colour: ``rgb`` (N, 3) is the degree-0 term already in RGB space
    (0.5 + C0 f_dc); ``sh_rest`` (N, K, 3) with K in {3, 8, 15}; ``dirs`` (N, 3) unit view
    directions (camera -> Gaussian).  Returns (N, 3), clamped to >= 0."""
    color = rgb
    if sh_rest is not None and sh_rest.shape[1] > 0:
        k = sh_rest.shape[1]
        if k not in (3, 8, 15):
            raise ValueError(f"sh_rest has {k} coefficients per channel; expected 3, 8 or 15 (SH degree 1-3)")
        x, y, z = (dirs[:, i : i + 1] for i in range(3))
        basis = [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
        if k >= 8:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            basis += [
                SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz, SH_C2[4] * (xx - yy),
            ]
        if k >= 15:
            basis += [
                SH_C3[0] * y * (3 * xx - yy),
                SH_C3[1] * xy * z,
                SH_C3[2] * y * (4 * zz - xx - yy),
                SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
                SH_C3[4] * x * (4 * zz - xx - yy),
                SH_C3[5] * z * (xx - yy),
                SH_C3[6] * x * (xx - 3 * yy),
            ]
        b = torch.cat(basis, dim=-1)  # (N, K)
        color = color + (b[:, :, None] * sh_rest).sum(1)
    return color.clamp_min(0.0)


def project(
    g: Gaussians,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    groups: torch.Tensor | None = None,
    n_groups: int = 0,
    filter_3d: torch.Tensor | None = None,
    mip_2d: bool = True,
    near: float = 0.01,
) -> Splats:
    """Project N Gaussians to the splats that can touch the ``width`` x ``height`` image.

    Culled: centre at camera z <= ``near``, opacity (after compensation) < 1/255, footprint
    entirely off-screen.  Features are ``[r, g, b, z, onehot(groups) (n_groups)]`` -> C = 4 + G.
    """
    dtype, dev = g.means.dtype, g.means.device
    viewmat = viewmat.to(dtype=dtype, device=dev)
    K = K.to(dtype=dtype, device=dev)
    Rw, tw = viewmat[:3, :3], viewmat[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    p_cam = g.means @ Rw.T + tw  # (N, 3)
    z_all = p_cam[:, 2]
    keep = z_all > near
    idx = keep.nonzero().squeeze(1)
    p = p_cam[idx]
    x, y, z = p.unbind(-1)

    # 3D covariance (with the 3D smoothing filter folded into the scales: Sigma + f I = R (S^2 + f) R^T).
    s2 = torch.exp(2 * g.log_scales[idx])  # (M, 3)
    opac = torch.sigmoid(g.opacity_logits[idx])
    if filter_3d is not None:
        f = filter_3d.to(dtype=dtype, device=dev)[idx, None]
        s2_f = s2 + f
        opac = opac * torch.sqrt(torch.prod(s2 / s2_f, dim=-1))
        s2 = s2_f
    Rq = quat_to_rotmat(g.quats[idx])
    M3 = Rw @ Rq  # rotation of the Gaussian in camera axes (M, 3, 3)
    cov_cam = (M3 * s2[:, None, :]) @ M3.transpose(1, 2)

    # EWA: Jacobian of the perspective projection at the (FoV-clamped) mean, as in gsplat.
    lim_x_pos = (width - cx) / fx + 0.3 * width / fx
    lim_x_neg = cx / fx + 0.3 * width / fx
    lim_y_pos = (height - cy) / fy + 0.3 * height / fy
    lim_y_neg = cy / fy + 0.3 * height / fy
    tx = z * torch.clamp(x / z, -lim_x_neg, lim_x_pos)
    ty = z * torch.clamp(y / z, -lim_y_neg, lim_y_pos)
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * tx / (z * z), zero, fy / z, -fy * ty / (z * z)], -1).reshape(-1, 2, 3)
    cov2 = J @ cov_cam @ J.transpose(1, 2)  # (M, 2, 2)
    a, b, c = cov2[:, 0, 0], cov2[:, 0, 1], cov2[:, 1, 1]
    if mip_2d:
        det_raw = a * c - b * b
        a, c = a + MIP_2D_VARIANCE, c + MIP_2D_VARIANCE
        det = a * c - b * b
        opac = opac * torch.sqrt(torch.clamp(det_raw / det, min=2.5e-5))
    else:
        a, c = a + DILATION_3DGS, c + DILATION_3DGS
        det = a * c - b * b
    conics = torch.stack([c / det, -b / det, a / det], -1)

    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)

    # Footprint: alpha = opac * exp(-q/2) >= 1/255  <=>  q <= 2 ln(255 opac); its bounding box.
    with torch.no_grad():
        q_max = 2 * torch.log((opac / ALPHA_MIN).clamp_min(1.0))
        ok = (opac >= ALPHA_MIN) & (det > 0)
        r = torch.sqrt(q_max)
        ext = torch.stack([r * torch.sqrt(a.clamp_min(0)), r * torch.sqrt(c.clamp_min(0))], -1) + EXTENT_MARGIN
        mx, my = means2d.unbind(-1)
        ok &= (mx + ext[:, 0] > 0.5) & (mx - ext[:, 0] < width - 0.5)
        ok &= (my + ext[:, 1] > 0.5) & (my - ext[:, 1] < height - 0.5)
        ok &= torch.isfinite(means2d).all(-1) & torch.isfinite(ext).all(-1)
    sel = ok.nonzero().squeeze(1)

    cam_pos = -Rw.T @ tw
    dirs = g.means[idx[sel]] - cam_pos
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sh_rest = g.sh_rest[idx[sel]] if g.sh_rest is not None else None
    color = eval_sh_colors(g.rgb[idx[sel]], sh_rest, dirs)
    feats = [color, z[sel, None]]
    if n_groups > 0:
        onehot = torch.nn.functional.one_hot(groups[idx[sel]], n_groups).to(dtype)
        feats.append(onehot)
    return Splats(
        index=idx[sel],
        means2d=means2d[sel],
        conics=conics[sel],
        opacities=opac[sel],
        depths=z[sel].detach(),
        features=torch.cat(feats, -1),
        extents=ext[sel],
    )


def pixel_ranges(splats: Splats, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Inclusive pixel-index boxes of the splats: ``lo`` (M, 2) and ``hi`` (M, 2) as (x, y) long,
    clamped to the image (pixel j is in the box when its centre j + 0.5 is within the extent)."""
    m = splats.means2d.detach()
    lo = torch.ceil(m - splats.extents - 0.5).long()
    hi = torch.floor(m + splats.extents - 0.5).long()
    lim = torch.tensor([width - 1, height - 1], device=m.device)
    return lo.clamp_min(0).minimum(lim), hi.clamp_min(0).minimum(lim)

