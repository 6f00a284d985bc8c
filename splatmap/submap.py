"""The metric submap folder (docs/data_format.md): reading and validating `transforms.json`, its
keyframes and its aggregated LiDAR cloud. Every problem raises `SubmapFormatError` naming the file
(and frame) at fault; nothing is skipped silently."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from splatmap.camera import rotation_error
from splatmap.ply import read_points_ply

TRANSFORMS = "transforms.json"


class SubmapFormatError(ValueError):
    """A submap folder that does not follow docs/data_format.md."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; pixel centres at +0.5 (nerfstudio's and gsplat's convention)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        return {"fl_x": self.fx, "fl_y": self.fy, "cx": self.cx, "cy": self.cy, "w": self.width, "h": self.height}


@dataclass(frozen=True)
class Keyframe:
    name: str  # the image's file stem, e.g. "kf_0003"
    image_path: Path
    c2w_gl: np.ndarray  # [4, 4] camera-to-submap, OpenGL camera axes
    intrinsics: Intrinsics
    depth_path: Path | None = None  # MVS depth prior (metres, z-depth), written by reloc-mvs
    normal_path: Path | None = None  # MVS normal prior
    gt_depth_path: Path | None = None  # synthetic worlds: exact z-depth, metres, OpenCV camera
    timestamp: float | None = None  # seconds


@dataclass(frozen=True)
class Submap:
    root: Path
    keyframes: list[Keyframe]
    lidar_path: Path
    meta: dict  # the parsed transforms.json


def parse_intrinsics(entry: dict, fallback: Intrinsics | None, where: str) -> Intrinsics:
    keys = ("fl_x", "fl_y", "cx", "cy", "w", "h")
    if fallback is None and not all(k in entry for k in keys):
        missing = [k for k in keys if k not in entry]
        raise SubmapFormatError(f"{where}: intrinsics incomplete, missing {missing}")
    base = fallback.to_json() if fallback is not None else {}
    vals = {k: entry.get(k, base.get(k)) for k in keys}
    intr = Intrinsics(
        float(vals["fl_x"]), float(vals["fl_y"]), float(vals["cx"]), float(vals["cy"]), int(vals["w"]), int(vals["h"])
    )
    if not (intr.fx > 0 and intr.fy > 0 and intr.width > 0 and intr.height > 0):
        raise SubmapFormatError(f"{where}: intrinsics must be positive, got {intr}")
    camera_model = entry.get("camera_model", "PINHOLE")
    distortion = [entry.get(k, 0.0) for k in ("k1", "k2", "k3", "k4", "p1", "p2")]
    if camera_model not in ("PINHOLE", "OPENCV") or any(float(d) != 0.0 for d in distortion):
        raise SubmapFormatError(
            f"{where}: only undistorted pinhole cameras are supported (camera_model "
            f"{camera_model!r}, distortion {distortion}); undistort the images first"
        )
    return intr


def _optional_file(root: Path, frame: dict, key: str, where: str) -> Path | None:
    if key not in frame:
        return None
    path = root / frame[key]
    if not path.is_file():
        raise SubmapFormatError(f"{where}: {key} {path} does not exist")
    return path


def check_image(path: Path, intrinsics: Intrinsics, where: str) -> None:
    """Raise unless `path` is a decodable image of the size the intrinsics say."""
    if not path.is_file():
        raise SubmapFormatError(f"{where}: image {path} does not exist")
    try:
        with Image.open(path) as img:
            img.load()
            size = img.size
    except Exception as err:  # PIL raises several types for corrupt files
        raise SubmapFormatError(f"{where}: image {path} cannot be read ({err})") from err
    if size != (intrinsics.width, intrinsics.height):
        raise SubmapFormatError(
            f"{where}: image {path} is {size[0]}x{size[1]} but the intrinsics say "
            f"{intrinsics.width}x{intrinsics.height}"
        )


def load_submap(root: Path, check_images: bool = True) -> Submap:
    """Parse and validate the submap folder `root`.

    Checks: transforms.json parses and has frames; each frame's image exists, decodes, and has the
    intrinsics' size; each transform_matrix is a finite rigid 4x4 with an orthonormal rotation;
    the LiDAR file exists (its points are checked by `read_lidar`); prior files exist.
    """
    root = Path(root)
    path = root / TRANSFORMS
    if not path.is_file():
        raise SubmapFormatError(f"{path} does not exist: not a submap folder")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SubmapFormatError(f"{path}: invalid JSON ({err})") from err
    frames = meta.get("frames")
    if not frames:
        raise SubmapFormatError(f"{path}: no frames (an empty submap)")
    top = parse_intrinsics(meta, None, str(path)) if "fl_x" in meta else None
    if "ply_file_path" not in meta:
        raise SubmapFormatError(f"{path}: no ply_file_path (the aggregated LiDAR cloud)")
    lidar_path = root / meta["ply_file_path"]
    if not lidar_path.is_file():
        raise SubmapFormatError(f"{path}: ply_file_path {lidar_path} does not exist")

    keyframes = []
    for i, frame in enumerate(frames):
        where = f"{path} frame {i} ({frame.get('file_path', '?')})"
        if "file_path" not in frame or "transform_matrix" not in frame:
            raise SubmapFormatError(f"{where}: needs file_path and transform_matrix")
        intr = parse_intrinsics(frame, top, where)
        c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
        if c2w.shape != (4, 4):
            raise SubmapFormatError(f"{where}: transform_matrix must be 4x4, got shape {c2w.shape}")
        if not np.all(np.isfinite(c2w)) or not np.allclose(c2w[3], [0, 0, 0, 1]):
            raise SubmapFormatError(f"{where}: transform_matrix must be finite with last row [0, 0, 0, 1]")
        problem = rotation_error(c2w[:3, :3])
        if problem:
            raise SubmapFormatError(f"{where}: the rotation of transform_matrix {problem}")
        image_path = root / frame["file_path"]
        if check_images:
            check_image(image_path, intr, where)
        keyframes.append(
            Keyframe(
                name=Path(frame["file_path"]).stem,
                image_path=image_path,
                c2w_gl=c2w,
                intrinsics=intr,
                depth_path=_optional_file(root, frame, "depth_file_path", where),
                normal_path=_optional_file(root, frame, "normal_file_path", where),
                gt_depth_path=_optional_file(root, frame, "gt_depth_file_path", where),
                timestamp=frame.get("timestamp"),
            )
        )
    return Submap(root, keyframes, lidar_path, meta)


def read_lidar(path: Path) -> np.ndarray:
    """The aggregated LiDAR cloud `[N, 3]` float32 in the submap frame; raises on an unreadable
    file, no points, or non-finite points (with their count)."""
    try:
        xyz, _ = read_points_ply(path)
    except ValueError as err:
        raise SubmapFormatError(str(err)) from err
    if len(xyz) == 0:
        raise SubmapFormatError(f"{path}: the LiDAR cloud is empty")
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise SubmapFormatError(f"{path}: {int(bad.sum())} of {len(xyz)} LiDAR points are NaN or infinite")
    return xyz
