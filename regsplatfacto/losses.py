"""Geometric losses of regsplatfacto (paper Sec. III-B), as pure functions; the camera maths they
use is `splatmap.camera`, the LiDAR index `splatmap.lidar`.

Frames and shapes: depth maps are z-depth `[H, W, 1]` in metres (OpenCV camera); normal maps are
unit vectors `[H, W, 3]` in the OpenCV camera frame, facing the camera; point clouds are `[N, 3]`
in the submap frame. Validity masks are boolean `[H, W, 1]`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from scipy.spatial import cKDTree
from torch import Tensor

from splatmap.camera import normals_from_depth, points_from_depth, project
from splatmap.lidar import LidarCloud


def depth_l1(depth: Tensor, prior: Tensor, valid: Tensor) -> Tensor:
    """L_MVSD: mean |d_GS - d_MVS| over the valid pixels (0 when none is valid)."""
    n = valid.sum()
    return torch.where(n > 0, (depth - prior).abs().masked_fill(~valid, 0.0).sum() / n.clamp_min(1), depth.sum() * 0)


def normal_cosine(normals: Tensor, prior: Tensor, valid: Tensor) -> Tensor:
    """L_MVSN: 1 - mean <n_GS, n_MVS> over the valid pixels (both in the same frame; 0 when none is valid)."""
    n = valid.sum()
    cos = (normals * prior).sum(-1, keepdim=True).masked_fill(~valid, 0.0)
    return torch.where(n > 0, 1.0 - cos.sum() / n.clamp_min(1), normals.sum() * 0)


def _reduce(d: Tensor, reduction: str, weights: Tensor | None = None) -> Tensor:
    """Mean or sum of `d [M]` over the entries whose `weights` (bool `[M]`) are set (all if None)."""
    if reduction not in ("mean", "sum"):
        raise ValueError(f"unknown reduction {reduction!r}; expected 'mean' or 'sum'")
    if weights is None:
        return d.mean() if reduction == "mean" else d.sum()
    w = weights.to(d.dtype)
    total = (d * w).sum()
    return total / w.sum().clamp_min(1) if reduction == "mean" else total


def chamfer_accuracy(
    points: Tensor, lidar: LidarCloud, reduction: str = "mean", weights: Tensor | None = None
) -> Tensor:
    """L_acc: distance from each rendered point `[M, 3]` to its nearest LiDAR point, averaged (or
    summed) over the points whose `weights` (bool `[M]`, from `sample_where`) are set. The match is
    fixed (no gradient); the distance is differentiable in `points`."""
    if len(points) == 0:
        return points.sum() * 0
    if weights is not None:  # unset entries are placeholders: match them cheaply (to a cloud point)
        points = torch.where(weights[:, None], points, lidar.on(points.device)[:1])
    return _reduce((points - lidar.nearest(points)).norm(dim=-1), reduction, weights)


def chamfer_completeness(
    lidar_points: Tensor,
    points: Tensor,
    reduction: str = "mean",
    lidar_weights: Tensor | None = None,
    point_weights: Tensor | None = None,
) -> Tensor:
    """L_comp: distance from each LiDAR point `[K, 3]` to its nearest rendered point `[M, 3]`,
    averaged (or summed) over the LiDAR points whose `lidar_weights` are set, matched only to the
    rendered points whose `point_weights` are set; differentiable in `points` (the match is found
    without gradient)."""
    if len(lidar_points) == 0 or len(points) == 0:
        return points.sum() * 0
    with torch.no_grad():
        if points.is_cuda:  # no host sync: placeholders are moved out of reach instead of dropped
            far = torch.full_like(points, 1e6)
            candidates = points if point_weights is None else torch.where(point_weights[:, None], points, far)
            idx = torch.cdist(lidar_points, candidates).argmin(dim=1)
        else:
            keep = torch.arange(len(points)) if point_weights is None else point_weights.nonzero()[:, 0]
            if len(keep) == 0:
                return points.sum() * 0
            idx = keep[cKDTree(points[keep].detach().numpy()).query(lidar_points.detach().numpy())[1]]
    loss = _reduce((lidar_points - points[idx]).norm(dim=-1), reduction, lidar_weights)
    return loss if point_weights is None else torch.where(point_weights.any(), loss, loss * 0)


def chamfer_weight(step: int, start: int = 2000, end: int = 8000, final: float = 5e-5) -> float:
    """The paper's schedule for lambda_Ch: 0 before `start`, a linear ramp to `final` at `end`, then constant."""
    if step < start:
        return 0.0
    if step >= end or end <= start:
        return final
    return final * (step - start) / (end - start)


