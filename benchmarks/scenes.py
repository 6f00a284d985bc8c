"""Deterministic random Gaussian scenes for rasterizer benchmarks and parity checks."""

from __future__ import annotations

import math

import torch


def random_scene(
    n: int, width: int, height: int, seed: int = 0, sh_degree: int = 3, footprint_px: tuple[float, float] = (0.5, 6.0),
    device: str = "cpu",
):
    """`n` Gaussians spread through the view frustum of one camera at the origin (OpenCV axes),
    2-8 m deep, with footprints of a few pixels to a few tens of pixels, SH colours of
    `sh_degree`, and a 60-degree horizontal field of view. Returns a dict of rasterization inputs."""
    g = torch.Generator().manual_seed(seed)
    f = 0.5 * width / math.tan(math.radians(30.0))
    z = 2.0 + 6.0 * torch.rand(n, generator=g)
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    means = torch.stack([(u - width / 2) * z / f, (v - height / 2) * z / f, z], dim=-1)
    # World-space size ~ 0.5-6 px at that depth, at the rendered resolution.
    px = torch.exp(torch.empty(n, 3).uniform_(math.log(footprint_px[0]), math.log(footprint_px[1]), generator=g))
    scales = px * z[:, None] / f
    quats = torch.randn(n, 4, generator=g)
    opacities = torch.rand(n, generator=g) * 0.9 + 0.05
    coeffs = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g) * 0.2
    coeffs[:, 0] = torch.rand(n, 3, generator=g) * 2.0 - 1.0
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    # A camera slightly rotated and shifted so that the view matrix is not trivial.
    a = math.radians(3.0)
    R = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    viewmat = torch.eye(4)
    viewmat[:3, :3] = R
    viewmat[:3, 3] = torch.tensor([0.05, -0.02, 0.1])
    scene = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=coeffs,
                 viewmats=viewmat[None], Ks=K[None], width=width, height=height, sh_degree=sh_degree)  # fmt: skip
    return {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in scene.items()}
