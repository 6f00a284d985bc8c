"""Our weights-free MVS backend: a plane sweep over inverse depth in torch (CPU or CUDA).

For a reference view and its sources:
1. fronto-parallel planes at `num_planes` inverse depths between the near and far bound;
2. every source image warped onto each plane (exact per-pixel reprojection, bilinear sampling);
3. matching cost 1 - ZNCC over a `window` x `window` patch of grey values (robust to the gain
   and offset changes of low sun and auto-exposure), per source;
4. per pixel and plane, the mean of the `best_k` lowest source costs (a source that is occluded
   or out of view there does not spoil the match: Kang et al., CVPR 2001);
5. cost aggregation by semi-global matching along 4 scan directions (Hirschmüller, PAMI 2008):
   smoothness in inverse-depth label space fills weakly textured ground;
6. winner-takes-all on the aggregated costs, then a parabola through the matching costs of the
   neighbouring planes (sub-plane refinement);
7. rejection of pixels whose own matching cost at the chosen depth is poor, of textureless
   reference patches, of depths stuck at the sweep's ends, and of speckles: small connected
   regions whose depth jumps from their surroundings (OpenCV's `filterSpeckles`, as stereo SGM
   pipelines do; on the synthetic worlds this removes most gross errors).
The multi-view geometric-consistency filter runs afterwards over a whole submap
(`reloc.mvs.consistency`), since it needs the neighbours' depths.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from reloc.mvs.backend import DepthPrediction, SceneBounds, View, scale_intrinsics
from splatmap.camera import points_from_depth


@dataclass(frozen=True)
class PlaneSweepConfig:
    num_planes: int = 128
    """Inverse-depth hypotheses between near and far."""
    window: int = 7
    """ZNCC patch side, pixels at the working resolution (odd)."""
    best_k: int = 3
    """Per pixel and plane, the mean of this many lowest source costs."""
    sgm_p1: float = 0.05
    """SGM penalty for a change of one plane between neighbours (cost units: 1 - ZNCC)."""
    sgm_p2: float = 0.6
    """SGM penalty for a larger jump (depth discontinuities)."""
    max_cost: float = 0.6
    """Keep a pixel only if its best-k cost at the chosen depth is below this (ZNCC above 0.4)."""
    min_std: float = 0.01
    """Reference patches with a grey-value standard deviation below this (images in [0, 1]) are
    textureless: no depth there."""
    max_side: int = 0
    """Sweep at a reduced resolution whose long side is at most this (0: full resolution); the
    depth is upsampled back to the reference's size."""
    speckle_size: float = 0.01
    """Connected regions (neighbours within `speckle_max_diff` planes) smaller than this share of
    the image are removed (0 disables)."""
    speckle_max_diff: float = 2.0
    """In planes of the fronto-parallel sweep."""
    ground_planes: bool = True
    """Also sweep planes parallel to the LiDAR ground plane (multi-direction sweep, Gallup et al.,
    CVPR 2007) and keep, per pixel, the family with the lower aggregated cost: oblique ground seen
    from a rover warps badly under fronto-parallel planes."""
    chunk: int = 16
    """Planes warped per batch (memory against speed)."""
    device: str = "auto"
    """auto: CUDA when available."""


