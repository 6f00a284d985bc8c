"""Writing a world in the on-disk format of docs/data_format.md."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from PIL import Image

from splatmap.ply import write_points_ply
from splatmap.submap import TRANSFORMS, Intrinsics

_NUMERIC_LIST = re.compile(r"\[\s+([-+0-9.eE,\s]+?)\s+\]")


def write_json(path: Path, obj) -> None:
    """Indented JSON with each list of plain numbers (matrix rows, vectors) on one line."""
    text = json.dumps(obj, indent=1)
    path.write_text(_NUMERIC_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text) + "\n")


def write_frame(root: Path, stem: str, image: np.ndarray, depth: np.ndarray) -> tuple[str, str]:
    """Write `images/<stem>.png` (RGB: the mono image on three channels, as nerfstudio expects) and
    `gt_depth/<stem>.npy` (float32 z-depth in metres, OpenCV camera, 0 where there is no terrain).
    Returns both paths relative to `root`."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "gt_depth").mkdir(parents=True, exist_ok=True)
    img_rel, depth_rel = f"images/{stem}.png", f"gt_depth/{stem}.npy"
    Image.fromarray(np.repeat(image[..., None], 3, axis=-1)).save(root / img_rel, optimize=False)
    np.save(root / depth_rel, depth.astype(np.float32))
    return img_rel, depth_rel


def write_submap(
    root: Path, intr: Intrinsics, frames: list[dict], lidar_xyz: np.ndarray, description: str, **lidar_fields
) -> None:
    """`transforms.json` (nerfstudio layout; `frames` carry file_path, transform_matrix = camera-to-submap
    in OpenGL axes, gt_depth_file_path, timestamp) and the aggregated `lidar.ply` in the submap frame
    (with per-point `lidar_fields`, e.g. intensity)."""
    root.mkdir(parents=True, exist_ok=True)
    write_points_ply(root / "lidar.ply", lidar_xyz, **lidar_fields)
    meta = {
        "camera_model": "PINHOLE",
        **intr.to_json(),
        "ply_file_path": "lidar.ply",
        "frame": description,
        "frames": frames,
    }
    write_json(root / TRANSFORMS, meta)


def write_keyframe_timestamps(path: Path, rows: list[tuple[float, int, int]]) -> None:
    """The relocalization fork's `keyframe_timestamps.csv`: timestamp_ns, unused, submap_id, kf_idx."""
    lines = ["# timestamp_ns,unused,submap_id,kf_idx"]
    lines += [f"{int(round(t * 1e9))},0,{sid},{k}" for t, sid, k in rows]
    path.write_text("\n".join(lines) + "\n")
