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
from stages.core.rotations import quat_to_matrix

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
    """The N input Gaussians as screen-space splats, in the input's dtype/device.

    visible (N,) bool: the splat can touch the image (culled ones have finite placeholder values
    and an empty footprint, so every tensor stays aligned with the input and no gather is needed).
    means2d (N, 2) pixels; conics (N, 3) the inverse 2D covariance ``(a, b, c)`` =
    ``[[a, b], [b, c]]``; opacities (N,) in (0, 1] after filter compensation; depths (N,) camera
    z (no grad); features (N, C) composited channels (rgb, depth, group one-hots); extents (N, 2)
    half-size in pixels of the box outside which the splat's alpha is < 1/255 (no grad).
    """

    visible: torch.Tensor
    means2d: torch.Tensor
    conics: torch.Tensor
    opacities: torch.Tensor
    depths: torch.Tensor
    features: torch.Tensor
    extents: torch.Tensor

    def __len__(self) -> int:
        return int(self.visible.shape[0])

    @property
    def n_visible(self) -> int:
        return int(self.visible.sum())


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
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))

    p_cam = g.means @ Rw.T + tw  # (N, 3)
    x, y, z_raw = p_cam.unbind(-1)
    in_front = z_raw > near
    z = torch.where(in_front, z_raw, torch.ones_like(z_raw))  # placeholder keeps culled splats finite

    # 3D covariance R diag(s^2) R^T; the 3D smoothing filter adds f to every s^2 (isotropic).
    s2 = torch.exp(2 * g.log_scales)  # (N, 3)
    opac = torch.sigmoid(g.opacity_logits)
    if filter_3d is not None:
        f = filter_3d.to(dtype=dtype, device=dev)[:, None]
        s2_f = s2 + f
        # sqrt(prod s^2 / prod(s^2 + f)) in log form: finite gradients even for degenerate scales
        opac = opac * torch.exp((g.log_scales - 0.5 * torch.log(s2_f)).sum(-1))
        s2 = s2_f

    # EWA: Jacobian of the perspective projection at the (FoV-clamped) mean, as in gsplat.
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * width / fx, cx / fx + 0.3 * width / fx
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * height / fy, cy / fy + 0.3 * height / fy
    tx = torch.clamp(x / z, -lim_x_neg, lim_x_pos)
    ty = torch.clamp(y / z, -lim_y_neg, lim_y_pos)
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * tx / z, zero, fy / z, -fy * ty / z], -1).reshape(-1, 2, 3)
    # A = J Rw Rq (N, 2, 3); Sigma2 = A diag(s^2) A^T.  Written with broadcasting, not bmm.
    JR = (J.reshape(-1, 3) @ Rw).reshape(-1, 2, 3)
    A = (JR[:, :, :, None] * quat_to_matrix(g.quats)[:, None, :, :]).sum(2)
    a = (A[:, 0] * A[:, 0] * s2).sum(-1)
    b = (A[:, 0] * A[:, 1] * s2).sum(-1)
    c = (A[:, 1] * A[:, 1] * s2).sum(-1)
    if mip_2d:
        det_raw = a * c - b * b
        a, c = a + MIP_2D_VARIANCE, c + MIP_2D_VARIANCE
        det = a * c - b * b
        opac = opac * torch.sqrt(torch.clamp(det_raw / det, min=2.5e-5))
    else:
        a, c = a + DILATION_3DGS, c + DILATION_3DGS
        det = a * c - b * b
    conics = torch.stack([c, -b, a], -1) / det[:, None]
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)

    # Footprint: alpha = opac * exp(-q/2) >= 1/255  <=>  q <= 2 ln(255 opac); its bounding box.
    with torch.no_grad():
        r = torch.sqrt(2 * torch.log((opac / ALPHA_MIN).clamp_min(1.0)))
        ext = torch.stack([r * torch.sqrt(a.clamp_min(0)), r * torch.sqrt(c.clamp_min(0))], -1) + EXTENT_MARGIN
        mx, my = means2d.unbind(-1)
        vis = in_front & (opac >= ALPHA_MIN) & (det > 0)
        vis &= (mx + ext[:, 0] > 0.5) & (mx - ext[:, 0] < width - 0.5)
        vis &= (my + ext[:, 1] > 0.5) & (my - ext[:, 1] < height - 0.5)
        vis &= torch.isfinite(means2d).all(-1) & torch.isfinite(ext).all(-1)

    if g.sh_rest is not None and g.sh_rest.shape[1] > 0:
        cam_pos = -Rw.T @ tw
        dirs = g.means - cam_pos
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        color = eval_sh_colors(g.rgb, g.sh_rest, dirs)
    else:
        color = g.rgb.clamp_min(0.0)
    feats = [color, z[:, None]]
    if n_groups > 0:
        feats.append(torch.nn.functional.one_hot(groups.long(), n_groups).to(dtype))
    return Splats(
        visible=vis,
        means2d=means2d,
        conics=conics,
        opacities=opac,
        depths=z.detach(),
        features=torch.cat(feats, -1),
        extents=ext,
    )


def pixel_ranges(splats: Splats, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Inclusive pixel-index boxes of the splats: ``lo`` (N, 2) and ``hi`` (N, 2) as (x, y) long,
    clamped to the image (pixel j is in the box when its centre j + 0.5 is within the extent).
    Invisible splats get the empty box lo = (0, 0), hi = (-1, -1)."""
    m = splats.means2d.detach()
    vis = splats.visible[:, None]
    lo = torch.ceil(torch.where(vis, m - splats.extents - 0.5, 0.0)).long()
    hi = torch.floor(torch.where(vis, m + splats.extents - 0.5, 0.0)).long()
    lim = torch.tensor([width - 1, height - 1], device=m.device)
    lo, hi = lo.clamp_min(0).minimum(lim), hi.clamp_min(0).minimum(lim)
    return torch.where(vis, lo, 0), torch.where(vis, hi, -1)

