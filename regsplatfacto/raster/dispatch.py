"""One entry point for rendering Gaussians: gsplat's CUDA kernels for CUDA tensors, the pure-PyTorch
reference everywhere else. Training, evaluation, pose estimation and reports all render through here.

`rasterization` renders colours (and depth); `render_expected_depth` renders the depth of an
earlier `rasterization` call's projection in a pass of its own, so that the gradients of the losses
on depth can be told apart from those on colour (regsplatfacto's densification statistic)."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from .composite import composite
from .projection import EPS2D
from .reference import RenderMode, rasterization_torch

Backend = Literal["auto", "gsplat", "torch"]


def resolve_backend(backend: Backend, is_cuda: bool) -> Literal["gsplat", "torch"]:
    """The backend `rasterization` uses for `backend` and tensors on CUDA (`is_cuda`) or not.

    gsplat's CUDA wrappers JIT-compile or crash when handed CPU tensors, so "gsplat" is refused
    for them before any gsplat CUDA function is touched.
    """
    if backend == "auto":
        return "gsplat" if is_cuda else "torch"
    if backend == "gsplat" and not is_cuda:
        raise ValueError("backend='gsplat' needs CUDA tensors; these are on the CPU (use backend='torch' or 'auto')")
    if backend not in ("gsplat", "torch"):
        raise ValueError(f"unknown rasterizer backend {backend!r}; expected 'auto', 'gsplat' or 'torch'")
    return backend


def rasterization(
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
    covars: Tensor | None = None,
    backend: Backend = "auto",
) -> tuple[Tensor, Tensor, dict]:
    """`gsplat.rasterization` (1.4.0 signature and return) on any device.

    `backend="auto"` runs gsplat's CUDA path when `means` is on a CUDA device and
    `rasterization_torch` otherwise; "torch" forces the reference (also on CUDA, for parity
    checks); "gsplat" forces gsplat and raises for CPU tensors. See `rasterization_torch` for
    shapes, frames and the returned `meta`.
    """
    gsplat_backend = resolve_backend(backend, means.is_cuda) == "gsplat"
    if gsplat_backend and sh_degree is not None:
        colors, sh_degree = _sh_colors_gsplat(means, colors, viewmats, sh_degree), None
    kwargs = dict(
        near_plane=near_plane,
        far_plane=far_plane,
        radius_clip=radius_clip,
        eps2d=eps2d,
        sh_degree=sh_degree,
        packed=packed,
        tile_size=tile_size,
        backgrounds=backgrounds,
        render_mode=render_mode,
        sparse_grad=sparse_grad,
        absgrad=absgrad,
        rasterize_mode=rasterize_mode,
        channel_chunk=channel_chunk,
        covars=covars,
    )
    if gsplat_backend:
        import gsplat  # imported here: nothing of gsplat's CUDA side is loaded on CPU-only paths

        return gsplat.rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs)
    return rasterization_torch(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs)


def _sh_colors_gsplat(means: Tensor, coeffs: Tensor, viewmats: Tensor, sh_degree: int) -> Tensor:
    """Colours `[C, N, 3]` from SH coefficients `[N, K, 3]` or `[C, N, K, 3]` seen from the cameras of
    `viewmats [C, 4, 4]` (world-to-camera), as gsplat 1.4's `rasterization` computes them (its SH
    kernel, then `+ 0.5` clamped at 0), but with the camera centres from the rigid inverse in closed
    form: gsplat's `torch.inverse(viewmats)` makes the host wait for the GPU at every call (the
    error check of `linalg.inv`). gsplat evaluates only Gaussians in view; the others get colours
    here too, which no pixel uses."""
    from gsplat import spherical_harmonics

    rot, trans = viewmats[:, :3, :3], viewmats[:, :3, 3]
    centres = -torch.einsum("cji,cj->ci", rot, trans)  # -R^T t  [C, 3]
    dirs = means[None, :, :] - centres[:, None, :]  # [C, N, 3]
    shs = coeffs.expand(len(viewmats), -1, -1, -1) if coeffs.dim() == 3 else coeffs
    return torch.clamp_min(spherical_harmonics(sh_degree, dirs, shs) + 0.5, 0.0)


def render_expected_depth(meta: dict, backend: Backend = "auto") -> tuple[Tensor, Tensor, Tensor]:
    """Expected depth of the Gaussians a `rasterization` call projected, composited in a pass of its own.

    Args:
        meta: the `meta` of a `rasterization` call (either backend, packed or not); its projection
            (`means2d`, `conics`, `opacities`, `depths`, `radii`) and tile lists (gsplat) or pairs
            (torch) are reused, not recomputed.
        backend: as for `rasterization`; it must resolve to the backend that produced `meta`.

    Returns:
        `(depth [C, H, W, 1], alpha [C, H, W, 1], means2d_depth)`: camera z averaged by the
        compositing weights (`sum w z / sum w`, as render mode "ED"), the pass's opacity, and the
        view of `meta["means2d"]` the pass read, with its gradient retained. Its `.grad` after
        the backward is the share of `meta["means2d"].grad` that came through this pass.
    """
    means2d = meta["means2d"].view_as(meta["means2d"])
    if means2d.requires_grad:
        means2d.retain_grad()
    depths, width, height = meta["depths"][..., None], meta["width"], meta["height"]
    if resolve_backend(backend, means2d.is_cuda) == "gsplat":
        if "flatten_ids" not in meta:
            raise ValueError("meta comes from the torch rasterizer; render its depth with backend='torch'")
        from regsplatfacto.upstream import rasterize_to_pixels  # gsplat's, private: loaded on CUDA paths only

        render, alpha = rasterize_to_pixels(means2d, depths, meta)
    else:
        if "flatten_ids" in meta:
            raise ValueError("meta comes from gsplat; render its depth with backend='gsplat' or 'auto'")
        c = meta["n_cameras"]
        camera = meta["camera_ids"]
        if camera is None:  # unpacked [C, N]
            camera = torch.arange(c, device=means2d.device).repeat_interleave(means2d.shape[1])
        render, alpha, _ = composite(
            means2d,
            meta["conics"],
            meta["opacities"],
            depths,
            meta["radii"],
            meta["depths"],
            camera,
            width,
            height,
            c,
            tile_size=meta["tile_size"],
            pairs=meta["pairs"],
        )
    return render / alpha.clamp(min=1e-10), alpha, means2d
