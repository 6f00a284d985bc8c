"""Differential GNSS ground truth: RTKLIB `.pos` solutions read into UTC-stamped WGS84 fixes, the
quality filter, and the fixes in a local east-north-up (ENU) frame at a fixed origin.

RTKLIB writes one solution per line after `%` header lines. S3LI's Etna tracks give the time as
`YYYY/MM/DD HH:MM:SS.sss`, its Vulcano tracks as `GPS-week seconds-of-week`; both are GPS time
unless the header says `UTC`. Columns after the time: latitude and longitude (degrees), ellipsoidal
height (m), and the quality flag Q (1 fix, 2 float, 3 SBAS, 4 DGPS, 5 single, 6 PPP).

The ENU frame is the tangent plane of the WGS84 ellipsoid at the origin: x east, y north, z up,
exact (no map projection), so a map tens of kilometres across stays metric.
"""

from __future__ import annotations

import calendar
import re
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from reloc.ingest.errors import IngestError

WGS84_A = 6378137.0
"""Semi-major axis, metres."""
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
"""First eccentricity squared."""
GPS_EPOCH_UNIX_S = 315964800
"""1980-01-06T00:00:00 UTC in Unix seconds."""
GPS_UTC_LEAP_S = 18
"""GPS time minus UTC since 2017-01-01 (no leap second since)."""
QUALITY = {1: "fix", 2: "float", 3: "SBAS", 4: "DGPS", 5: "single", 6: "PPP"}

_DATE = re.compile(r"^\d{4}/\d{2}/\d{2}$")


@dataclass(frozen=True)
class GnssTrack:
    """WGS84 fixes at UTC times: `t_ns [N]` (Unix nanoseconds), `lat`, `lon` (degrees), `h`
    (ellipsoidal height, metres) and RTKLIB's quality flag `q [N]`; `source` is the file."""

    t_ns: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    q: np.ndarray
    source: str

    def __len__(self) -> int:
        return len(self.t_ns)

    def select(self, keep: np.ndarray) -> GnssTrack:
        return GnssTrack(self.t_ns[keep], self.lat[keep], self.lon[keep], self.h[keep], self.q[keep], self.source)

    def quality_counts(self) -> str:
        """e.g. `412 fix, 37 float`."""
        values, counts = np.unique(self.q, return_counts=True)
        return ", ".join(f"{c} {QUALITY.get(int(v), f'Q={v}')}" for v, c in zip(values, counts, strict=True))


def _stamp_ns(tokens: list[str], utc: bool, leap_s: int) -> int:
    """UTC Unix nanoseconds of a solution line's two time tokens (date and time, or GPS week and
    seconds of the week)."""
    if _DATE.match(tokens[0]):
        day = datetime.strptime(tokens[0], "%Y/%m/%d")
        hh, mm, ss = tokens[1].split(":")
        seconds = calendar.timegm(day.timetuple()) + int(hh) * 3600 + int(mm) * 60
        frac = round(float(ss) * 1e9)
        t = seconds * 1_000_000_000 + frac
    else:
        week, sow = int(tokens[0]), float(tokens[1])
        t = (GPS_EPOCH_UNIX_S + week * 604800) * 1_000_000_000 + round(sow * 1e9)
    if not utc:
        t -= leap_s * 1_000_000_000
    return t


def read_pos(path: Path, leap_seconds: int = GPS_UTC_LEAP_S) -> GnssTrack:
    """The fixes of an RTKLIB `.pos` file (latitude/longitude/height output, either time format),
    stamped in UTC: GPS time minus `leap_seconds` unless the header names UTC. Raises naming the
    file and line of anything else (ECEF or degree-minute-second output, a malformed row)."""
    path = Path(path)
    if not path.is_file():
        raise IngestError(f"{path}: no such GNSS solution (.pos) file")
    utc = False
    rows, stamps = [], []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        if line.startswith("%"):
            header = line[1:]
            if "x-ecef" in header or "e-baseline" in header:
                raise IngestError(
                    f"{path}:{n}: ECEF/baseline solutions are not supported; export latitude/longitude/height "
                    "in degrees from RTKLIB (its default `.pos` output)"
                )
            if "latitude(d'\")" in header:
                raise IngestError(f"{path}:{n}: latitude in degrees-minutes-seconds; export it in degrees")
            if "latitude" in header and "UTC" in header.split("latitude")[0]:
                utc = True
            continue
        tokens = line.split()
        try:
            t = _stamp_ns(tokens, utc, leap_seconds)
            lat, lon, h = (float(v) for v in tokens[2:5])
            q = int(tokens[5])
        except (ValueError, IndexError) as err:
            raise IngestError(
                f"{path}:{n}: not an RTKLIB solution 'time lat lon height Q ...' ({err}): {line[:80]!r}"
            ) from None
        stamps.append(t)
        rows.append((lat, lon, h, q))
    if not rows:
        raise IngestError(f"{path}: holds no GNSS solutions")
    a = np.asarray(rows)
    order = np.argsort(np.asarray(stamps), kind="stable")
    return GnssTrack(
        np.asarray(stamps, np.int64)[order], *(a[order, i] for i in range(3)), a[order, 3].astype(int), str(path)
    )


def geodetic_to_ecef(lat_deg, lon_deg, h) -> np.ndarray:
    """Earth-centred, Earth-fixed coordinates `[N, 3]` (metres) of WGS84 latitude, longitude
    (degrees) and ellipsoidal height (metres)."""
    lat, lon = np.radians(np.asarray(lat_deg, np.float64)), np.radians(np.asarray(lon_deg, np.float64))
    h = np.asarray(h, np.float64)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)  # prime-vertical radius of curvature
    return np.stack(
        [
            (n + h) * np.cos(lat) * np.cos(lon),
            (n + h) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - WGS84_E2) + h) * np.sin(lat),
        ],
        axis=-1,
    )


def R_enu_ecef(lat_deg: float, lon_deg: float) -> np.ndarray:
    """`[3, 3]` rotation from ECEF axes to the east-north-up axes at a latitude and longitude."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, sp, cp = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-sp, cp, 0.0], [-sl * cp, -sl * sp, cl], [cl * cp, cl * sp, sl]])


def to_enu(track: GnssTrack, origin: tuple[float, float, float]) -> np.ndarray:
    """The fixes `[N, 3]` in the ENU frame at `origin` (latitude, longitude in degrees, height m)."""
    o = geodetic_to_ecef(*origin)
    return (geodetic_to_ecef(track.lat, track.lon, track.h) - o) @ R_enu_ecef(origin[0], origin[1]).T
