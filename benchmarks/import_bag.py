"""`reloc-import s3li` on a bag of S3LI's sizes: wall time and peak memory (resident set size).

Writes (with benchmarks/bags.py) an S3LI Etna-like sequence: a ROS 1 bag of `--images` mono8
688x512 images at 30 Hz of ground texture panning as the rover drives (2 px per frame, so the
co-visibility trigger fires about every 15 frames), `--scans` Blickfeld scans of 17,400 points
(150 x 116 beams over 70 x 30 degrees onto flat ground, swept in 0.1 s), a 100 Hz SLAM trajectory
in its own frame and a 5 Hz D-GNSS track; then imports it in a child process with the defaults
(co-visibility keyframes, 30 m submaps, 5 cm voxels), the last fifth of the drive as queries, and
reports the child's wall time and peak RSS. `--half` also imports a bag of half as many images and
scans, without validation, to show memory does not grow with the bag.

    python -m benchmarks.import_bag --out /tmp/import_bench [--json docs/results/import_bag.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import skimage.data
from scipy.spatial.transform import Rotation

from benchmarks.bags import BagWriter, ScanTruth, drive, enu_to_geodetic, write_pinhole_yaml, write_pos, write_tum
from reloc.ingest.recording import parse_transform
from reloc.ingest.sources import S3LI_VARIANTS
from splatmap.camera import invert_rigid, rigid
from splatmap.submap import Intrinsics

T0_NS = 1_625_140_000 * 10**9
ETNA = Intrinsics(579.4882694716105, 579.4882694716105, 342.6329879760742, 256.30628776550293, 688, 512)
BEAMS = (150, 116)
"""Horizontal x vertical beams: 17,400 points a scan, as S3LI's Blickfeld Cube 1."""
SPEED, IMAGE_HZ, PX_PER_FRAME = 1.0, 30.0, 2


