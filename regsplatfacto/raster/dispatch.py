"""One entry point for rendering Gaussians: gsplat's CUDA kernels for CUDA tensors, the pure-PyTorch
reference everywhere else. Training, evaluation, pose estimation and reports all render through here."""

from __future__ import annotations

from typing import Dict, Literal, Optional, Tuple

from torch import Tensor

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
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = True,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: RenderMode = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    channel_chunk: int = 32,
    covars: Optional[Tensor] = None,
    backend: Backend = "auto",
) -> Tuple[Tensor, Tensor, Dict]:
    """`gsplat.rasterization` (1.4.0 signature and return) on any device.

    `backend="auto"` runs gsplat's CUDA path when `means` is on a CUDA device and
    `rasterization_torch` otherwise; "torch" forces the reference (also on CUDA, for parity
    checks); "gsplat" forces gsplat and raises for CPU tensors. See `rasterization_torch` for
    shapes, frames and the returned `meta`.
    """
    kwargs = dict(
        near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip, eps2d=eps2d, sh_degree=sh_degree,
        packed=packed, tile_size=tile_size, backgrounds=backgrounds, render_mode=render_mode,
        sparse_grad=sparse_grad, absgrad=absgrad, rasterize_mode=rasterize_mode, channel_chunk=channel_chunk,
        covars=covars,
    )  # fmt: skip
    if resolve_backend(backend, means.is_cuda) == "gsplat":
        import gsplat  # imported here: nothing of gsplat's CUDA side is loaded on CPU-only paths

        return gsplat.rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs)
    return rasterization_torch(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs)
