"""The synthetic world generator: geometry, conventions, ground truth and determinism."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
from scipy import ndimage

from reloc.world.config import PRESETS
from reloc.world.generate import build_terrain, world_rngs
from reloc.world.trajectory import Pass, RevisitConfig, mapping_path, revisit_passes
from splatmap.camera import (
    c2w_cv_from_gl,
    c2w_gl_from_cv,
    invert_rigid,
    rotation_angle_deg,
    rotation_error,
    yaw_pitch_roll_matrix,
)
from splatmap.submap import load_submap, read_lidar


def _submaps(world):
    return [load_submap(p) for p in sorted(world.glob("submap_*"))]


def test_gt_depth_agrees_with_lidar_points(tiny_world):
    """LiDAR returns (separate rays from a separate sensor pose, noisy, voxel-averaged, moved into
    the submap frame) land on the surface the keyframes' exact depth maps describe."""
    residuals = []
    for submap in _submaps(tiny_world):
        xyz = read_lidar(submap.lidar_path)
        for kf in submap.keyframes:
            c2w = c2w_cv_from_gl(kf.c2w_gl)
            pc = (xyz - c2w[:3, 3]) @ c2w[:3, :3]
            pc = pc[pc[:, 2] > 0.5]
            i = kf.intrinsics
            u, v = i.fx * pc[:, 0] / pc[:, 2] + i.cx, i.fy * pc[:, 1] / pc[:, 2] + i.cy
            inside = (u >= 0.5) & (u < i.width - 0.5) & (v >= 0.5) & (v < i.height - 0.5)
            u, v, z = u[inside], v[inside], pc[inside, 2]
            depth = np.load(kf.gt_depth_path)
            # Compare on smooth depth only (no silhouette edge or sky in the 3x3 neighbourhood).
            lo, hi = ndimage.minimum_filter(depth, 3), ndimage.maximum_filter(depth, 3)
            smooth = ((lo > 0) & (hi - lo < 0.1 * hi))[v.astype(int), u.astype(int)]
            at_point = ndimage.map_coordinates(depth, [v - 0.5, u - 0.5], order=1)  # pixel centres at +0.5
            residuals.append((z - at_point)[smooth])
    r = np.concatenate(residuals)
    assert len(r) > 10_000
    assert np.median(np.abs(r)) < 0.03, "the bulk agrees to LiDAR noise (2.5 cm) and voxel size (5 cm)"
    assert np.mean(np.abs(r) < 0.1) > 0.75, "most points are on the visible surface; the rest are occluded"
    assert np.percentile(r, 5) > -0.1, "no LiDAR point floats in front of the surface the camera sees"


def test_poses_and_depth_describe_the_terrain(tiny_world):
    """Unproject GT depth through camera-to-submap (OpenGL) and T_world_submap: the points lie on the
    terrain height field rebuilt independently from the world's config and seed."""
    cfg = PRESETS["tiny"][1]
    terrain = build_terrain(cfg, world_rngs(cfg)["detail"])[0]
    world_map = json.loads((tiny_world / "map.json").read_text())
    gaps = []
    for entry, submap in zip(world_map["submaps"], _submaps(tiny_world), strict=True):
        T_ws = np.asarray(entry["T_world_submap"])
        for kf in submap.keyframes:
            depth = np.load(kf.gt_depth_path)
            i = kf.intrinsics
            vv, uu = np.nonzero(depth > 0)
            d = depth[vv, uu]
            cam = np.stack([(uu + 0.5 - i.cx) / i.fx * d, (vv + 0.5 - i.cy) / i.fy * d, d, np.ones_like(d)], -1)
            world = cam @ (T_ws @ c2w_cv_from_gl(kf.c2w_gl)).T
            gaps.append(world[:, 2] - terrain.height_at(world[:, 0], world[:, 1]))
    g = np.concatenate(gaps)
    # The mesh is the height field's triangulation (bilinear vs linear within a cell); boulders sit on top.
    assert np.median(np.abs(g)) < 0.01
    assert np.mean(np.abs(g) < 0.05) > 0.9
    assert np.percentile(g, 1) > -0.05, "nothing is seen below the ground"


def test_every_pose_is_a_rotation(tiny_world):
    mats = [kf.c2w_gl for s in _submaps(tiny_world) for kf in s.keyframes]
    mats += [np.asarray(s["T_world_submap"]) for s in json.loads((tiny_world / "map.json").read_text())["submaps"]]
    mats += [
        np.asarray(q["transform_matrix"]) for q in json.loads((tiny_world / "queries.json").read_text())["queries"]
    ]
    assert len(mats) > 30
    for T in mats:
        assert rotation_error(T[:3, :3], tol=1e-9) is None
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])


def test_opencv_opengl_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = yaw_pitch_roll_matrix(*rng.uniform(-np.pi, np.pi, 3))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3) * 10
        np.testing.assert_allclose(c2w_cv_from_gl(c2w_gl_from_cv(T)), T)
        np.testing.assert_allclose(invert_rigid(T) @ T, np.eye(4), atol=1e-12)
        # The same world point is in front of the camera in both conventions: +z (OpenCV), -z (OpenGL).
        p_world = T @ np.array([0.3, -0.2, 4.0, 1.0])  # 4 m along the OpenCV optical axis
        p_gl = invert_rigid(c2w_gl_from_cv(T)) @ p_world
        np.testing.assert_allclose(p_gl[:3], [0.3, 0.2, -4.0], atol=1e-9)
    assert abs(rotation_angle_deg(np.eye(3), yaw_pitch_roll_matrix(np.radians(5.0), 0.0, 0.0)) - 5.0) < 1e-9


