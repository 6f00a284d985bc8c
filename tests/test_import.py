"""`reloc-import` round trips on recordings made from the tiny world (benchmarks/bags.py): an S3LI
Etna-like ROS 1 bag (mono8 images, Blickfeld scans on a lagging LiDAR clock, a D-GNSS track in
latitude/longitude, a SLAM trajectory rotated and shifted against ENU), a ROS 2 bag (Bayer images,
camera_info, odometry of the rover body) with its queries in a second bag (rgb8), and a plain
folder (PNG, NPY/PLY/PCD scans, TUM poses). Every import must give back the world: keyframe poses
within 1e-4 m / 1e-3 degrees, the LiDAR points its scans saw within 1 cm, submaps cut by driven
distance; the map trains with `ns-train regsplatfacto` and evaluates with `reloc-eval`; an
interrupted import resumes to the same files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from benchmarks.bags import (
    BagWriter,
    ScanTruth,
    Shot,
    SlerpPath,
    depth_points,
    enu_to_geodetic,
    lidar_scan,
    world_shots,
    write_pinhole_yaml,
    write_pos,
    write_tum,
)
from reloc.cli.config_file import subcommand_cli
from reloc.cli.demo import write_eval_queries
from reloc.ingest.importer import import_map
from reloc.ingest.recording import parse_transform
from reloc.ingest.sources import S3LI_VARIANTS, SOURCES
from reloc.pipeline import TrainStage, latest_run, ns_train_argv
from reloc.world.config import world_config
from reloc.world.generate import build_terrain, world_rngs
from reloc.world.overlap import Viewpoint, relevance
from reloc.world.render import TerrainScene
from reloc.world.writer import write_json
from splatmap.camera import R_BODY_CAM_CV, c2w_cv_from_gl, rigid, rotation_angle_deg
from splatmap.mapdata import load_map, load_queries
from splatmap.ply import write_points_ply
from splatmap.submap import load_submap, read_lidar
from tests.conftest import TRAIN_SCHEDULE

BIN = Path(sys.executable).parent
T0_NS = 1_700_000_000 * 10**9
"""The recordings' clock: the world's second 0 (its clock starts at 0) at a 2023 Unix time."""
ORIGIN = (37.7510, 14.9934, 2870.0)
"""The world frame's origin as WGS84 latitude, longitude, height: ENU there is the world frame."""
T_SLAM_ENU = rigid(
    Rotation.from_euler("ZYX", [40.0, 3.0, -2.0], degrees=True).as_matrix(), np.array([100.0, -50.0, 7.0])
)
"""The SLAM trajectory's frame against ENU: rotated about every axis and shifted."""
T_BODY_CAM = rigid(R_BODY_CAM_CV @ Rotation.from_euler("x", -15, degrees=True).as_matrix(), np.array([0.3, 0.0, 1.3]))
"""The camera on the rover body (x forward, z up), 15 degrees down: what odometry and SLAM track."""
LIDAR_LAG_NS = round(S3LI_VARIANTS["etna"]["lidar_time_offset_s"] * 1e9)
"""The Etna preset's LiDAR clock offset: its stamps are this much behind the camera's."""
SCAN_DELAY_NS, SWEEP_S = 20_000_000, 0.08
"""A scan starts 20 ms after its image and sweeps its field top to bottom in 80 ms."""
QUERIES_FROM = "60:"
"""The tiny world's mapping pass lasts 36 s; its revisit passes start at 96 s."""
SETTINGS = [
    "--keyframes.trigger",
    "distance",
    "--keyframes.distance-m",
    "0.1",
    "--submaps.length-m",
    "12",
    "--lidar.voxel-m",
    "0.005",
    "--queries.spacing-m",
    "1",
]
"""Every image a keyframe (the world's images are its keyframes), the world's 12 m submaps, a 5 mm
voxel (each aggregated point within 1 cm of a scanned one), every query."""


@dataclass
class WorldRecording:
    """The tiny world as a rover would record it."""

    keyframes: list[Shot]
    queries: list[Shot]
    path: SlerpPath
    """The camera's path through every shot (its poses between shots: the pose stream's model)."""
    scans: list[tuple[int, ScanTruth]]
    """(true start time, scan) after each shot."""
    T_cam_lidar: np.ndarray


