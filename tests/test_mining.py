"""reloc/retrieval/mining.py: which views see the same ground, from depth maps alone, against the
world's exact answer (reloc-synth's ray-cast overlaps stored with every query, and ray casts of the
keyframes' own ground through the world's terrain)."""

import json

import numpy as np
import pytest

from reloc.retrieval.mining import (
    MiningConfig,
    View,
    covisible_pairs,
    far_pairs,
    hard_negatives,
    map_views,
    seen_matrix,
    submap_overlaps,
)
from reloc.world.config import world_config
from reloc.world.generate import build_terrain, world_rngs
from reloc.world.overlap import Viewpoint, query_points, seen_by
from reloc.world.render import TerrainScene
from splatmap.camera import c2w_cv_from_gl
from splatmap.mapdata import load_map, load_queries


@pytest.fixture(scope="module")
def mined(tiny_world):
    wc = world_config(tiny_world)
    cfg = MiningConfig(near=wc.overlap_range[0], far=wc.overlap_range[1])
    views = map_views(tiny_world, depth="gt")
    return wc, cfg, views, seen_matrix(views, cfg)


def test_submap_overlaps_from_depth_maps_match_the_worlds_ray_cast_ones(tiny_world, mined):
    wc, cfg, views, _ = mined
    exact = {q["name"]: q["overlap"] for q in json.loads((tiny_world / "queries.json").read_text())["queries"]}
    errors, same = [], 0
    queries = load_queries(tiny_world, submaps=load_map(tiny_world))
    for q in queries:
        anchor = View("", q.name, c2w_cv_from_gl(q.c2w_gl_world), q.intrinsics.K(), np.load(q.gt_depth_path))
        mine = submap_overlaps(anchor, views, cfg)
        errors += [abs(mine.get(s, 0.0) - exact[q.name].get(s, 0.0)) for s in set(mine) | set(exact[q.name])]
        same += {s for s, o in mine.items() if o >= wc.overlap_min} == set(q.relevant_submaps)
    assert errors and np.mean(errors) <= 0.05 and max(errors) <= 0.2, (np.mean(errors), max(errors))
    assert same == len(queries)  # the relevant submaps of every query


def test_positives_see_each_others_ground_and_negatives_none(tiny_world, mined):
    wc, cfg, views, seen = mined
    # The ground truth: each keyframe's ground ray-cast through the world's terrain (no boulders).
    scene = TerrainScene(build_terrain(wc, world_rngs(wc)["detail"])[0], coarse=wc.coarse)
    vps = [Viewpoint(v.submap, v.name, v.c2w_cv, v.K, v.depth.shape[1], v.depth.shape[0]) for v in views]
    exact = np.zeros_like(seen)
    for i, a in enumerate(views):
        pts = query_points(a.c2w_cv, a.K, a.depth, cfg.near, cfg.far)
        for j, vp in enumerate(vps):
            exact[i, j] = seen_by(scene, pts, vp, 2 * cfg.far).mean() if len(pts) >= cfg.min_points else 0.0
    assert np.abs(seen - exact).mean() <= 0.05, np.abs(seen - exact).mean()
    pairs = covisible_pairs(views, seen, cfg)
    assert pairs and any(views[i].submap != views[j].submap for i, j in pairs)  # across submaps too
    for i, j in pairs:
        assert exact[i, j] >= cfg.covisible_min - 0.1
    negatives = far_pairs(views, seen, min_distance_m=cfg.far)  # the tiny world spans 37 m
    assert negatives
    for i, j in negatives:
        assert exact[i, j] == 0 and exact[j, i] == 0
        assert np.linalg.norm(views[i].c2w_cv[:3, 3] - views[j].c2w_cv[:3, 3]) >= cfg.far


def test_a_map_without_mvs_depth_names_the_keyframe_and_the_fix(tiny_world):
    with pytest.raises(
        FileNotFoundError, match=r"transforms.json: keyframe \S+ has no mvs depth \(run reloc-mvs first\)"
    ):
        map_views(tiny_world, depth="mvs")


def test_hard_negatives_are_the_far_views_the_descriptor_finds_most_alike():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(6, 8))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    far = [(0, 3), (0, 4), (0, 5), (1, 5), (2, 4)]
    chosen = hard_negatives(far, d, per_anchor=2)
    for anchor in range(6):
        candidates = {j for i, j in far if i == anchor} | {i for i, j in far if j == anchor}
        expected = sorted(candidates, key=lambda j: -float(d[j] @ d[anchor]))[:2]
        assert [j for i, j in chosen if i == anchor] == expected
