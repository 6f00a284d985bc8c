"""Camera calibration in, undistorted pinhole images out.

Read from (`read_calibration`):
- an OpenCV FileStorage YAML (`%YAML:1.0`): camodocal's pinhole layout, as S3LI's
  `cfg/cam0_pinhole.yaml` (`projection_parameters`, `distortion_parameters`, `image_width`), or
  OpenCV's calibration output (`camera_matrix`, `distortion_coefficients`);
- a Kalibr camchain (`cam0: {intrinsics: [fu, fv, pu, pv], distortion_model: radtan | equidistant,
  distortion_coeffs, resolution: [w, h]}`), S3LI Vulcano's format;
- a ROS `camera_info` YAML (`camera_matrix: {data}`, `distortion_coefficients: {data}`), or a plain
  one (`fx, fy, cx, cy, width, height` and optionally `k1, k2, p1, p2, k3`);
- or a bag's `sensor_msgs/CameraInfo` (`from_camera_info`).

Every one of them puts the centre of the top-left pixel at (0, 0) (OpenCV's convention); the map
format puts it at (0.5, 0.5) (docs/data_format.md), so the written principal point is the
calibration's plus half a pixel. Distorted images are undistorted (`Undistorter`), optionally
resized, because the map format takes undistorted pinhole images only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import yaml

from reloc.ingest.errors import IngestError
from splatmap.submap import Intrinsics

DistortionModel = Literal["none", "radtan", "equidistant"]


@dataclass(frozen=True)
class Calibration:
    """A camera's intrinsics `K [3, 3]` (OpenCV convention: the top-left pixel's centre at (0, 0)),
    distortion coefficients (radtan: k1, k2, p1, p2[, k3]; equidistant: k1..k4) and the image size
    it was calibrated at; `source` names the file or topic."""

    K: np.ndarray
    dist: tuple[float, ...]
    model: DistortionModel
    width: int
    height: int
    source: str

    def __post_init__(self):
        if not (self.K[0, 0] > 0 and self.K[1, 1] > 0 and self.width > 0 and self.height > 0):
            raise IngestError(f"{self.source}: focal lengths and image size must be positive (K {self.K.tolist()})")
        if self.model == "radtan" and len(self.dist) not in (4, 5, 8):
            raise IngestError(f"{self.source}: radtan distortion needs 4, 5 or 8 coefficients, got {len(self.dist)}")
        if self.model == "equidistant" and len(self.dist) != 4:
            raise IngestError(f"{self.source}: equidistant distortion needs 4 coefficients, got {len(self.dist)}")

    @property
    def distorted(self) -> bool:
        return self.model != "none" and any(d != 0.0 for d in self.dist)


def _radtan_or_none(dist: list[float]) -> DistortionModel:
    return "radtan" if any(float(d) != 0.0 for d in dist) else "none"


def _from_filestorage(path: Path) -> Calibration:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        size = (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real()))
        if not fs.getNode("projection_parameters").empty():  # camodocal
            model = fs.getNode("model_type").string() or "PINHOLE"
            if model != "PINHOLE":
                raise IngestError(f"{path}: camera model {model!r} is not supported (PINHOLE only)")
            proj, dist = fs.getNode("projection_parameters"), fs.getNode("distortion_parameters")
            fx, fy, cx, cy = (proj.getNode(k).real() for k in ("fx", "fy", "cx", "cy"))
            coeffs = [dist.getNode(k).real() for k in ("k1", "k2", "p1", "p2")] if not dist.empty() else [0.0] * 4
            K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        elif not fs.getNode("camera_matrix").empty():  # OpenCV's calibration output
            K = fs.getNode("camera_matrix").mat().astype(np.float64)
            d = fs.getNode("distortion_coefficients")
            coeffs = d.mat().ravel().tolist() if not d.empty() else [0.0] * 4
        else:
            raise IngestError(
                f"{path}: an OpenCV YAML without projection_parameters or camera_matrix; see reloc/ingest/calib.py "
                "for the calibration layouts read"
            )
    finally:
        fs.release()
    return Calibration(K, tuple(coeffs), _radtan_or_none(coeffs), *size, str(path))


def _from_yaml(path: Path, data: dict, camera: str) -> Calibration:
    if any(isinstance(v, dict) and "intrinsics" in v for v in data.values()):  # Kalibr camchain
        if camera not in data:
            raise IngestError(f"{path}: a Kalibr camchain without {camera!r}; it has {sorted(data)} (--camera)")
        cam = data[camera]
        if cam.get("camera_model", "pinhole") != "pinhole":
            raise IngestError(f"{path} {camera}: camera model {cam['camera_model']!r} is not supported (pinhole only)")
        fu, fv, pu, pv = cam["intrinsics"]
        model = cam.get("distortion_model", "radtan")
        if model not in ("radtan", "equidistant", "none"):
            raise IngestError(f"{path} {camera}: distortion model {model!r} is not supported (radtan, equidistant)")
        coeffs = [float(c) for c in cam.get("distortion_coeffs", [])]
        K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]], dtype=np.float64)
        w, h = cam["resolution"]
        return Calibration(K, tuple(coeffs), model if any(coeffs) else "none", int(w), int(h), f"{path} {camera}")
    if "camera_matrix" in data:  # ROS camera_info YAML
        K = np.asarray(data["camera_matrix"]["data"], np.float64).reshape(3, 3)
        coeffs = [float(c) for c in data.get("distortion_coefficients", {}).get("data", [])]
        model = data.get("distortion_model", "plumb_bob")
        if model not in ("plumb_bob", "rational_polynomial", "equidistant"):
            raise IngestError(f"{path}: distortion model {model!r} is not supported")
        kind = "equidistant" if model == "equidistant" else _radtan_or_none(coeffs)
        return Calibration(K, tuple(coeffs), kind, int(data["image_width"]), int(data["image_height"]), str(path))
    if {"fx", "fy", "cx", "cy", "width", "height"} <= set(data):
        coeffs = [float(data.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")]
        K = np.array([[data["fx"], 0.0, data["cx"]], [0.0, data["fy"], data["cy"]], [0.0, 0.0, 1.0]], np.float64)
        return Calibration(
            K, tuple(coeffs), _radtan_or_none(coeffs), int(data["width"]), int(data["height"]), str(path)
        )
    raise IngestError(
        f"{path}: not a calibration layout reloc-import reads (keys {sorted(data)[:12]}); it reads camodocal/OpenCV "
        "YAML, Kalibr camchains, ROS camera_info YAML, or fx, fy, cx, cy, width, height"
    )


def read_calibration(path: Path, camera: str = "cam0") -> Calibration:
    """The calibration in `path` (any layout of the module docstring; `camera`: which camera of a
    Kalibr camchain)."""
    path = Path(path)
    if not path.is_file():
        raise IngestError(f"{path}: no such calibration file")
    text = path.read_text(errors="replace")
    if text.lstrip().startswith("%YAML"):
        return _from_filestorage(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise IngestError(f"{path}: not valid YAML ({err})") from None
    if not isinstance(data, dict):
        raise IngestError(f"{path}: holds a {type(data).__name__}, not a calibration mapping")
    try:
        return _from_yaml(path, data, camera)
    except IngestError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise IngestError(f"{path}: incomplete calibration ({type(err).__name__}: {err})") from None


def from_camera_info(msg, topic: str, rectified: bool) -> Calibration:
    """The calibration a `sensor_msgs/CameraInfo` message carries: of the raw images (K and D), or
    with `rectified`, of the rectified ones (`image_rect` topics: the projection matrix P's left
    3x3, no distortion), as ROS's image_geometry reads it."""
    if rectified:
        P = np.asarray(msg.p if hasattr(msg, "p") else msg.P, np.float64).reshape(3, 4)
        return Calibration(P[:, :3].copy(), (0.0,) * 4, "none", int(msg.width), int(msg.height), f"{topic} (P)")
    K = np.asarray(msg.k if hasattr(msg, "k") else msg.K, np.float64).reshape(3, 3)
    coeffs = [float(c) for c in (msg.d if hasattr(msg, "d") else msg.D)]
    model = msg.distortion_model or "plumb_bob"
    if model not in ("plumb_bob", "rational_polynomial", "equidistant", ""):
        raise IngestError(f"{topic}: distortion model {model!r} is not supported; pass --calib")
    kind = "equidistant" if model == "equidistant" else _radtan_or_none(coeffs)
    return Calibration(K, tuple(coeffs), kind, int(msg.width), int(msg.height), topic)


