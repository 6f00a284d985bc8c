"""LiDAR scans into a submap's cloud: spurious and unusable returns dropped, each point moved into
the world at its own time (de-skew: a scan sweeps while the rover moves), then accumulated in the
submap's frame as a voxel-averaged cloud that never holds more than its voxels and one batch of
scans (`VoxelCloud`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from reloc.ingest.decode import CloudFields, Points
from reloc.ingest.errors import Dropped, IngestError
from reloc.ingest.trajectory import Trajectory


@dataclass(frozen=True)
class LidarConfig:
    voxel_m: float = 0.05
    """Voxel edge of the aggregated cloud (the mean of the points in each voxel); 0 keeps every point."""
    min_intensity: float | None = 15.0
    """Keep returns brighter than this (the S3LI toolkit drops Blickfeld returns at or below 15 as
    spurious); None keeps all. A cloud without an intensity field is not filtered (the summary says so)."""
    min_range_m: float = 0.5
    """Returns nearer than this (the rover itself, dust) are dropped."""
    max_range_m: float = 60.0
    deskew: bool = True
    """Move each point with the pose at its own time (the cloud's per-point time field)."""
    max_scan_s: float = 0.5
    """A scan whose point times reach farther than this from its stamp is an error: the time
    field's unit is wrong."""
    fields: CloudFields = field(default_factory=CloudFields)


def usable(points: Points, cfg: LidarConfig, stream: str, dropped: Dropped) -> np.ndarray:
    """`[N]` bool: the points to keep; the others are counted in `dropped` by reason (non-finite,
    low intensity, out of range)."""
    finite = np.isfinite(points.xyz).all(axis=1)
    dropped.add(stream, "non-finite points", int((~finite).sum()))
    keep = finite
    if points.intensity is not None and cfg.min_intensity is not None:
        bright = points.intensity > cfg.min_intensity
        dropped.add(stream, f"points of intensity <= {cfg.min_intensity:g}", int((keep & ~bright).sum()))
        keep = keep & bright
    r = np.linalg.norm(np.where(finite[:, None], points.xyz, 0.0), axis=1)
    near = (r >= cfg.min_range_m) & (r <= cfg.max_range_m)
    dropped.add(stream, "points out of range", int((keep & ~near).sum()))
    return keep & near


def to_world(
    points: Points, t_ns: int, poses: Trajectory, T_cam_lidar: np.ndarray, cfg: LidarConfig, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """`(world [M, 3], has_pose [N] bool)`: the points (LiDAR frame, `[N, 3]`) in the world, each
    with the camera pose at its own time `t_ns + offset` (or at `t_ns` without de-skew or time
    field) times `T_cam_lidar`; points at times without a pose are left out (`has_pose` False)."""
    if cfg.deskew and points.offset_s is not None and len(points.xyz):
        lo, hi = float(points.offset_s.min()), float(points.offset_s.max())
        if max(hi - lo, abs(lo), abs(hi)) > cfg.max_scan_s:
            raise IngestError(
                f"{where}: the points' times span [{lo:.3g}, {hi:.3g}] s from the scan's stamp, more than "
                f"--lidar.max-scan-s {cfg.max_scan_s} s; "
                "the time field's unit is wrong (set --lidar.fields.time-unit-s, e.g. 1e-9 for nanoseconds, "
                "1e-6 for microseconds) or name another field (--lidar.fields.time)"
            )
        stamps, inverse = np.unique(t_ns + np.round(points.offset_s * 1e9).astype(np.int64), return_inverse=True)
    else:
        stamps, inverse = np.array([t_ns], np.int64), np.zeros(len(points.xyz), np.int64)
    T, ok = poses.at(stamps)
    T_world_lidar = T @ T_cam_lidar
    has = ok[inverse]
    R, t = T_world_lidar[inverse[has], :3, :3], T_world_lidar[inverse[has], :3, 3]
    return np.einsum("nij,nj->ni", R, points.xyz[has]) + t, has


class VoxelCloud:
    """A cloud accumulated scan by scan as the mean point (and mean intensity) of every occupied
    voxel of edge `voxel_m` (0: every point kept), in the frame the points are given in. Points are
    reduced to voxels in batches, so memory stays at the voxels plus one batch."""

    KEY_BITS = 21
    """Bits per axis of a packed voxel index: +-2^20 voxels (52 km at 5 cm) around the frame's origin."""

    def __init__(self, voxel_m: float, batch: int = 1 << 20):
        self.voxel_m, self.batch = voxel_m, batch
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending = 0
        self._reduced = 0

    def add(self, xyz: np.ndarray, intensity: np.ndarray | None) -> None:
        """Add points `[N, 3]` and their intensities `[N]` (None: unknown, NaN)."""
        if not len(xyz):
            return
        inten = np.full(len(xyz), np.nan) if intensity is None else intensity.astype(np.float64)
        if self.voxel_m > 0:
            ijk = np.floor(xyz / self.voxel_m).astype(np.int64)
            half = 1 << (self.KEY_BITS - 1)
            if np.abs(ijk).max() >= half:
                raise IngestError(
                    f"LiDAR points {np.abs(xyz).max():.0f} m from the submap's origin: beyond the voxel grid's "
                    f"{half * self.voxel_m / 1000:.0f} km; check --lidar.max-range-m and the poses"
                )
            u = ijk + half
            keys = (u[:, 0] << (2 * self.KEY_BITS)) | (u[:, 1] << self.KEY_BITS) | u[:, 2]
        else:
            keys = np.arange(self._reduced + self._pending, self._reduced + self._pending + len(xyz))
        self._parts.append((keys, xyz.astype(np.float64), inten, np.ones(len(xyz))))
        self._pending += len(xyz)
        if self._pending > max(self.batch, self._reduced):
            self._reduce()

    def _reduce(self) -> None:
        if len(self._parts) <= 1 and not self._pending:
            return
        keys, sums, inten, counts = (np.concatenate(a) for a in zip(*self._parts, strict=True))
        uniq, inverse = np.unique(keys, return_inverse=True)
        sums = np.stack([np.bincount(inverse, sums[:, i], len(uniq)) for i in range(3)], axis=-1)
        self._parts = [(uniq, sums, np.bincount(inverse, inten, len(uniq)), np.bincount(inverse, counts, len(uniq)))]
        self._reduced, self._pending = len(uniq), 0

    def __len__(self) -> int:
        self._reduce()
        return self._reduced

    def points(self) -> tuple[np.ndarray, np.ndarray | None]:
        """`(xyz [K, 3] float64, intensity [K] or None)`: the voxel means, in voxel-index order."""
        self._reduce()
        if not self._parts:
            return np.zeros((0, 3)), None
        _, sums, inten, counts = self._parts[0]
        mean_i = inten / counts
        return sums / counts[:, None], (mean_i.astype(np.float32) if np.all(np.isfinite(mean_i)) else None)
