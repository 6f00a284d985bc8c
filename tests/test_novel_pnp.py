"""Relocalization through novel views (reloc.pose.novel_pnp): where the reference views are put
(checked against the world's own terrain and LiDAR), how a query picks the views it is matched
with, that saved references come back only for the settings they were made with, and that queries
of a same-heading repeat pass land on the ideal map."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from reloc.eval.ideal_map import IDEAL, IdealSubmaps
from reloc.eval.localize import EvalConfig, evaluate
from reloc.eval.report import summarise
from reloc.pose.features import Features, nearest_by_dot
from reloc.pose.novel_pnp import (
    NovelPnPConfig,
    NovelReferences,
    below_horizon,
    sample_reference_poses,
)
from reloc.pose.pnp import PnPConfig
from reloc.world.config import world_config
from reloc.world.generate import build_terrain, world_rngs
from splatmap.camera import c2w_cv_from_gl, rotation_angle_deg
from splatmap.mapdata import load_map
from splatmap.submap import load_submap, read_lidar


def _submap(world, index=1):
    entry = load_map(world)[index]
    sub = load_submap(entry.path)
    kf = np.stack([c2w_cv_from_gl(k.c2w_gl) for k in sorted(sub.keyframes, key=lambda k: k.name)])
    return entry, kf, read_lidar(sub.lidar_path)


def test_reference_poses_cover_the_headings_over_mapped_ground_above_the_terrain(tiny_world):
    cfg = NovelPnPConfig(spacing_m=2.0, lateral_m=(-3.0, 0.0, 3.0), headings=8, extend_m=2.0)
    entry, kf, lidar = _submap(tiny_world)
    poses = sample_reference_poses(kf, lidar, cfg)
    up = np.array(cfg.up)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)

    # Each position has every heading, the first the path's own, the others around the circle.
    positions = poses[:, :3, 3].reshape(-1, cfg.headings, 3)
    assert np.ptp(positions, axis=1).max() < 1e-9
    # The camera's x axis lies in the ground plane (the rover's side), so its azimuth turns with
    # the heading; the forward axis, pitched down on tilted ground, would not.
    yaw = np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0])).reshape(-1, cfg.headings)
    steps = (np.diff(yaw, axis=1) + 360.0) % 360.0
    np.testing.assert_allclose(steps, 360.0 / cfg.headings, atol=4.0)  # the ground's tilt bends them a little
    assert len(positions) >= 15  # 3 lateral offsets along a ~12 m submap (+2 m each way) every 2 m

    # A view at a keyframe's place and heading has about that keyframe's attitude: the camera
    # tilts with the ground under it as the rover's does (slopes up to ~15 degrees here; the
    # LiDAR's plane is not the wheels' contact, hence a few degrees).
    on_path = sample_reference_poses(kf, lidar, dataclasses.replace(cfg, spacing_m=0.05, lateral_m=(0.0,), headings=1))
    errors = []
    for c2w in kf:
        d = np.linalg.norm((on_path[:, :3, 3] - c2w[:3, 3])[:, :2], axis=1)
        if d.min() < 0.1:
            errors.append(rotation_angle_deg(on_path[d.argmin(), :3, :3], c2w[:3, :3]))
    assert len(errors) >= len(kf) // 2 and np.median(errors) < 7.0 and max(errors) < 15.0
    tilt = np.degrees(np.arccos(np.clip(R[:, :, 1] @ -up, -1, 1)))  # the camera's down axis off the vertical
    assert np.ptp(tilt) > 5.0  # the attitude follows the terrain, not one fixed pitch

    # Above the world's terrain, at about the keyframes' height over it, and over LiDAR returns.
    terrain = build_terrain(world_config(tiny_world), world_rngs(world_config(tiny_world))["detail"])[0]
    world = (entry.T_world_submap[:3, :3] @ poses[:, :3, 3].T).T + entry.T_world_submap[:3, 3]
    clearance = world[:, 2] - terrain.height_at(world[:, 0], world[:, 1])
    kf_world = (entry.T_world_submap[:3, :3] @ kf[:, :3, 3].T).T + entry.T_world_submap[:3, 3]
    kf_clearance = kf_world[:, 2] - terrain.height_at(kf_world[:, 0], kf_world[:, 1])
    assert clearance.min() > 0.5 * kf_clearance.min()
    assert abs(np.median(clearance) - np.median(kf_clearance)) < 0.25
    horizontal = np.linalg.norm(poses[:, None, :2, 3] - lidar[None, :, :2], axis=-1)
    assert ((horizontal < cfg.lidar_radius_m).sum(axis=1) >= cfg.min_lidar_points).all()

    # Offsets wider than the LiDAR reaches lose positions instead of leaving the map.
    far = sample_reference_poses(kf, lidar, dataclasses.replace(cfg, lateral_m=(0.0, 60.0)))
    assert len(far) == len(poses) // 3
    with pytest.raises(ValueError, match="not in one submap frame"):
        sample_reference_poses(kf, lidar + np.array([500.0, 0.0, 0.0]), cfg)


def test_below_horizon_is_the_downward_rays():
    K = np.array([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]])
    level = np.eye(4)
    level[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # forward +y, down -z
    mask = below_horizon(level, K, 80, 60, np.array([0.0, 0.0, 1.0]))
    assert mask[31:].all() and not mask[:30].any()  # rows below the principal point's row (y > 30)


def test_views_are_voted_for_by_their_descriptors():
    rng = np.random.default_rng(0)
    unit = lambda a: (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)
    descs = [unit(rng.normal(size=(n, 16))) for n in (30, 40, 20)]
    feats = [Features(np.zeros((len(d), 2)), d, (8, 6)) for d in descs]
    refs = NovelReferences(
        np.zeros((3, 6, 8, 3), np.uint8), np.zeros((3, 6, 8)), np.eye(4)[None].repeat(3, 0), np.eye(3), feats, 3
    )
    # 12 descriptors near view 2's, 5 near view 0's, none near view 1's.
    noisy = lambda d: unit(d + 0.01 * rng.normal(size=d.shape))
    query = Features(np.zeros((17, 2)), np.concatenate([noisy(descs[2][:12]), noisy(descs[0][:5])]), (8, 6))
    views, votes = refs.vote(query, 3)
    assert views.tolist() == [2, 0] and votes.tolist() == [12, 5]  # a view without votes is not matched
    assert refs.vote(query, 1)[0].tolist() == [2]


def test_nearest_by_dot_in_blocks_is_the_dense_argmax():
    rng = np.random.default_rng(3)
    database = rng.normal(size=(1000, 8)).astype(np.float32)
    database[500] = database[20]  # a tie: the first row wins, as in a dense argmax
    queries = np.concatenate([rng.normal(size=(40, 8)), 5 * database[20:21]]).astype(np.float32)
    dense = np.argmax(queries @ database.T, axis=1)
    for block in (41, 41 * 7, 1 << 25):  # one database row per block, blocks across the tie, all at once
        got = nearest_by_dot(torch.from_numpy(queries), torch.from_numpy(database), max_elements=block)
        assert got.tolist() == dense.tolist()
    assert dense[-1] == 20


def test_saved_references_come_back_for_their_key_only(tmp_path):
    rng = np.random.default_rng(1)
    feats = [Features(rng.uniform(0, 8, (n, 2)), rng.normal(size=(n, 4)).astype(np.float32), (8, 6)) for n in (3, 0, 5)]
    refs = NovelReferences(
        rng.integers(0, 255, (3, 6, 8, 3), dtype=np.uint8),
        rng.uniform(1, 5, (3, 6, 8)).astype(np.float32),
        np.eye(4)[None].repeat(3, 0),
        np.eye(3),
        feats,
        7,
    )
    key = {"config": dataclasses.asdict(NovelPnPConfig()), "step": 300}
    refs.save(tmp_path / "v.npz", key)
    back = NovelReferences.load(tmp_path / "v.npz", key)
    for name in ("images", "depths", "c2w_cv", "K", "descriptors"):
        np.testing.assert_array_equal(getattr(back, name), getattr(refs, name))
    np.testing.assert_array_equal(back.votes.owner, refs.votes.owner)
    assert back.sampled == 7 and [len(f.keypoints) for f in back.features] == [3, 0, 5]
    np.testing.assert_array_equal(back.features[2].keypoints, feats[2].keypoints)
    assert NovelReferences.load(tmp_path / "v.npz", {**key, "step": 301}) is None
    assert NovelReferences.load(tmp_path / "missing.npz", key) is None
    assert [p.name for p in tmp_path.iterdir()] == ["v.npz"]  # no temporary file left
    # A file cut short (a crash mid-write) is rebuilt, not an error.
    data = (tmp_path / "v.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    assert NovelReferences.load(tmp_path / "cut.npz", key) is None


def test_repeat_queries_land_on_the_ideal_map(small_world, tmp_path):
    """With the world's own renderer as the map and oracle retrieval, novel-view PnP and its
    refinement place most same-heading repeat queries (1.5 m beside the mapping pass, and those past
    a submap's end that still overlap it) within (0.5 m, 2 degrees); every query gets a record, a
    failure counted against recall. (The repeat queries only, views every 4 m and 4 headings, 512
    keypoints per image, to keep the test short.)"""
    meta = json.loads((small_world / "queries.json").read_text())
    meta["queries"] = [q for q in meta["queries"] if q.get("revisit") == "repeat"]
    (tmp_path / "queries.json").write_text(json.dumps(meta))
    cfg = EvalConfig(
        methods=("novel-pnp", "novel-pnp-refined"),
        retrieval="oracle",
        map="ideal",
        top_k=1,
        novel_pnp=NovelPnPConfig(spacing_m=4.0, lateral_m=(-1.5, 1.5), headings=4, views_matched=2),
        pnp=PnPConfig(matcher_kwargs={"max_keypoints": 512}),
    )
    records = evaluate(
        small_world, None, [], tmp_path / "out", cfg, tmp_path / "queries.json", submaps=IdealSubmaps(small_world)
    )
    assert {r["variant"] for r in records} == {IDEAL}
    assert len(records) == 2 * len(meta["queries"]) > 0 and {r["revisit"] for r in records} == {"repeat"}
    summary = summarise(records, top_k=1, thresholds=((0.5, 2.0),))
    for method in cfg.methods:
        assert summary["by_revisit"][IDEAL][method]["repeat"]["0.5m_2deg"] >= 0.5, method


def test_saved_references_are_rebuilt_for_other_render_settings(tiny_world, tmp_path):
    """A submap's saved reference views are loaded for the render settings they were rendered
    with (no render at all) and rebuilt for others: a depth cut at another opacity is another map."""
    from reloc.pose.features import make_matcher
    from reloc.pose.novel_pnp import build_references

    submap = IdealSubmaps(tiny_world).get("submap_001", IDEAL)
    submap.cache_dir = tmp_path
    renders = []
    draw = submap.render
    submap.render = lambda *args: renders.append(1) or draw(*args)
    cfg = NovelPnPConfig(spacing_m=8.0, lateral_m=(0.0,), headings=2)
    matcher = make_matcher("aliked-lightglue", max_keypoints=64)
    first = build_references(submap, matcher, "aliked-lightglue", cfg)
    assert len(renders) == first.sampled > 0
    again = build_references(submap, matcher, "aliked-lightglue", cfg)
    assert len(renders) == first.sampled  # loaded, not rendered
    np.testing.assert_array_equal(again.depths, first.depths)
    submap.render_settings = {"min_accumulation": 0.2}
    build_references(submap, matcher, "aliked-lightglue", cfg)
    assert len(renders) == 2 * first.sampled and len(list(tmp_path.glob("novel_views_*.npz"))) == 2


def test_textured_references_coloured_by_the_neighbours_are_saved_apart(tiny_world, tmp_path):
    """With `TextureConfig.neighbours` the neighbouring submaps' keyframes colour the views too:
    they see ground this submap's keyframes did not (more of the views is kept with what no
    keyframe saw dropped), and the views are saved under their own key."""
    from reloc.pose.features import make_matcher
    from reloc.pose.novel_pnp import build_references
    from reloc.pose.textured import TextureConfig

    submap = IdealSubmaps(tiny_world).get("submap_001", IDEAL)
    submap.cache_dir = tmp_path
    assert [n.entry.name for n in submap.neighbours(1)] == ["submap_000", "submap_002"]
    cfg = NovelPnPConfig(spacing_m=8.0, lateral_m=(0.0,), headings=4, min_coverage=0.0)
    matcher = make_matcher("aliked-lightglue", max_keypoints=64)
    alone = build_references(submap, matcher, "aliked-lightglue", cfg, TextureConfig(unseen="drop"))
    joined = build_references(submap, matcher, "aliked-lightglue", cfg, TextureConfig(unseen="drop", neighbours=1))
    assert len(list(tmp_path.glob("novel_views_*.npz"))) == 2
    assert joined.sampled == alone.sampled == len(alone.depths) == len(joined.depths)
    assert (joined.depths > 0).sum() > 1.05 * (alone.depths > 0).sum()
