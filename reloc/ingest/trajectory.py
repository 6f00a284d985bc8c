"""Poses over time and their interpolation: a `Trajectory` holds `T_world_frame(t)` samples and gives
the pose at any time inside them by SE(3) interpolation (slerp of the rotation, linear in the
translation), which is exact for a constant angular and linear velocity between two samples; TUM
text trajectories are read here too.

Times are integer nanoseconds (`t_ns`, as ROS stamps), so a 19-digit epoch stamp keeps its last
digit; the interpolation itself runs in float seconds relative to the first sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from reloc.ingest.errors import IngestError


def seconds_to_ns(text: str) -> int:
    """Integer nanoseconds of a decimal seconds string, exactly (no float rounding)."""
    return int((Decimal(text) * 1_000_000_000).to_integral_value())


def time_range_text(t0_ns: int, t1_ns: int) -> str:
    """A time range for messages: `[t0, t1] s (d s)`, in seconds since the Unix epoch."""
    return f"[{t0_ns * 1e-9:.3f}, {t1_ns * 1e-9:.3f}] s ({(t1_ns - t0_ns) * 1e-9:.1f} s)"


@dataclass(frozen=True)
class Trajectory:
    """Pose samples `T_world_frame` at increasing times `t_ns [N]`: rotations `R` (N rotations) and
    positions `p [N, 3]`. `name` says where they came from (a topic, a file) for messages; a query
    time farther than `max_gap_s` from the samples around it has no pose."""

    t_ns: np.ndarray
    R: Rotation
    p: np.ndarray
    name: str
    max_gap_s: float = 1.0

    @classmethod
    def from_matrices(cls, t_ns, T: np.ndarray, name: str, max_gap_s: float = 1.0) -> Trajectory:
        """From times `[N]` and rigid transforms `[N, 4, 4]`, sorted by time; a repeated time keeps
        its first sample. Raises when fewer than two distinct times remain."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        T = np.asarray(T, dtype=np.float64)
        order = np.argsort(t_ns, kind="stable")
        t_ns, T = t_ns[order], T[order]
        keep = np.concatenate([[True], np.diff(t_ns) > 0])
        t_ns, T = t_ns[keep], T[keep]
        if len(t_ns) < 2:
            raise IngestError(f"{name}: {len(t_ns)} pose(s); at least two at different times are needed")
        if not np.all(np.isfinite(T)):
            bad = int((~np.isfinite(T).reshape(len(T), -1).all(axis=1)).sum())
            raise IngestError(f"{name}: {bad} poses are NaN or infinite")
        return cls(t_ns, Rotation.from_matrix(T[:, :3, :3]), T[:, :3, 3].copy(), name, max_gap_s)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def start_ns(self) -> int:
        return int(self.t_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.t_ns[-1])

    def range_text(self) -> str:
        return time_range_text(self.start_ns, self.end_ns)

    def matrices(self) -> np.ndarray:
        """The samples as `[N, 4, 4]` transforms."""
        T = np.tile(np.eye(4), (len(self), 1, 1))
        T[:, :3, :3], T[:, :3, 3] = self.R.as_matrix(), self.p
        return T

    def at(self, t_ns) -> tuple[np.ndarray, np.ndarray]:
        """`(T [M, 4, 4], ok [M] bool)`: the poses at times `t_ns [M]`; ok is False outside the
        samples' time range or between samples more than `max_gap_s` apart (those poses are the
        identity); a time of a sample gets that sample."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        i = np.clip(np.searchsorted(self.t_ns, t, side="right") - 1, 0, len(self) - 2)
        t0, t1 = self.t_ns[i], self.t_ns[i + 1]
        on_sample = (t == t0) | (t == t1)
        ok = (t >= self.t_ns[0]) & (t <= self.t_ns[-1]) & (((t1 - t0) * 1e-9 <= self.max_gap_s) | on_sample)
        alpha = np.where(ok, (t - t0) / (t1 - t0).astype(np.float64), 0.0)
        R0 = self.R[i]
        step = (R0.inv() * self.R[i + 1]).as_rotvec()
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = (R0 * Rotation.from_rotvec(alpha[:, None] * step)).as_matrix()
        T[:, :3, 3] = self.p[i] + alpha[:, None] * (self.p[i + 1] - self.p[i])
        T[~ok] = np.eye(4)
        return T, ok

    def then(self, T_frame_new: np.ndarray, name: str | None = None) -> Trajectory:
        """The trajectory of a frame rigidly attached to this one: `T_world_new = T_world_frame @ T_frame_new`."""
        return Trajectory.from_matrices(self.t_ns, self.matrices() @ T_frame_new, name or self.name, self.max_gap_s)

    def moved(self, T_new_world: np.ndarray, name: str | None = None) -> Trajectory:
        """The same poses in another world frame: `T_new_frame = T_new_world @ T_world_frame`."""
        return Trajectory.from_matrices(self.t_ns, T_new_world @ self.matrices(), name or self.name, self.max_gap_s)


def read_tum(path: Path, max_gap_s: float = 1.0) -> Trajectory:
    """A TUM trajectory file: one pose per line, `t x y z qx qy qz qw` (seconds; the pose maps the
    tracked frame to the trajectory's world frame), `#` comments. Raises naming the file and line
    of a malformed row or a quaternion far from unit length."""
    path = Path(path)
    if not path.is_file():
        raise IngestError(f"{path}: no such TUM trajectory file")
    stamps, rows = [], []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.replace(",", " ").split()
        try:
            if len(tokens) != 8:
                raise ValueError(f"{len(tokens)} values")
            stamp, values = seconds_to_ns(tokens[0]), [float(v) for v in tokens[1:]]
        except (ValueError, InvalidOperation) as err:
            raise IngestError(f"{path}:{n}: not a TUM pose 't x y z qx qy qz qw' ({err}): {line[:80]!r}") from None
        q = np.asarray(values[3:])
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise IngestError(f"{path}:{n}: quaternion (qx, qy, qz, qw) = {values[3:]} is not of unit length")
        stamps.append(stamp)
        rows.append(values)
    if not rows:
        raise IngestError(f"{path}: holds no poses")
    rows = np.asarray(rows)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(rows[:, 3:]).as_matrix()
    T[:, :3, 3] = rows[:, :3]
    return Trajectory.from_matrices(np.asarray(stamps, np.int64), T, str(path), max_gap_s)
