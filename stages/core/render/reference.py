"""A naive dense float64 splat renderer, the slow reference the tests compare every backend with:
every Gaussian against every pixel, depth-sorted, with the exact 3DGS compositing rules, written
independently of the fast paths (Jacobian by autograd, rotation by quaternion products)."""

from __future__ import annotations

import torch

from stages.core.gaussians import Gaussians


def _quat_mul(p, q):
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        -1,
    )


def _rotmat(q):
    """(4,) wxyz -> (3, 3) by rotating the basis vectors: R e_k = q e_k q*."""
    q = q / q.norm()
    conj = q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)
    cols = []
    for k in range(3):
        e = torch.zeros(4, dtype=q.dtype)
        e[k + 1] = 1.0
        cols.append(_quat_mul(_quat_mul(q, e), conj)[1:])
    return torch.stack(cols, 1)


def reference_render(g: Gaussians, viewmat, K, width, height, background=None, filter_3d=None, mip_2d=True, near=0.01):
    """Returns (rgb (H, W, 3), alpha (H, W), depth (H, W)); no FoV clamping, so keep means in view."""
    viewmat, K = viewmat.double(), K.double()
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
    pix = torch.stack([xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5], -1)  # (P, 2)
    P = pix.shape[0]

    splats = []
    for i in range(len(g)):
        p = R @ g.means[i].double() + t
        if p[2] <= near:
            continue

        def proj(pc):
            return torch.stack([fx * pc[0] / pc[2] + cx, fy * pc[1] / pc[2] + cy])

        J = torch.autograd.functional.jacobian(proj, p, create_graph=True)
        s2 = torch.exp(2 * g.log_scales[i].double())
        opac = torch.sigmoid(g.opacity_logits[i].double())
        if filter_3d is not None:
            opac = opac * torch.sqrt(torch.prod(s2) / torch.prod(s2 + filter_3d[i].double()))
            s2 = s2 + filter_3d[i].double()
        Rq = _rotmat(g.quats[i].double())
        cov3 = Rq @ torch.diag(s2) @ Rq.T
        cov2 = J @ R @ cov3 @ R.T @ J.T
        eye = torch.eye(2, dtype=torch.float64)
        if mip_2d:
            cov2f = cov2 + 0.1 * eye
            opac = opac * torch.sqrt(torch.clamp(torch.det(cov2) / torch.det(cov2f), min=2.5e-5))
        else:
            cov2f = cov2 + 0.3 * eye
        splats.append((p[2], proj(p), torch.linalg.inv(cov2f), opac, g.rgb[i].double().clamp_min(0)))
    splats.sort(key=lambda s: float(s[0].detach()))

    T = torch.ones(P, dtype=torch.float64)
    color = torch.zeros(P, 3, dtype=torch.float64)
    dep = torch.zeros(P, dtype=torch.float64)
    done = torch.zeros(P, dtype=torch.bool)
    for z, m, conic, opac, rgb in splats:
        d = m[None, :] - pix
        power = -0.5 * torch.einsum("pi,ij,pj->p", d, conic, d)
        alpha = torch.clamp(opac * torch.exp(power), max=0.99)
        valid = (alpha >= 1.0 / 255.0) & ~done
        test_T = T * (1 - alpha)
        stop = valid & (test_T < 1e-4)
        done = done | stop
        contrib = valid & ~stop
        w = torch.where(contrib, alpha * T, torch.zeros_like(T))
        color = color + w[:, None] * rgb
        dep = dep + w * z
        T = torch.where(contrib, test_T, T)
    rgb_img = color.reshape(height, width, 3)
    if background is not None:
        rgb_img = rgb_img + T.reshape(height, width, 1) * background.double()
    alpha_img = (1 - T).reshape(height, width)
    depth = torch.where(alpha_img > 1e-8, dep.reshape(height, width) / alpha_img.clamp_min(1e-8), torch.zeros_like(alpha_img))
    return rgb_img, alpha_img, depth
