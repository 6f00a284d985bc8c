"""The sources `reloc-import` reads, one config class each, registered in `SOURCES`:

- `s3li`: a DLR S3LI sequence: its ROS 1 bag, the D-GNSS track (`GT/<seq>/global_lle.pos`), a
  SLAM/VIO trajectory (TUM) for orientation, and the camera calibration; `--variant etna`
  (rectified mono8 `/stereo/left/image_rect`) or `vulcano` (raw Bayer `/g319c_left/image_raw`,
  undistorted with a Kalibr camchain, a quarter of its size as the toolkit makes it);
- `rosbag`: any ROS 1 or ROS 2 bag: an image topic, a PointCloud2 topic and a pose source
  (`topic:NAME` for nav_msgs/Odometry, geometry_msgs/PoseStamped, PoseWithCovarianceStamped,
  TransformStamped or tf2_msgs/TFMessage; `tum:FILE`), optionally GNSS to place it in ENU;
- `folder`: images, scans and a TUM pose file in a folder (`reloc.ingest.files`).

Each opens into a `Recording`: camera-to-world poses of the image topic's optical frame (OpenCV
axes): the pose source's poses times `--T-body-cam` (the camera in the pose source's frame;
identity: the pose source tracks the camera itself), and with GNSS aligned to local ENU.
`--T-cam-lidar` maps LiDAR points into the camera frame (identity when omitted). Transforms are
`x y z yaw pitch roll`, `x y z qx qy qz qw`, or a 3x4 / 4x4 matrix (`parse_transform`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from reloc.ingest.align import AlignConfig, align_to_gnss
from reloc.ingest.bag import Bag
from reloc.ingest.calib import Calibration, Undistorter, from_camera_info, read_calibration
from reloc.ingest.decode import (
    IMAGE_TYPES,
    POINTCLOUD_TYPES,
    POSE_TYPES,
    CloudFields,
    CorruptMessage,
    decode_image,
    decode_pointcloud2,
    decode_poses,
    stamp_ns,
)
from reloc.ingest.errors import Dropped, IngestError
from reloc.ingest.files import IMAGE_SUFFIXES, SCAN_SUFFIXES, read_image_file, read_scan_file, stamped_files
from reloc.ingest.gnss import GPS_UTC_LEAP_S, read_pos, to_enu
from reloc.ingest.importer import ImportConfig
from reloc.ingest.recording import IMAGE_RANK, SCAN_RANK, Event, Frame, Recording, Scan, parse_transform, queries_from
from reloc.ingest.trajectory import Trajectory, read_tum

Transform = tuple[float, ...]


@dataclass(kw_only=True)
class GnssOptions:
    """How a GNSS track places the poses (the `s3li` and `rosbag` sources)."""

    gnss_max_quality: int = 2
    """Keep GNSS fixes of RTKLIB quality Q at most this (1 fix, 2 float, 5 single)."""
    enu_origin: tuple[float, float, float] | None = None
    """ENU origin: latitude, longitude (degrees), height (m); default: the first kept fix."""
    leap_seconds: int = GPS_UTC_LEAP_S
    """GPS time minus UTC, for .pos files in GPS time."""
    align: AlignConfig = field(default_factory=AlignConfig)


@dataclass(frozen=True)
class BagSettings:
    """How to read one bag: what the `rosbag` and `s3li` commands resolve their options to."""

    image_topic: str
    lidar_topic: str
    pose_source: str
    calib: Path | None
    camera: str
    camera_info_topic: str | None
    rectified: bool | None
    image_scale: float
    undistort_alpha: float
    T_cam_lidar: np.ndarray
    T_body_cam: np.ndarray
    tf_frames: tuple[str, str] | None
    gnss: Path | None
    geo: GnssOptions
    image_time_offset_s: float
    lidar_time_offset_s: float
    max_pose_gap_s: float
    bag_time: bool
    fields: CloudFields


def camera_info_topic(image_topic: str) -> str:
    """The `camera_info` topic beside an image topic (`/cam/image_raw[/compressed]` → `/cam/camera_info`)."""
    topic = image_topic.removesuffix("/compressed")
    return topic.rsplit("/", 1)[0] + "/camera_info"


def _calibration(bag: Bag, s: BagSettings) -> Calibration:
    if s.calib is not None:
        return read_calibration(s.calib, s.camera)
    topic = s.camera_info_topic or camera_info_topic(s.image_topic)
    if topic not in bag.types:
        raise IngestError(
            f"{bag.path}: no --calib given and no camera_info topic {topic!r} beside {s.image_topic} "
            f"(--camera-info-topic); its topics are:\n{bag.topics_text()}"
        )
    bag.require(topic, ("sensor_msgs/msg/CameraInfo",), "--camera-info-topic")
    rectified = s.rectified if s.rectified is not None else "rect" in s.image_topic.rsplit("/", 1)[-1]
    for _, msgtype, _, raw in bag.messages([topic]):
        return from_camera_info(bag.deserialize(raw, msgtype), f"{bag.path} {topic}", rectified)
    raise IngestError(f"{bag.path}: topic {topic} holds no message; pass --calib")


def _topic_poses(bag: Bag, topic: str, s: BagSettings, dropped: Dropped) -> Trajectory:
    msgtype = bag.require(topic, POSE_TYPES, "--pose-source topic:NAME")
    stamps, poses, pairs = [], [], {}
    for _, _, t, raw in bag.messages([topic]):
        try:
            found = decode_poses(bag.deserialize(raw, msgtype), msgtype)
        except (ValueError, CorruptMessage) as err:
            dropped.corrupt(topic, f"bag time {t}: {err}")
            continue
        for stamp, T, parent, child in found:
            stamp = t if s.bag_time else stamp
            pairs[(parent, child)] = pairs.get((parent, child), 0) + 1
            if s.tf_frames is None or (parent, child) == tuple(s.tf_frames):
                stamps.append(stamp)
                poses.append(T)
    if msgtype == "tf2_msgs/msg/TFMessage" and s.tf_frames is None and len(pairs) > 1:
        listed = ", ".join(f"{p} -> {c} ({n})" for (p, c), n in sorted(pairs.items()))
        raise IngestError(
            f"{bag.path} {topic}: transforms between several frames ({listed}); pick one with --tf-frames PARENT CHILD"
        )
    if not poses:
        raise IngestError(
            f"{bag.path} {topic}: no pose{'' if s.tf_frames is None else f' from {s.tf_frames[0]} to {s.tf_frames[1]}'}"
        )
    return Trajectory.from_matrices(np.asarray(stamps), np.stack(poses), f"{bag.path.name}:{topic}", s.max_pose_gap_s)


def pose_source(text: str, bag: Bag, s: BagSettings, dropped: Dropped) -> Trajectory:
    """The poses `--pose-source` names: `topic:NAME` (in `bag`) or `tum:FILE`."""
    scheme, _, value = text.partition(":")
    if scheme == "topic" and value:
        return _topic_poses(bag, value, s, dropped)
    if scheme == "tum" and value:
        return read_tum(Path(value), s.max_pose_gap_s)
    raise IngestError(
        f"--pose-source {text!r}: give topic:NAME (a pose topic of the bag) or tum:FILE (a TUM trajectory)"
    )


def place(
    poses: Trajectory, gnss: Path | None, s: BagSettings, origin: tuple[float, float, float] | None, dropped: Dropped
) -> tuple[Trajectory, dict | None, dict | None]:
    """`(camera-to-world poses, geo, alignment residuals)`: the pose source's poses aligned to the
    GNSS fixes in ENU at `origin` (default: the first good fix), if any, then times `T_body_cam`."""
    geo = residuals = None
    if gnss is not None:
        track = read_pos(gnss, s.geo.leap_seconds)
        good = track.select(track.q <= s.geo.gnss_max_quality)
        dropped.add(str(gnss), f"fixes of quality > {s.geo.gnss_max_quality}", len(track) - len(good))
        if not len(good):
            raise IngestError(
                f"{gnss}: no fix of quality <= {s.geo.gnss_max_quality} ({track.quality_counts()}); raise "
                "--gnss-max-quality (RTKLIB Q: 1 fix, 2 float, 5 single)"
            )
        if origin is None:
            origin = (float(good.lat[0]), float(good.lon[0]), float(good.h[0]))
        poses, residuals = align_to_gnss(poses, good.t_ns, to_enu(good, origin), good, s.geo.align)
        geo = {"origin": list(origin), "datum": "WGS84", "gnss": str(gnss)}
    return poses.then(s.T_body_cam, f"{poses.name} (camera)"), geo, residuals


def open_bag(path: Path, s: BagSettings, pose_text: str, gnss: Path | None, origin, dropped: Dropped) -> Recording:
    """A bag as a `Recording` (see the module docstring)."""
    bag = Bag(path)
    try:
        bag.require(s.image_topic, IMAGE_TYPES, "--image-topic")
        bag.require(s.lidar_topic, POINTCLOUD_TYPES, "--lidar-topic")
        undistort = Undistorter(_calibration(bag, s), s.image_scale, s.undistort_alpha)
        poses, geo, residuals = place(pose_source(pose_text, bag, s, dropped), gnss, s, origin, dropped)
    except BaseException:
        bag.close()
        raise
    image_offset, lidar_offset = round(s.image_time_offset_s * 1e9), round(s.lidar_time_offset_s * 1e9)

    def image(msg, where: str) -> np.ndarray:
        rgb = decode_image(msg, where)
        undistort.check(rgb, f"{bag.path} {s.image_topic}")
        return undistort(rgb)

    def events(position: int | None) -> Iterator[Event]:
        for topic, msgtype, t_bag, raw in bag.messages([s.image_topic, s.lidar_topic], position):
            try:
                msg = bag.deserialize(raw, msgtype)
                t = t_bag if s.bag_time else stamp_ns(msg)
            except ValueError as err:
                dropped.corrupt(topic, f"bag time {t_bag}: {err}")
                continue
            if topic == s.image_topic:
                where = f"{bag.path.name} {topic} at {(t + image_offset) * 1e-9:.6f} s"
                yield Frame(t + image_offset, (t + image_offset, IMAGE_RANK, t_bag), where, partial(image, msg, where))
            else:
                where = f"{bag.path.name} {topic} at {(t + lidar_offset) * 1e-9:.6f} s"
                load = partial(decode_pointcloud2, msg, s.fields, where)
                yield Scan(t + lidar_offset, (t + lidar_offset, SCAN_RANK, t_bag), where, load)

    notes = []
    if undistort.cal.distorted:
        notes.append(
            f"images undistorted ({undistort.cal.model}, alpha {s.undistort_alpha}) from {undistort.cal.source}"
        )
    return Recording(
        name=str(bag.path),
        image_stream=s.image_topic,
        lidar_stream=s.lidar_topic,
        intrinsics=undistort.intrinsics,
        poses=poses,
        T_cam_lidar=s.T_cam_lidar,
        start_ns=bag.start_ns,
        end_ns=bag.end_ns,
        events=events,
        close=bag.close,
        geo=geo,
        alignment=residuals,
        notes=notes,
    )


@dataclass(kw_only=True)
class RosbagImport(ImportConfig, GnssOptions):
    """`reloc-import rosbag`: any ROS 1 (.bag) or ROS 2 (folder) bag."""

    kind: ClassVar[str] = "rosbag"
    bag: Path
    """The bag: a ROS 1 .bag file or a ROS 2 bag folder."""
    image_topic: str
    """sensor_msgs/Image (any encoding: mono8, rgb8, bgr8, Bayer, ...) or sensor_msgs/CompressedImage."""
    lidar_topic: str
    """sensor_msgs/PointCloud2 (x, y, z; intensity and a per-point time field when present)."""
    pose_source: str
    """topic:NAME (Odometry, PoseStamped, PoseWithCovarianceStamped, TransformStamped, TFMessage)
    or tum:FILE (t x y z qx qy qz qw)."""
    calib: Path | None = None
    """Pinhole YAML, OpenCV YAML or Kalibr camchain; default: the bag's camera_info beside the image topic."""
    camera: str = "cam0"
    """Which camera of a Kalibr camchain."""
    camera_info_topic: str | None = None
    """The camera_info topic (default: beside the image topic)."""
    rectified: bool | None = None
    """Whether the images are rectified, so camera_info's P (not K and D) describes them; None:
    when the image topic's name says so (image_rect)."""
    image_scale: float = 1.0
    """Resize the (undistorted) images by this factor."""
    undistort_alpha: float = 0.0
    """0: undistorted images keep only valid pixels; 1: every source pixel (black borders)."""
    T_cam_lidar: Transform = ()
    """LiDAR → camera (maps LiDAR points into the camera's OpenCV frame); identity when omitted."""
    T_body_cam: Transform = ()
    """The camera's optical frame in the pose source's frame; identity: the poses are the camera's."""
    tf_frames: tuple[str, str] | None = None
    """For a tf topic: the PARENT CHILD frames whose transform is the pose."""
    gnss: Path | None = None
    """An RTKLIB .pos track: the poses are aligned to it and the map placed in local ENU."""
    image_time_offset_s: float = 0.0
    """Added to the image stamps (a camera clock offset)."""
    lidar_time_offset_s: float = 0.0
    """Added to the scan stamps (a LiDAR clock offset)."""
    max_pose_gap_s: float = 1.0
    """No pose is interpolated across a gap in the pose source longer than this."""
    bag_time: bool = False
    """Stamp every message with its bag (receive) time instead of its header stamp (for drivers
    that leave the header unstamped)."""
    queries_from: str | None = None
    """Queries from START:END (seconds from the bag's start; left out of the map) or a second bag."""
    queries_pose_source: str | None = None
    """The second bag's pose source (default: --pose-source; a tum: file must be given anew)."""
    queries_gnss: Path | None = None
    """The second bag's GNSS track (default: --gnss)."""

    def settings(self) -> BagSettings:
        return BagSettings(
            self.image_topic,
            self.lidar_topic,
            self.pose_source,
            self.calib,
            self.camera,
            self.camera_info_topic,
            self.rectified,
            self.image_scale,
            self.undistort_alpha,
            parse_transform(self.T_cam_lidar, "--T-cam-lidar"),
            parse_transform(self.T_body_cam, "--T-body-cam"),
            self.tf_frames,
            self.gnss,
            GnssOptions(**{f.name: getattr(self, f.name) for f in fields(GnssOptions)}),
            self.image_time_offset_s,
            self.lidar_time_offset_s,
            self.max_pose_gap_s,
            self.bag_time,
            self.lidar.fields,
        )

    def inputs(self) -> list[Path]:
        files = [self.bag, self.calib, self.gnss, self.queries_gnss]
        files += [
            Path(p.split(":", 1)[1]) for p in (self.pose_source, self.queries_pose_source or "") if p.startswith("tum:")
        ]
        spec = queries_from(self.queries_from)
        return [p for p in (*files, spec if isinstance(spec, Path) else None) if p is not None]

    def open(self, dropped: Dropped, origin=None) -> Recording:
        return open_bag(self.bag, self.settings(), self.pose_source, self.gnss, origin or self.enu_origin, dropped)

    def open_queries(self, path: Path, dropped: Dropped, origin) -> Recording:
        pose = self.queries_pose_source or self.pose_source
        if self.queries_pose_source is None and pose.startswith("tum:"):
            raise IngestError(
                f"--queries-from {path}: a second bag needs its own trajectory (--queries-pose-source tum:FILE)"
            )
        return open_bag(path, self.settings(), pose, self.queries_gnss or self.gnss, origin, dropped)


