"""reloc-eval's arithmetic (issue #8): errors in the world frame, recall with failures and
errors exactly at the thresholds, candidate selection, and the summary layout."""

import numpy as np
import pytest

from reloc.eval.pose_recall import pose_errors, recall, recall_best_of, select
from reloc.eval.report import summarise
from splatmap.camera import invert_rigid, rigid, yaw_pitch_roll_matrix


def test_pose_errors_undo_the_submap_frame():
    T_world_submap = rigid(yaw_pitch_roll_matrix(1.1, -0.2, 0.3), np.array([120.0, -40.0, 7.0]))
    gt_world = rigid(yaw_pitch_roll_matrix(0.4, 0.1, -0.05), np.array([130.0, -35.0, 8.5]))
    est_submap = invert_rigid(T_world_submap) @ gt_world  # the exact pose, expressed in the submap
    t, r = pose_errors(est_submap, T_world_submap, gt_world)
    assert t == pytest.approx(0.0, abs=1e-9) and r == pytest.approx(0.0, abs=1e-5)
    # 1 m along the submap's own x axis and 5 deg about a camera axis.
    off = est_submap.copy()
    off[:3, 3] += [1.0, 0.0, 0.0]
    off[:3, :3] = off[:3, :3] @ yaw_pitch_roll_matrix(0.0, 0.0, np.radians(5.0))
    t, r = pose_errors(off, T_world_submap, gt_world)
    assert t == pytest.approx(1.0, abs=1e-9) and r == pytest.approx(5.0, abs=1e-6)
    # Ignoring the submap frame would be ~130 m off: the transform is really applied.
    assert pose_errors(est_submap, np.eye(4), gt_world)[0] > 100


def test_recall_counts_failures_and_is_inclusive_at_thresholds():
    pairs = [(10.0, 15.0), (10.000001, 1.0), (1.0, 15.000001), (None, None), (float("inf"), 0.0), (0.5, 0.5)]
    assert recall(pairs, 10.0, 15.0) == pytest.approx(2 / 6)
    assert recall(pairs, 2.0, 10.0) == pytest.approx(1 / 6)
    assert np.isnan(recall([], 10.0, 15.0))


def _cand(rank, ok, t=None, r=None, conf=0.0):
    return {"rank": rank, "ok": ok, "t_err_m": t, "r_err_deg": r, "confidence": conf}


def test_selection_by_rank_confidence_and_best_of_k():
    cands = [_cand(1, True, 30.0, 50.0, 0.2), _cand(2, False), _cand(3, True, 1.0, 2.0, 0.9)]
    assert select(cands, "rank", 1) == (30.0, 50.0)
    assert select(cands, "rank", 2) == (None, None)  # failed
    assert select(cands, "confidence") == (1.0, 2.0)
    assert select([_cand(1, False)], "confidence") == (None, None)
    per_query = [cands, [_cand(1, True, 5.0, 5.0, 0.5)], [_cand(1, False)]]
    assert recall_best_of(per_query, 1, 10, 15) == pytest.approx(1 / 3)
    assert recall_best_of(per_query, 3, 10, 15) == pytest.approx(2 / 3)


def test_summary_layout_and_values():
    def rec(query, cands, relevant=("s1",)):
        return {
            "variant": "regsplatfacto",
            "method": "pnp",
            "query": query,
            "relevant_submaps": list(relevant),
            "candidates": [{**c, "ms": 3.0} for c in cands],
        }

    records = [
        rec("a", [_cand(1, True, 1.0, 1.0, 0.9), _cand(2, True, 50.0, 90.0, 0.1)]),
        rec("b", [_cand(1, True, 50.0, 90.0, 0.1), _cand(2, True, 5.0, 12.0, 0.8)]),
        rec("c", [_cand(1, False), _cand(2, False)]),
        rec("neg", [_cand(1, True, 1.0, 1.0, 0.9)], relevant=()),
    ]
    s = summarise(records, top_k=2)
    assert s["queries"] == 3 and s["hard_negatives"] == 1
    assert s["recall"]["regsplatfacto"]["pnp"] == pytest.approx({"10m_15deg": 2 / 3, "2m_10deg": 1 / 3})
    assert s["per_rank"]["regsplatfacto"]["pnp"]["1"] == pytest.approx({"10m_15deg": 1 / 3, "2m_10deg": 1 / 3})
    assert s["per_rank"]["regsplatfacto"]["pnp"]["2"] == pytest.approx({"10m_15deg": 1 / 3, "2m_10deg": 0.0})
    assert s["recall_best_of_top_k"]["regsplatfacto"]["pnp"]["10m_15deg"] == pytest.approx(2 / 3)
    assert s["failures"]["regsplatfacto"]["pnp"] == pytest.approx(2 / 6)


