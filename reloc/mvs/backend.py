"""What every MVS backend takes and returns (plane sweep, MVSAnywhere): one reference view and its
source views in, a metric z-depth map and its validity mask out, at the reference's resolution."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class View:
    """One posed keyframe as the backends see it."""

    name: str
    image: np.ndarray  # [H, W, 3] float32 RGB in [0, 1]
    K: np.ndarray  # [3, 3] pixels, pixel centres at +0.5
    c2w_cv: np.ndarray  # [4, 4] camera-to-submap, OpenCV camera axes, metres


@dataclass(frozen=True)
class SceneBounds:
    """What the submap's LiDAR says about the scene in a reference view (reloc.mvs.bounds)."""

    near: float  # z-depth range, metres
    far: float
    ground_normal_cv: np.ndarray | None = None  # [3] unit normal of the ground plane fitted to the in-view
    # LiDAR, reference camera frame (OpenCV), pointing from the camera down into the ground
    ground_offsets: tuple[float, float] | None = None  # camera-to-plane distances along that normal, metres


@dataclass(frozen=True)
class DepthPrediction:
    depth: np.ndarray  # [H, W] float32 z-depth in metres along the reference's OpenCV z axis; 0 = invalid
    valid: np.ndarray  # [H, W] bool


class MVSBackend(Protocol):
    name: str

    def predict(self, ref: View, sources: list[View], bounds: SceneBounds | None) -> DepthPrediction:
        """Depth of `ref` from `sources` (best first). `bounds` from the submap's LiDAR, when it has
        one; backends that find their own depth range may ignore it."""
        ...


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """K `[3, 3]` of an image of `from_size` (w, h) for the same image resampled to `to_size`.

    With pixel centres at +0.5 (ours and MVSA's), resampling with `align_corners=False` maps the
    continuous pixel coordinate x to x * (w' / w), so rows 0 and 1 of K scale and nothing shifts.
    """
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    return np.diag([sx, sy, 1.0]) @ np.asarray(K, dtype=np.float64)
