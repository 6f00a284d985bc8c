"""Point clouds as binary PLY, read and written without open3d (it is not on GPU machines)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement


def write_points_ply(path: Path, xyz: np.ndarray, **fields: np.ndarray) -> None:
    """Write `xyz [N, 3]` (float32) plus optional per-point scalar `fields` (e.g. intensity) as binary PLY."""
    xyz = np.asarray(xyz, dtype=np.float32)
    dtype = [("x", "f4"), ("y", "f4"), ("z", "f4")] + [(k, np.asarray(v).dtype.str) for k, v in fields.items()]
    data = np.empty(len(xyz), dtype=dtype)
    data["x"], data["y"], data["z"] = xyz.T
    for k, v in fields.items():
        data[k] = v
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))


def read_points_ply(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """`(xyz [N, 3] float32, {field: [N]})` from a PLY file's vertex element.

    Raises ValueError naming the file when it cannot be parsed or has no x, y, z.
    """
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"].data
    except Exception as err:  # plyfile raises several types for malformed files
        raise ValueError(f"{path}: not a readable PLY point cloud ({err})") from err
    names = vertex.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"{path}: PLY vertices have no x, y, z properties (found {list(names)})")
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=-1).astype(np.float32)
    return xyz, {k: np.asarray(vertex[k]) for k in names if k not in ("x", "y", "z")}