def test_queries_and_relevance(tiny_world):
    queries = json.loads((tiny_world / "queries.json").read_text())["queries"]
    world_map = json.loads((tiny_world / "map.json").read_text())
    names = {s["name"] for s in world_map["submaps"]}
    mapping_end = max(s["time_range"][1] for s in world_map["submaps"])
    kinds = {q["revisit"] for q in queries}
    assert kinds == {"reverse", "crossing", "parallel"}
    assert any(q["relevant_submaps"] for q in queries) and any(not q["relevant_submaps"] for q in queries)
    for q in queries:
        assert q["timestamp"] > mapping_end + 30.0, "revisits happen at least 30 s after mapping"
        assert set(q["relevant_submaps"]) <= names
        assert all(q["overlap"][s] >= 0.5 for s in q["relevant_submaps"])
        assert (tiny_world / q["file_path"]).is_file() and (tiny_world / q["gt_depth_file_path"]).is_file()
    # A reverse-heading query looks back at where the mapping pass came from: its optical axis is
    # within 90 degrees of the opposite of the mapping keyframes' (their first submap's x axis).
    T_ws = np.asarray(world_map["submaps"][0]["T_world_submap"])
    rev = [q for q in queries if q["revisit"] == "reverse"]
    axes = np.array([c2w_cv_from_gl(np.asarray(q["transform_matrix"]))[:3, 2] for q in rev])
    assert np.all(axes @ T_ws[:3, 0] < 0)


def test_repeat_pass_follows_the_mapping_pass_sideways():
    """The same-heading repeat: driven last, the mapping pass's heading, `repeat_offset` to its left;
    adding it leaves the other passes as they were."""
    cfg = PRESETS["small"][1]
    mapping = Pass("mapping", "mapping", mapping_path(cfg.path, cfg.crop[:2]), 0.0)
    base = revisit_passes(
        mapping, RevisitConfig(**{**cfg.revisits.__dict__, "repeat_fraction": 0.0}), np.random.default_rng(3)
    )
    passes = revisit_passes(mapping, cfg.revisits, np.random.default_rng(3))
    assert [p.name for p in passes] == [p.name for p in base] + ["repeat"]
    for a, b in zip(base, passes[:-1], strict=True):
        np.testing.assert_array_equal(a.xy, b.xy)
        assert a.t0 == b.t0
    rep = passes[-1]
    assert rep.kind == "repeat" and rep.t0 > base[-1].t0 + base[-1].arclength[-1]
    assert len(rep.xy) == len(mapping.xy)
    inner = slice(10, -10)  # np.gradient is one-sided at the ends
    dh = np.angle(np.exp(1j * (rep.heading[inner] - mapping.heading[inner])))
    assert np.abs(dh).max() < np.radians(2.0)
    d = rep.xy - mapping.xy
    left = np.stack([-np.sin(mapping.heading), np.cos(mapping.heading)], -1)
    np.testing.assert_allclose((d * left).sum(1)[inner], cfg.revisits.repeat_offset, atol=1e-6)


def test_same_seed_same_world(tiny_world, tmp_path):
    def digest(root):
        out = {}
        for p in sorted(root.rglob("*")):
            if p.is_file():
                data = p.read_bytes()
                if p.name == "manifest.json":
                    m = json.loads(data)
                    m.pop("timings_s")
                    data = json.dumps(m, sort_keys=True).encode()
                out[str(p.relative_to(root))] = hashlib.sha256(data).hexdigest()
        return out

    again = tmp_path / "again"
    subprocess.run(
        [sys.executable, "-m", "reloc.cli.synth", "tiny", "--out", str(again)], check=True, capture_output=True
    )
    assert digest(again) == digest(tiny_world)
    other = tmp_path / "other"
    subprocess.run(
        [sys.executable, "-m", "reloc.cli.synth", "tiny", "--out", str(other), "--seed", "1"],
        check=True,
        capture_output=True,
    )
    a, b = digest(other), digest(tiny_world)
    assert a["submap_000/images/kf_0000.png"] != b["submap_000/images/kf_0000.png"]


def test_manifest_labels_real_and_synthetic_parts(tiny_world):
    m = json.loads((tiny_world / "manifest.json").read_text())
    assert m["preset"] == "tiny" and m["seeds"]["world"] == 0
    assert "volcano" in m["terrain"]["real"]["provenance"]
    assert m["terrain"]["synthetic"]["craters_placed"] > 0 and m["terrain"]["synthetic"]["boulders_placed"] > 0
    assert m["versions"]["open3d"] and m["albedo"]["high_frequency"].startswith("scikit-image")
    assert m["counts"]["submaps"] == 3 and m["counts"]["keyframes"] == 24
    assert (tiny_world / "overview.png").stat().st_size > 10_000


def test_volcano_dem_read_in_parallel_without_touching_home(tmp_path):
    """R's `volcano` (87x61 posts, 94-195 m), loaded by three processes at once with an empty HOME, as
    parallel tests on a fresh machine do: each reads the same heights, and HOME stays empty
    (importing pydataset would unpack its archive there, and concurrent unpacking races)."""
    home = tmp_path / "home"
    home.mkdir()
    code = (
        "from reloc.world.terrain import load_dem; z = load_dem('volcano').z; print(z.shape, z.min(), z.max(), z.sum())"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code],
            env=dict(os.environ, HOME=str(home)),
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for _ in range(3)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], outs
    assert len({out for out, _ in outs}) == 1
    assert outs[0][0].startswith("(61, 87) 94.0 195.0")  # transposed to rows = south→north
    assert list(home.iterdir()) == []