def test_recall_by_revisit_type():
    """Per revisit type: the confidence pick's recall and median errors over that type's queries
    alone; hard negatives stay out; a query without a type counts as "unlabelled"."""

    def rec(query, revisit, t, r, relevant=("s1",)):
        cands = [_cand(1, True, t, r, 0.9)] if t is not None else [_cand(1, False)]
        return {
            "variant": "v",
            "method": "m",
            "query": query,
            "revisit": revisit,
            "relevant_submaps": list(relevant),
            "candidates": [{**c, "ms": 1.0} for c in cands],
        }

    records = [
        rec("r1", "repeat", 0.5, 1.0),
        rec("r2", "repeat", 5.0, 12.0),
        rec("r3", "repeat", None, None),
        rec("x1", "crossing", 30.0, 90.0),
        rec("b1", "reverse", 1.5, 9.0),
        rec("b2", "reverse", 8.0, 14.0),
        rec("u1", None, 0.1, 0.1),
        rec("p1", "parallel", 0.1, 0.1, relevant=()),
    ]
    by = summarise(records, top_k=1)["by_revisit"]["v"]["m"]
    assert set(by) == {"repeat", "crossing", "reverse", "unlabelled"}
    assert by["repeat"] == pytest.approx(
        {"queries": 3, "10m_15deg": 2 / 3, "2m_10deg": 1 / 3, "t_m": 2.75, "r_deg": 6.5}
    )
    assert by["crossing"] == pytest.approx(
        {"queries": 1, "10m_15deg": 0.0, "2m_10deg": 0.0, "t_m": 30.0, "r_deg": 90.0}
    )
    assert by["reverse"] == pytest.approx({"queries": 2, "10m_15deg": 1.0, "2m_10deg": 0.5, "t_m": 4.75, "r_deg": 11.5})
    assert by["unlabelled"]["queries"] == 1 and by["unlabelled"]["2m_10deg"] == 1.0
    # The types partition the queries: their counts add up to the overall count.
    assert sum(row["queries"] for row in by.values()) == summarise(records, top_k=1)["queries"]


def test_hard_negatives_accepted():
    """Queries without a relevant submap: the share the confidence pick gives a pose, and the share
    whose pick the map verified (confidence above 1); None for a method that saw none."""

    def rec(method, query, cands, relevant=()):
        return {
            "variant": "v",
            "method": method,
            "query": query,
            "revisit": "parallel",
            "relevant_submaps": list(relevant),
            "candidates": [{**c, "ms": 1.0} for c in cands],
        }

    records = [
        rec("m", "p1", [_cand(1, True, 40.0, 90.0, 1.3), _cand(2, True, 30.0, 80.0, 0.4)]),
        rec("m", "p2", [_cand(1, True, 40.0, 90.0, 0.7), _cand(2, False)]),
        rec("m", "p3", [_cand(1, False), _cand(2, False)]),
        rec("m", "p4", [_cand(1, True, 40.0, 90.0, 0.9), _cand(2, True, 30.0, 80.0, 1.01)]),
        rec("n", "q1", [_cand(1, True, 1.0, 1.0, 0.9)], relevant=("s1",)),
    ]
    accepted = summarise(records, top_k=2)["hard_negatives_accepted"]["v"]
    assert accepted["m"] == pytest.approx({"any": 3 / 4, "verified": 2 / 4})
    assert accepted["n"] is None


def test_view_quality_summary_and_masked_metrics():
    """Means per (variant, revisit) over the rendered queries; PSNR over a mask against its closed
    form; SSIM of an image with itself is 1."""
    from reloc.eval.view_quality import masked_psnr, masked_ssim, summarise_view_quality

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    render = image.copy()
    mask = np.zeros((24, 32), bool)
    mask[:12] = True
    render[~mask] = 0  # outside the mask: ignored
    render[:6] = np.clip(image[:6].astype(int) + 51, 0, 255).astype(np.uint8)
    diff = (render[mask].astype(float) - image[mask]) / 255.0
    assert masked_psnr(render, image, mask) == pytest.approx(10 * np.log10(1 / np.mean(diff**2)))
    assert masked_ssim(image, image, mask) == pytest.approx(1.0)
    assert masked_ssim(render, image, mask) < 0.99

    def row(q, revisit, psnr, coverage, submap="s1"):
        return {
            "variant": "v",
            "query": q,
            "revisit": revisit,
            "submap": submap,
            "psnr": psnr,
            "ssim": 0.5,
            "lpips": None,
            "coverage": coverage,
        }

    records = [
        row("a", "repeat", 20.0, 0.9),
        row("b", "repeat", 22.0, 0.7),
        row("c", "reverse", 15.0, 0.3),
        row("d", "reverse", None, None, submap=None),
    ]
    s = summarise_view_quality(records)["v"]
    # Records written before the depth metrics existed have none of them.
    s_repeat = {"queries": 2, "unrendered": 0, "psnr": 21.0, "ssim": 0.5, "lpips": None, "coverage": 0.8}
    assert s["repeat"] == pytest.approx({**s_repeat, "depth_rel_err": None, "depth_ok": None})
    assert s["reverse"]["queries"] == 2 and s["reverse"]["unrendered"] == 1 and s["reverse"]["psnr"] == 15.0


def test_depth_accuracy_against_the_true_depth():
    """Closed forms: a map that renders the true depth on half the ground (the other half
    uncovered) has no error and half the ground right; one 10 % too far everywhere has a 0.1
    error and none right (the tolerance is 5 %); sky pixels (true depth 0) count in neither."""
    from reloc.eval.view_quality import DEPTH_TOLERANCE, depth_accuracy

    true = np.full((4, 6), 8.0)
    true[0] = 0.0  # sky
    half = true.copy()
    half[1:, :3] = 0.0  # uncovered
    assert depth_accuracy(half, true) == pytest.approx({"depth_rel_err": 0.0, "depth_ok": 0.5})
    far = np.where(true > 0, 1.1 * true, 3.0)  # what the map draws in the sky does not count
    assert depth_accuracy(far, true) == pytest.approx({"depth_rel_err": 0.1, "depth_ok": 0.0})
    within = true * (1 + 0.9 * DEPTH_TOLERANCE)
    assert depth_accuracy(within, true)["depth_ok"] == pytest.approx(1.0)
    assert depth_accuracy(np.zeros_like(true), true) == {"depth_rel_err": None, "depth_ok": 0.0}
    assert depth_accuracy(true, np.zeros_like(true)) == {"depth_rel_err": None, "depth_ok": None}
