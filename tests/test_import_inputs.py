"""`reloc-import`'s stages against closed-form truth (pose interpolation, WGS84, the Umeyama fit,
the co-visibility trigger, image and point-cloud decoding, calibration layouts and undistortion,
the voxel cloud), and every bad input it refuses, each with its message: small recordings made
here with benchmarks/bags.py."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage.data
from scipy.spatial.transform import Rotation

from benchmarks.bags import (
    BagWriter,
    ScanTruth,
    drive,
    enu_to_geodetic,
    write_kalibr,
    write_pinhole_yaml,
    write_pos,
    write_tum,
)
from reloc.ingest.align import umeyama
from reloc.ingest.bag import Bag
from reloc.ingest.calib import Undistorter, from_camera_info, read_calibration
from reloc.ingest.decode import CloudFields, decode_image, decode_pointcloud2
from reloc.ingest.errors import Dropped, IngestError
from reloc.ingest.gnss import WGS84_A, WGS84_F, geodetic_to_ecef, read_pos, to_enu
from reloc.ingest.importer import TimeOrder, import_map
from reloc.ingest.keyframes import CovisibilityTrigger, KeyframeConfig, median_displacement
from reloc.ingest.lidar import VoxelCloud
from reloc.ingest.recording import Scan, TimeSpan, parse_span, parse_transform, queries_from
from reloc.ingest.sources import RosbagImport
from reloc.ingest.trajectory import Trajectory, read_tum
from reloc.world.lidar import voxel_downsample
from splatmap.camera import rigid, rotation_angle_deg
from splatmap.submap import Intrinsics

T0_NS = 1_750_000_000 * 10**9


# --- closed-form truth ----------------------------------------------------------------------------


def test_interpolation_is_exact_for_a_constant_twist():
    """Slerp + linear translation is exact for a constant angular velocity about a fixed axis and a
    constant linear velocity; no pose across a gap longer than max_gap_s (but at its samples), none
    outside the samples."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    omega, v, R0 = 0.4, np.array([1.0, 0.2, -0.1]), Rotation.from_euler("xyz", [10, 20, 30], degrees=True)

    def truth(t_s):
        return rigid((Rotation.from_rotvec(omega * t_s * axis) * R0).as_matrix(), v * t_s + [5.0, 6.0, 7.0])

    stamps = T0_NS + np.array([0, 10**9, 2 * 10**9, 5 * 10**9])  # a 3 s gap at the end
    traj = Trajectory.from_matrices(
        stamps, np.stack([truth((t - T0_NS) * 1e-9) for t in stamps]), "truth", max_gap_s=1.5
    )
    query = T0_NS + np.array([0, 123_456_789, 999_999_999, 1_500_000_000, 2 * 10**9, 3 * 10**9, 5 * 10**9, 6 * 10**9])
    T, ok = traj.at(query)
    assert ok.tolist() == [True, True, True, True, True, False, True, False]
    for Ti, t in zip(T[ok], query[ok], strict=True):
        want = truth((t - T0_NS) * 1e-9)
        assert np.abs(Ti[:3, 3] - want[:3, 3]).max() < 1e-12
        assert rotation_angle_deg(Ti[:3, :3], want[:3, :3]) < 1e-9


