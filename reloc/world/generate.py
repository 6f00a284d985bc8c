"""Generate a synthetic planetary-analog benchmark world (docs/data_format.md, docs/worlds.md).

Stages: terrain (real DEM + labelled synthetic detail) → ray-casting scene → mapping pass and
keyframes → submaps cut along the pass, each with its frame, keyframes and aggregated LiDAR →
revisit passes and query images → ground-truth relevant submaps → files, overview and manifest.
"""

from __future__ import annotations

import importlib.metadata
import platform
import time
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from reloc.world.albedo import Albedo
from reloc.world.boulders import place_boulders
from reloc.world.config import WorldConfig, to_dict
from reloc.world.lidar import scan, voxel_downsample
from reloc.world.overlap import Viewpoint, relevance
from reloc.world.overview import plot_overview, submap_box
from reloc.world.render import TerrainScene, render_camera
from reloc.world.terrain import HeightField, load_dem, resample_crop, synthetic_detail
from reloc.world.trajectory import Pass, RoverPoses, keyframe_indices, mapping_path, revisit_passes, spaced_indices
from reloc.world.writer import write_frame, write_json, write_keyframe_timestamps, write_submap
from splatmap.camera import c2w_gl_from_cv, invert_rigid, rigid, yaw_pitch_roll_matrix
from splatmap.submap import Intrinsics

SUBMAP_FRAME = (
    "submap frame: metres, origin on the ground under the rover at the submap's first keyframe, "
    "x along that keyframe's heading, z up; transform_matrix = camera-to-submap, OpenGL camera axes"
)
WORLD_FRAME = "world frame: metres, x east, y north, z up (the terrain crop's south-west corner at the origin)"


def _versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "open3d", "scikit-image", "matplotlib", "pydataset", "pillow", "regsplatfacto-reloc"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())


def _check_inside(terrain: HeightField, xy: np.ndarray, what: str, margin: float = 5.0) -> None:
    x0, x1, y0, y1 = terrain.extent
    if (
        xy[:, 0].min() < x0 + margin
        or xy[:, 0].max() > x1 - margin
        or xy[:, 1].min() < y0 + margin
        or xy[:, 1].max() > y1 - margin
    ):
        raise ValueError(
            f"the {what} leaves the terrain crop (x {x0:.0f}..{x1:.0f}, y {y0:.0f}..{y1:.0f} m): "
            f"it spans x {xy[:, 0].min():.0f}..{xy[:, 0].max():.0f}, y {xy[:, 1].min():.0f}.."
            f"{xy[:, 1].max():.0f}; change --path.* or --crop"
        )


def world_rngs(cfg: WorldConfig) -> dict[str, np.random.Generator]:
    """Independent random streams of a world, all derived from `cfg.seed`."""
    names = ("detail", "rover", "revisit", "lidar", "image", "boulders")
    return dict(
        zip(names, (np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(len(names))), strict=True)
    )


def build_terrain(cfg: WorldConfig, rng: np.random.Generator):
    """The world's terrain: `(height field, DEM source, synthetic layers, share mirrored beyond the DEM)`."""
    dem = load_dem(cfg.dem, cfg.jacksboro_post)
    base, mirrored = resample_crop(dem, cfg.crop, cfg.grid)
    detail = synthetic_detail(base.z.shape, cfg.grid, cfg.detail, rng)
    terrain = HeightField(base.z + detail.roughness + detail.craters, cfg.grid)
    return terrain, dem, detail, mirrored


