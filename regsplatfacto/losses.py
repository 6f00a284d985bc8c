"""Geometric losses of regsplatfacto (paper Sec. III-B), as pure functions.

Frames and shapes: depth maps are z-depth `[H, W, 1]` in metres (OpenCV camera); normal maps are
unit vectors `[H, W, 3]` in the OpenCV camera frame, facing the camera; point clouds are `[N, 3]`
in the submap frame. Validity masks are boolean `[H, W, 1]`.
"""

from __future__ import annotations

import torch
from scipy.spatial import cKDTree
from torch import Tensor


def depth_l1(depth: Tensor, prior: Tensor, valid: Tensor) -> Tensor:
    """L_MVSD: mean |d_GS - d_MVS| over the valid pixels (0 when none is valid)."""
    n = valid.sum()
    return torch.where(n > 0, (depth - prior).abs().masked_fill(~valid, 0.0).sum() / n.clamp_min(1), depth.sum() * 0)


def points_from_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points `[H, W, 3]` (OpenCV) from z-depth `[H, W, 1]` and intrinsics `K [3, 3]`;
    pixel centres at +0.5."""
    h, w = depth.shape[:2]
    v, u = torch.meshgrid(torch.arange(h, device=depth.device, dtype=depth.dtype) + 0.5,
                          torch.arange(w, device=depth.device, dtype=depth.dtype) + 0.5, indexing="ij")  # fmt: skip
    z = depth[..., 0]
    return torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], dim=-1)


def normals_from_depth(depth: Tensor, K: Tensor, valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Camera-frame unit normals `[H, W, 3]` (OpenCV, facing the camera) by central differences of
    the back-projected depth, and where they are defined `[H, W, 1]`: interior pixels whose four
    neighbours are valid (and, if given, `valid` itself)."""
    p = points_from_depth(depth, K)
    dx = p[1:-1, 2:] - p[1:-1, :-2]  # along +u
    dy = p[2:, 1:-1] - p[:-2, 1:-1]  # along +v
    n = torch.cross(dy, dx, dim=-1)  # points towards the camera (-z) for a surface facing it
    n = torch.nn.functional.normalize(n, dim=-1)
    out = torch.zeros_like(p)
    out[1:-1, 1:-1] = n
    ok = torch.zeros(depth.shape, dtype=torch.bool, device=depth.device)
    if valid is None:
        valid = depth > 0
    v = valid[..., 0]
    ok[1:-1, 1:-1, 0] = v[1:-1, 1:-1] & v[1:-1, 2:] & v[1:-1, :-2] & v[2:, 1:-1] & v[:-2, 1:-1]
    return out, ok


def normal_cosine(normals: Tensor, prior: Tensor, valid: Tensor) -> Tensor:
    """L_MVSN: 1 - mean <n_GS, n_MVS> over the valid pixels (both in the same frame; 0 when none is valid)."""
    n = valid.sum()
    cos = (normals * prior).sum(-1, keepdim=True).masked_fill(~valid, 0.0)
    return torch.where(n > 0, 1.0 - cos.sum() / n.clamp_min(1), normals.sum() * 0)


class LidarCloud:
    """A fixed LiDAR cloud `[N, 3]` (submap frame) with a KD-tree for nearest-neighbour matching."""

    def __init__(self, xyz: Tensor):
        self.xyz = xyz
        self.tree = cKDTree(xyz.detach().cpu().numpy())

    def nearest(self, points: Tensor) -> Tensor:
        """The cloud's nearest point `[M, 3]` to each of `points [M, 3]` (no gradient)."""
        _, idx = self.tree.query(points.detach().cpu().numpy())
        return self.xyz.to(points.device)[torch.from_numpy(idx).to(points.device)]


def _reduce(d: Tensor, reduction: str) -> Tensor:
    if reduction == "mean":
        return d.mean()
    if reduction == "sum":
        return d.sum()
    raise ValueError(f"unknown reduction {reduction!r}; expected 'mean' or 'sum'")


def chamfer_accuracy(points: Tensor, lidar: LidarCloud, reduction: str = "mean") -> Tensor:
    """L_acc: distance from each rendered point `[M, 3]` to its nearest LiDAR point, averaged (or
    summed). The match is fixed (KD-tree, no gradient); the distance is differentiable in `points`."""
    if len(points) == 0:
        return points.sum() * 0
    return _reduce((points - lidar.nearest(points)).norm(dim=-1), reduction)


def chamfer_completeness(lidar_points: Tensor, points: Tensor, reduction: str = "mean") -> Tensor:
    """L_comp: distance from each LiDAR point `[K, 3]` to its nearest rendered point `[M, 3]`,
    averaged (or summed), differentiable in `points` (the match is found without gradient)."""
    if len(lidar_points) == 0 or len(points) == 0:
        return points.sum() * 0
    with torch.no_grad():
        if points.is_cuda:
            idx = torch.cdist(lidar_points, points).argmin(dim=1)
        else:
            idx = torch.from_numpy(cKDTree(points.detach().numpy()).query(lidar_points.detach().numpy())[1])
    return _reduce((lidar_points - points[idx]).norm(dim=-1), reduction)


def project(points: Tensor, w2c_cv: Tensor, K: Tensor, width: int, height: int, near: float = 0.1):
    """`(inside [N] bool, pixel column [N], pixel row [N], z [N])` of submap-frame points `[N, 3]`:
    inside = in front of the camera (z > near) and inside its image."""
    pc = points @ w2c_cv[:3, :3].T + w2c_cv[:3, 3]
    z = pc[:, 2]
    zs = z.clamp_min(1e-6)
    u = K[0, 0] * pc[:, 0] / zs + K[0, 2]
    v = K[1, 1] * pc[:, 1] / zs + K[1, 2]
    inside = (z > near) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return inside, u.long().clamp(0, width - 1), v.long().clamp(0, height - 1), z


def chamfer_weight(step: int, start: int = 2000, end: int = 8000, final: float = 5e-5) -> float:
    """The paper's schedule for lambda_Ch: 0 before `start`, a linear ramp to `final` at `end`, then constant."""
    if step < start:
        return 0.0
    if step >= end or end <= start:
        return final
    return final * (step - start) / (end - start)


def subsample(n: int, k: int, generator: torch.Generator | None = None, device=None) -> Tensor:
    """Indices of `min(n, k)` items drawn without replacement."""
    if n <= k:
        return torch.arange(n, device=device)
    return torch.randperm(n, generator=generator, device="cpu")[:k].to(device)


def masked_mean_pool(values: Tensor, valid: Tensor, factor: int) -> tuple[Tensor, Tensor]:
    """Downscale `values [H, W, C]` by `factor` averaging only valid pixels; a cell is valid when
    any of its pixels is. Avoids smearing invalid (zero) depth into its neighbours."""
    if factor == 1:
        return values, valid
    v = valid.to(values.dtype).permute(2, 0, 1)[None]
    x = (values.permute(2, 0, 1)[None] * v)
    num = torch.nn.functional.avg_pool2d(x, factor, ceil_mode=False)
    den = torch.nn.functional.avg_pool2d(v, factor, ceil_mode=False)
    out = (num / den.clamp_min(1e-12))[0].permute(1, 2, 0)
    return out, (den[0].permute(1, 2, 0) > 0)