def test_tum_files_round_trip_and_name_a_bad_line(tmp_path):
    t = T0_NS + np.array([0, 333_333_333, 10**9 + 7])
    T = np.stack([rigid(Rotation.from_euler("z", a).as_matrix(), [a, 2 * a, 0.0]) for a in (0.1, 0.2, 0.3)])
    write_tum(tmp_path / "t.txt", t, T)
    traj = read_tum(tmp_path / "t.txt")
    assert traj.t_ns.tolist() == t.tolist() and np.abs(traj.matrices() - T).max() < 1e-11
    (tmp_path / "bad.txt").write_text("# t x y z qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(IngestError, match=r"bad.txt:3: not a TUM pose"):
        read_tum(tmp_path / "bad.txt")
    (tmp_path / "q.txt").write_text("1.0 0 0 0 0 0 0 2\n")
    with pytest.raises(IngestError, match=r"q.txt:1: quaternion .* is not of unit length"):
        read_tum(tmp_path / "q.txt")


def test_wgs84_at_known_points():
    a, b = WGS84_A, WGS84_A * (1 - WGS84_F)
    got = geodetic_to_ecef([0.0, 90.0, 0.0, -90.0], [0.0, 0.0, 90.0, 45.0], [0.0, 0.0, 100.0, 10.0])
    want = [[a, 0, 0], [0, 0, b], [0, a + 100.0, 0], [0, 0, -(b + 10.0)]]
    assert np.abs(got - np.array(want)).max() < 1e-6


@pytest.mark.parametrize(("time_format", "time_system"), [("date", "GPST"), ("week", "GPST"), ("date", "UTC")])
def test_rtklib_tracks_read_back_in_utc_and_enu(tmp_path, time_format, time_system):
    """Both of S3LI's time formats and either time system; positions 1 km around the origin come
    back in ENU to the micrometre."""
    origin = (37.75, 14.99, 2900.0)
    enu = np.random.default_rng(0).uniform(-1000, 1000, (20, 3))
    t = T0_NS + np.arange(20) * 200_000_123
    write_pos(tmp_path / "g.pos", t, *enu_to_geodetic(enu, origin), np.ones(20), time_format, time_system)
    track = read_pos(tmp_path / "g.pos")
    assert track.t_ns.tolist() == t.tolist()
    assert np.abs(to_enu(track, origin) - enu).max() < 1e-5


def test_umeyama_recovers_a_rigid_transform_a_similarity_and_a_yaw():
    rng = np.random.default_rng(1)
    src = rng.normal(0, 20, (50, 3))
    R = Rotation.from_euler("ZYX", [70, -4, 6], degrees=True).as_matrix()
    for scale, yaw_only, Rt in (
        (False, False, R),
        (True, False, R),
        (False, True, Rotation.from_euler("z", 70, degrees=True).as_matrix()),
    ):
        s = 2.5 if scale else 1.0
        dst = s * src @ Rt.T + [10.0, -3.0, 2.0]
        T, got_s = umeyama(src, dst, scale, yaw_only)
        assert (
            abs(got_s - s) < 1e-9
            and np.abs(T[:3, :3] - s * Rt).max() < 1e-9
            and np.abs(T[:3, 3] - [10, -3, 2]).max() < 1e-7
        )


def test_covisibility_trigger_measures_the_displacement_euclidean():
    """A texture moved along the image diagonal by (d, -d): the S3LI toolkit's |dx + dy| is 0 for
    any d; the Euclidean median is d * sqrt(2), and the trigger fires past 30 px."""
    texture = cv2.cvtColor(skimage.data.gravel(), cv2.COLOR_GRAY2RGB)

    def view(dx: int, dy: int) -> np.ndarray:
        return np.ascontiguousarray(texture[150 + dy : 150 + dy + 240, 150 + dx : 150 + dx + 320])

    trigger = CovisibilityTrigger(KeyframeConfig(covisibility_px=30.0, distance_m=1e9, angle_deg=1e9))
    pose = np.eye(4)
    assert trigger.check(pose, view(0, 0))
    trigger.accept(pose, view(0, 0))
    assert not trigger.check(pose, view(20, -20))  # 28.3 px
    assert trigger.check(pose, view(23, -23))  # 32.5 px
    pts_a = trigger._features(view(0, 0))[0]
    assert median_displacement(pts_a + [23, -23], pts_a) == pytest.approx(23 * np.sqrt(2))
    # No texture, no matches: the distance rule decides.
    blank = np.zeros((240, 320, 3), np.uint8)
    trigger = CovisibilityTrigger(KeyframeConfig(distance_m=1.0, angle_deg=10.0))
    trigger.accept(pose, blank)
    assert not trigger.check(rigid(np.eye(3), [0.5, 0, 0]), blank) and trigger.check(
        rigid(np.eye(3), [1.2, 0, 0]), blank
    )


def test_voxel_cloud_in_batches_is_the_one_pass_voxel_mean():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-3, 3, (30000, 3))
    cloud = VoxelCloud(0.25, batch=4000)
    for part in np.array_split(pts, 7):
        cloud.add(part, np.ones(len(part), np.float32))
    got, intensity = cloud.points()
    want = voxel_downsample(pts, 0.25)
    assert got.shape == want.shape and np.abs(got - want).max() < 1e-12 and np.all(intensity == 1.0)
    keep_all = VoxelCloud(0.0, batch=100)
    keep_all.add(pts[:500], None)
    keep_all.add(pts[500:700], None)
    assert np.array_equal(keep_all.points()[0], pts[:700]) and keep_all.points()[1] is None


