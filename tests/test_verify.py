"""Geometric verification of retrieved candidates (reloc.retrieval.verify): the epipolar inlier
count of synthetic correspondences is their true count; on the `small` world, a repeat query's
relevant submap placed second behind the submap farthest from it comes first after verification
for most queries, verified candidates are ordered by inliers and the rest keep their order."""

import numpy as np
import pytest

from reloc.retrieval.verify import VerifyConfig, epipolar_inliers, verify_candidates
from splatmap.mapdata import load_map, load_queries
from splatmap.submap import load_submap


def test_epipolar_inliers_count_the_matches_of_one_rigid_scene():
    rng = np.random.default_rng(0)
    points = rng.uniform([-5, -3, 8], [5, 3, 20], size=(60, 3))
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    angle = np.radians(10)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([1.0, 0.1, 0.2])
    project = lambda p: (p @ K.T)[:, :2] / (p @ K.T)[:, 2:]
    a, b = project(points), project(points @ R.T + t)
    outliers = 25
    a_all = np.concatenate([a, rng.uniform([0, 0], [320, 240], (outliers, 2))])
    b_all = np.concatenate([b, rng.uniform([0, 0], [320, 240], (outliers, 2))])
    n = epipolar_inliers(a_all, b_all, 1.0)
    # Every true match, and at most the few random pairs that happen to lie within 1 px of their line.
    assert 60 <= n <= 60 + 4
    assert epipolar_inliers(a[:7], b[:7], 1.0) == 0


def test_verification_brings_the_relevant_submap_first(small_world):
    centres = {
        e.name: {
            k.name: (e.T_world_submap @ k.c2w_gl)[:3, 3] for k in load_submap(e.path, check_images=False).keyframes
        }
        for e in load_map(small_world)
    }
    results = []
    for q in load_queries(small_world):
        if q.revisit != "repeat" or not q.relevant_submaps:
            continue
        p = q.c2w_gl_world[:3, 3]
        nearest = lambda s, p=p: min(centres[s], key=lambda k: np.linalg.norm(centres[s][k] - p))
        far = max(centres, key=lambda s: min(np.linalg.norm(c - p) for c in centres[s].values()))
        relevant = q.relevant_submaps[0]
        candidates = [
            {"rank": 1, "submap": far, "score": 0.9, "best_frame": nearest(far), "frame_rank": 1},
            {"rank": 2, "submap": relevant, "score": 0.8, "best_frame": nearest(relevant), "frame_rank": 2},
            {"rank": 3, "submap": "beyond_top_k", "score": 0.7, "best_frame": "kf", "frame_rank": 3},
        ]
        results.append(
            {
                "query": q.name,
                "image": str(q.image_path),
                "revisit": q.revisit,
                "relevant_submaps": list(q.relevant_submaps),
                "first_relevant_rank": 2,
                "candidates": candidates,
                "top_frames": [],
            }
        )
    assert len(results) >= 20
    cfg = VerifyConfig(top_k=2, frames=1)
    out = verify_candidates(results, small_world, cfg)
    first = np.mean([r["first_relevant_rank"] == 1 for r in out])
    assert first >= 0.7, first
    for r in out:
        head = r["candidates"][:2]
        assert [c["rank"] for c in r["candidates"]] == [1, 2, 3] and r["candidates"][2]["submap"] == "beyond_top_k"
        verified = [c for c in head if c["inliers"] >= cfg.min_inliers]
        assert head[: len(verified)] == sorted(verified, key=lambda c: -c["inliers"])
        rest = [c["retrieval_rank"] for c in head[len(verified) :]]
        assert rest == sorted(rest)


def test_a_retrieved_frame_missing_from_the_map_is_named(small_world):
    q = next(q for q in load_queries(small_world) if q.relevant_submaps)
    result = {
        "query": q.name,
        "image": str(q.image_path),
        "revisit": q.revisit,
        "relevant_submaps": list(q.relevant_submaps),
        "first_relevant_rank": 1,
        "candidates": [{"rank": 1, "submap": "submap_000", "score": 0.9, "best_frame": "kf_9999", "frame_rank": 1}],
        "top_frames": [],
    }
    with pytest.raises(KeyError, match=r"no keyframe 'kf_9999' in submap_000"):
        verify_candidates([result], small_world, VerifyConfig(top_k=1))
