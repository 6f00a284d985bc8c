"""Recordings made to order, for `reloc-import`'s tests (tests/test_import*.py) and its benchmark
(benchmarks/import_bag.py): ROS 1 / ROS 2 bags written with `rosbags` (images in any encoding,
Blickfeld-layout point clouds, odometry, camera_info), RTKLIB `.pos` tracks, TUM trajectories,
calibration files and plain folders, from a `reloc-synth` world's posed images and exact depth.

The truth they carry is the world's: `world_shots` reads its keyframes and queries (camera-to-world
poses, images, exact depth), `scan_from_depth` makes a LiDAR scan of the points that depth shows,
each point measured from the sensor's pose at its own time, so an importer that de-skews and
places it right gets back exactly the world's points.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation, Slerp

from reloc.ingest.gnss import GPS_EPOCH_UNIX_S, GPS_UTC_LEAP_S, WGS84_A, WGS84_E2, R_enu_ecef, geodetic_to_ecef
from splatmap.camera import R_BODY_CAM_CV, c2w_cv_from_gl, invert_rigid
from splatmap.mapdata import load_map, load_queries
from splatmap.submap import Intrinsics, load_submap

BLICKFELD_FIELDS = (("x", 7), ("y", 7), ("z", 7), ("intensity", 6), ("ambient_light", 6), ("point_id", 6))
BLICKFELD_FIELDS += (("point_time_offset", 6),)
"""The Blickfeld Cube 1 PointCloud2 layout: x, y, z float32, then uint32 fields; point_step 28."""


@dataclass(frozen=True)
class Shot:
    """One camera exposure: time, camera-to-world `c2w_cv [4, 4]` (OpenCV axes), `image [H, W, 3]`
    uint8 RGB, exact z-depth `[H, W]` (0: none) and intrinsics (pixel centres at +0.5)."""

    t_ns: int
    c2w_cv: np.ndarray
    image: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics


def world_shots(world: Path, t0_ns: int) -> tuple[list[Shot], list[Shot]]:
    """`(keyframes, queries)` of a reloc-synth world in time order, their world times shifted by
    `t0_ns` (a world's clock starts at 0)."""

    def shot(t: float, c2w_cv, image_path, depth_path, intr) -> Shot:
        rgb = np.asarray(Image.open(image_path).convert("RGB"))
        return Shot(t0_ns + round(t * 1e9), c2w_cv, rgb, np.load(depth_path), intr)

    keyframes = []
    for entry in load_map(world):
        for kf in load_submap(entry.path).keyframes:
            c2w = entry.T_world_submap @ c2w_cv_from_gl(kf.c2w_gl)
            keyframes.append(shot(kf.timestamp, c2w, kf.image_path, kf.gt_depth_path, kf.intrinsics))
    queries = [
        shot(q.timestamp, c2w_cv_from_gl(q.c2w_gl_world), q.image_path, q.gt_depth_path, q.intrinsics)
        for q in load_queries(world)
    ]
    return sorted(keyframes, key=lambda s: s.t_ns), sorted(queries, key=lambda s: s.t_ns)


class SlerpPath:
    """A camera path through posed samples `(t_ns [N], c2w [N, 4, 4])`, interpolated between the
    two samples around a time with scipy's slerp and a linear translation (the motion model of a
    pose stream). `dense(step_s)` samples it more densely, with every original sample kept."""

    def __init__(self, t_ns: np.ndarray, c2w: np.ndarray):
        self.t_ns, self.c2w = np.asarray(t_ns, np.int64), np.asarray(c2w)

    def __call__(self, t_ns: np.ndarray) -> np.ndarray:
        t_ns = np.asarray(t_ns, np.int64)
        i = np.clip(np.searchsorted(self.t_ns, t_ns, side="right") - 1, 0, len(self.t_ns) - 2)
        out = np.empty((len(t_ns), 4, 4))
        for j in np.unique(i):
            sel = i == j
            a, b = self.t_ns[j], self.t_ns[j + 1]
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix(self.c2w[[j, j + 1], :3, :3]))
            alpha = (t_ns[sel] - a) / (b - a)
            out[sel] = np.eye(4)
            out[sel, :3, :3] = slerp(alpha).as_matrix()
            out[sel, :3, 3] = self.c2w[j, :3, 3] + alpha[:, None] * (self.c2w[j + 1, :3, 3] - self.c2w[j, :3, 3])
        return out

    def dense(self, step_s: float) -> tuple[np.ndarray, np.ndarray]:
        """`(t_ns, c2w)` every ~`step_s` seconds: each interval split into equal parts."""
        times = []
        for a, b in zip(self.t_ns[:-1], self.t_ns[1:], strict=True):
            n = max(1, int(np.ceil((b - a) * 1e-9 / step_s)))
            times += [a + (b - a) * k // n for k in range(n)]
        times.append(self.t_ns[-1])
        t = np.asarray(times, np.int64)
        return t, self(t)


@dataclass(frozen=True)
class ScanTruth:
    """A scan as written (`xyz [N, 3]` in the LiDAR frame, `intensity`, `offset_ns`, both uint32)
    and the world points of its genuine returns (`world [M, 3]`, M <= N)."""

    xyz: np.ndarray
    intensity: np.ndarray
    offset_ns: np.ndarray
    world: np.ndarray


def depth_points(shot: Shot, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """`(world [N, 3], row [N])`: the points `shot`'s exact depth shows at every `stride`-th pixel,
    and their image rows as fractions of the height."""
    intr = shot.intrinsics
    v, u = np.mgrid[stride // 2 : intr.height : stride, stride // 2 : intr.width : stride]
    d = shot.depth[v, u]
    v, u, d = v[d > 0], u[d > 0], d[d > 0]
    cam = np.stack([(u + 0.5 - intr.cx) / intr.fx * d, (v + 0.5 - intr.cy) / intr.fy * d, d, np.ones_like(d)], -1)
    return (cam @ shot.c2w_cv.T)[:, :3], v / intr.height


def lidar_scan(
    world: np.ndarray,
    t_ns: int,
    offset_ns: np.ndarray,
    camera_path,
    T_cam_lidar: np.ndarray,
    rng: np.random.Generator,
    spurious: int = 20,
    nonfinite: int = 5,
) -> ScanTruth:
    """A scan of the world points `[N, 3]`, each measured at `t_ns + offset_ns` from the LiDAR's
    pose then (`camera_path(t_ns) @ T_cam_lidar`), plus `spurious` dim returns (intensity <= 15,
    floating in front of the sensor) and `nonfinite` NaN returns."""
    T_lidar_world = invert_rigid(camera_path(t_ns + offset_ns) @ T_cam_lidar)
    xyz = np.einsum("nij,nj->ni", T_lidar_world[:, :3, :3], world) + T_lidar_world[:, :3, 3]
    dim = rng.normal(0.0, 2.0, (spurious, 3)) + [0.0, 0.0, 8.0]
    nan = np.full((nonfinite, 3), np.nan)
    return ScanTruth(
        np.concatenate([xyz, dim, nan]).astype(np.float32),
        np.concatenate(
            [rng.integers(40, 250, len(xyz)), rng.integers(0, 16, spurious), np.full(nonfinite, 100)]
        ).astype(np.uint32),
        np.concatenate([offset_ns, np.zeros(spurious + nonfinite, np.int64)]).astype(np.uint32),
        world,
    )


class BagWriter:
    """A ROS 1 (`ros=1`: PATH.bag) or ROS 2 (`ros=2`: folder PATH) bag being written; topics are
    added as first written. Messages are built with the bag's own typestore (`make`)."""

    def __init__(self, path: Path, ros: int):
        self.ros = ros
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
        self.writer = Writer1(path) if ros == 1 else Writer2(path, version=9)
        self.writer.open()
        self.conns: dict[str, object] = {}

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.writer.close()

    def make(self, msgtype: str, **fields):
        return self.ts.types[msgtype](**fields)

    def header(self, t_ns: int, frame: str):
        stamp = self.make("builtin_interfaces/msg/Time", sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        extra = {"seq": 0} if self.ros == 1 else {}
        return self.make("std_msgs/msg/Header", stamp=stamp, frame_id=frame, **extra)

    def write(self, topic: str, msg, t_ns: int) -> None:
        """`msg` on `topic` at bag time `t_ns`."""
        msgtype = msg.__msgtype__
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros == 1 else self.ts.serialize_cdr(msg, msgtype)
        self.writer.write(self.conns[topic], t_ns, data)

    def raw(self, topic: str, msgtype: str, data: bytes, t_ns: int) -> None:
        """Bytes written as a message of `msgtype` on `topic` as they are (a corrupt message)."""
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        self.writer.write(self.conns[topic], t_ns, data)

    def image(self, t_ns: int, rgb: np.ndarray, encoding: str, frame: str = "camera"):
        """A sensor_msgs/Image of `rgb [H, W, 3]` in `encoding`: mono8 (its grey), rgb8, bgr8 or
        bayer_rggb8 (the RGGB mosaic of it)."""
        h, w = rgb.shape[:2]
        if encoding == "mono8":
            data = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        elif encoding == "rgb8":
            data = rgb
        elif encoding == "bgr8":
            data = rgb[..., ::-1]
        elif encoding == "bayer_rggb8":
            data = np.empty((h, w), np.uint8)
            data[0::2, 0::2], data[0::2, 1::2] = rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1]
            data[1::2, 0::2], data[1::2, 1::2] = rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]
        else:
            raise ValueError(encoding)
        data = np.ascontiguousarray(data)
        return self.make(
            "sensor_msgs/msg/Image",
            header=self.header(t_ns, frame),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=data.strides[0],
            data=data.reshape(-1),
        )

    def compressed(self, t_ns: int, rgb: np.ndarray, fmt: str = "png", frame: str = "camera"):
        ok, buf = cv2.imencode(f".{fmt}", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        return self.make(
            "sensor_msgs/msg/CompressedImage", header=self.header(t_ns, frame), format=fmt, data=buf.reshape(-1)
        )

    def cloud(self, t_ns: int, scan: ScanTruth, frame: str = "lidar"):
        """A Blickfeld-layout sensor_msgs/PointCloud2 (point_step 28) of the scan."""
        n = len(scan.xyz)
        rec = np.zeros(n, [(name, "<f4" if dt == 7 else "<u4") for name, dt in BLICKFELD_FIELDS])
        rec["x"], rec["y"], rec["z"] = scan.xyz.T
        rec["intensity"], rec["point_time_offset"] = scan.intensity, scan.offset_ns
        rec["ambient_light"], rec["point_id"] = 7, np.arange(n)
        fields = [
            self.make("sensor_msgs/msg/PointField", name=name, offset=4 * i, datatype=dt, count=1)
            for i, (name, dt) in enumerate(BLICKFELD_FIELDS)
        ]
        return self.make(
            "sensor_msgs/msg/PointCloud2",
            header=self.header(t_ns, frame),
            height=1,
            width=n,
            fields=fields,
            is_bigendian=False,
            point_step=28,
            row_step=28 * n,
            data=rec.view(np.uint8),
            is_dense=False,
        )

    def odometry(self, t_ns: int, T: np.ndarray, frame: str = "odom", child: str = "base_link"):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        point = self.make("geometry_msgs/msg/Point", x=T[0, 3], y=T[1, 3], z=T[2, 3])
        quat = self.make("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3])
        pose = self.make(
            "geometry_msgs/msg/PoseWithCovariance",
            pose=self.make("geometry_msgs/msg/Pose", position=point, orientation=quat),
            covariance=np.zeros(36),
        )
        zero = self.make("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        twist = self.make(
            "geometry_msgs/msg/TwistWithCovariance",
            twist=self.make("geometry_msgs/msg/Twist", linear=zero, angular=zero),
            covariance=np.zeros(36),
        )
        return self.make(
            "nav_msgs/msg/Odometry", header=self.header(t_ns, frame), child_frame_id=child, pose=pose, twist=twist
        )

    def camera_info(self, t_ns: int, intr: Intrinsics, frame: str = "camera"):
        """sensor_msgs/CameraInfo of pinhole intrinsics (written in ROS's convention: the centre of
        the top-left pixel at (0, 0))."""
        K = intr.K() - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        names = ("D", "K", "R", "P") if self.ros == 1 else ("d", "k", "r", "p")
        values = (np.zeros(5), K.reshape(-1), np.eye(3).reshape(-1), P.reshape(-1))
        roi = self.make("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self.make(
            "sensor_msgs/msg/CameraInfo",
            header=self.header(t_ns, frame),
            height=intr.height,
            width=intr.width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **dict(zip(names, values, strict=True)),
        )


def ecef_to_geodetic(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS84 latitude, longitude (degrees) and height of ECEF points `[N, 3]`, by fixed-point
    iteration on the latitude (to 1e-12 rad)."""
    x, y, z = xyz.T
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1 - WGS84_E2))
    for _ in range(20):
        n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - n
        new = np.arctan2(z, p * (1 - WGS84_E2 * n / (n + h)))
        if np.max(np.abs(new - lat)) < 1e-13:
            lat = new
            break
        lat = new
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    return np.degrees(lat), np.degrees(lon), p / np.cos(lat) - n


def enu_to_geodetic(enu: np.ndarray, origin: tuple[float, float, float]):
    """WGS84 latitude, longitude, height of points `[N, 3]` given in the ENU frame at `origin`."""
    ecef = geodetic_to_ecef(*origin) + enu @ R_enu_ecef(origin[0], origin[1])
    return ecef_to_geodetic(ecef)


def write_pos(
    path: Path, t_ns: np.ndarray, lat, lon, h, q, time_format: str = "date", time_system: str = "GPST"
) -> None:
    """An RTKLIB solution file: UTC times `t_ns` written in GPS time (or UTC), as a date and time
    (S3LI Etna) or GPS week and seconds (Vulcano), to the nanosecond (RTKLIB's `out-timendec` 9);
    11 decimals of a degree (~1 um)."""
    lines = [
        "% program   : RTKPOST ver.2.4.3 b34 (made by benchmarks/bags.py)",
        "% (lat/lon/height=WGS84/ellipsoidal,Q=1:fix,2:float,3:sbas,4:dgps,5:single,6:ppp,ns=# of satellites)",
        f"%  {time_system:<21} latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)",
    ]
    for t, a, b, c, qq in zip(t_ns, lat, lon, h, q, strict=True):
        t = int(t) + (GPS_UTC_LEAP_S * 10**9 if time_system == "GPST" else 0)
        if time_format == "date":
            day = datetime.fromtimestamp(t // 10**9, tz=timezone.utc).strftime("%Y/%m/%d %H:%M:%S")
            stamp = f"{day}.{t % 10**9:09d}"
        else:
            week, ns = divmod(t - GPS_EPOCH_UNIX_S * 10**9, 604800 * 10**9)
            stamp = f"{week} {ns // 10**9}.{ns % 10**9:09d}"
        lines.append(f"{stamp} {a:16.11f} {b:16.11f} {c:12.6f} {int(qq):3d}  10   0.0050   0.0050   0.0100")
    Path(path).write_text("\n".join(lines) + "\n")


def write_tum(path: Path, t_ns, T: np.ndarray) -> None:
    """Poses `T [N, 4, 4]` at times `t_ns [N]` as a TUM trajectory (nanosecond-exact stamps)."""
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, p, qq in zip(t_ns, T[:, :3, 3], q, strict=True):
        lines.append(f"{int(t) // 10**9}.{int(t) % 10**9:09d} " + " ".join(f"{v:.12f}" for v in (*p, *qq)))
    Path(path).write_text("\n".join(lines) + "\n")


def write_pinhole_yaml(path: Path, intr: Intrinsics) -> None:
    """S3LI's cfg/cam0_pinhole.yaml layout (camodocal, OpenCV FileStorage) of pinhole intrinsics."""
    Path(path).write_text(
        "%YAML:1.0\n---\nmodel_type: PINHOLE\ncamera_name: camera_left\n"
        f"image_width: {intr.width}\nimage_height: {intr.height}\n"
        "distortion_parameters:\n   k1: 0\n   k2: 0\n   p1: 0\n   p2: 0\n"
        f"projection_parameters:\n   fx: {intr.fx!r}\n   fy: {intr.fy!r}\n"
        f"   cx: {intr.cx - 0.5!r}\n   cy: {intr.cy - 0.5!r}\n"
    )


def write_kalibr(path: Path, K: np.ndarray, dist: list[float], size: tuple[int, int], model: str = "radtan") -> None:
    """A Kalibr camchain with one camera (`K` in OpenCV's convention)."""
    cam = {
        "camera_model": "pinhole",
        "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
        "distortion_model": model,
        "distortion_coeffs": [float(d) for d in dist],
        "resolution": list(size),
        "rostopic": "/cam0/image_raw",
    }
    Path(path).write_text(json.dumps({"cam0": cam}, indent=1))  # JSON is YAML


def drive(
    n: int, speed_mps: float, rate_hz: float, t0_ns: int, radius_m: float = 200.0
) -> Iterator[tuple[int, np.ndarray]]:
    """`n` camera poses `(t_ns, c2w_cv)` of a rover driving a circle of `radius_m` at `speed_mps`,
    sampled at `rate_hz`: camera 1.3 m up, looking ahead and 15 degrees down."""
    pitch = Rotation.from_euler("x", -np.radians(15.0))
    base = Rotation.from_matrix(R_BODY_CAM_CV)
    for i in range(n):
        t = i / rate_hz
        a = speed_mps * t / radius_m
        T = np.eye(4)
        T[:3, :3] = (Rotation.from_euler("z", a) * base * pitch).as_matrix()
        T[:3, 3] = [radius_m * np.sin(a), radius_m * (1 - np.cos(a)), 1.3]
        yield t0_ns + round(t * 1e9), T