def _etna_T_cam_lidar() -> Transform:
    """The S3LI toolkit's Etna LiDAR → camera transform (scripts/create_dataset.py): the rotation
    q (w, x, y, z) = (0.701916, 0.711917, -0.0208134, -0.00745561), corrected by -0.04 rad about the
    camera's y axis, and t = (0.1, 0, 0) m."""
    q = Rotation.from_euler("y", -0.04) * Rotation.from_quat([0.711917, -0.0208134, -0.00745561, 0.701916])
    return (0.1, 0.0, 0.0, *(float(v) for v in q.as_quat()))


S3LI_VARIANTS: dict[str, dict] = {
    "etna": {
        "image_topic": "/stereo/left/image_rect",
        "lidar_topic": "/bf_lidar/points_raw",
        "T_cam_lidar": _etna_T_cam_lidar(),
        "lidar_time_offset_s": 0.1,  # the toolkit's LiDAR clock offset on Etna
        "image_scale": 1.0,
    },
    "vulcano": {
        "image_topic": "/g319c_left/image_raw",
        "lidar_topic": "/bf_lidar/points_raw",
        # camera_left -> lidar as the S3LI Vulcano notes give it: xyz (0.15, -0.02, -0.02) m, ypr
        # (-0.005, 0, 1.623) rad. Not checked against a recording: verify with the summary's
        # "LiDAR in view" share and override with --T-cam-lidar.
        "T_cam_lidar": (0.15, -0.02, -0.02, -0.005, 0.0, 1.623),
        "lidar_time_offset_s": 0.0,
        "image_scale": 0.25,  # the toolkit's image_resize_factor
    },
}


