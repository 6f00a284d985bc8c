"""Rover paths over the terrain: the forward-driving mapping pass, revisit passes for the queries
(reverse heading, crossings, a parallel hard-negative pass, a same-heading repeat),
terrain-following attitude, keyframe selection, and camera/LiDAR poses.

Frames: world x east, y north, z up. The rover body is z-up with x forward and y left; cameras
and the LiDAR are returned as sensor-to-world transforms in OpenCV axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from reloc.world.terrain import HeightField
from splatmap.camera import R_BODY_CAM_CV, rigid, yaw_pitch_roll_matrix


@dataclass(frozen=True)
class PathConfig:
    """The mapping pass: an elliptical arc with a gentle meander, driven counter-clockwise."""

    centre: tuple[float, float] = (370.0, 140.0)  # metres, in the DEM's frame (like the crop)
    radius: tuple[float, float] = (40.0, 30.0)  # metres (x, y semi-axes)
    start_deg: float = 200.0  # where on the ellipse the pass starts
    length: float = 60.0  # metres of driving
    meander_m: float = 1.5  # lateral meander amplitude
    meander_wavelength: float = 25.0


@dataclass(frozen=True)
class RoverConfig:
    camera_height: float = 1.35  # metres above the ground under the rover (S3LI-like 1.2-1.5 m)
    camera_pitch_deg: float = 15.0  # camera tilted down from the body's forward axis (10-20)
    attitude_jitter_deg: float = 1.0  # smooth roll/pitch wobble on top of the terrain's slope
    suspension_m: float = 0.6  # the body follows the terrain smoothed over this scale
    wheelbase: float = 1.2
    track: float = 1.0
    speed: float = 1.0  # m/s, for timestamps
    keyframe_distance: float = 1.5  # a keyframe every 1-2 m ...
    keyframe_yaw_deg: float = 10.0  # ... or 10 degrees of yaw
    lidar_spacing: float = 0.5  # metres of driving between LiDAR scans
    lidar_offset: tuple[float, float, float] = (0.1, 0.0, 0.0)  # LiDAR in the camera frame (OpenCV axes), metres


@dataclass(frozen=True)
class RevisitConfig:
    reverse_offset: float = 3.0  # lateral offset of the reverse-heading pass (0-10 m)
    reverse_fraction: float = 1.0  # share of the mapping pass driven again in reverse
    crossings: int = 2  # passes crossing the mapping path at 60-90 degrees
    crossing_length: float = 24.0
    parallel_offset: float = 20.0  # the hard negative, 15-25 m to the side
    parallel_fraction: float = 0.6
    query_spacing: float = 3.0  # metres between query images on a revisit pass
    gap_s: float = 60.0  # seconds between passes
    # A same-heading repeat of the mapping pass, shifted sideways (a rover re-driving its route);
    # driven last, so a world without it has the same other passes and query times.
    repeat_fraction: float = 0.0  # share of the mapping pass driven again (0: no repeat pass)
    repeat_offset: float = 1.5  # metres to the left of the mapping pass (negative: right)


@dataclass
class Pass:
    """A driven path sampled every `step` metres."""

    name: str  # "mapping", "reverse", "crossing_0", "parallel", "repeat", ...
    kind: str  # "mapping", "reverse", "crossing", "parallel" or "repeat"
    xy: np.ndarray  # [S, 2]
    t0: float  # seconds at the first sample

    @property
    def heading(self) -> np.ndarray:
        d = np.gradient(self.xy, axis=0)
        return np.arctan2(d[:, 1], d[:, 0])

    @property
    def arclength(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1))])


STEP = 0.05  # metres between path samples


def _resample(xy: np.ndarray, step: float = STEP) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    q = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], -1)


def _unit_left(xy: np.ndarray) -> np.ndarray:
    """Unit vectors `[S, 2]` pointing to the left of the path's direction."""
    d = np.gradient(xy, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.stack([-d[:, 1], d[:, 0]], -1)


def _offset(xy: np.ndarray, lateral: float) -> np.ndarray:
    """The path shifted `lateral` metres to its left."""
    return xy + lateral * _unit_left(xy)


def mapping_path(cfg: PathConfig, origin: tuple[float, float]) -> np.ndarray:
    """Densely sampled mapping pass `[S, 2]` of about `cfg.length` metres, in the world frame whose
    origin is the crop corner `origin` (DEM metres)."""
    rx, ry = cfg.radius
    # Overshoot the angle range, then cut to length after resampling by arc length.
    mean_r = 0.5 * (rx + ry)
    ang = np.radians(cfg.start_deg) + np.linspace(0.0, 1.6 * cfg.length / mean_r, 20000)
    cx, cy = cfg.centre[0] - origin[0], cfg.centre[1] - origin[1]
    xy = np.stack([cx + rx * np.cos(ang), cy + ry * np.sin(ang)], -1)
    xy = _resample(xy)
    wobble = cfg.meander_m * np.sin(2 * np.pi * np.arange(len(xy)) * STEP / cfg.meander_wavelength)
    xy = _resample(xy + wobble[:, None] * _unit_left(xy))
    n = int(round(cfg.length / STEP))
    if len(xy) < n:
        raise ValueError(f"mapping path shorter than the requested {cfg.length} m")
    return xy[:n]


def revisit_passes(mapping: Pass, cfg: RevisitConfig, rng: np.random.Generator) -> list[Pass]:
    """Reverse-heading pass, crossings at 60-90 degrees, a parallel pass and the optional same-heading
    repeat, driven in that order after the mapping pass."""
    passes: list[Pass] = []
    xy = mapping.xy
    t = mapping.t0 + mapping.arclength[-1]
    if cfg.reverse_fraction > 0:
        n = int(len(xy) * cfg.reverse_fraction)
        rev = _offset(xy[:n][::-1], cfg.reverse_offset)
        passes.append(Pass("reverse", "reverse", rev, t + cfg.gap_s))
        t = passes[-1].t0 + passes[-1].arclength[-1]
    heading = mapping.heading
    for k in range(cfg.crossings):
        # Spread the crossings along the path, away from its ends.
        i = int(len(xy) * (k + 1) / (cfg.crossings + 1))
        angle = heading[i] + np.radians(rng.uniform(60.0, 90.0)) * rng.choice([-1.0, 1.0])
        d = np.array([np.cos(angle), np.sin(angle)])
        half = cfg.crossing_length / 2
        seg = xy[i] + np.linspace(-half, half, int(cfg.crossing_length / STEP))[:, None] * d
        passes.append(Pass(f"crossing_{k}", "crossing", seg, t + cfg.gap_s))
        t = passes[-1].t0 + passes[-1].arclength[-1]
    if cfg.parallel_fraction > 0:
        n = int(len(xy) * cfg.parallel_fraction)
        start = (len(xy) - n) // 2
        par = _offset(xy[start : start + n], cfg.parallel_offset)
        passes.append(Pass("parallel", "parallel", par, t + cfg.gap_s))
        t = passes[-1].t0 + passes[-1].arclength[-1]
    if cfg.repeat_fraction > 0:
        n = int(len(xy) * cfg.repeat_fraction)
        passes.append(Pass("repeat", "repeat", _offset(xy[:n], cfg.repeat_offset), t + cfg.gap_s))
    return passes


class RoverPoses:
    """Terrain-following rover attitude and sensor poses along passes."""

    def __init__(self, terrain: HeightField, cfg: RoverConfig, rng: np.random.Generator):
        # Wheels and suspension average the ground: the body follows the terrain low-passed
        # over `suspension_m`, not every bump under a wheel.
        sigma = cfg.suspension_m / terrain.dx
        self.terrain = HeightField(
            ndimage.gaussian_filter(terrain.z, sigma, mode="nearest"), terrain.dx, terrain.x0, terrain.y0
        )
        self.cfg = cfg
        # Smooth attitude wobble: a few sinusoids over arc length with seeded phases.
        self._wobble = [
            (rng.uniform(5.0, 30.0), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)) for _ in range(3)
        ]

    def body_to_world(self, xy: np.ndarray, heading: float, s: float) -> np.ndarray:
        """4x4 rover body pose at ground point `xy`: yaw = heading, pitch/roll from the terrain under the wheels."""
        cfg, h = self.cfg, self.terrain.height_at
        f = np.array([np.cos(heading), np.sin(heading)])
        left = np.array([-f[1], f[0]])
        pts = np.stack(
            [
                xy + f * cfg.wheelbase / 2,
                xy - f * cfg.wheelbase / 2,
                xy + left * cfg.track / 2,
                xy - left * cfg.track / 2,
                xy,
            ]
        )
        z = h(pts[:, 0], pts[:, 1])
        pitch = np.arctan2(z[1] - z[0], cfg.wheelbase)  # positive: nose down
        roll = np.arctan2(z[2] - z[3], cfg.track)
        amp = np.radians(cfg.attitude_jitter_deg) / len(self._wobble)
        pitch += sum(amp * np.sin(2 * np.pi * s / wl + ph) for wl, ph, _ in self._wobble)
        roll += sum(amp * np.sin(2 * np.pi * s / wl + ph) for wl, _, ph in self._wobble)
        return rigid(yaw_pitch_roll_matrix(heading, pitch, roll), np.array([xy[0], xy[1], z[4]]))

    def camera_to_world_cv(self, body_to_world: np.ndarray) -> np.ndarray:
        """Camera pose (OpenCV axes) on its mast, pitched down by `camera_pitch_deg`."""
        cam_in_body = rigid(
            yaw_pitch_roll_matrix(0.0, np.radians(self.cfg.camera_pitch_deg), 0.0) @ R_BODY_CAM_CV,
            np.array([0.3, 0.0, self.cfg.camera_height]),
        )
        return body_to_world @ cam_in_body

    def lidar_to_world(self, camera_to_world_cv: np.ndarray) -> np.ndarray:
        """LiDAR pose: the camera's orientation, offset by `lidar_offset` in the camera frame."""
        return camera_to_world_cv @ rigid(np.eye(3), np.array(self.cfg.lidar_offset))

    def poses_at(self, p: Pass, index: np.ndarray) -> list[np.ndarray]:
        """Camera-to-world (OpenCV) poses at the pass's sample indices."""
        heading, s = p.heading, p.arclength
        return [self.camera_to_world_cv(self.body_to_world(p.xy[i], heading[i], s[i])) for i in index]


def keyframe_indices(p: Pass, distance: float, yaw_deg: float) -> np.ndarray:
    """Sample indices where a keyframe triggers: every `distance` metres or `yaw_deg` of yaw change."""
    s, heading = p.arclength, np.unwrap(p.heading)
    picked = [0]
    for i in range(1, len(s)):
        if s[i] - s[picked[-1]] >= distance or abs(heading[i] - heading[picked[-1]]) >= np.radians(yaw_deg):
            picked.append(i)
    return np.asarray(picked)


def spaced_indices(p: Pass, spacing: float) -> np.ndarray:
    """Sample indices every `spacing` metres along the pass."""
    s = p.arclength
    return np.searchsorted(s, np.arange(0.0, s[-1] + 1e-9, spacing)).clip(0, len(s) - 1)
