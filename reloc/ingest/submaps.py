"""Cutting the keyframe stream into submaps by driven distance, and each submap's own frame.

A submap collects keyframes until the camera has driven `length_m` since its first keyframe (the
path length over every posed image, not the straight-line distance); the keyframe after that starts
the next submap. Its frame (`T_world_submap`) is that of its first keyframe, levelled: origin at the
camera centre, z up (the world's z), x along the camera's heading (its optical axis on the
horizontal), so submap coordinates stay small (float32-safe) and gravity-aligned like the synthetic
worlds' (docs/data_format.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUBMAP_FRAME = (
    "submap frame: metres, origin at the camera centre of the submap's first keyframe, z up (the world's), "
    "x along that camera's heading; transform_matrix = camera-to-submap, OpenGL camera axes"
)


@dataclass(frozen=True)
class SubmapConfig:
    length_m: float = 30.0
    """Driven distance per submap (the camera's path length; the paper's regime: 20-50 m)."""
    min_keyframes: int = 3
    """The recording's last submap is dropped when it ends with fewer keyframes than this."""


def submap_frame(c2w_cv: np.ndarray) -> np.ndarray:
    """`T_world_submap [4, 4]` for a submap whose first keyframe has camera-to-world `c2w_cv`
    (OpenCV axes, world z up): origin at the camera centre, z up, x along the optical axis
    projected on the horizontal (the camera's x axis for a camera looking straight up or down)."""
    heading = c2w_cv[:3, 2].copy()
    heading[2] = 0.0
    if np.linalg.norm(heading) < 1e-6:
        heading = c2w_cv[:3, 0].copy()
        heading[2] = 0.0
    x = heading / np.linalg.norm(heading)
    z = np.array([0.0, 0.0, 1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = c2w_cv[:3, 3]
    return T
