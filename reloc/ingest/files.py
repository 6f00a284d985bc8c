"""Recordings as plain files (`reloc-import folder`): images and LiDAR scans named by their
timestamps, and the point cloud formats they come in (PLY, NumPy, PCD).

A file's timestamp is the number its name ends with: `1625140000.123456.png`,
`img1625140000.123456.png` (the S3LI toolkit's names) or, with `stamp_unit` "ns",
`1625140000123456789.pcd`.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from reloc.ingest.decode import CloudFields, CorruptMessage, Points, points_from_columns
from reloc.ingest.errors import IngestError
from reloc.ingest.trajectory import seconds_to_ns
from splatmap.ply import read_points_ply

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SCAN_SUFFIXES = (".ply", ".npy", ".pcd")
_STAMP = re.compile(r"(\d+(?:\.\d+)?)$")
PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("I", 1): "i1"}
PCD_TYPES |= {("I", 2): "i2", ("I", 4): "i4", ("U", 8): "u8", ("I", 8): "i8"}


def stamped_files(folder: Path, suffixes: tuple[str, ...], stamp_unit: str) -> list[tuple[int, Path]]:
    """`[(t_ns, path)]` of the files in `folder` with one of `suffixes`, sorted by time; raises
    naming a file whose name ends in no number, or two files of the same time."""
    folder = Path(folder)
    if not folder.is_dir():
        raise IngestError(f"{folder}: no such folder")
    out = []
    for path in sorted(p for p in folder.iterdir() if p.suffix.lower() in suffixes):
        m = _STAMP.search(path.stem)
        if m is None:
            raise IngestError(
                f"{path}: its name ends in no timestamp (expected e.g. 1625140000.123456{path.suffix} or "
                f"img1625140000.123456{path.suffix})"
            )
        out.append((seconds_to_ns(m.group(1)) if stamp_unit == "s" else int(float(m.group(1))), path))
    if not out:
        raise IngestError(f"{folder}: holds no {'/'.join(suffixes)} files")
    out.sort()
    for (t0, a), (t1, b) in zip(out, out[1:], strict=False):
        if t0 == t1:
            raise IngestError(f"{a} and {b} have the same timestamp")
    return out


def read_image_file(path: Path) -> np.ndarray:
    """`[H, W, 3]` uint8 RGB of an 8-bit PNG or JPEG (grey images on three channels)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise CorruptMessage(f"{path}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_pcd(path: Path) -> dict[str, np.ndarray]:
    """The fields of a PCD file (ASCII or binary; not binary_compressed) as columns by name."""
    raw = Path(path).read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise CorruptMessage(f"{path}: a PCD header without DATA")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if line and not line.startswith("#"):
            key, *values = line.split()
            header[key.upper()] = values
    try:
        names, sizes, types = header["FIELDS"], [int(s) for s in header["SIZE"]], header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        dtype = np.dtype(
            [
                (nm, PCD_TYPES[(t, s)], (c,)) if c > 1 else (nm, PCD_TYPES[(t, s)])
                for nm, s, t, c in zip(names, sizes, types, counts, strict=True)
            ]
        )
    except (KeyError, ValueError, IndexError) as err:
        raise CorruptMessage(f"{path}: malformed PCD header ({type(err).__name__}: {err})") from None
    kind = header["DATA"][0].lower()
    if kind == "binary":
        if len(raw) - pos < n * dtype.itemsize:
            raise CorruptMessage(f"{path}: {len(raw) - pos} bytes of data for {n} points of {dtype.itemsize} bytes")
        rec = np.frombuffer(raw, dtype, count=n, offset=pos)
    elif kind == "ascii":
        table = np.loadtxt(raw[pos:].decode("ascii").splitlines(), ndmin=2)
        if table.shape != (n, sum(counts)):
            raise CorruptMessage(f"{path}: {table.shape} values for {n} points of {sum(counts)} values")
        rec = np.zeros(n, dtype)
        col = 0
        for nm, c in zip(names, counts, strict=True):
            rec[nm] = table[:, col] if c == 1 else table[:, col : col + c]
            col += c
    else:
        raise IngestError(
            f"{path}: PCD DATA {kind} is not supported; convert it to binary or ascii (pcl_convert_pcd_ascii_binary)"
        )
    return {nm: rec[nm] for nm in names}


def read_scan_file(path: Path, fields: CloudFields) -> Points:
    """One scan (the LiDAR's frame) from a PLY (x, y, z and any fields), a PCD, or a NumPy file:
    a structured array with named fields, or `[N, 3]` x y z, `[N, 4]` + intensity, `[N, 5]` +
    intensity and time offset in seconds."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        try:
            xyz, extra = read_points_ply(path)
        except ValueError as err:
            raise CorruptMessage(str(err)) from None
        columns = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], **extra}
    elif suffix == ".pcd":
        columns = read_pcd(path)
    else:
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as err:
            raise CorruptMessage(f"{path}: not a readable .npy file ({err})") from None
        if arr.dtype.names:
            columns = {nm: arr[nm] for nm in arr.dtype.names}
        elif arr.ndim == 2 and arr.shape[1] in (3, 4, 5):
            columns = dict(zip(("x", "y", "z", fields.intensity, "time_offset"), arr.T, strict=False))
            if arr.shape[1] == 5:
                fields = CloudFields(fields.intensity, "time_offset", 1.0)
        else:
            raise IngestError(
                f"{path}: a {arr.shape} array; expected [N, 3|4|5] (x y z [intensity [time s]]) or named fields"
            )
    return points_from_columns(columns, fields, str(path))