def generate_world(cfg: WorldConfig, out: Path, preset: str | None = None) -> dict:
    """Write the world for `cfg` under `out` (created; must be empty or absent). Returns the manifest."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty; choose a new --out")
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t_start = clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = round(now - clock, 3)
        clock = now

    rngs = world_rngs(cfg)
    lidar_seed, image_seed = int(rngs["lidar"].integers(2**31)), int(rngs["image"].integers(2**31))

    # Terrain: the real DEM, resampled, plus synthetic detail below its resolution.
    terrain, dem, detail, mirrored = build_terrain(cfg, rngs["detail"])
    lap("terrain")

    # Mapping pass, keyframes, submaps; revisit passes and query poses.
    mapping = Pass("mapping", "mapping", mapping_path(cfg.path, cfg.crop[:2]), 0.0)
    _check_inside(terrain, mapping.xy, "mapping pass")
    rover = RoverPoses(terrain, cfg.rover, rngs["rover"])
    s_map, heading = mapping.arclength, mapping.heading
    kf_idx = keyframe_indices(mapping, cfg.rover.keyframe_distance, cfg.rover.keyframe_yaw_deg)
    kf_c2w = rover.poses_at(mapping, kf_idx)
    n_sub = max(1, int(round(s_map[-1] / cfg.submap_length)))
    sub_of_kf = np.minimum((s_map[kf_idx] / s_map[-1] * n_sub).astype(int), n_sub - 1)
    fx, fy, cx, cy = cfg.image.intrinsics()
    intr = Intrinsics(fx, fy, cx, cy, cfg.image.width, cfg.image.height)
    K = intr.K()

    passes = revisit_passes(mapping, cfg.revisits, rngs["revisit"])
    for p in passes:
        _check_inside(terrain, p.xy, f"{p.name} pass")
    q_samples = []  # (pass, sample index, camera-to-world OpenCV)
    for p in passes:
        idx = spaced_indices(p, cfg.revisits.query_spacing)
        q_samples += [(p, int(i), c2w) for i, c2w in zip(idx, rover.poses_at(p, idx), strict=True)]
    lap("trajectory")

    driven = np.concatenate([mapping.xy] + [p.xy for p in passes])
    lo, hi = driven.min(0) - cfg.core_margin, driven.max(0) + cfg.core_margin
    core = (lo[0], hi[0], lo[1], hi[1])
    rock_v, rock_t, n_boulders = place_boulders(terrain, core, driven, cfg.boulders, rngs["boulders"])
    scene = TerrainScene(terrain, core=core, coarse=cfg.coarse, rocks=(rock_v, rock_t))
    albedo = Albedo(cfg.albedo)
    lap("scene")

    scan_idx = spaced_indices(mapping, cfg.rover.lidar_spacing)
    submaps, viewpoints, kf_rows = [], [], []
    with _progress() as progress:
        task = progress.add_task("rendering keyframes", total=len(kf_idx))
        for sid in range(n_sub):
            name = f"submap_{sid:03d}"
            members = np.flatnonzero(sub_of_kf == sid)
            first = kf_idx[members[0]]
            body0 = rover.body_to_world(mapping.xy[first], heading[first], s_map[first])
            T_world_submap = rigid(yaw_pitch_roll_matrix(heading[first], 0.0, 0.0), body0[:3, 3])
            T_submap_world = invert_rigid(T_world_submap)
            root = out / name
            frames = []
            for k, m in enumerate(members):
                i = kf_idx[m]
                stem = f"kf_{k:04d}"
                image, depth = render_camera(
                    scene,
                    albedo,
                    cfg.sun,
                    cfg.camera,
                    kf_c2w[m],
                    K,
                    intr.width,
                    intr.height,
                    np.random.default_rng([image_seed, 0, int(i)]),
                )
                img_rel, depth_rel = write_frame(root, stem, image, depth)
                t = mapping.t0 + s_map[i] / cfg.rover.speed
                frames.append(
                    {
                        "file_path": img_rel,
                        "transform_matrix": c2w_gl_from_cv(T_submap_world @ kf_c2w[m]).tolist(),
                        "gt_depth_file_path": depth_rel,
                        "timestamp": round(float(t), 4),
                    }
                )
                viewpoints.append(Viewpoint(name, stem, kf_c2w[m], K, intr.width, intr.height))
                kf_rows.append((t, sid, k))
                progress.advance(task)
            # LiDAR scans driven while this submap's keyframes were taken, aggregated in its frame.
            s_lo, s_hi = (
                s_map[first] - 0.5 * cfg.rover.keyframe_distance,
                s_map[kf_idx[members[-1]]] + 0.5 * cfg.rover.keyframe_distance,
            )
            scans = [i for i in scan_idx if s_lo <= s_map[i] < s_hi]
            pts = [
                scan(scene, rover.lidar_to_world(c2w), cfg.lidar, np.random.default_rng([lidar_seed, int(i)]))
                for i, c2w in zip(scans, rover.poses_at(mapping, np.asarray(scans)), strict=True)
            ]
            cloud_world = voxel_downsample(np.concatenate(pts), cfg.lidar.voxel_m)
            cloud = cloud_world @ T_submap_world[:3, :3].T + T_submap_world[:3, 3]
            write_submap(root, intr, frames, cloud, SUBMAP_FRAME)
            kf_xy = np.array([f["transform_matrix"] for f in frames])[:, :2, 3]
            submaps.append(
                {
                    "name": name,
                    "path": name,
                    "T_world_submap": T_world_submap.tolist(),
                    "keyframes": len(members),
                    "lidar_points": len(cloud),
                    "lidar_scans": len(scans),
                    "time_range": [frames[0]["timestamp"], frames[-1]["timestamp"]],
                    "_box": submap_box(kf_xy, T_world_submap),
                }
            )
        lap("keyframes+lidar")

        # Queries on the revisit passes, with their ground-truth relevant submaps.
        task = progress.add_task("rendering queries", total=len(q_samples))
        queries = []
        (out / "queries").mkdir(exist_ok=True)
        for p, i, c2w in q_samples:
            t = p.t0 + p.arclength[i] / cfg.rover.speed
            image, depth = render_camera(
                scene,
                albedo,
                cfg.sun,
                cfg.camera,
                c2w,
                K,
                intr.width,
                intr.height,
                np.random.default_rng([image_seed, 1, int(round(t * 1000))]),
            )
            overlaps, covisible = relevance(scene, c2w, K, depth, viewpoints, *cfg.overlap_range)
            relevant = sorted((s for s, o in overlaps.items() if o >= cfg.overlap_min), key=lambda s: -overlaps[s])
            progress.advance(task)
            stem = f"img{t:.3f}"
            img_rel, depth_rel = write_frame(out / "queries", stem, image, depth)
            queries.append(
                {
                    "name": stem,
                    "file_path": f"queries/{img_rel}",
                    "gt_depth_file_path": f"queries/{depth_rel}",
                    **intr.to_json(),
                    "transform_matrix": c2w_gl_from_cv(c2w).tolist(),
                    "timestamp": round(float(t), 4),
                    "revisit": p.kind,
                    "pass": p.name,
                    "relevant_submaps": relevant,
                    "overlap": {s: round(o, 4) for s, o in sorted(overlaps.items())},
                    "covisible_keyframes": [f"{s}/{k}" for s, k in covisible],
                }
            )
        lap("queries")

    write_json(
        out / "map.json",
        {
            "frame": WORLD_FRAME,
            "submap_frame": SUBMAP_FRAME,
            "submaps": [{k: v for k, v in s.items() if not k.startswith("_")} for s in submaps],
        },
    )
    write_json(
        out / "queries.json",
        {
            "frame": WORLD_FRAME,
            "pose": "transform_matrix = camera-to-world, OpenGL camera axes (as transforms.json)",
            "relevance": f"a submap is relevant when its keyframes saw >= {cfg.overlap_min} of the query's ground "
            f"{cfg.overlap_range[0]}-{cfg.overlap_range[1]} m away; covisible keyframes saw >= 0.5 of it "
            "with a view-angle difference <= 45 deg; queries relevant to no submap are hard negatives",
            "queries": queries,
        },
    )
    write_keyframe_timestamps(out / "keyframe_timestamps.csv", kf_rows)
    title = (
        f"{preset or 'custom'} world: {cfg.dem} DEM, {len(submaps)} submaps, {len(viewpoints)} keyframes, "
        f"{len(queries)} queries, sun {cfg.sun.elevation_deg:.0f} deg elev / {cfg.sun.azimuth_deg:.0f} deg az"
    )
    plot_overview(
        out / "overview.png",
        terrain,
        mapping.xy,
        [(p.xy, p.kind) for p in passes],
        [(s["name"], s["_box"]) for s in submaps],
        [(np.asarray(q["transform_matrix"])[:2, 3], q["revisit"]) for q in queries],
        title,
        cfg.sun.azimuth_deg,
        cfg.sun.elevation_deg,
    )
    lap("write+overview")

    kinds = {p.kind for p in passes}
    manifest = {
        "preset": preset,
        "config": to_dict(cfg),
        "seeds": {"world": cfg.seed, "lidar": lidar_seed, "image": image_seed},
        "terrain": {
            "real": {
                "dem": cfg.dem,
                "provenance": dem.provenance,
                "post_m": dem.post,
                "crop_m": list(cfg.crop),
                "resampled_to_m": cfg.grid,
                "share_mirrored_beyond_dem": round(mirrored, 4),
            },
            "synthetic": {
                "roughness": "fBm by spectral synthesis",
                "craters": "simple bowls, N(>D) ∝ D^-2",
                "boulders": "jittered icosphere rock meshes, log-uniform diameters",
                **detail.counts,
                "boulders_placed": n_boulders,
            },
            "triangles": scene.n_triangles,
        },
        "albedo": albedo.sources(),
        "sun_direction_world": [round(float(v), 6) for v in cfg.sun.direction()],
        "counts": {
            "submaps": len(submaps),
            "keyframes": len(viewpoints),
            "queries": len(queries),
            "queries_by_revisit": {k: sum(q["revisit"] == k for q in queries) for k in sorted(kinds)},
            "queries_without_relevant_submap": {
                k: sum(q["revisit"] == k and not q["relevant_submaps"] for q in queries) for k in sorted(kinds)
            },
            "mapping_length_m": round(float(s_map[-1]), 2),
        },
        "timings_s": {**timings, "total": round(time.perf_counter() - t_start, 3)},
        "versions": _versions(),
    }
    write_json(out / "manifest.json", manifest)
    return manifest
