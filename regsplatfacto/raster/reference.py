"""Pure-PyTorch Gaussian rasterizer with the call, return and semantics of `gsplat.rasterization`
(gsplat 1.4.0) for everything splatfacto and this project use. Runs on any device, CPU included."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from .composite import composite
from .projection import EPS2D, project_gaussians
from .sh import sh_to_rgb

RenderMode = Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"]


def rasterization_torch(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = EPS2D,
    sh_degree: int | None = None,
    packed: bool = True,
    tile_size: int = 16,
    backgrounds: Tensor | None = None,
    render_mode: RenderMode = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    channel_chunk: int = 32,
    distributed: bool = False,
    camera_model: Literal["pinhole", "ortho", "fisheye"] = "pinhole",
    covars: Tensor | None = None,
) -> tuple[Tensor, Tensor, dict]:
    """Render Gaussians into C pinhole cameras; see `gsplat.rasterization` for the arguments.

    Shapes: `means [N,3]` (world), `quats [N,4]` (wxyz, any norm), `scales [N,3]`, `opacities [N]`,
    `colors [N,D]` or `[C,N,D]` (post-activation, `sh_degree=None`) or SH coefficients `[N,K,3]` /
    `[C,N,K,3]`, `viewmats [C,4,4]` (world-to-camera, OpenCV), `Ks [C,3,3]`, `backgrounds [C,D]`.

    Returns `(render_colors [C,H,W,X], render_alphas [C,H,W,1], meta)`, X = D, 1 or D+1 by
    `render_mode`; depth is camera z ("D": sum w z, "ED": sum w z / sum w). `meta` holds what
    `gsplat.strategy.DefaultStrategy` reads: `means2d` (`.grad`; `.absgrad` when `absgrad`),
    `radii` (`[C,N]` int32, or `[nnz]` packed), `gaussian_ids`/`camera_ids` (packed), `depths`,
    `conics`, `opacities`, `width`, `height`, `n_cameras`, `tile_size`, `tile_width`, `tile_height`.
    gsplat's tile-intersection buffers (`isect_ids`, `flatten_ids`, ...) have no counterpart here;
    `pairs` (the composited Gaussian-pixel pairs) is this rasterizer's own, reused by
    `render_expected_depth`.

    `channel_chunk` has no effect (all channels are composited at once); `sparse_grad`,
    `distributed` and non-pinhole cameras are not supported and raise.
    """
    if camera_model != "pinhole":
        raise NotImplementedError(f"the torch rasterizer supports camera_model='pinhole' only, got {camera_model!r}")
    if sparse_grad or distributed:
        raise NotImplementedError("the torch rasterizer supports neither sparse_grad nor distributed rendering")
    if render_mode not in ("RGB", "D", "ED", "RGB+D", "RGB+ED"):
        raise ValueError(f"unknown render_mode {render_mode!r}")
    if rasterize_mode not in ("classic", "antialiased"):
        raise ValueError(f"unknown rasterize_mode {rasterize_mode!r}")
    n, c = means.shape[0], viewmats.shape[0]
    if means.shape != (n, 3) or opacities.shape != (n,) or viewmats.shape != (c, 4, 4) or Ks.shape != (c, 3, 3):
        raise ValueError(
            f"bad shapes: means {tuple(means.shape)}, opacities {tuple(opacities.shape)}, "
            f"viewmats {tuple(viewmats.shape)}, Ks {tuple(Ks.shape)}"
        )

    proj = project_gaussians(
        means,
        quats,
        scales,
        viewmats,
        Ks,
        width,
        height,
        eps2d=eps2d,
        near_plane=near_plane,
        far_plane=far_plane,
        radius_clip=radius_clip,
        calc_compensations=rasterize_mode == "antialiased",
        covars=covars,
    )
    opac = opacities[None, :].expand(c, n)
    if proj.compensations is not None:
        opac = opac * proj.compensations

    if sh_degree is None:
        feats = colors if colors.dim() == 3 else colors[None].expand(c, -1, -1)
    else:
        coeffs = colors if colors.dim() == 4 else colors[None].expand(c, -1, -1, -1)
        rot, trans = viewmats[:, :3, :3], viewmats[:, :3, 3]
        cam_centres = -torch.einsum("cji,cj->ci", rot, trans)  # -R^T t
        feats = sh_to_rgb(sh_degree, means[None] - cam_centres[:, None], coeffs)
    if render_mode in ("D", "ED"):
        feats = proj.depths[..., None]
    elif render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, proj.depths[..., None]], dim=-1)

    radii, means2d, depths, conics = proj.radii, proj.means2d, proj.depths, proj.conics
    camera = torch.arange(c, device=means.device).repeat_interleave(n)
    camera_ids = gaussian_ids = None
    if packed:
        camera_ids, gaussian_ids = torch.nonzero(radii > 0, as_tuple=True)
        radii, means2d, depths = (
            radii[camera_ids, gaussian_ids],
            means2d[camera_ids, gaussian_ids],
            depths[camera_ids, gaussian_ids],
        )
        conics, opac, feats = (
            conics[camera_ids, gaussian_ids],
            opac[camera_ids, gaussian_ids],
            feats[camera_ids, gaussian_ids],
        )
        camera = camera_ids

    render, alphas, pairs = composite(
        means2d, conics, opac, feats, radii, depths, camera, width, height, c, tile_size=tile_size, absgrad=absgrad
    )
    if backgrounds is not None:
        bg = backgrounds
        if render_mode in ("D", "ED"):
            bg = torch.zeros_like(backgrounds[:, :1])
        elif render_mode in ("RGB+D", "RGB+ED"):
            bg = torch.cat([backgrounds, torch.zeros_like(backgrounds[:, :1])], dim=-1)
        render = render + (1.0 - alphas) * bg[:, None, None, :]
    if render_mode in ("ED", "RGB+ED"):
        render = torch.cat([render[..., :-1], render[..., -1:] / alphas.clamp(min=1e-10)], dim=-1)

    meta = {
        "camera_ids": camera_ids,
        "gaussian_ids": gaussian_ids,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "conics": conics,
        "opacities": opac,
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "tile_width": -(-width // tile_size),
        "tile_height": -(-height // tile_size),
        "n_cameras": c,
        "pairs": pairs,
    }
    return render, alphas, meta
