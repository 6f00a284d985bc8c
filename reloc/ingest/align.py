"""Orientation for position-only ground truth: a trajectory (SLAM/VIO, in its own frame) aligned to
GNSS positions in ENU by the least-squares similarity of Umeyama (1991; Horn's closed form without
scale), so that its orientations come into the ENU frame; the residuals say how well it fits.

The S3LI toolkit aligns its SLAM trajectories to the D-GNSS track the same way (Horn's method),
in three splits; here one transform is fitted over the whole track, so the map keeps one rigid world
frame (split alignments would bend it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reloc.ingest.errors import IngestError
from reloc.ingest.gnss import GnssTrack
from reloc.ingest.trajectory import Trajectory, time_range_text


@dataclass(frozen=True)
class AlignConfig:
    scale: bool = False
    """Also fit a scale (a monocular trajectory); a metric one (stereo, VIO, LiDAR) keeps its own."""
    yaw_only: bool = False
    """Rotate about the vertical only (4 degrees of freedom): for a trajectory whose frame is
    already gravity-aligned (a VIO frame, z up), so GNSS height noise cannot tilt the map."""
    min_fixes: int = 10
    """Fewer GNSS fixes inside the trajectory's time range than this is an error."""


def umeyama(src: np.ndarray, dst: np.ndarray, scale: bool = False, yaw_only: bool = False) -> tuple[np.ndarray, float]:
    """`(T [4, 4], s)`: the similarity `dst ≈ s R src + t` over point pairs `[N, 3]` minimising the
    squared distances (T holds `s R` and `t`; s = 1 unless `scale`). `yaw_only` restricts R to
    rotations about z."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    if yaw_only:
        cov = a[:, :2].T @ b[:, :2]  # the 2-D Procrustes problem in the horizontal plane
        yaw = np.arctan2(cov[0, 1] - cov[1, 0], cov[0, 0] + cov[1, 1])
        c, s_ = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    else:
        U, _, Vt = np.linalg.svd(b.T @ a / len(src))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])  # a rotation, never a reflection
        R = U @ D @ Vt
    s = float(np.sum((a @ R.T) * b) / np.sum(a * a)) if scale else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T, s


def align_to_gnss(
    trajectory: Trajectory, fixes_t_ns: np.ndarray, fixes_enu: np.ndarray, track: GnssTrack, cfg: AlignConfig
) -> tuple[Trajectory, dict]:
    """`(aligned trajectory, residuals)`: the trajectory moved (and with `cfg.scale`, scaled) onto
    the GNSS fixes `[N, 3]` (ENU) at their times, and the fit's residuals in metres (`rms_m`,
    `median_m`, `max_m`, `fixes`, `scale`). Raises when too few fixes fall inside the
    trajectory's time range, with both ranges."""
    T, ok = trajectory.at(fixes_t_ns)
    if ok.sum() < cfg.min_fixes:
        have = time_range_text(int(track.t_ns[0]), int(track.t_ns[-1])) if len(track) else "none"
        raise IngestError(
            f"{track.source}: {int(ok.sum())} GNSS fixes fall inside the trajectory {trajectory.name} "
            f"{trajectory.range_text()}; the fixes span {have}; at least {cfg.min_fixes} are needed. "
            "Check that the .pos file belongs to this sequence (and its time system: GPST vs UTC, --leap-seconds)"
        )
    src, dst = T[ok, :3, 3], fixes_enu[ok]
    T_enu_traj, s = umeyama(src, dst, cfg.scale, cfg.yaw_only)
    err = np.linalg.norm(src @ T_enu_traj[:3, :3].T + T_enu_traj[:3, 3] - dst, axis=1)
    residuals = {
        "fixes": int(ok.sum()),
        "rms_m": float(np.sqrt(np.mean(err**2))),
        "median_m": float(np.median(err)),
        "max_m": float(err.max()),
        "scale": s,
    }
    rigid = T_enu_traj.copy()
    rigid[:3, :3] /= s  # poses stay rigid: the scale goes into the positions
    scaled = Trajectory(trajectory.t_ns, trajectory.R, trajectory.p * s, trajectory.name, trajectory.max_gap_s)
    return scaled.moved(rigid, f"{trajectory.name} aligned to {track.source}"), residuals