class Undistorter:
    """Undistorts (and resizes by `scale`) the images of one calibrated camera into a pinhole camera.

    `alpha` (0..1) picks the output camera as OpenCV's `getOptimalNewCameraMatrix` does: 0 keeps
    only valid pixels (no black border), 1 keeps every source pixel. Undistorted or not, the output
    intrinsics are `intrinsics` (map convention: pixel centres at +0.5)."""

    def __init__(self, cal: Calibration, scale: float = 1.0, alpha: float = 0.0):
        if not scale > 0:
            raise IngestError(f"--image-scale must be positive, got {scale}")
        self.cal, self.scale = cal, scale
        w, h = round(cal.width * scale), round(cal.height * scale)
        self.size = (w, h)
        self.maps = None
        D = np.asarray(cal.dist, np.float64)
        if not cal.distorted:
            # Scaling about the image corner: a pixel-centre coordinate u (0 at the first centre)
            # maps to (u + 0.5) s - 0.5.
            K = cal.K.copy()
            K[:2] *= [[w / cal.width], [h / cal.height]]
            K[0, 2] = (cal.K[0, 2] + 0.5) * w / cal.width - 0.5
            K[1, 2] = (cal.K[1, 2] + 0.5) * h / cal.height - 0.5
        elif cal.model == "equidistant":
            K = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
                cal.K, D, (cal.width, cal.height), np.eye(3), balance=alpha, new_size=(w, h)
            )
            self.maps = cv2.fisheye.initUndistortRectifyMap(cal.K, D, np.eye(3), K, (w, h), cv2.CV_16SC2)
        else:
            K, _ = cv2.getOptimalNewCameraMatrix(cal.K, D, (cal.width, cal.height), alpha, (w, h))
            self.maps = cv2.initUndistortRectifyMap(cal.K, D, None, K, (w, h), cv2.CV_16SC2)
        self.intrinsics = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5, w, h)

    def check(self, image: np.ndarray, where: str) -> None:
        """Raise unless `image` has the calibrated size."""
        h, w = image.shape[:2]
        if (w, h) != (self.cal.width, self.cal.height):
            raise IngestError(
                f"{where} carries {w}x{h} images but the calibration {self.cal.source} is for "
                f"{self.cal.width}x{self.cal.height}; give this camera's calibration (at its recorded resolution)"
            )

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The undistorted, resized image (same dtype and channels)."""
        if self.maps is not None:
            return cv2.remap(image, *self.maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if self.size != (self.cal.width, self.cal.height):
            return cv2.resize(image, self.size, interpolation=cv2.INTER_AREA)
        return image