def ground_texture(height: int, width: int) -> np.ndarray:
    """A long strip of lunar and gravel texture (grey, uint8) for the camera to pan over."""
    tiles = [skimage.data.moon(), skimage.data.gravel()]
    rows = []
    for i in range(height // 512 + 1):
        row = np.concatenate([np.rot90(tiles[(i + j) % 2], i % 4) for j in range(width // 512 + 1)], axis=1)
        rows.append(row[:, :width])
    return np.ascontiguousarray(np.concatenate(rows)[:height])


def beam_directions() -> np.ndarray:
    """Unit beams `[B, 3]` in the camera's OpenCV frame: 70 degrees across, 30 down from 5 above."""
    az = np.radians(np.linspace(-35.0, 35.0, BEAMS[0]))
    el = np.radians(np.linspace(-5.0, 25.0, BEAMS[1]))  # positive: down (OpenCV y)
    a, e = np.meshgrid(az, el)
    return np.stack([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)], -1).reshape(-1, 3)


def write_sequence(root: Path, images: int, scans: int) -> dict[str, Path]:
    """The bag, trajectory, GNSS track and calibration under `root`; returns their paths."""
    root.mkdir(parents=True)
    duration = images / IMAGE_HZ
    poses = list(drive(int(duration * 100) + 1, SPEED, 100.0, T0_NS))  # the camera at 100 Hz
    t_pose = np.array([t for t, _ in poses])
    c2w = np.stack([T for _, T in poses])
    T_cam_lidar = parse_transform(S3LI_VARIANTS["etna"]["T_cam_lidar"], "etna")
    lag = round(S3LI_VARIANTS["etna"]["lidar_time_offset_s"] * 1e9)
    texture = ground_texture(ETNA.height + PX_PER_FRAME * images, ETNA.width)
    dirs = beam_directions()
    rng = np.random.default_rng(0)
    t_images = T0_NS + np.round(np.arange(images) / IMAGE_HZ * 1e9).astype(np.int64)
    t_scans = T0_NS + np.round(np.arange(scans) * duration / scans * 1e9).astype(np.int64)
    events = sorted([(t, 0, i) for i, t in enumerate(t_images)] + [(t, 1, j) for j, t in enumerate(t_scans)])
    at = lambda t: c2w[min(np.searchsorted(t_pose, t), len(c2w) - 1)]
    with BagWriter(root / "sequence.bag", ros=1) as bag:
        for t, kind, i in events:
            if kind == 0:
                top = PX_PER_FRAME * (images - 1 - i)  # the ground comes towards the camera
                grey = texture[top : top + ETNA.height]
                bag.write(
                    "/stereo/left/image_rect", bag.image(int(t), np.repeat(grey[..., None], 3, -1), "mono8"), int(t)
                )
                continue
            offsets = np.round(np.repeat(np.linspace(0.0, 0.1, BEAMS[1]), BEAMS[0]) * 1e9).astype(np.int64)
            T = at(t)  # the scan's sweep at its pose (nearest 100 Hz sample)
            d = dirs @ T[:3, :3].T
            r = np.where(d[:, 2] < -1e-3, -T[2, 3] / np.minimum(d[:, 2], -1e-3), 100.0)
            world = T[:3, 3] + d * np.minimum(r, 100.0)[:, None]
            T_lidar_world = invert_rigid(T @ T_cam_lidar)
            xyz = world @ T_lidar_world[:3, :3].T + T_lidar_world[:3, 3]
            scan = ScanTruth(
                xyz.astype(np.float32),
                rng.integers(0, 255, len(xyz)).astype(np.uint32),
                offsets.astype(np.uint32),
                world,
            )
            bag.write("/bf_lidar/points_raw", bag.cloud(int(t) - lag, scan), int(t) + 50_000_000)
    T_slam_enu = rigid(Rotation.from_euler("z", 30, degrees=True).as_matrix(), np.array([10.0, 20.0, 0.0]))
    write_tum(root / "traj.txt", t_pose, T_slam_enu @ c2w)
    fixes = slice(None, None, 20)  # 5 Hz
    lat, lon, h = enu_to_geodetic(c2w[fixes, :3, 3], (37.75, 14.99, 2900.0))
    write_pos(root / "global_lle.pos", t_pose[fixes], lat, lon, h, np.ones(len(lat)))
    write_pinhole_yaml(root / "cam0_pinhole.yaml", ETNA)
    return {
        "bag": root / "sequence.bag",
        "gt": root / "global_lle.pos",
        "traj": root / "traj.txt",
        "calib": root / "cam0_pinhole.yaml",
    }


PEAK = """
import resource, runpy, sys
sys.argv = ["reloc-import", *sys.argv[2:]]
try:
    runpy.run_module("reloc.cli.ingest", run_name="__main__")
finally:
    open(sys.argv_peak, "w").write(str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))
"""
"""Runs reloc-import and writes its own peak RSS (KiB) to the file named first."""


def import_child(files: dict[str, Path], out: Path, queries_from_s: float, validate: bool) -> dict:
    """Run `reloc-import s3li` in a child process; its wall time, peak RSS and summary."""
    peak_file = out.with_suffix(".peak")
    argv = ["s3li", "--bag", str(files["bag"]), "--gt", str(files["gt"]), "--trajectory", str(files["traj"])]
    argv += ["--calib", str(files["calib"]), "--out", str(out), "--queries-from", f"{queries_from_s:.1f}:"]
    argv += [] if validate else ["--no-validate"]
    code = PEAK.replace("sys.argv_peak", repr(str(peak_file)))
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, "-", *argv], capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(proc.stdout[-3000:] + proc.stderr[-3000:])
    summary = json.loads((out / "import.json").read_text())
    return {
        "wall_s": round(wall, 1),
        "peak_rss_mib": round(int(peak_file.read_text()) / 1024, 1),
        "validated": validate,
        "submaps": summary["submaps"],
        "keyframes": summary["keyframes"],
        "lidar_points": summary["lidar_points"],
        "lidar_scans": summary["lidar_scans"],
        "queries": summary["queries"],
        "alignment_rms_m": summary["alignment"]["rms_m"],
        "dropped": summary["dropped"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="working folder (emptied)")
    parser.add_argument("--images", type=int, default=2000)
    parser.add_argument("--scans", type=int, default=700)
    parser.add_argument("--half", action="store_true", help="also import a bag of half the size, unvalidated")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    runs = []
    sizes = [(args.images, args.scans, True), (args.images, args.scans, False)]
    if args.half:
        sizes.append((args.images // 2, args.scans // 2, False))
    written = {}
    for images, scans, validate in sizes:
        if (images, scans) not in written:
            start = time.perf_counter()
            files = write_sequence(args.out / f"seq_{images}", images, scans)
            written[(images, scans)] = files
            size = files["bag"].stat().st_size / 2**20
            print(f"wrote {files['bag']} ({size:.0f} MiB) in {time.perf_counter() - start:.0f} s")
        files = written[(images, scans)]
        out = args.out / f"map_{images}_{'validated' if validate else 'unvalidated'}"
        run = {"images": images, "scans": scans, "bag_mib": round(files["bag"].stat().st_size / 2**20, 1)}
        run |= import_child(files, out, queries_from_s=0.8 * images / IMAGE_HZ, validate=validate)
        print(json.dumps(run))
        runs.append(run)
    result = {"runs": runs, "python": platform.python_version(), "cv2": cv2.__version__}
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