def _grey(image: np.ndarray, size: tuple[int, int], device) -> torch.Tensor:
    """`[1, 1, h, w]` luma of an `[H, W, 3]` image in [0, 1], area-resized to size (h, w)."""
    t = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32)).to(device)
    g = (t @ torch.tensor([0.299, 0.587, 0.114], device=device))[None, None]
    return g if g.shape[-2:] == size else F.interpolate(g, size=size, mode="area")


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k x k window `[..., h, w]` (edges replicated), separable running sums: O(1) per
    pixel in k, and far faster on a CPU than a stride-1 average pool."""
    r = k // 2
    x = F.pad(x, (r, r, r, r), mode="replicate")
    for dim in (-1, -2):
        c = F.pad(x.cumsum(dim), (1, 0) if dim == -1 else (0, 0, 1, 0))
        x = (c.narrow(dim, k, c.shape[dim] - k) - c.narrow(dim, 0, c.shape[dim] - k)) / k
    return x


def sgm_aggregate(cost: torch.Tensor, p1: float, p2: float) -> torch.Tensor:
    """Semi-global aggregation of a cost volume `[D, h, w]` along the 4 axis-aligned scan
    directions; returns the mean of the 4 path costs `[D, h, w]`."""
    total = torch.zeros_like(cost)
    for dim in (2, 1):  # along rows (x), then along columns (y)
        for flip in (False, True):
            c = cost.flip(dim) if flip else cost
            c = c if dim == 2 else c.transpose(1, 2)  # scan along the last axis: [D, lines, steps]
            paths = torch.empty_like(c)
            big = torch.full_like(c[:1, :, 0], float("inf"))
            prev = c[..., 0]
            paths[..., 0] = prev
            for s in range(1, c.shape[-1]):
                best = prev.min(0, keepdim=True).values
                step = torch.cat([big, prev[:-1]]), torch.cat([prev[1:], big])
                prev = c[..., s] + torch.minimum(torch.minimum(prev, torch.minimum(*step) + p1), best + p2) - best
                paths[..., s] = prev
            paths = paths if dim == 2 else paths.transpose(1, 2)
            total += paths.flip(dim) if flip else paths
    return total / 4


class PlaneSweepBackend:
    """`MVSBackend` by plane sweep; see the module docstring for the steps."""

    name = "planesweep"

    def __init__(self, config: PlaneSweepConfig = PlaneSweepConfig()):
        self.config = config
        self.device = torch.device(
            "cuda"
            if config.device == "auto" and torch.cuda.is_available()
            else ("cpu" if config.device == "auto" else config.device)
        )

    def predict(self, ref: View, sources: list[View], bounds: SceneBounds | None) -> DepthPrediction:
        if bounds is None:
            raise ValueError(
                f"{ref.name}: the plane sweep needs scene bounds (a depth range); reloc-mvs takes them "
                "from the submap's LiDAR cloud, which has too few points in this view"
            )
        if not 0 < bounds.near < bounds.far:
            raise ValueError(f"{ref.name}: invalid depth range ({bounds.near}, {bounds.far})")
        if not sources:
            raise ValueError(f"{ref.name}: no source views")
        cfg, dev = self.config, self.device
        H, W = ref.image.shape[:2]
        s = min(1.0, cfg.max_side / max(H, W)) if cfg.max_side else 1.0
        h, w = max(1, round(H * s)), max(1, round(W * s))
        K_ref = scale_intrinsics(ref.K, (W, H), (w, h))
        grey_ref = _grey(ref.image, (h, w), dev)
        src_imgs, src_K = [], []
        for v in sources:
            Hs, Ws = v.image.shape[:2]
            hs, ws = max(1, round(Hs * s)), max(1, round(Ws * s))
            src_imgs.append(_grey(v.image, (hs, ws), dev))
            src_K.append(scale_intrinsics(v.K, (Ws, Hs), (ws, hs)))
        unit = torch.ones(h, w, 1, dtype=torch.float64, device=dev)
        rays = points_from_depth(unit, torch.from_numpy(K_ref).to(dev)).reshape(-1, 3).T  # [3, P] ref camera, z = 1

        # Plane families n . X = 1 / q: fronto-parallel (n = z, q = inverse depth) and, with a
        # ground estimate, ground-parallel (q = inverse height above the plane), where flat ground
        # is one label and SGM's smoothness holds exactly.
        families = [(torch.ones(h * w, device=dev), 1.0 / bounds.near, 1.0 / bounds.far)]
        if cfg.ground_planes and bounds.ground_normal_cv is not None:
            n = torch.from_numpy(np.asarray(bounds.ground_normal_cv, dtype=np.float64)).to(dev)
            lo, hi = bounds.ground_offsets
            families.append(((n @ rays).float(), 1.0 / lo, 1.0 / hi))
        best = None
        for along, q0, q1 in families:
            q = torch.linspace(q0, q1, cfg.num_planes, device=dev)
            cost = self._cost_volume(
                grey_ref, rays, ref.c2w_cv, along, q, bounds, src_imgs, src_K, [v.c2w_cv for v in sources]
            )
            agg = sgm_aggregate(torch.nan_to_num(cost, nan=2.0), cfg.sgm_p1, cfg.sgm_p2)
            idx = agg.argmin(0)  # [h, w]
            inner = idx.clamp(1, cfg.num_planes - 2)
            # sub-plane fit on the matching cost itself: SGM's penalties pull a parabola through the
            # aggregated costs towards the label (~0.3 plane of bias on a textured plane)
            raw = torch.where(torch.isfinite(cost), cost, agg)
            c0, cm, cp = (raw.gather(0, (inner + o)[None])[0] for o in (0, -1, 1))
            curvature = cm - 2 * c0 + cp
            offset = torch.where(curvature > 1e-9, 0.5 * (cm - cp) / curvature.clamp_min(1e-9), torch.zeros_like(c0))
            q_fine = q[inner] + offset.clamp(-0.5, 0.5) * (q[1] - q[0])
            depth = 1.0 / (q_fine * along.reshape(h, w)).clamp_min(1e-9)
            match = cost.gather(0, idx[None])[0]
            ok = (idx > 0) & (idx < cfg.num_planes - 1) & torch.isfinite(match)
            ok &= (depth >= bounds.near) & (depth <= bounds.far)
            score = torch.where(ok, agg.gather(0, idx[None])[0], torch.full_like(c0, float("inf")))
            if best is None:
                best = [score, depth, match, ok]
            else:
                better = score < best[0]
                best = [torch.where(better, new, old) for new, old in zip((score, depth, match, ok), best, strict=True)]
        _, depth, match, ok = best
        std = (_box(grey_ref**2, cfg.window) - _box(grey_ref, cfg.window) ** 2).clamp_min(0).sqrt()[0, 0]
        valid = ok & (match < cfg.max_cost) & (std > cfg.min_std)
        if cfg.speckle_size > 0:
            valid &= self._not_speckle(depth, valid, bounds)
        depth = torch.where(valid, depth, torch.zeros_like(depth))
        if (h, w) != (H, W):
            depth, valid = _upsample(depth, valid, (H, W))
        return DepthPrediction(depth.cpu().numpy().astype(np.float32), valid.cpu().numpy())

    def _not_speckle(self, depth: torch.Tensor, valid: torch.Tensor, bounds: SceneBounds) -> torch.Tensor:
        """False on the pixels of connected regions smaller than `speckle_size` of the image."""
        cfg = self.config
        q_near, q_far = 1.0 / bounds.near, 1.0 / bounds.far
        label = (1.0 / depth.clamp_min(1e-9) - q_far) / (q_near - q_far) * (cfg.num_planes - 1)
        fixed = torch.where(valid, 1 + 16 * label, torch.zeros_like(label)).round().cpu().numpy().astype(np.int16)
        size = int(cfg.speckle_size * depth.numel())
        cv2.filterSpeckles(fixed, 0, size, int(16 * cfg.speckle_max_diff))  # in place; 0 = removed
        return torch.from_numpy(fixed > 0).to(depth.device)

    def _cost_volume(self, grey_ref, rays, c2w_ref, along, q, bounds, src_imgs, src_K, src_c2w) -> torch.Tensor:
        """Best-k mean of the per-source 1 - ZNCC for the planes n . X = 1 / q_i, `[D, h, w]`; NaN
        where no source sees the patch or the plane meets the ray outside the depth range.
        along: `[P]` n . ray per pixel (the ray's z = 1), so the plane's depth there is 1 / (q along)."""
        cfg, dev = self.config, self.device
        h, w = grey_ref.shape[-2:]
        mu_r = _box(grey_ref, cfg.window)
        var_r = (_box(grey_ref**2, cfg.window) - mu_r**2).clamp_min(cfg.min_std**2)
        # x_src(d) = d * A + b in homogeneous source pixels, A = K_s R_sr rays, b = K_s t_sr
        A, b = [], []
        for K_s, T in zip(src_K, src_c2w, strict=True):
            T_sr = np.linalg.inv(T) @ c2w_ref  # ref camera → source camera
            Ks = torch.from_numpy(K_s).to(dev)
            A.append((Ks @ torch.from_numpy(T_sr[:3, :3]).to(dev) @ rays).float())
            b.append((Ks @ torch.from_numpy(T_sr[:3, 3]).to(dev)).float())
        k = min(cfg.best_k, len(src_imgs))
        out = torch.empty(len(q), h, w, device=dev)
        for start in range(0, len(q), cfg.chunk):
            depth = 1.0 / (q[start : start + cfg.chunk, None] * along[None]).clamp_min(1e-9)  # [C, P]
            in_range = ((depth >= bounds.near) & (depth <= bounds.far)).reshape(-1, 1, h, w)
            costs = []
            for img, A_s, b_s in zip(src_imgs, A, b, strict=True):
                hs, ws = img.shape[-2:]
                x = depth[:, None] * A_s[None] + b_s[None, :, None]  # [C, 3, P]
                z = x[:, 2].clamp_min(1e-6)
                grid = torch.stack([2 * x[:, 0] / z / ws - 1, 2 * x[:, 1] / z / hs - 1], -1)  # [C, P, 2]
                seen = (x[:, 2] > 1e-6) & (grid.abs() <= 1).all(-1)
                warped = F.grid_sample(img, grid.reshape(1, -1, w, 2), mode="bilinear", align_corners=False)
                warped = warped.reshape(-1, 1, h, w)  # [C, 1, h, w]
                mu_s = _box(warped, cfg.window)
                var_s = (_box(warped**2, cfg.window) - mu_s**2).clamp_min(cfg.min_std**2)
                cov = _box(warped * grey_ref, cfg.window) - mu_s * mu_r
                zncc = cov / (var_s * var_r).sqrt()
                whole = _box(seen.reshape(-1, 1, h, w).float(), cfg.window) > 0.999  # patch fully in view
                costs.append(torch.where(whole & in_range, 1 - zncc, torch.full_like(zncc, float("nan")))[:, 0])
            c = torch.stack(costs)  # [S, C, h, w]
            best = torch.nan_to_num(c, nan=float("inf")).topk(k, dim=0, largest=False).values
            n = torch.isfinite(best).sum(0)
            mean = torch.where(torch.isfinite(best), best, torch.zeros_like(best)).sum(0) / n.clamp_min(1)
            out[start : start + len(depth)] = torch.where(n > 0, mean, torch.full_like(mean, float("nan")))
        return out


def _upsample(depth: torch.Tensor, valid: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear upsampling of inverse depth from valid pixels only; a pixel stays valid only where
    all the low-resolution pixels it blends are valid."""
    inv = torch.where(valid, 1.0 / depth.clamp_min(1e-9), torch.zeros_like(depth))[None, None]
    m = valid.float()[None, None]
    inv_up = F.interpolate(inv, size=size, mode="bilinear", align_corners=False)[0, 0]
    m_up = F.interpolate(m, size=size, mode="bilinear", align_corners=False)[0, 0]
    ok = m_up > 0.999
    return torch.where(ok, m_up / inv_up.clamp_min(1e-12), torch.zeros_like(inv_up)), ok
