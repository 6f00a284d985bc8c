"""Decoding ROS messages (as `rosbags` deserialises them) into arrays: images into RGB, point clouds
into points with their intensities and per-point times, pose messages into transforms.

A message that cannot be what its type says (a buffer shorter than its size, an undecodable JPEG)
raises `CorruptMessage`, which the reader counts and skips; what no message of the stream can be
decoded by (an encoding nobody knows) raises `IngestError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from rosbags.image import ImageConversionError, ImageFormatError
from rosbags.image.image import convert_color, to_cvtype  # public, not re-exported by the package
from scipy.spatial.transform import Rotation

from reloc.ingest.errors import IngestError

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POINTCLOUD_TYPES = ("sensor_msgs/msg/PointCloud2",)
POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
    "tf2_msgs/msg/TFMessage",
)
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
"""sensor_msgs/PointField datatypes (INT8 ... FLOAT64) as NumPy type codes."""
TIME_FIELDS = ("point_time_offset", "time_offset", "t", "time", "timestamp", "offset_time")
"""Per-point time fields, by the names drivers use (Blickfeld, Ouster, Velodyne, Livox), first found wins."""


class CorruptMessage(ValueError):
    """One message that does not hold what its type and fields say."""


def stamp_ns(msg) -> int:
    """A message's header stamp in nanoseconds."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def decode_image(msg, where: str) -> np.ndarray:
    """`[H, W, 3]` uint8 RGB of a `sensor_msgs/Image` (any encoding rosbags-image knows: mono8/16,
    rgb8, bgr8, Bayer RGGB/BGGR/GBRG/GRBG, YUV, ...; row padding honoured) or a
    `sensor_msgs/CompressedImage` (JPEG, PNG)."""
    if hasattr(msg, "format"):  # CompressedImage
        img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise CorruptMessage(f"{where}: the {msg.format or 'compressed'} image data does not decode")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    try:
        _, _, typestr, channels = to_cvtype(msg.encoding)
    except ImageFormatError:
        raise IngestError(
            f"{where}: image encoding {msg.encoding!r} is not supported; supported are mono8/16, rgb8, bgr8, "
            "rgba8, bgra8, bayer_rggb8 (and the other Bayer orders), yuv422, nv12/nv21, or a CompressedImage topic"
        ) from None
    dtype = np.dtype(typestr)
    row = msg.width * channels * dtype.itemsize
    data = np.asarray(msg.data, np.uint8)
    if msg.width == 0 or msg.height == 0 or msg.step < row or len(data) < msg.step * (msg.height - 1) + row:
        raise CorruptMessage(
            f"{where}: {len(data)} bytes cannot hold a {msg.width}x{msg.height} {msg.encoding} image "
            f"with step {msg.step}"
        )
    rows = np.lib.stride_tricks.as_strided(data, shape=(msg.height, row), strides=(msg.step, 1))
    img = np.ascontiguousarray(rows).view(dtype.newbyteorder(">" if msg.is_bigendian else "<"))
    img = img.astype(dtype.newbyteorder("="), copy=False).reshape(msg.height, msg.width, channels)
    if channels == 1:
        img = img[..., 0]
    try:
        rgb = convert_color(img, msg.encoding, "rgb8")
    except (ImageConversionError, cv2.error) as err:
        raise IngestError(f"{where}: cannot convert {msg.encoding!r} images to RGB ({err})") from None
    return np.ascontiguousarray(rgb)


@dataclass(frozen=True)
class Points:
    """One scan: points `xyz [N, 3]` (metres, the sensor's frame), `intensity [N]` (or None when
    the cloud has no such field) and per-point time offsets `offset_s [N]` from the scan's stamp
    (or None)."""

    xyz: np.ndarray
    intensity: np.ndarray | None
    offset_s: np.ndarray | None


@dataclass(frozen=True)
class CloudFields:
    """Which PointCloud2 fields to read besides x, y, z."""

    intensity: str = "intensity"
    """The intensity field (Blickfeld and most drivers: `intensity`); a cloud without it is not
    intensity-filtered (the summary says so)."""
    time: str | None = None
    """The per-point time field; None: the first of `TIME_FIELDS` the cloud has."""
    time_unit_s: float | None = None
    """Seconds per unit of the time field; None: 1 for float fields (Velodyne's `time`), 1e-9 for
    integer ones (nanoseconds: Blickfeld's `point_time_offset`, Ouster's `t`)."""