@dataclass(kw_only=True)
class S3LIImport(ImportConfig, GnssOptions):
    """`reloc-import s3li`: a DLR S3LI sequence (Etna or Vulcano)."""

    kind: ClassVar[str] = "s3li"
    bag: Path
    """Bagfiles/<seq>.bag (ROS 1)."""
    gt: Path
    """The D-GNSS track: GT/<seq>/global_lle.pos (Etna) or d-gnss/*.pos (Vulcano)."""
    trajectory: Path
    """A SLAM/VIO trajectory of the sequence (TUM text, e.g. Eval/BASALT_STEREO_INERTIAL/<seq>/*.txt):
    orientation, aligned to the GNSS positions."""
    calib: Path | None = None
    """Etna: cfg/cam0_pinhole.yaml (default: the bag's /stereo/left/camera_info); Vulcano: the Kalibr camchain."""
    variant: Literal["etna", "vulcano"] = "etna"
    camera: str = "cam0"
    image_topic: str | None = None
    """Default: the variant's (/stereo/left/image_rect, /g319c_left/image_raw)."""
    lidar_topic: str | None = None
    """Default: /bf_lidar/points_raw."""
    T_cam_lidar: Transform | None = None
    """Default: the variant's (the toolkit's calibration)."""
    T_body_cam: Transform = ()
    """The camera in the trajectory's frame (identity: the trajectory is the left camera's)."""
    queries_from: str | None = None
    """Queries from START:END (seconds from the bag's start) or another sequence's bag."""
    queries_trajectory: Path | None = None
    """That sequence's trajectory (needed with a second bag)."""
    queries_gt: Path | None = None
    """That sequence's GNSS track (default: --gt, when it holds both)."""

    def rosbag(self) -> RosbagImport:
        """The same import as a `rosbag` one: the variant's topics and calibration filled in."""
        v = S3LI_VARIANTS[self.variant]
        shared = {f.name: getattr(self, f.name) for f in (*fields(ImportConfig), *fields(GnssOptions))}
        return RosbagImport(
            **shared,
            bag=self.bag,
            image_topic=self.image_topic or v["image_topic"],
            lidar_topic=self.lidar_topic or v["lidar_topic"],
            pose_source=f"tum:{self.trajectory}",
            calib=self.calib,
            camera=self.camera,
            image_scale=v["image_scale"],
            T_cam_lidar=v["T_cam_lidar"] if self.T_cam_lidar is None else self.T_cam_lidar,
            T_body_cam=self.T_body_cam,
            gnss=self.gt,
            lidar_time_offset_s=v["lidar_time_offset_s"],
            queries_from=self.queries_from,
            queries_pose_source=None if self.queries_trajectory is None else f"tum:{self.queries_trajectory}",
            queries_gnss=self.queries_gt,
        )

    def inputs(self) -> list[Path]:
        return self.rosbag().inputs()

    def open(self, dropped: Dropped, origin=None) -> Recording:
        return self.rosbag().open(dropped, origin)

    def open_queries(self, path: Path, dropped: Dropped, origin) -> Recording:
        return self.rosbag().open_queries(path, dropped, origin)


