"""Accuracy of predicted depth and normal maps against ground truth (synthetic worlds), pooled over
pixels so that frames of any size and coverage add up correctly.

AbsRel = mean |d - d*| / d*, RMSE = sqrt(mean (d - d*)^2) in metres, delta1 = share of pixels with
max(d / d*, d* / d) < 1.25 — all over pixels valid in both; completeness = share of ground-truth
pixels that have a prediction. Normal error: angle between unit normals, over pixels with both.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass
class DepthErrors:
    """Sums over pixels; add frames with `+`, read the metrics with `summary()`."""

    gt_pixels: int = 0
    pixels: int = 0  # valid in both
    abs_rel: float = 0.0
    squared: float = 0.0
    delta1: int = 0
    normal_pixels: int = 0
    normal_angle_deg: float = 0.0
    normal_below_10deg: int = 0

    @classmethod
    def of(
        cls, depth: np.ndarray, gt: np.ndarray, normals: np.ndarray | None = None, gt_normals: np.ndarray | None = None
    ) -> DepthErrors:
        """depth, gt: `[H, W]` z-depth in metres, 0 = invalid; normals `[H, W, 3]` unit, 0 = invalid."""
        if depth.shape != gt.shape:
            raise ValueError(f"depth {depth.shape} and ground truth {gt.shape} differ in size")
        has_gt = gt > 0
        both = has_gt & (depth > 0)
        d, g = depth[both].astype(np.float64), gt[both].astype(np.float64)
        e = cls(
            int(has_gt.sum()),
            int(both.sum()),
            float((np.abs(d - g) / g).sum()),
            float(((d - g) ** 2).sum()),
            int((np.maximum(d / g, g / d) < 1.25).sum()),
        )
        if normals is not None and gt_normals is not None:
            ok = (np.linalg.norm(normals, axis=-1) > 0.5) & (np.linalg.norm(gt_normals, axis=-1) > 0.5)
            cos = np.clip((normals[ok] * gt_normals[ok]).sum(-1), -1.0, 1.0)
            angle = np.degrees(np.arccos(cos))
            e.normal_pixels, e.normal_angle_deg, e.normal_below_10deg = (
                int(ok.sum()),
                float(angle.sum()),
                int((angle < 10).sum()),
            )
        return e

    def __add__(self, other: DepthErrors) -> DepthErrors:
        return DepthErrors(*(getattr(self, f.name) + getattr(other, f.name) for f in fields(self)))

    def summary(self) -> dict:
        n, m = max(self.pixels, 1), max(self.normal_pixels, 1)
        out = {
            "abs_rel": self.abs_rel / n if self.pixels else None,
            "rmse_m": float(np.sqrt(self.squared / n)) if self.pixels else None,
            "delta1": self.delta1 / n if self.pixels else None,
            "completeness": self.pixels / self.gt_pixels if self.gt_pixels else None,
        }
        if self.normal_pixels:
            out["normal_mean_angle_deg"] = self.normal_angle_deg / m
            out["normal_below_10deg"] = self.normal_below_10deg / m
        return out
