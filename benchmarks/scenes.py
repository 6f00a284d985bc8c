"""Deterministic scenes for the GPU benchmarks and parity tests (tests/cuda): random Gaussians for the
rasterizer, a plane with its LiDAR cloud and MVS priors for the geometric losses."""

from __future__ import annotations

import math

import torch


def random_scene(
    n: int,
    width: int,
    height: int,
    seed: int = 0,
    sh_degree: int = 3,
    footprint_px: tuple[float, float] = (0.5, 6.0),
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
    scene = dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opacities,
        colors=coeffs,
        viewmats=viewmat[None],
        Ks=K[None],
        width=width,
        height=height,
        sh_degree=sh_degree,
    )
    return {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in scene.items()}


RASTER_CASES = [  # (gaussians, width, height, footprint std-dev range in px, rasterize_mode)
    (5_000, 64, 48, (0.3, 1.2), "classic"),
    (20_000, 128, 96, (0.3, 1.2), "classic"),
    (100_000, 320, 240, (0.3, 1.2), "classic"),
    (20_000, 128, 96, (0.5, 6.0), "classic"),
    (20_000, 128, 96, (0.3, 1.2), "antialiased"),
]
"""The scenes on which the torch rasterizer is compared with gsplat's CUDA kernels (tests/cuda) and timed
against them (benchmarks/raster_gpu_parity.py)."""
RASTER_INPUTS = ("means", "quats", "scales", "opacities", "colors")
"""The differentiable inputs of a `random_scene`."""


def render_scene(scene: dict, params: dict, backend: str, mode: str, absgrad: bool = True, render_mode: str = "RGB+ED"):
    """`regsplatfacto.raster.rasterization` of a `random_scene` with the inputs `params` (unpacked,
    SH colours), `means2d`'s gradient retained: `(render, alpha, meta)`."""
    from regsplatfacto.raster import rasterization

    out, alpha, meta = rasterization(
        *(params[k] for k in RASTER_INPUTS),
        scene["viewmats"],
        scene["Ks"],
        scene["width"],
        scene["height"],
        sh_degree=scene["sh_degree"],
        render_mode=render_mode,
        packed=False,
        absgrad=absgrad,
        rasterize_mode=mode,
        backend=backend,
    )
    meta["means2d"].retain_grad()
    return out, alpha, meta


def plane_view(width: int, height: int, factor: int, lidar_points: int, seed: int, device: str):
    """Inputs of `regsplatfacto.losses.geometric_losses` for a camera (submap frame = camera frame)
    facing the slanted plane z = 4 + 0.3 x: noisy rendered depth `[H, W, 1]`, a random coverage mask,
    K, the identity w2c, MVS depth and normal priors at `factor` times the resolution (a fifth of the
    depth invalid); and `lidar_points` LiDAR points on the plane inside the view (on the CPU)."""
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    v, u = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    x = (u - K[0, 2]) / K[0, 0]
    z = 4.0 / (1 - 0.3 * x)  # ray (x, y, 1) * z meets the plane
    depth = (z + 0.05 * torch.randn(z.shape, generator=g))[..., None]
    covered = (torch.rand(z.shape, generator=g) > 0.1)[..., None]
    big = torch.nn.functional.interpolate(z[None, None], scale_factor=factor, mode="nearest")[0, 0]
    depth_prior = torch.where(torch.rand(big.shape, generator=g) > 0.2, big, torch.zeros(())).unsqueeze(-1)
    n = torch.nn.functional.normalize(torch.tensor([0.3, 0.0, -1.0]), dim=0)
    normal_prior = n.expand(*big.shape, 3).clone()
    xs = (torch.rand(lidar_points, generator=g) - 0.5) * 0.9 * width / f
    ys = (torch.rand(lidar_points, generator=g) - 0.5) * 0.9 * height / f
    zs = 4.0 / (1 - 0.3 * xs)
    cloud = torch.stack([xs * zs, ys * zs, zs], -1)
    inputs = (depth, covered, K, torch.eye(4), depth_prior, normal_prior)  # w2c: identity
    return tuple(t.to(device) for t in inputs), cloud