@dataclass(kw_only=True)
class FolderImport(ImportConfig):
    """`reloc-import folder`: DATA/images/<t>.png|jpg, DATA/lidar/<t>.ply|npy|pcd, DATA/poses.txt (TUM),
    DATA/intrinsics.yaml."""

    kind: ClassVar[str] = "folder"
    data: Path
    """The folder (layout above; file names end with their timestamps)."""
    calib: Path | None = None
    """The calibration (any layout --calib reads); default: DATA/intrinsics.yaml."""
    poses: Path | None = None
    """The TUM pose file; default: DATA/poses.txt."""
    T_cam_lidar: Transform = ()
    T_body_cam: Transform = ()
    stamp_unit: Literal["s", "ns"] = "s"
    """The unit of the timestamps in the file names."""
    max_pose_gap_s: float = 1.0
    queries_from: str | None = None
    """Queries from START:END (seconds from the first file) or a second folder of the same layout."""

    def inputs(self) -> list[Path]:
        spec = queries_from(self.queries_from)
        return [p for p in (self.calib, self.poses, spec if isinstance(spec, Path) else None) if p is not None] + [
            self.data
        ]

    def open(self, dropped: Dropped, origin=None) -> Recording:
        return self._open(Path(self.data), self.poses or Path(self.data) / "poses.txt")

    def open_queries(self, path: Path, dropped: Dropped, origin) -> Recording:
        return self._open(path, path / "poses.txt")

    def _open(self, data: Path, poses_path: Path) -> Recording:
        if not data.is_dir():
            raise IngestError(f"{data}: no such folder")
        undistort = Undistorter(read_calibration(self.calib or data / "intrinsics.yaml"))
        poses = read_tum(poses_path, self.max_pose_gap_s).then(parse_transform(self.T_body_cam, "--T-body-cam"))
        image_files = stamped_files(data / "images", IMAGE_SUFFIXES, self.stamp_unit)
        scan_files = stamped_files(data / "lidar", SCAN_SUFFIXES, self.stamp_unit)

        def image(path: Path) -> np.ndarray:
            rgb = read_image_file(path)
            undistort.check(rgb, str(path))
            return undistort(rgb)

        def events(position: int | None) -> Iterator[Event]:
            stream = [Frame(t, (t, IMAGE_RANK, t), str(p), partial(image, p)) for t, p in image_files]
            stream += [
                Scan(t, (t, SCAN_RANK, t), str(p), partial(read_scan_file, p, self.lidar.fields)) for t, p in scan_files
            ]
            for ev in sorted(stream, key=lambda e: e.key):
                if position is None or ev.key[2] >= position:
                    yield ev

        start = min(image_files[0][0], scan_files[0][0])
        end = max(image_files[-1][0], scan_files[-1][0])
        return Recording(
            name=str(data),
            image_stream=str(data / "images"),
            lidar_stream=str(data / "lidar"),
            intrinsics=undistort.intrinsics,
            poses=poses,
            T_cam_lidar=parse_transform(self.T_cam_lidar, "--T-cam-lidar"),
            start_ns=start,
            end_ns=end,
            events=events,
        )


SOURCES: dict[str, type[ImportConfig]] = {"s3li": S3LIImport, "rosbag": RosbagImport, "folder": FolderImport}
"""`reloc-import <kind>`: the source configs by subcommand."""
