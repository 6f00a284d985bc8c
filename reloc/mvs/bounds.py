"""Scene bounds of a reference view from the submap's LiDAR cloud: the depth range to sweep and
the local ground plane (for ground-parallel sweeping planes)."""

from __future__ import annotations

import numpy as np

from reloc.mvs.backend import SceneBounds
from splatmap.camera import project_points


def bounds_from_lidar(
    lidar: np.ndarray,
    c2w_cv: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    min_points: int = 50,
    margin: float = 1.25,
    near_margin: float = 2.0,
) -> SceneBounds | None:
    """`SceneBounds` of a camera (camera-to-submap, OpenCV axes) from LiDAR points `[N, 3]` (submap
    frame) in its view; None when fewer than `min_points` are in view.

    Depth range: the 1st-99th percentile of the in-view z-depths, the near end divided by
    `near_margin` (a LiDAR's vertical field is often narrower than the camera's: the ground at the
    image's bottom edge is nearer than any LiDAR point), the far end times `margin`. Ground: the
    least-squares plane (smallest principal axis) of the nearer half of the in-view points (distant
    hills would tilt it), its normal oriented from the camera towards the plane, and the range of
    camera-to-point distances along it, widened by `margin`.
    """
    inside, _, _, z = project_points(lidar, c2w_cv, K, width, height)
    if inside.sum() < min_points:
        return None
    zs = z[inside]
    near = max(0.1, float(np.percentile(zs, 1)) / near_margin)
    far = float(np.percentile(zs, 99)) * margin
    cam = (lidar[inside] - c2w_cv[:3, 3]) @ c2w_cv[:3, :3]  # camera frame
    near_half = cam[zs <= np.median(zs)]
    centroid = near_half.mean(0)
    normal = np.linalg.svd(near_half - centroid, full_matrices=False)[2][-1]
    if normal @ centroid < 0:  # the camera (origin) lies on the negative side: n points to the ground
        normal = -normal
    offsets = cam @ normal
    below = offsets[offsets > 0]
    if len(below) < min_points:
        return SceneBounds(near, far)
    lo, hi = float(np.percentile(below, 1)) / margin, float(np.percentile(below, 99)) * margin
    return SceneBounds(near, far, normal.astype(np.float64), (lo, hi))
