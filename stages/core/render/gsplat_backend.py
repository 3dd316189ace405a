"""The ``gsplat`` backend: CUDA rasterization through ``gsplat.rasterization`` (lazy import).

Mapping of our conventions onto gsplat (>= 1.4):

* scales = exp(log_scales), opacities = sigmoid(logits); the Mip-Splatting 3D filter is folded in
  beforehand (scales = sqrt(s^2 + f), opacities *= sqrt(prod s^2 / prod(s^2 + f))), as gsplat has
  no 3D filter.
* 2D Mip filter -> ``rasterize_mode="antialiased", eps2d=0.1``; without it ``"classic", eps2d=0.3``.
* colours: view-dependent colour evaluated in torch (same SH code as the other backends) and
  passed as post-activation features ``[rgb, onehot(groups)]`` with ``sh_degree=None``;
  ``render_mode="RGB+D"`` appends the accumulated depth, which we normalise exactly as the other
  backends do.  The background is composited here (gsplat gets none).
* Same pixel-centre convention (j + 0.5) and OpenCV viewmat/K; ``near_plane=near``.

Known differences from ``torch``/``cpu`` (all below visual significance): gsplat clamps alpha at
0.999 instead of 0.99, uses its own footprint radius, and does not clamp the 2D compensation
ratio at 2.5e-5.
"""

from __future__ import annotations

from functools import lru_cache

import torch

from stages.core.gaussians import Gaussians
from stages.core.render.project import DILATION_3DGS, MIP_2D_VARIANCE, eval_sh_colors


@lru_cache(maxsize=1)
def gsplat_available() -> bool:
    """True when gsplat imports and CUDA is usable."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:  # ImportError, or a broken CUDA build raising at import
        return False
    return True


def gsplat_arguments(g: Gaussians, viewmat, K, width, height, groups, n_groups, filter_3d, mip_2d, near) -> dict:
    """Keyword arguments for ``gsplat.rasterization`` reproducing our renderer's model."""
    dtype, dev = g.means.dtype, g.means.device
    viewmat = viewmat.to(dtype=dtype, device=dev)
    K = K.to(dtype=dtype, device=dev)
    s2 = torch.exp(2 * g.log_scales)
    opac = torch.sigmoid(g.opacity_logits)
    if filter_3d is not None:
        f = filter_3d.to(dtype=dtype, device=dev)[:, None]
        opac = opac * torch.exp((g.log_scales - 0.5 * torch.log(s2 + f)).sum(-1))
        s2 = s2 + f
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    dirs = g.means + R.T @ t  # means - camera centre (camera centre = -R^T t)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    feats = [eval_sh_colors(g.rgb, g.sh_rest, dirs)]
    if n_groups > 0:
        feats.append(torch.nn.functional.one_hot(groups.long(), n_groups).to(dtype))
    return dict(
        means=g.means,
        quats=g.quats,
        scales=torch.sqrt(s2),
        opacities=opac,
        colors=torch.cat(feats, -1),
        viewmats=viewmat[None],
        Ks=K[None],
        width=width,
        height=height,
        near_plane=near,
        eps2d=MIP_2D_VARIANCE if mip_2d else DILATION_3DGS,
        rasterize_mode="antialiased" if mip_2d else "classic",
        render_mode="RGB+D",
        sh_degree=None,
        packed=False,
        tile_size=16,
        backgrounds=None,
    )


def features_from_gsplat(colors: torch.Tensor, alphas: torch.Tensor, n_groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """gsplat's (1, H, W, 3 + G + 1) colours [rgb, groups, accumulated depth] and (1, H, W, 1) alphas
    -> our (H, W, 4 + G) channels [rgb, depth, groups] and (H, W) transmittance."""
    c = colors[0]
    feat = torch.cat([c[..., :3], c[..., -1:], c[..., 3 : 3 + n_groups]], -1)
    return feat, 1 - alphas[0, ..., 0]


def render_gsplat(g, viewmat, K, width, height, background, groups, n_groups, filter_3d, mip_2d, near):
    from gsplat import rasterization

    from stages.core.render.render import finish

    args = gsplat_arguments(g, viewmat, K, width, height, groups, n_groups, filter_3d, mip_2d, near)
    colors, alphas, meta = rasterization(**args)
    feat, T = features_from_gsplat(colors, alphas, n_groups)
    radii = meta.get("radii")
    n_visible = int((radii > 0).any(-1).sum()) if radii is not None and radii.dim() >= 2 else -1
    return finish(feat, T, background, n_groups, "gsplat", n_visible)
