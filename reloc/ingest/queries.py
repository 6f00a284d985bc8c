"""Ground-truth relevance of a real map's submaps to its query images, with no terrain model: the
rule `reloc-synth` uses (`reloc/world/overlap.py`), in its depth-map form
(`reloc.retrieval.mining.relevance`), with depth drawn from LiDAR.

A keyframe's depth is its submap's aggregated cloud seen from the keyframe, a query's is the scans
recorded within `scan_window_s` of it seen from the query; both through a z-buffer
(`lidar_depth`) at a reduced width (`depth_width`), where the LiDAR's point spacing fills the
pixels. A submap is relevant to a query when its keyframes see at least `overlap_min` of the
query's ground `overlap.near`-`overlap.far` metres away.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from reloc.retrieval.mining import MiningConfig, View
from splatmap.camera import c2w_cv_from_gl, project_points
from splatmap.mapdata import SubmapEntry
from splatmap.submap import Intrinsics, load_submap, read_lidar


@dataclass(frozen=True)
class QueryConfig:
    spacing_m: float = 2.0
    """A query image every this many metres of driving (0: every posed image)."""
    overlap_min: float = 0.5
    """A submap is relevant when its keyframes saw at least this share of the query's ground (reloc-synth's)."""
    overlap: MiningConfig = field(default_factory=MiningConfig)
    """The overlap rule's ranges and tolerances (the query ground 3-20 m away; covisible keyframes)."""
    depth_width: int = 128
    """Width in pixels of the LiDAR depth maps the overlap is computed on."""
    scan_window_s: float = 0.5
    """A query's depth comes from the scans within this many seconds of it."""


def scaled_camera(intr: Intrinsics, width: int) -> tuple[np.ndarray, int, int]:
    """`(K [3, 3], w, h)` of the camera resampled to `width` pixels (pixel centres at +0.5)."""
    s = min(1.0, width / intr.width)
    w, h = max(1, round(intr.width * s)), max(1, round(intr.height * s))
    K = intr.K()
    K[0] *= w / intr.width
    K[1] *= h / intr.height
    return K, w, h


def lidar_depth(points: np.ndarray, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """`[height, width]` z-depth (metres, 0 = none) of points `[N, 3]` seen by a camera
    (camera-to-frame, OpenCV axes; points in the same frame): the nearest point in each pixel, and
    a pixel with none takes the nearest depth of its 3x3 neighbours (the LiDAR's spacing leaves
    one-pixel gaps between its points)."""
    inside, u, v, z = project_points(points, c2w_cv, K, width, height)
    depth = np.full(width * height, np.inf)
    np.minimum.at(depth, v[inside].astype(int) * width + u[inside].astype(int), z[inside])
    depth = depth.reshape(height, width)
    filled = ndimage.minimum_filter(depth, size=3, mode="constant", cval=np.inf)
    depth = np.where(np.isfinite(depth), depth, filled)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def keyframe_views(entries: list[SubmapEntry], cfg: QueryConfig) -> list[View]:
    """Every keyframe of the written submaps as a `View` in the world frame, its depth the submap's
    LiDAR (`lidar_depth` at `cfg.depth_width`); one submap's cloud in memory at a time."""
    views = []
    for entry in entries:
        submap = load_submap(entry.path, check_images=False)
        xyz = read_lidar(submap.lidar_path).astype(np.float64)
        for kf in submap.keyframes:
            K, w, h = scaled_camera(kf.intrinsics, cfg.depth_width)
            c2w_cv = c2w_cv_from_gl(kf.c2w_gl)
            depth = lidar_depth(xyz, c2w_cv, K, w, h)
            views.append(View(entry.name, kf.name, entry.T_world_submap @ c2w_cv, K, depth))
    return views


def relevance_record(overlaps: dict[str, float], covisible: list[View], overlap_min: float) -> dict:
    """A query's `relevant_submaps` (most overlapping first), `overlap` and `covisible_keyframes`
    as queries.json writes them (docs/data_format.md)."""
    relevant = sorted((s for s, o in overlaps.items() if o >= overlap_min), key=lambda s: -overlaps[s])
    return {
        "relevant_submaps": relevant,
        "overlap": {s: round(o, 4) for s, o in sorted(overlaps.items())},
        "covisible_keyframes": [f"{v.submap}/{v.name}" for v in covisible],
    }