def sample_where(mask: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """`k` indices into a boolean `mask [N]`, drawn uniformly without replacement among its True
    entries, and which of them are True `[k]` (all of them unless fewer than `k` are; the rest are
    placeholders to be masked out). Fixed-size, so it needs no host sync on a GPU, unlike boolean
    indexing."""
    k = min(k, mask.numel())
    key = torch.rand(mask.shape, device=mask.device) + mask.to(torch.float32)  # True entries rank first
    idx = key.topk(k, sorted=False).indices
    return idx, mask[idx]


def masked_mean_pool(values: Tensor, valid: Tensor, factor: int) -> tuple[Tensor, Tensor]:
    """Downscale `values [H, W, C]` by `factor` averaging only valid pixels; a cell is valid when
    any of its pixels is. Avoids smearing invalid (zero) depth into its neighbours."""
    if factor == 1:
        return values, valid
    v = valid.to(values.dtype).permute(2, 0, 1)[None]
    x = values.permute(2, 0, 1)[None] * v
    num = torch.nn.functional.avg_pool2d(x, factor, ceil_mode=False)
    den = torch.nn.functional.avg_pool2d(v, factor, ceil_mode=False)
    out = (num / den.clamp_min(1e-12))[0].permute(1, 2, 0)
    return out, (den[0].permute(1, 2, 0) > 0)


@dataclass(frozen=True)
class GeometricTerms:
    """Which geometric terms a training step computes, and their settings. Hashable: with the input
    shapes it keys the step's CUDA graph (regsplatfacto/graphs.py)."""

    depth_weight: float = 0.0
    """lambda_MVSD (0: no MVS depth term)."""
    normal_weight: float = 0.0
    """lambda_MVSN (0: no MVS normal term)."""
    chamfer: bool = False
    """Compute the (unweighted) symmetric LiDAR Chamfer term."""
    factor: int = 1
    """Downscale of the rendered view against the full-resolution priors."""
    chamfer_samples: int = 4096
    chamfer_reduction: str = "sum"
    completeness_weight: float = 1.0

    @property
    def names(self) -> tuple[str, ...]:
        """Loss-dict names of the terms `geometric_losses` returns, in its order."""
        on = (
            ("mvs_depth", self.depth_weight > 0),
            ("mvs_normal", self.normal_weight > 0),
            ("lidar_chamfer", self.chamfer),
        )
        return tuple(name for name, active in on if active)


def geometric_losses(
    terms: GeometricTerms,
    lidar: LidarCloud | None,
    depth: Tensor,
    covered: Tensor,
    K: Tensor,
    w2c_cv: Tensor,
    *priors: Tensor,
) -> tuple[Tensor, ...]:
    """The geometric terms of one rendered view, in the order of `terms.names`: the weighted MVS
    depth L1 and normal cosine, and the unweighted Chamfer term (its weight follows the schedule).

    `depth [h, w, 1]` rendered z-depth and `covered [h, w, 1]` its pixels dense enough to take part;
    `K [3, 3]` the intrinsics at that resolution; `w2c_cv [4, 4]` world-to-camera (OpenCV axes);
    `priors`: the full-resolution MVS depth `[H, W, 1]` (if `terms.depth_weight`), then normals
    `[H, W, 3]` (if `terms.normal_weight`), pooled here by `terms.factor`. Fixed shapes throughout
    and no host sync on a GPU, so the whole function can be captured in a CUDA graph."""
    out, priors = [], list(priors)
    if terms.depth_weight > 0:
        prior = priors.pop(0)
        prior, valid = masked_mean_pool(prior, prior > 0, terms.factor)
        out.append(terms.depth_weight * depth_l1(depth, prior, valid & covered))
    if terms.normal_weight > 0:
        prior = priors.pop(0)
        prior, valid = masked_mean_pool(prior, prior.norm(dim=-1, keepdim=True) > 0.5, terms.factor)
        normals, ok = normals_from_depth(depth, K, covered)
        out.append(
            terms.normal_weight * normal_cosine(normals, torch.nn.functional.normalize(prior, dim=-1), ok & valid)
        )
    if terms.chamfer:
        if lidar is None:
            raise ValueError("the Chamfer term needs the submap's LiDAR cloud")
        out.append(view_chamfer(terms, lidar, depth, covered, K, w2c_cv))
    return tuple(out)


def view_chamfer(
    terms: GeometricTerms, lidar: LidarCloud, depth: Tensor, covered: Tensor, K: Tensor, w2c_cv: Tensor
) -> Tensor:
    """Symmetric Chamfer between the rendered-depth points of one view and the LiDAR cloud:
    accuracy (rendered -> LiDAR) + lambda_comp x completeness (in-view LiDAR -> rendered), over
    `terms.chamfer_samples` points of each side (fixed-size samples with masks: no host sync)."""
    h, w = depth.shape[:2]
    pick, pick_ok = sample_where(covered.reshape(-1), terms.chamfer_samples)
    R = w2c_cv[:3, :3].T  # camera-to-submap rotation
    pts = points_from_depth(depth, K).reshape(-1, 3)[pick] @ R.T - R @ w2c_cv[:3, 3]
    acc = chamfer_accuracy(pts, lidar, terms.chamfer_reduction, pick_ok)
    cloud = lidar.on(depth.device)
    inside, u, v, z = project(cloud, w2c_cv, K, w, h)
    # LiDAR points well behind the rendered surface are hidden from this view: they would drag
    # the near surface to the far one. Points where nothing is rendered yet stay.
    d = depth.detach()[v, u, 0]
    seen = inside & (~covered[v, u, 0] | (z <= 1.2 * d + 0.3))
    lidar_pick, lidar_ok = sample_where(seen, terms.chamfer_samples)
    comp = chamfer_completeness(cloud[lidar_pick], pts, terms.chamfer_reduction, lidar_ok, pick_ok)
    return acc + terms.completeness_weight * comp
