"""What every source gives the importer: a `Recording` — a calibrated camera, its camera-to-world
poses over time, the LiDAR's mounting, and a stream of image and scan events in recording order,
each decoded only when asked (`load`) — plus the small types around it: `TimeSpan` (a part of a
recording) and rigid transforms typed on the command line (`parse_transform`)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from reloc.ingest.decode import Points
from reloc.ingest.errors import IngestError
from reloc.ingest.trajectory import Trajectory
from splatmap.camera import rigid, rotation_error
from splatmap.submap import Intrinsics

IMAGE_RANK, SCAN_RANK = 0, 1
"""Order of an image and a scan with the same stamp."""


@dataclass(frozen=True)
class Frame:
    """One image: header stamp `t_ns`, `key` (its place in the processing order: stamp, rank,
    recording position), `where` (file or topic and stamp, for messages), and `load()` → `[H, W, 3]`
    uint8 RGB, undistorted to the recording's `intrinsics` (raises `CorruptMessage` for a broken one)."""

    t_ns: int
    key: tuple[int, int, int]
    where: str
    load: Callable[[], np.ndarray]


@dataclass(frozen=True)
class Scan:
    """One LiDAR scan: as `Frame`, with `load()` → `Points` in the LiDAR's frame."""

    t_ns: int
    key: tuple[int, int, int]
    where: str
    load: Callable[[], Points]


Event = Frame | Scan


@dataclass
class Recording:
    """An opened source.

    `poses`: camera-to-world of the camera's optical frame (OpenCV axes); the world frame is local
    ENU at `geo["origin"]` when GNSS placed it, else the pose source's own frame. `T_cam_lidar`
    `[4, 4]` maps LiDAR coordinates into the camera's. `events(position)` yields every image and
    scan from a recording position on (None: the start; a key's third element is a position),
    in recording order; the importer puts them in stamp order. `image_stream` and `lidar_stream`
    name the streams in counts and messages."""

    name: str
    image_stream: str
    lidar_stream: str
    intrinsics: Intrinsics
    poses: Trajectory
    T_cam_lidar: np.ndarray
    start_ns: int
    end_ns: int
    events: Callable[[int | None], Iterator[Event]]
    close: Callable[[], None] = lambda: None
    geo: dict | None = None
    alignment: dict | None = None
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class TimeSpan:
    """Stamps `start_ns <= t < end_ns`."""

    start_ns: int
    end_ns: int

    def __contains__(self, t_ns: int) -> bool:
        return self.start_ns <= t_ns < self.end_ns


def parse_span(text: str, start_ns: int, end_ns: int) -> TimeSpan:
    """`START:END` seconds from a recording's start (either side may be empty: its start or end)."""
    lo, _, hi = text.partition(":")
    try:
        a = start_ns if not lo.strip() else start_ns + round(float(lo) * 1e9)
        b = end_ns + 1 if not hi.strip() else start_ns + round(float(hi) * 1e9)
    except ValueError:
        raise IngestError(f"--queries-from {text!r}: not START:END seconds (e.g. 600:900 or 600:)") from None
    if b <= a:
        raise IngestError(f"--queries-from {text!r}: the span ends before it starts")
    return TimeSpan(a, b)


def queries_from(text: str | None) -> Path | str | None:
    """`--queries-from`: a time span of the same recording (`START:END`, returned as text, resolved
    once the recording is open) or a second recording (a path)."""
    if text is None:
        return None
    lo, colon, hi = text.partition(":")
    spanlike = colon and all(not part.strip() or part.strip().replace(".", "", 1).isdigit() for part in (lo, hi))
    return text if spanlike else Path(text)


def parse_transform(values: tuple[float, ...], option: str) -> np.ndarray:
    """A rigid transform `[4, 4]` from the command line: empty (identity); 6 values `x y z yaw
    pitch roll` (metres, radians; R = Rz(yaw) Ry(pitch) Rx(roll)); 7 values `x y z qx qy qz qw`;
    or 12 / 16 values, a row-major 3x4 / 4x4 matrix."""
    v = np.asarray(values, np.float64)
    if len(v) == 0:
        return np.eye(4)
    if len(v) == 6:
        T = rigid(Rotation.from_euler("ZYX", v[3:]).as_matrix(), v[:3])
    elif len(v) == 7:
        if abs(np.linalg.norm(v[3:]) - 1.0) > 1e-3:
            raise IngestError(f"{option}: quaternion (qx, qy, qz, qw) = {v[3:].tolist()} is not of unit length")
        T = rigid(Rotation.from_quat(v[3:]).as_matrix(), v[:3])
    elif len(v) in (12, 16):
        T = np.eye(4)
        T[: len(v) // 4] = v.reshape(-1, 4)
        problem = rotation_error(T[:3, :3])
        if problem or not np.allclose(T[3], [0, 0, 0, 1]):
            raise IngestError(f"{option}: not a rigid transform (the rotation {problem or 'is fine'}, last row {T[3]})")
    else:
        raise IngestError(
            f"{option}: {len(v)} values; give 6 (x y z yaw pitch roll), 7 (x y z qx qy qz qw), 12 or 16 (a matrix)"
        )
    return T