def test_events_come_in_stamp_order_within_the_reorder_window():
    """Messages read out of stamp order by up to the window come out sorted; one stamped further
    back than the window behind those already released is dropped and counted."""
    stamps = [0, 300, 100, 200, 900, 600, 1500, 50, 1600, 2600]  # ms, in recording order
    events = [Scan(t * 10**6, (t * 10**6, 1, i), "", lambda: None) for i, t in enumerate(stamps)]
    dropped = Dropped()
    out = [e.t_ns // 10**6 for e in TimeOrder(events, 500 * 10**6, dropped, lambda e: "/scan")]
    assert out == [0, 100, 200, 300, 600, 900, 1500, 1600, 2600]
    assert dropped.to_json() == {"/scan": {"stamped > 0.5 s before messages read earlier": 1}}


def test_transforms_and_query_spans_from_the_command_line():
    T = rigid(Rotation.from_euler("ZYX", [0.3, -0.2, 0.1]).as_matrix(), [1.0, 2.0, 3.0])
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    for values in ((1, 2, 3, 0.3, -0.2, 0.1), (1, 2, 3, *q), tuple(T[:3].reshape(-1)), tuple(T.reshape(-1))):
        assert np.abs(parse_transform(values, "--T") - T).max() < 1e-12
    assert np.array_equal(parse_transform((), "--T"), np.eye(4))
    with pytest.raises(IngestError, match="--T-cam-lidar: 5 values"):
        parse_transform((1, 2, 3, 4, 5), "--T-cam-lidar")
    with pytest.raises(IngestError, match="not a rigid transform"):
        parse_transform(tuple((2 * T).reshape(-1)), "--T")
    assert queries_from("600:") == "600:" and queries_from("10.5:20") == "10.5:20"
    assert queries_from("bags/revisit.bag") == Path("bags/revisit.bag")
    assert parse_span("600:", T0_NS, T0_NS + 10**12) == TimeSpan(T0_NS + 600 * 10**9, T0_NS + 10**12 + 1)
    with pytest.raises(IngestError, match="the span ends before it starts"):
        parse_span("20:10", T0_NS, T0_NS + 10**12)


# --- decoding --------------------------------------------------------------------------------------


def test_images_decode_to_rgb_in_every_encoding(tmp_path):
    """mono8, rgb8, bgr8 (with row padding), PNG and JPEG CompressedImage, and Bayer RGGB, through a
    ROS 2 bag; Bayer on a card of flat colours, whose inside the demosaicing must give exactly."""
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    card = np.zeros((24, 32, 3), np.uint8)
    card[:, :16], card[:, 16:] = (200, 40, 10), (10, 90, 220)
    with BagWriter(tmp_path / "bag", ros=2) as bag:
        for enc in ("mono8", "rgb8"):
            bag.write(f"/{enc}", bag.image(T0_NS, rgb, enc), T0_NS)
        padded = bag.image(T0_NS, rgb, "bgr8")
        rows = np.asarray(padded.data).reshape(24, 96)
        padded.data, padded.step = np.concatenate([rows, np.zeros((24, 4), np.uint8)], axis=1).reshape(-1), 100
        bag.write("/bgr8", padded, T0_NS)
        bag.write("/png", bag.compressed(T0_NS, rgb, "png"), T0_NS)
        bag.write("/jpeg", bag.compressed(T0_NS, card, "jpg"), T0_NS)
        bag.write("/bayer", bag.image(T0_NS, card, "bayer_rggb8"), T0_NS)
    with Bag(tmp_path / "bag") as bag:
        got = {t: decode_image(bag.deserialize(raw, mt), t) for t, mt, _, raw in bag.messages(list(bag.types))}
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    assert np.array_equal(got["/mono8"], np.repeat(grey[..., None], 3, axis=-1))
    for topic in ("/rgb8", "/bgr8", "/png"):
        assert np.array_equal(got[topic], rgb), topic
    assert np.array_equal(got["/bayer"][2:-2, 2:14], card[2:-2, 2:14]) and np.array_equal(
        got["/bayer"][2:-2, 18:-2], card[2:-2, 18:-2]
    )
    assert np.abs(got["/jpeg"][4:-4, 4:12].astype(int) - card[4:-4, 4:12]).max() <= 8


def test_point_clouds_decode_by_field_name(tmp_path):
    """The Blickfeld layout, and another driver's: float64 x, y, z, a float time in seconds, padding."""
    rng = np.random.default_rng(4)
    xyz = rng.normal(0, 5, (50, 3)).astype(np.float32)
    scan = ScanTruth(xyz, rng.integers(0, 255, 50).astype(np.uint32), rng.integers(0, 10**8, 50).astype(np.uint32), xyz)
    with BagWriter(tmp_path / "bag", ros=2) as bag:
        bag.write("/bf", bag.cloud(T0_NS, scan), T0_NS)
        rec = np.zeros(50, [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("time", "<f4"), ("pad", "V12")])
        rec["x"], rec["y"], rec["z"], rec["time"] = *xyz.T, scan.offset_ns * 1e-9
        fields = [
            bag.make("sensor_msgs/msg/PointField", name=n, offset=o, datatype=d, count=1)
            for n, o, d in (("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("time", 24, 7))
        ]
        msg = bag.cloud(T0_NS, scan)
        msg.fields, msg.point_step, msg.row_step, msg.data = fields, 40, 2000, rec.view(np.uint8)
        bag.write("/other", msg, T0_NS)
    with Bag(tmp_path / "bag") as bag:
        got = {
            t: decode_pointcloud2(bag.deserialize(raw, mt), CloudFields(), t)
            for t, mt, _, raw in bag.messages(["/bf", "/other"])
        }
    assert np.array_equal(got["/bf"].xyz, xyz) and np.array_equal(got["/bf"].intensity, scan.intensity)
    assert np.abs(got["/bf"].offset_s - scan.offset_ns * 1e-9).max() < 1e-15
    assert np.array_equal(got["/other"].xyz, xyz) and got["/other"].intensity is None
    assert np.abs(got["/other"].offset_s - scan.offset_ns * 1e-9).max() < 1e-8


# --- calibration -----------------------------------------------------------------------------------


def test_calibration_layouts_and_the_half_pixel(tmp_path):
    """S3LI's camodocal YAML, a ROS camera_info YAML, a plain one: all in OpenCV's pixel convention,
    written as the map's (+0.5)."""
    intr = Intrinsics(579.488, 579.488, 342.633, 256.306, 688, 512)
    write_pinhole_yaml(tmp_path / "cam0_pinhole.yaml", intr)
    (tmp_path / "ros.yaml").write_text(
        "image_width: 688\nimage_height: 512\ncamera_matrix: {rows: 3, cols: 3, data: [579.488, 0, 342.133, 0, "
        "579.488, 255.806, 0, 0, 1]}\ndistortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, "
        "data: [0, 0, 0, 0, 0]}\n"
    )
    (tmp_path / "plain.yaml").write_text(
        "fx: 579.488\nfy: 579.488\ncx: 342.133\ncy: 255.806\nwidth: 688\nheight: 512\n"
    )
    for name in ("cam0_pinhole.yaml", "ros.yaml", "plain.yaml"):
        got = Undistorter(read_calibration(tmp_path / name)).intrinsics
        assert np.allclose([got.fx, got.fy, got.cx, got.cy], [intr.fx, intr.fy, intr.cx, intr.cy]) and (
            got.width,
            got.height,
        ) == (688, 512), name
    half = Undistorter(read_calibration(tmp_path / "plain.yaml"), scale=0.25).intrinsics
    assert (
        (half.width, half.height) == (172, 128)
        and half.cx == pytest.approx(intr.cx * 0.25)
        and half.fx == pytest.approx(intr.fx * 0.25)
    )
    # A bag's camera_info: of the raw images (K, D), or of rectified ones (P).
    with BagWriter(tmp_path / "bag", ros=2) as bag:
        info = bag.camera_info(T0_NS, intr)
    info.d = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    info.p = (info.p.reshape(3, 4) * [[1.02], [1.02], [1.0]]).reshape(-1)
    raw, rect = from_camera_info(info, "/cam/camera_info", False), from_camera_info(info, "/cam/camera_info", True)
    assert (
        raw.distorted
        and raw.K[0, 0] == intr.fx
        and not rect.distorted
        and rect.K[0, 0] == pytest.approx(1.02 * intr.fx)
    )
    (tmp_path / "unknown.yaml").write_text("focal: 3\n")
    with pytest.raises(IngestError, match="not a calibration layout"):
        read_calibration(tmp_path / "unknown.yaml")


def test_kalibr_radtan_images_are_undistorted_to_the_pinhole_camera(tmp_path):
    """Dots drawn where a radtan camera sees 3-D points land, once undistorted, where the output
    pinhole camera (`Undistorter.intrinsics`, pixel centres at +0.5) projects those points."""
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    dist = [-0.25, 0.08, 0.001, -0.0005]
    write_kalibr(tmp_path / "camchain.yaml", K, dist, (320, 240))
    undistort = Undistorter(read_calibration(tmp_path / "camchain.yaml"))
    grid = np.stack(np.meshgrid(np.linspace(-0.35, 0.35, 5), np.linspace(-0.25, 0.25, 4)), -1).reshape(-1, 2)
    points = np.column_stack([grid, np.ones(len(grid))])
    distorted = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, np.asarray(dist))[0][:, 0]
    image = np.zeros((240 * 8, 320 * 8), np.uint8)  # dots drawn at 8x, then averaged down: sub-pixel centres
    for u, v in distorted:
        cv2.circle(image, (round((u + 0.5) * 8 - 0.5), round((v + 0.5) * 8 - 0.5)), 12, 255, -1)
    image = cv2.resize(image, (320, 240), interpolation=cv2.INTER_AREA)
    out = undistort(np.repeat(image[..., None], 3, axis=-1))[..., 0].astype(np.float64)
    n, labels = cv2.connectedComponents((out > 20).astype(np.uint8))
    K_out = undistort.intrinsics.K()
    want = points @ K_out.T
    want = want[:, :2] / want[:, 2:]
    for i in range(1, n):
        rows, cols = np.nonzero(labels == i)
        w = out[rows, cols]
        centre = np.array([np.sum(w * (cols + 0.5)), np.sum(w * (rows + 0.5))]) / w.sum()
        assert np.min(np.linalg.norm(want - centre, axis=1)) < 0.3
    assert n - 1 == len(points)


# --- bad input -------------------------------------------------------------------------------------


def small_bag(
    path: Path,
    ros: int = 2,
    n: int = 30,
    encoding: str = "mono8",
    corrupt: tuple[int, ...] = (),
    pose_shift_s: float = 0.0,
    info_size: tuple[int, int] = (64, 48),
    time_unit: float = 1e-9,
    garbage_scans: tuple[int, ...] = (),
    tf: bool = False,
) -> Path:
    """A 3 s drive at 10 Hz: 64x48 images of a moving texture, camera_info, scans of a plane
    (x, y, z, intensity, point_time_offset in `time_unit` s), odometry of the camera (stamped
    `pose_shift_s` late), and with `tf` the same poses on /tf (odom -> camera) beside another
    transform (odom -> wheel); the images at `corrupt` with half their bytes, the scans at
    `garbage_scans` 7 bytes that deserialise as nothing."""
    texture = cv2.cvtColor(skimage.data.moon(), cv2.COLOR_GRAY2RGB)
    intr = Intrinsics(50.0, 50.0, 32.0, 24.0, *info_size)
    rng = np.random.default_rng(5)
    with BagWriter(path, ros=ros) as bag:
        bag.write("/cam/camera_info", bag.camera_info(T0_NS, intr), T0_NS)
        for i, (t, c2w) in enumerate(drive(n, 1.0, 10.0, T0_NS)):
            img = np.ascontiguousarray(texture[100 + 2 * i : 148 + 2 * i, 100:164])
            msg = bag.image(t, img, encoding)
            if i in corrupt:
                msg.data = msg.data[: len(msg.data) // 2]
            bag.write("/cam/image_raw", msg, t)
            ground = rng.uniform([-5, 1.3, 4], [5, 1.3, 20], (300, 3))  # 1.3 m below the camera, ahead
            world = ground @ c2w[:3, :3].T + c2w[:3, 3]
            T_lidar_world = np.linalg.inv(c2w)
            xyz = (world @ T_lidar_world[:3, :3].T + T_lidar_world[:3, 3]).astype(np.float32)
            offsets = np.round(np.linspace(0.0, 0.05, 300) / time_unit).astype(np.uint32)
            bag.write(
                "/lidar/points", bag.cloud(t, ScanTruth(xyz, np.full(300, 100, np.uint32), offsets, world)), t + 1
            )
            if i in garbage_scans:
                bag.raw("/lidar/points", "sensor_msgs/msg/PointCloud2", b"garbage", t + 3)
            bag.write("/odom", bag.odometry(t + round(pose_shift_s * 1e9), c2w), t + 2)
            if tf:
                stamped = [transform(bag, t, c2w, "odom", "camera"), transform(bag, t, np.eye(4), "odom", "wheel")]
                bag.write("/tf", bag.make("tf2_msgs/msg/TFMessage", transforms=stamped), t + 4)
    return path


def transform(bag: BagWriter, t_ns: int, T: np.ndarray, parent: str, child: str):
    """A geometry_msgs/TransformStamped of `T` (parent <- child)."""
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return bag.make(
        "geometry_msgs/msg/TransformStamped",
        header=bag.header(t_ns, parent),
        child_frame_id=child,
        transform=bag.make(
            "geometry_msgs/msg/Transform",
            translation=bag.make("geometry_msgs/msg/Vector3", x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=bag.make("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def rosbag(bag: Path, out: Path, **kw) -> RosbagImport:
    options = {"image_topic": "/cam/image_raw", "lidar_topic": "/lidar/points", "pose_source": "topic:/odom"}
    return RosbagImport(out=out, bag=bag, validate=False, **{**options, **kw})


def test_small_bag_imports(tmp_path):
    summary = import_map(rosbag(small_bag(tmp_path / "bag"), tmp_path / "map"))
    assert summary["submaps"] == 1 and summary["keyframes"] >= 3 and summary["lidar_points"] > 0


def test_missing_topic_lists_the_bags_topics(tmp_path):
    bag = small_bag(tmp_path / "bag")
    with pytest.raises(IngestError) as err:
        import_map(rosbag(bag, tmp_path / "map", image_topic="/camera/image"))
    message = str(err.value)
    assert "has no topic '/camera/image' (--image-topic)" in message
    for line in ("/cam/image_raw  [sensor_msgs/msg/Image, 30 messages]", "/odom  [nav_msgs/msg/Odometry, 30 messages]"):
        assert line in message
    with pytest.raises(
        IngestError, match=r"topic '/odom' is nav_msgs/msg/Odometry, not one of sensor_msgs/msg/PointCloud2"
    ):
        import_map(rosbag(bag, tmp_path / "map", lidar_topic="/odom"))


def test_unknown_image_encoding(tmp_path):
    bag = small_bag(tmp_path / "bag", encoding="mono8")
    weird = tmp_path / "weird"
    with BagWriter(weird, ros=2) as w, Bag(bag) as b:
        for topic, msgtype, t, raw in b.messages(list(b.types)):
            msg = b.deserialize(raw, msgtype)
            if topic == "/cam/image_raw":
                msg.encoding = "yuv420p"
            w.write(topic, msg, t)
    with pytest.raises(IngestError, match=r"image encoding 'yuv420p' is not supported; supported are mono8"):
        import_map(rosbag(weird, tmp_path / "map"))


def test_corrupt_messages_are_skipped_and_counted_then_fatal(tmp_path):
    bag = small_bag(tmp_path / "bag", corrupt=(4, 9), garbage_scans=(12,))
    summary = import_map(rosbag(bag, tmp_path / "map"))
    assert summary["dropped"]["/cam/image_raw"]["corrupt"] == 2 and summary["dropped"]["/lidar/points"]["corrupt"] == 1
    with pytest.raises(
        IngestError,
        match=r"/cam/image_raw: 2 corrupt messages, more than --max-corrupt 1 \(the last: .* bytes cannot hold a 64x48",
    ):
        import_map(rosbag(bag, tmp_path / "map2", max_corrupt=1))


def test_streams_that_never_overlap_give_both_time_ranges(tmp_path):
    bag = small_bag(tmp_path / "bag", pose_shift_s=1000.0)
    with pytest.raises(IngestError) as err:
        import_map(rosbag(bag, tmp_path / "map"))
    message = str(err.value)
    assert "never overlap in time" in message
    assert f"stamps [{T0_NS * 1e-9:.3f}, " in message and f"({(T0_NS + 1000 * 10**9) * 1e-9:.3f}, " in message.replace(
        "[", "("
    )


def test_no_gnss_in_the_trajectorys_time_range(tmp_path):
    bag = small_bag(tmp_path / "bag")
    t, T = zip(*drive(30, 1.0, 10.0, T0_NS), strict=True)
    write_tum(tmp_path / "traj.txt", np.array(t), np.stack(T))
    enu = np.stack(T)[:, :3, 3]
    a_day_early = np.array(t) - 86400 * 10**9
    write_pos(tmp_path / "g.pos", a_day_early, *enu_to_geodetic(enu, (37.7, 15.0, 2000.0)), np.ones(30))
    with pytest.raises(IngestError) as err:
        import_map(rosbag(bag, tmp_path / "map", pose_source=f"tum:{tmp_path / 'traj.txt'}", gnss=tmp_path / "g.pos"))
    message = str(err.value)
    assert "0 GNSS fixes fall inside the trajectory" in message and "the fixes span [" in message
    assert f"[{T0_NS * 1e-9:.3f}, " in message and f"[{(T0_NS - 86400 * 10**9) * 1e-9:.3f}, " in message
    write_pos(tmp_path / "single.pos", np.array(t), *enu_to_geodetic(enu, (37.7, 15.0, 2000.0)), np.full(30, 5))
    with pytest.raises(
        IngestError, match=r"single.pos: no fix of quality <= 2 \(30 single\); raise --gnss-max-quality"
    ):
        import_map(
            rosbag(bag, tmp_path / "map", pose_source=f"tum:{tmp_path / 'traj.txt'}", gnss=tmp_path / "single.pos")
        )


def test_calibration_disagreeing_with_the_images(tmp_path):
    bag = small_bag(tmp_path / "bag", info_size=(640, 480))
    with pytest.raises(
        IngestError, match=r"carries 64x48 images but the calibration .*/cam/camera_info is for 640x480"
    ):
        import_map(rosbag(bag, tmp_path / "map"))


def test_lidar_time_field_in_the_wrong_unit(tmp_path):
    bag = small_bag(tmp_path / "bag", time_unit=1e-6)  # microseconds, read as nanoseconds: fine ...
    import_map(rosbag(bag, tmp_path / "ok"))
    with pytest.raises(
        IngestError,
        match=r"the points' times span \[0, 5e\+04\] s from the scan's stamp, more than --lidar.max-scan-s 0.5 s",
    ):
        cfg = rosbag(bag, tmp_path / "map")
        cfg.lidar = type(cfg.lidar)(fields=CloudFields(time_unit_s=1.0))  # ... but read as seconds, wrong
        import_map(cfg)


def test_an_output_folder_of_other_content_or_settings_is_refused(tmp_path):
    bag = small_bag(tmp_path / "bag")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(IngestError, match="exists and is not an import's folder"):
        import_map(rosbag(bag, tmp_path / "full"))
    import_map(rosbag(bag, tmp_path / "map"))
    with pytest.raises(IngestError, match="holds an import of other inputs or settings"):
        import_map(rosbag(bag, tmp_path / "map", image_scale=0.5))


def test_cli_prints_the_error_and_exits_1(tmp_path, capsys, monkeypatch):
    from reloc.cli import ingest

    monkeypatch.setenv("COLUMNS", "300")  # no line wrapped
    bag = small_bag(tmp_path / "bag")
    argv = ["reloc-import", "rosbag", "--bag", str(bag), "--image-topic", "/nope", "--lidar-topic", "/lidar/points"]
    monkeypatch.setattr("sys.argv", [*argv, "--pose-source", "topic:/odom", "--out", str(tmp_path / "map")])
    with pytest.raises(SystemExit) as exit_:
        ingest.main()
    assert exit_.value.code == 1
    out = capsys.readouterr().out
    assert "reloc-import:" in out and "has no topic '/nope'" in out
    assert "/cam/image_raw  [sensor_msgs/msg/Image, 30 messages]" in out  # printed as it is, not as markup


def test_tf_pose_source_picks_its_frames(tmp_path):
    """Poses from /tf: refused while it holds several transforms, with their frames listed; with
    --tf-frames, the map the odometry gives."""
    bag = small_bag(tmp_path / "bag", tf=True)
    with pytest.raises(
        IngestError, match=r"several frames \(odom -> camera \(30\), odom -> wheel \(30\)\); pick one with --tf-frames"
    ):
        import_map(rosbag(bag, tmp_path / "map", pose_source="topic:/tf"))
    via_tf = import_map(rosbag(bag, tmp_path / "tf", pose_source="topic:/tf", tf_frames=("odom", "camera")))
    via_odom = import_map(rosbag(bag, tmp_path / "odom"))
    files = lambda root: {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.suffix in (".ply", ".png")}
    assert via_tf["keyframes"] == via_odom["keyframes"] and files(tmp_path / "tf") == files(tmp_path / "odom")
