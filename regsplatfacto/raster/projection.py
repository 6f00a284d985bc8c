"""EWA projection of 3D Gaussians into pinhole cameras, with gsplat 1.4.0's semantics.

Frames: `means` are in the world frame; `viewmats` are world-to-camera in OpenCV axes
(x right, y down, z forward); `Ks` are pixel intrinsics whose pixel centres sit at +0.5.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

EPS2D = 0.3
"""gsplat's default blur (pixels squared) added to every 2D covariance; every renderer here and the
densification strategy that measures footprints without it share this value."""


class Projection(NamedTuple):
    """Per-camera projected Gaussians, each `[C, N, ...]`; entries with `radii == 0` are culled."""

    radii: Tensor  # [C, N] int32, ceil(3 sqrt(lambda_max)) of the blurred 2D covariance
    means2d: Tensor  # [C, N, 2] pixel coordinates
    depths: Tensor  # [C, N] camera-space z
    conics: Tensor  # [C, N, 3] upper triangle (a, b, c) of the inverse blurred 2D covariance
    compensations: Tensor | None  # [C, N] sqrt(det(S) / det(S + eps2d I)), antialiased mode


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices `[..., 3, 3]` from (not necessarily unit) wxyz quaternions `[..., 4]`."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(quats.shape[:-1] + (3, 3))


def covariances_world(quats: Tensor, scales: Tensor) -> Tensor:
    """World-frame covariances `[N, 3, 3]` = (R S)(R S)^T from quaternions `[N, 4]` and scales `[N, 3]`."""
    m = quat_to_rotmat(quats) * scales[:, None, :]
    return m @ m.transpose(-1, -2)


def project_gaussians(
    means: Tensor,
    quats: Tensor | None,
    scales: Tensor | None,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    eps2d: float = EPS2D,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    calc_compensations: bool = False,
    covars: Tensor | None = None,
) -> Projection:
    """Project Gaussians `means [N,3]`, `quats [N,4]`, `scales [N,3]` into cameras
    `viewmats [C,4,4]` (world-to-camera, OpenCV) with intrinsics `Ks [C,3,3]`.

    As gsplat 1.4.0: the Jacobian is evaluated at the mean clamped to 1.3x the field of view,
    `eps2d` is added to the 2D covariance (the low-pass filter), the radius is
    `ceil(3 sqrt(lambda_max))`, and a Gaussian is culled when its depth is outside
    `[near_plane, far_plane]`, its blurred determinant is not positive, its radius is at most
    `radius_clip`, or its bounding square misses the image. Explicit world covariances
    `covars [N,3,3]` replace `quats` and `scales` when given.
    """
    rot = viewmats[:, :3, :3]
    trans = viewmats[:, :3, 3]
    means_c = torch.einsum("cij,nj->cni", rot, means) + trans[:, None, :]
    cov_w = covars if covars is not None else covariances_world(quats, scales)
    cov_c = torch.einsum("cij,njk,clk->cnil", rot, cov_w, rot)

    x, y, z = means_c.unbind(-1)
    depth_ok = (z >= near_plane) & (z <= far_plane)
    # Culled entries never reach the image, but their gradients must stay finite (0 * inf = nan).
    z = torch.where(depth_ok, z, torch.ones_like(z))
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    tx = z * torch.clamp(x / z, min=-(cx / fx + 0.3 * tan_fovx), max=(width - cx) / fx + 0.3 * tan_fovx)
    ty = z * torch.clamp(y / z, min=-(cy / fy + 0.3 * tan_fovy), max=(height - cy) / fy + 0.3 * tan_fovy)
    j00, j11 = fx / z, fy / z
    j02, j12 = -fx * tx / (z * z), -fy * ty / (z * z)
    s00, s01, s02 = cov_c[..., 0, 0], cov_c[..., 0, 1], cov_c[..., 0, 2]
    s11, s12, s22 = cov_c[..., 1, 1], cov_c[..., 1, 2], cov_c[..., 2, 2]
    c00 = j00 * j00 * s00 + 2 * j00 * j02 * s02 + j02 * j02 * s22
    c01 = j00 * j11 * s01 + j00 * j12 * s02 + j02 * j11 * s12 + j02 * j12 * s22
    c11 = j11 * j11 * s11 + 2 * j11 * j12 * s12 + j12 * j12 * s22

    det_orig = c00 * c11 - c01 * c01
    c00, c11 = c00 + eps2d, c11 + eps2d
    det = c00 * c11 - c01 * c01
    det_ok = det > 0
    det_safe = torch.where(det_ok, det, torch.ones_like(det))
    conics = torch.stack([c11 / det_safe, -c01 / det_safe, c00 / det_safe], dim=-1)
    compensations = None
    if calc_compensations:
        compensations = torch.sqrt(torch.clamp(det_orig / det_safe, min=0.0))
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)

    with torch.no_grad():
        b = 0.5 * (c00 + c11)
        v1 = b + torch.sqrt(torch.clamp(b * b - det, min=0.01))
        radius = torch.ceil(3.0 * torch.sqrt(v1))
        u, v = means2d[..., 0], means2d[..., 1]
        visible = (
            depth_ok
            & det_ok
            & (radius > radius_clip)
            & (u + radius > 0)
            & (u - radius < width)
            & (v + radius > 0)
            & (v - radius < height)
        )
        radii = torch.where(visible, radius, torch.zeros_like(radius)).to(torch.int32)
    return Projection(radii, means2d, means_c[..., 2], conics, compensations)