def cloud_dtype(msg, where: str) -> np.dtype:
    """The NumPy record layout of a PointCloud2's points (its fields at their offsets, `point_step` wide)."""
    names, formats, offsets = [], [], []
    order = ">" if msg.is_bigendian else "<"
    for f in msg.fields:
        if f.datatype not in POINTFIELD_DTYPES:
            raise CorruptMessage(f"{where}: field {f.name!r} has unknown datatype {f.datatype}")
        base = np.dtype(order + POINTFIELD_DTYPES[f.datatype])
        names.append(f.name)
        formats.append(base if f.count <= 1 else np.dtype((base, (f.count,))))
        offsets.append(f.offset)
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})
    except ValueError as err:
        raise CorruptMessage(f"{where}: fields {names} do not fit point_step {msg.point_step} ({err})") from None


def decode_pointcloud2(msg, fields: CloudFields, where: str) -> Points:
    """The points of a `sensor_msgs/PointCloud2` (any field layout with x, y, z; Blickfeld Cube 1:
    x, y, z float32, intensity, ambient_light, point_id, point_time_offset uint32, point_step 28)."""
    dtype = cloud_dtype(msg, where)
    n = msg.width * msg.height
    data = np.asarray(msg.data, np.uint8)
    if msg.row_step < msg.width * msg.point_step or len(data) < msg.row_step * msg.height:
        raise CorruptMessage(
            f"{where}: {len(data)} bytes cannot hold {msg.height} rows of {msg.width} points "
            f"(row_step {msg.row_step}, point_step {msg.point_step})"
        )
    rows = data[: msg.row_step * msg.height].reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step]
    rec = np.ascontiguousarray(rows).reshape(-1).view(dtype)[:n]
    return points_from_columns({name: rec[name] for name in dtype.names or ()}, fields, where)


def points_from_columns(columns: dict[str, np.ndarray], fields: CloudFields, where: str) -> Points:
    """`Points` from per-point columns by name (a point cloud's fields: x, y, z and any others)."""
    if not {"x", "y", "z"} <= set(columns):
        raise IngestError(f"{where}: the point cloud has no x, y, z fields (fields: {sorted(columns)})")
    xyz = np.stack([columns["x"], columns["y"], columns["z"]], axis=-1).astype(np.float64)
    intensity = columns[fields.intensity].astype(np.float32) if fields.intensity in columns else None
    name = fields.time or next((f for f in TIME_FIELDS if f in columns), None)
    if name is None:
        return Points(xyz, intensity, None)
    if name not in columns:
        raise IngestError(f"{where}: no point time field {name!r} (fields: {sorted(columns)})")
    raw = columns[name]
    unit = fields.time_unit_s
    if unit is None:
        unit = 1.0 if np.issubdtype(raw.dtype, np.floating) else 1e-9
    return Points(xyz, intensity, raw.astype(np.float64) * unit)


def _rigid(position, orientation) -> np.ndarray:
    T = np.eye(4)
    q = [orientation.x, orientation.y, orientation.z, orientation.w]
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = [position.x, position.y, position.z]
    return T


def decode_poses(msg, msgtype: str) -> list[tuple[int, np.ndarray, str, str]]:
    """`[(t_ns, T_parent_child [4, 4], parent frame, child frame)]` of a pose message
    (`POSE_TYPES`; a TFMessage gives all its transforms). Raises CorruptMessage for a
    quaternion far from unit length."""
    if msgtype == "tf2_msgs/msg/TFMessage":
        return [p for tf in msg.transforms for p in decode_poses(tf, "geometry_msgs/msg/TransformStamped")]
    if msgtype == "geometry_msgs/msg/TransformStamped":
        position, orientation = msg.transform.translation, msg.transform.rotation
        child = msg.child_frame_id
    elif msgtype == "nav_msgs/msg/Odometry":
        position, orientation, child = msg.pose.pose.position, msg.pose.pose.orientation, msg.child_frame_id
    elif msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        position, orientation, child = msg.pose.pose.position, msg.pose.pose.orientation, ""
    else:
        position, orientation, child = msg.pose.position, msg.pose.orientation, ""
    norm = np.linalg.norm([orientation.x, orientation.y, orientation.z, orientation.w])
    if not np.isfinite(norm) or abs(norm - 1.0) > 1e-3:
        raise CorruptMessage(f"orientation quaternion of norm {norm:.4f}, not a rotation")
    return [(stamp_ns(msg), _rigid(position, orientation), msg.header.frame_id, child)]