def record(world: Path) -> WorldRecording:
    keyframes, queries = world_shots(world, T0_NS)
    shots = keyframes + queries
    path = SlerpPath(np.array([s.t_ns for s in shots]), np.stack([s.c2w_cv for s in shots]))
    T_cam_lidar = parse_transform(S3LI_VARIANTS["etna"]["T_cam_lidar"], "etna")
    rng = np.random.default_rng(0)
    scans = []
    for shot, after in zip(shots, shots[1:] + [None], strict=True):
        world_pts, row = depth_points(shot, stride=2)
        moving = after is not None and after.t_ns - shot.t_ns < 10 * 10**9  # the same pass
        offsets = np.round(row * SWEEP_S * 1e9).astype(np.int64) if moving else np.zeros(len(row), np.int64)
        t = shot.t_ns + (SCAN_DELAY_NS if moving else 0)
        scans.append((t, lidar_scan(world_pts, t, offsets, path, T_cam_lidar, rng)))
    return WorldRecording(keyframes, queries, path, scans, T_cam_lidar)


def pose_stream(rec: WorldRecording, T_frame_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(t_ns, T_world_frame)` at ~10 Hz within each pass (none in the minute between passes) of
    the frame carrying the camera at `T_frame_cam`."""
    times, poses = [], []
    for shots in (rec.keyframes, *passes(rec.queries)):
        t, c2w = SlerpPath(np.array([s.t_ns for s in shots]), np.stack([s.c2w_cv for s in shots])).dense(0.1)
        times.append(t)
        poses.append(c2w @ np.linalg.inv(T_frame_cam))
    return np.concatenate(times), np.concatenate(poses)


def passes(shots: list[Shot]) -> list[list[Shot]]:
    """Shots split where more than 10 s pass between two."""
    out = [[shots[0]]]
    for a, b in zip(shots, shots[1:], strict=False):
        if b.t_ns - a.t_ns > 10 * 10**9:
            out.append([])
        out[-1].append(b)
    return out


def write_s3li(rec: WorldRecording, root: Path) -> dict[str, Path]:
    """An S3LI Etna sequence: the bag (mono8 images, Blickfeld scans stamped by a clock
    `LIDAR_LAG_NS` behind), global_lle.pos (the body's positions, plus single-point fixes 3 m off that the
    quality filter must drop), a SLAM trajectory of the body in its own frame, cam0_pinhole.yaml."""
    root.mkdir(parents=True)
    with BagWriter(root / "seq.bag", ros=1) as bag:
        for shot in rec.keyframes + rec.queries:
            bag.write("/stereo/left/image_rect", bag.image(shot.t_ns, shot.image, "mono8"), shot.t_ns)
        for t, scan in rec.scans:
            bag.write("/bf_lidar/points_raw", bag.cloud(t - LIDAR_LAG_NS, scan), t + 30_000_000)
    t, T_world_body = pose_stream(rec, T_BODY_CAM)
    write_tum(root / "traj.txt", t, T_SLAM_ENU @ T_world_body)
    fixes = np.concatenate([T_world_body[::2, :3, 3], T_world_body[1::10, :3, 3] + [3.0, 0.0, 0.0]])
    q = np.concatenate([np.ones(len(T_world_body[::2])), np.full(len(T_world_body[1::10]), 5)])
    t_fix = np.concatenate([t[::2], t[1::10]])
    order = np.argsort(t_fix)
    write_pos(root / "global_lle.pos", t_fix[order], *enu_to_geodetic(fixes[order], ORIGIN), q[order])
    write_pinhole_yaml(root / "cam0_pinhole.yaml", rec.keyframes[0].intrinsics)
    return {
        "bag": root / "seq.bag",
        "gt": root / "global_lle.pos",
        "traj": root / "traj.txt",
        "calib": root / "cam0_pinhole.yaml",
    }


def write_ros2(rec: WorldRecording, root: Path) -> tuple[Path, Path]:
    """Two ROS 2 bags: the mapping pass (bayer_rggb8 images, camera_info, odometry of the rover
    body, Blickfeld scans) and the revisits (rgb8 images)."""
    root.mkdir(parents=True)
    t_pose, T_world_body = pose_stream(rec, T_BODY_CAM)
    bags = []
    for name, shots, encoding in (("map", rec.keyframes, "bayer_rggb8"), ("revisits", rec.queries, "rgb8")):
        lo, hi = shots[0].t_ns, shots[-1].t_ns + 10**9
        with BagWriter(root / name, ros=2) as bag:
            bag.write("/cam/camera_info", bag.camera_info(lo, shots[0].intrinsics), lo)
            for shot in shots:
                bag.write("/cam/image_raw", bag.image(shot.t_ns, shot.image, encoding), shot.t_ns)
            for t, scan in rec.scans:
                if lo <= t < hi:
                    bag.write("/lidar/points", bag.cloud(t, scan), t)
            for t, T in zip(t_pose, T_world_body, strict=True):
                if lo <= t < hi:
                    bag.write("/odom", bag.odometry(int(t), T), int(t))
        bags.append(root / name)
    return bags[0], bags[1]


def write_folder(rec: WorldRecording, root: Path) -> Path:
    """A folder: images/<t>.png, lidar/<t>.npy|ply|pcd (in turn), poses.txt of the camera, intrinsics.yaml."""
    (root / "images").mkdir(parents=True)
    (root / "lidar").mkdir()
    from PIL import Image

    for shot in rec.keyframes + rec.queries:
        Image.fromarray(shot.image).save(root / "images" / f"{shot.t_ns // 10**9}.{shot.t_ns % 10**9:09d}.png")
    for i, (t, scan) in enumerate(rec.scans):
        stem = f"{root / 'lidar'}/{t // 10**9}.{t % 10**9:09d}"
        intensity = scan.intensity.astype(np.float32)
        if i % 3 == 0:  # x y z intensity time (s)
            np.save(f"{stem}.npy", np.column_stack([scan.xyz, intensity, scan.offset_ns * 1e-9]))
        elif i % 3 == 1:
            write_points_ply(Path(f"{stem}.ply"), scan.xyz, intensity=intensity, t=scan.offset_ns)
        else:
            write_pcd(Path(f"{stem}.pcd"), scan)
    t, c2w = pose_stream(rec, np.eye(4))
    write_tum(root / "poses.txt", t, c2w)
    intr = rec.keyframes[0].intrinsics
    write_json(
        root / "intrinsics.yaml",
        {
            "fx": intr.fx,
            "fy": intr.fy,
            "cx": intr.cx - 0.5,
            "cy": intr.cy - 0.5,
            "width": intr.width,
            "height": intr.height,
        },
    )
    return root


def write_pcd(path: Path, scan: ScanTruth) -> None:
    """A binary PCD of the scan (x y z float, intensity and point_time_offset uint32)."""
    n = len(scan.xyz)
    rec = np.zeros(n, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<u4"), ("point_time_offset", "<u4")])
    rec["x"], rec["y"], rec["z"] = scan.xyz.T
    rec["intensity"], rec["point_time_offset"] = scan.intensity, scan.offset_ns
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity point_time_offset\nSIZE 4 4 4 4 4\nTYPE F F F U U\n"
        f"COUNT 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    path.write_bytes(header.encode() + rec.tobytes())


def shot_at(shots: list[Shot], t_s: float) -> Shot:
    """The shot at a timestamp as the map writes it (float seconds: sub-microsecond rounding)."""
    best = min(shots, key=lambda s: abs(s.t_ns * 1e-9 - t_s))
    assert abs(best.t_ns * 1e-9 - t_s) < 1e-6, t_s
    return best


def pose_errors(c2w_cv: np.ndarray, shot: Shot) -> tuple[float, float]:
    """(metres, degrees) between a camera-to-world pose and the shot's true one."""
    return float(np.linalg.norm(c2w_cv[:3, 3] - shot.c2w_cv[:3, 3])), float(
        rotation_angle_deg(c2w_cv[:3, :3], shot.c2w_cv[:3, :3])
    )


def check_map(out: Path, rec: WorldRecording, submap_length: float) -> list[list[float]]:
    """Assert the imported map at `out` is the world: each keyframe a world keyframe (once) at its
    true pose, each submap cut where the camera has driven `submap_length` since its first
    keyframe, its LiDAR the points of the scans from its first keyframe to the next submap's (the
    last: to the next world keyframe, which began a submap too short to keep, or the revisits),
    each within 1 cm of one, and the other way round. Returns the submaps' keyframe times."""
    entries = load_map(out)
    submaps = [load_submap(e.path) for e in entries]
    times = [[kf.timestamp for kf in s.keyframes] for s in submaps]
    errors = [
        pose_errors(e.T_world_submap @ c2w_cv_from_gl(kf.c2w_gl), shot_at(rec.keyframes, kf.timestamp))
        for e, s in zip(entries, submaps, strict=True)
        for kf in s.keyframes
    ]
    assert max(t for t, _ in errors) < 1e-4 and max(r for _, r in errors) < 1e-3, np.max(errors, axis=0)
    flat = [t for ts in times for t in ts]
    assert flat == sorted(flat) and len(set(flat)) == len(flat)
    # The cut rule, against the true camera path: driven >= L at a submap's first keyframe since
    # the previous submap's first one, < L at the keyframe before it.
    true_pos = {s.t_ns: s.c2w_cv[:3, 3] for s in rec.keyframes}
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(np.stack(list(true_pos.values())), axis=0), axis=1))])
    arc_at = {t: a for t, a in zip(true_pos, arc, strict=True)}
    for prev, cur in zip(times, times[1:], strict=False):
        first, last, nxt = (arc_at[shot_at(rec.keyframes, t).t_ns] for t in (prev[0], prev[-1], cur[0]))
        assert last - first < submap_length <= nxt - first
    last = shot_at(rec.keyframes, times[-1][-1]).t_ns
    end = min([s.t_ns for s in rec.keyframes if s.t_ns > last] + [T0_NS + round(float(QUERIES_FROM[:-1]) * 1e9)])
    bounds = [shot_at(rec.keyframes, ts[0]).t_ns for ts in times] + [end]
    for i, e in enumerate(entries):
        got = read_lidar(e.path / "lidar.ply").astype(np.float64) @ e.T_world_submap[:3, :3].T + e.T_world_submap[:3, 3]
        want = np.concatenate([s.world for t, s in rec.scans if bounds[i] <= t < bounds[i + 1]])
        assert cKDTree(want).query(got)[0].max() < 0.01, e.name
        assert cKDTree(got).query(want)[0].max() < 0.01, e.name
    return times


@pytest.fixture(scope="module")
def recording(tiny_world) -> WorldRecording:
    return record(tiny_world)


def cli_import(argv: list[str]) -> None:
    """`reloc-import ARGV` through its entry point, in this process."""
    from reloc.cli import ingest

    old = sys.argv
    sys.argv = ["reloc-import", *argv]
    try:
        ingest.main()
    finally:
        sys.argv = old


def s3li_argv(files: dict[str, Path], out: Path) -> list[str]:
    body_cam = [str(v) for v in T_BODY_CAM[:3].reshape(-1)]
    return [
        "s3li",
        "--bag", str(files["bag"]),
        "--gt", str(files["gt"]),
        "--trajectory", str(files["traj"]),
        "--calib", str(files["calib"]),
        "--T-body-cam", *body_cam,
        "--enu-origin", *map(str, ORIGIN),
        "--queries-from", QUERIES_FROM,
        "--lidar.max-range-m", "1000",
        *SETTINGS,
        "--out", str(out),
    ]  # fmt: skip


@pytest.fixture(scope="module")
def s3li(recording, tmp_path_factory) -> tuple[dict[str, Path], Path]:
    """`(files, map folder)`: the S3LI Etna-like sequence imported by `reloc-import s3li` (the
    Etna preset: its topics, LiDAR mounting and clock offset), queries from its revisits."""
    root = tmp_path_factory.mktemp("s3li")
    files = write_s3li(recording, root / "sequence")
    cli_import(s3li_argv(files, root / "map"))
    return files, root / "map"


def test_s3li_sequence_round_trip(recording, s3li):
    files, out = s3li
    times = check_map(out, recording, submap_length=12.0)
    assert len(times) >= 2
    record_ = json.loads((out / "import.json").read_text())
    # Orientation from the SLAM trajectory aligned to the position-only GNSS: an exact fit.
    assert record_["alignment"]["rms_m"] < 1e-5 and record_["geo"]["origin"] == list(ORIGIN)
    assert json.loads((out / "map.json").read_text())["geo"]["origin"] == list(ORIGIN)
    # What was left out, by reason: counted from the recording, not typed in.
    n_scans = len(recording.scans)
    fixes = [line.split() for line in files["gt"].read_text().splitlines() if not line.startswith("%")]
    dropped = record_["dropped"]
    assert dropped["/bf_lidar/points_raw"] == {
        "non-finite points": 5 * n_scans,
        "points of intensity <= 15": 20 * n_scans,
    }
    assert dropped[str(files["gt"])] == {"fixes of quality > 2": sum(f[5] == "5" for f in fixes)}
    # The camera as calibrated: the world's intrinsics (the file's half-pixel convention undone).
    assert load_submap(out / "submap_000").keyframes[0].intrinsics == recording.keyframes[0].intrinsics
    # Queries: the revisits' images at their true poses.
    queries = load_queries(out, submaps=load_map(out))
    assert len(queries) == len(recording.queries)
    errors = [pose_errors(c2w_cv_from_gl(q.c2w_gl_world), shot_at(recording.queries, q.timestamp)) for q in queries]
    assert max(t for t, _ in errors) < 1e-4 and max(r for _, r in errors) < 1e-3


def test_rerun_of_a_finished_import_prints_its_summary(s3li, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")  # no line wrapped
    files, out = s3li
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    cli_import(s3li_argv(files, out))
    printed = capsys.readouterr().out
    assert "holds this import already; nothing to do" in printed
    for row in ("submaps", "keyframes", "LiDAR points", "GNSS alignment residual", "non-finite points"):
        assert row in printed
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_ros2_bags_round_trip(recording, s3li, tmp_path):
    """A generic ROS 2 recording: Bayer images with camera_info (no --calib), odometry of the rover
    body (--T-body-cam), scans on the camera's clock; its revisits in a second bag (rgb8). The same
    map as the S3LI import's: the same submap cuts, poses and points."""
    mapping, revisits = write_ros2(recording, tmp_path / "bags")
    out = tmp_path / "map"
    cli_import(
        [
            "rosbag",
            "--bag",
            str(mapping),
            "--image-topic",
            "/cam/image_raw",
            "--lidar-topic",
            "/lidar/points",
            "--pose-source",
            "topic:/odom",
            "--T-body-cam",
            *(str(v) for v in T_BODY_CAM[:3].reshape(-1)),
            "--T-cam-lidar",
            *(str(v) for v in recording.T_cam_lidar[:3].reshape(-1)),
            "--queries-from",
            str(revisits),
            "--lidar.max-range-m",
            "1000",
            *SETTINGS,
            "--out",
            str(out),
        ]  # fmt: skip
    )
    assert check_map(out, recording, submap_length=12.0) == check_map(s3li[1], recording, submap_length=12.0)
    queries = load_queries(out, submaps=load_map(out))
    assert len(queries) == len(recording.queries)
    errors = [pose_errors(c2w_cv_from_gl(q.c2w_gl_world), shot_at(recording.queries, q.timestamp)) for q in queries]
    assert max(t for t, _ in errors) < 1e-4 and max(r for _, r in errors) < 1e-3
    s3li_queries = json.loads((s3li[1] / "queries.json").read_text())["queries"]
    assert [q["relevant_submaps"] for q in json.loads((out / "queries.json").read_text())["queries"]] == [
        q["relevant_submaps"] for q in s3li_queries
    ]


def test_folder_round_trip(recording, tmp_path):
    """Images, NPY / PLY / PCD scans and a TUM file in a folder; queries from a time span."""
    data = write_folder(recording, tmp_path / "recording")
    out = tmp_path / "map"
    cli_import(
        [
            "folder",
            "--data",
            str(data),
            "--T-cam-lidar",
            *(str(v) for v in recording.T_cam_lidar[:3].reshape(-1)),
            "--queries-from",
            QUERIES_FROM,
            "--lidar.max-range-m",
            "1000",
            "--no-validate",
            *SETTINGS,
            "--out",
            str(out),
        ]  # fmt: skip
    )
    check_map(out, recording, submap_length=12.0)
    assert len(load_queries(out)) == len(recording.queries)


def test_relevant_submaps_match_the_worlds_exact_overlap(tiny_world, recording, s3li):
    """The imported queries' relevant submaps (the overlap rule on LiDAR depth) against the rule on
    the world's exact geometry (its terrain ray-cast from the query's exact depth,
    reloc/world/overlap.py), for the imported submaps' keyframes."""
    wc = world_config(tiny_world)
    scene = TerrainScene(build_terrain(wc, world_rngs(wc)["detail"])[0], coarse=wc.coarse)
    out = s3li[1]
    viewpoints = [
        Viewpoint(
            e.name,
            kf.name,
            e.T_world_submap @ c2w_cv_from_gl(kf.c2w_gl),
            kf.intrinsics.K(),
            kf.intrinsics.width,
            kf.intrinsics.height,
        )
        for e in load_map(out)
        for kf in load_submap(e.path).keyframes
    ]
    errors, same = [], []
    for q in json.loads((out / "queries.json").read_text())["queries"]:
        shot = shot_at(recording.queries, q["timestamp"])
        exact, _ = relevance(scene, shot.c2w_cv, shot.intrinsics.K(), shot.depth, viewpoints, *wc.overlap_range)
        errors += [abs(q["overlap"].get(s, 0.0) - exact.get(s, 0.0)) for s in set(q["overlap"]) | set(exact)]
        same.append(set(q["relevant_submaps"]) == {s for s, o in exact.items() if o >= wc.overlap_min})
    assert any(q for q in same) and np.mean(same) >= 0.9, same
    assert np.mean(errors) <= 0.15 and max(errors) <= 0.35, (np.mean(errors), max(errors))


def test_interrupted_import_resumes_to_identical_files(s3li, tmp_path):
    """Ctrl-C in the middle of a submap: the finished ones stay, the rerun starts at the first
    unfinished one, and every file ends as in the uninterrupted import."""
    files, done = s3li
    out = tmp_path / "map"
    cfg = subcommand_cli(SOURCES, "", s3li_argv(files, out))

    def interrupt(submap: str, keyframes: int) -> None:
        if submap == "submap_001" and keyframes == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        import_map(cfg, on_keyframe=interrupt)
    state = json.loads((out / "import_state.json").read_text())
    assert [s["name"] for s in state["submaps"]] == ["submap_000"] and not (out / "submap_001").exists()
    summary = import_map(cfg)
    assert summary["resumed_submaps"] == 1
    files_of = lambda root: {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    assert files_of(out) == files_of(done)


def test_imported_submap_trains_and_the_map_evaluates(s3li, tmp_path):
    """`ns-train` (the LiDAR-seeded, Chamfer-supervised variant: the full method also needs
    reloc-mvs's priors) trains on an imported submap, and `reloc-eval` relocalizes the imported
    queries relevant to it against the run."""
    out = s3li[1]
    env = dict(os.environ, TORCH_COMPILE_DISABLE="1", COLUMNS="200")
    schedule = TRAIN_SCHEDULE.scaled(3)
    argv = ns_train_argv(TrainStage("regsplatfacto-chamfer-lidar", out / "submap_001", tmp_path / "runs", schedule))
    proc = subprocess.run([str(BIN / "ns-train"), *argv], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert latest_run(tmp_path / "runs", "submap_001", "regsplatfacto-chamfer-lidar") is not None
    n = write_eval_queries(out / "queries.json", ["submap_001"], tmp_path / "queries.json")
    cmd = [
        str(BIN / "reloc-eval"),
        "--map", str(out),
        "--runs", str(tmp_path / "runs"),
        "--queries", str(tmp_path / "queries.json"),
        "--out", str(tmp_path / "eval"),
        "--eval.retrieval", "oracle",
        "--eval.methods", "pnp",
        "--eval.pnp.matcher", "sift",
        "--eval.top-k", "1",
        "--panels", "0",
        "--no-view-quality",
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert summary["queries"] == n and set(summary["recall"]) == {"regsplatfacto-chamfer-lidar"}
