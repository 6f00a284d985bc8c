"""Multi-view geometric consistency of depth maps (the check of MVSNet / COLMAP fusion): a
reference pixel keeps its depth only if enough neighbouring views agree with it.

For a reference pixel p with depth d: lift it to the submap frame, project it into a neighbour,
read the neighbour's depth there, lift that point and project it back into the reference. The
neighbour agrees when the round trip lands within `max_reprojection_px` of p and the depth it
comes back with is within `max_relative_depth` of d.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from splatmap.camera import points_from_depth


@dataclass(frozen=True)
class ConsistencyConfig:
    min_views: int = 1
    """Neighbours that must agree. With hole filling, 1 covers 62.4 % of `small`'s ground truth
    against 47.3 % with 2, at AbsRel 0.037 against 0.033 (docs/results.md, "MVS priors")."""
    max_reprojection_px: float = 1.0
    """Round-trip pixel distance, at the reference's resolution."""
    max_relative_depth: float = 0.05
    """|d_back - d| / d."""


def _lift(depth: torch.Tensor, K: torch.Tensor, c2w_cv: torch.Tensor) -> torch.Tensor:
    """Submap-frame points `[H, W, 3]` of a z-depth map `[H, W]`; pixel centres at +0.5."""
    return points_from_depth(depth[..., None], K) @ c2w_cv[:3, :3].T + c2w_cv[:3, 3]


def _project(
    points: torch.Tensor, K: torch.Tensor, c2w_cv: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel coordinates (u, v) and z-depth of submap-frame points `[..., 3]` in a camera."""
    cam = (points - c2w_cv[:3, 3]) @ c2w_cv[:3, :3]
    z = cam[..., 2]
    zs = z.clamp_min(1e-9)
    return K[0, 0] * cam[..., 0] / zs + K[0, 2], K[1, 1] * cam[..., 1] / zs + K[1, 2], z


def agreeing_views(
    ref: int,
    neighbours: list[int],
    depths: list[np.ndarray],
    Ks: list[np.ndarray],
    c2w_cv: list[np.ndarray],
    config: ConsistencyConfig = ConsistencyConfig(),
) -> np.ndarray:
    """How many of `neighbours` agree with each pixel of view `ref`: `[H, W]` int (0 where the
    reference has no depth). depths: z-depth maps `[H_i, W_i]`, 0 = invalid; Ks `[3, 3]`;
    c2w_cv `[4, 4]` camera-to-submap, OpenCV axes."""
    t = lambda a: torch.from_numpy(np.asarray(a, dtype=np.float64))  # noqa: E731  (float64: metric round trips)
    d_ref, K_ref, T_ref = t(depths[ref]), t(Ks[ref]), t(c2w_cv[ref])
    h, w = d_ref.shape
    valid = d_ref > 0
    X = _lift(d_ref, K_ref, T_ref)
    v0, u0 = torch.meshgrid(
        torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij"
    )
    count = torch.zeros(h, w, dtype=torch.int64)
    for j in neighbours:
        d_j, K_j, T_j = t(depths[j]), t(Ks[j]), t(c2w_cv[j])
        hj, wj = d_j.shape
        u, v, z = _project(X, K_j, T_j)
        # the neighbour's depth in the pixel the point falls in (nearest: no blending across edges)
        iu, iv = torch.floor(u).long(), torch.floor(v).long()
        inside = valid & (z > 0) & (iu >= 0) & (iu < wj) & (iv >= 0) & (iv < hj)
        dj = torch.where(inside, d_j[iv.clamp(0, hj - 1), iu.clamp(0, wj - 1)], torch.zeros_like(z))
        # lift the neighbour's surface along the same ray and bring it back into the reference
        cam_j = torch.stack([(u - K_j[0, 2]) / K_j[0, 0] * dj, (v - K_j[1, 2]) / K_j[1, 1] * dj, dj], -1)
        back = cam_j @ T_j[:3, :3].T + T_j[:3, 3]
        ub, vb, zb = _project(back, K_ref, T_ref)
        reproj = torch.hypot(ub - u0, vb - v0)
        rel = (zb - d_ref).abs() / d_ref.clamp_min(1e-9)
        count += (inside & (dj > 0) & (reproj < config.max_reprojection_px) & (rel < config.max_relative_depth)).long()
    return count.numpy()


def filter_depths(
    depths: list[np.ndarray],
    Ks: list[np.ndarray],
    c2w_cv: list[np.ndarray],
    sources: list[list[int]],
    config: ConsistencyConfig = ConsistencyConfig(),
) -> list[np.ndarray]:
    """Each depth map with the pixels that fewer than `min_views` of its sources agree with set to 0."""
    return [
        np.where(agreeing_views(i, sources[i], depths, Ks, c2w_cv, config) >= config.min_views, depths[i], 0.0).astype(
            np.float32
        )
        for i in range(len(depths))
    ]
