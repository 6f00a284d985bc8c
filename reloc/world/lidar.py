"""A simulated solid-state LiDAR (Blickfeld Cube 1-like): a fixed raster of beams over about
70 x 30 degrees, Gaussian range noise, random dropout and a range gate.

Frames: the sensor's pose is a sensor-to-world transform in OpenCV-like axes (x right, y down,
z along the boresight), so the LiDAR can share the camera's mounting conventions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reloc.world.render import TerrainScene


@dataclass(frozen=True)
class LidarConfig:
    fov_h_deg: float = 70.0
    fov_v_deg: float = 30.0
    lines: int = 60  # scan lines across the vertical field of view
    points_per_line: int = 140
    range_noise_m: float = 0.025  # std-dev along the beam
    dropout: float = 0.07  # fraction of returns lost at random
    min_range_m: float = 0.5
    max_range_m: float = 60.0
    voxel_m: float = 0.05  # aggregated clouds are voxel-averaged at this size

    def beam_directions(self) -> np.ndarray:
        """Unit beam directions `[B, 3]` in the sensor frame."""
        az = np.radians(np.linspace(-self.fov_h_deg / 2, self.fov_h_deg / 2, self.points_per_line))
        el = np.radians(np.linspace(-self.fov_v_deg / 2, self.fov_v_deg / 2, self.lines))
        a, e = np.meshgrid(az, el)
        d = np.stack([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)], -1)
        return d.reshape(-1, 3)


def scan(scene: TerrainScene, sensor_to_world: np.ndarray, cfg: LidarConfig, rng: np.random.Generator) -> np.ndarray:
    """One scan's returns `[M, 3]` in world coordinates."""
    dirs = cfg.beam_directions() @ sensor_to_world[:3, :3].T
    origins = np.broadcast_to(sensor_to_world[:3, 3], dirs.shape)
    r = scene.cast(origins, dirs)
    r = r + rng.standard_normal(r.shape) * cfg.range_noise_m
    keep = np.isfinite(r) & (r >= cfg.min_range_m) & (r <= cfg.max_range_m) & (rng.random(r.shape) >= cfg.dropout)
    return (origins[keep] + dirs[keep] * r[keep, None]).astype(np.float64)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean of the points in each occupied voxel of size `voxel` (metres), in a stable order."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    return sums / counts[:, None]
