"""Colours for LiDAR points from the keyframes that see them (seed colours for the Gaussians)."""

from __future__ import annotations

import numpy as np
from PIL import Image

from splatmap.camera import c2w_cv_from_gl, project_points
from splatmap.submap import Keyframe

CELL_PX = 4  # z-buffer cell size for the visibility test


def colour_points(xyz: np.ndarray, keyframes: list[Keyframe]) -> tuple[np.ndarray, np.ndarray]:
    """`(rgb [N, 3] uint8, seen [N] bool)`: each point takes the colour of the pixel it projects to
    in the closest keyframe that sees it. A point is seen when it is in front of the camera, inside
    the image, and within 5 % (+5 cm) of the nearest LiDAR point in its 4x4-pixel cell (a z-buffer
    built from the cloud itself, so occluded points are not coloured by their occluder)."""
    n = len(xyz)
    best_z = np.full(n, np.inf)
    rgb = np.zeros((n, 3), np.uint8)
    for kf in keyframes:
        intr = kf.intrinsics
        inside, u, v, z = project_points(xyz, c2w_cv_from_gl(kf.c2w_gl), intr.K(), intr.width, intr.height)
        if not inside.any():
            continue
        idx = np.flatnonzero(inside)
        cols, rows = u[idx].astype(int), v[idx].astype(int)
        cell = (rows // CELL_PX) * (intr.width // CELL_PX + 1) + cols // CELL_PX
        zmin = np.full(cell.max() + 1, np.inf)
        np.minimum.at(zmin, cell, z[idx])
        visible = z[idx] <= zmin[cell] * 1.05 + 0.05
        better = visible & (z[idx] < best_z[idx])
        if not better.any():
            continue
        image = np.asarray(Image.open(kf.image_path).convert("RGB"))
        take = idx[better]
        rgb[take] = image[rows[better], cols[better]]
        best_z[take] = z[take]
    return rgb, np.isfinite(best_z)
