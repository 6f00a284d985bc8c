"""The pose-estimator seam (reloc.pose.estimator, reloc.pose.estimators): the registry resolves
every method `reloc-eval` knows and refuses others by naming the registered ones; a method added
by one registry line runs through `evaluate`, whose records keep their fields; a failure is a
failed candidate that counts against recall; a refined method wraps its base and refines a given
prior instead of estimating again."""

import json
from pathlib import Path

import numpy as np
import pytest

from reloc.eval.localize import DEFAULT_METHODS, METHODS, EvalConfig, evaluate, keyframe_centres, oracle_candidates
from reloc.eval.report import summarise
from reloc.pose.estimator import Candidate, PoseResult, QueryImage
from reloc.pose.estimators import (
    ESTIMATORS,
    EstimatorContext,
    Fallback,
    NovelPnPEstimator,
    PnPEstimator,
    Refined,
    SixDGSEstimator,
    make_estimator,
)
from reloc.pose.pnp import PnPConfig
from reloc.world.config import PRESETS
from reloc.world.terrain_view import keyframe_in_world, terrain_renderer
from splatmap.camera import c2w_cv_from_gl, invert_rigid, rigid, rotation_angle_deg, yaw_pitch_roll_matrix
from splatmap.mapdata import load_map, load_queries

CANDIDATE_FIELDS = {"rank", "submap", "relevant", "ok", "t_err_m", "r_err_deg", "confidence", "ms", "failure", "c2w_cv"}


class Counted:
    """A tiny real estimator: the pose `pose_of(query name, submap entry)` (None: it fails), with
    its calls counted in `calls`."""

    config_fields = frozenset()
    prior_method = None

    def __init__(self, pose_of, calls: list, confidence: float = 0.5):
        self.pose_of, self.calls, self.confidence = pose_of, calls, confidence

    def prepare(self, submap):
        return None

    def estimate(self, query, candidate, prior=None) -> PoseResult:
        self.calls.append((query.name, candidate.submap.entry.name))
        c2w = self.pose_of(query.name, candidate.submap.entry)
        if c2w is None:
            return PoseResult.failed("sees nothing", looked=True)
        return PoseResult(c2w, self.confidence, timings={"guess": 0.0})


class WorldSubmap:
    """A submap of a generated world standing in for a trained one: the world's own renderer."""

    def __init__(self, entry, render=None):
        self.entry, self.run, self.pipeline, self.step, self.prepared = entry, None, None, 0, {}
        self.renders = 0
        self._render = render

    def render(self, c2w_cv, K, width, height):
        self.renders += 1
        return self._render(self.entry.T_world_submap @ c2w_cv, K, width, height)


class WorldSubmaps:
    """`TrainedSubmaps`' interface over a generated world: one variant, every submap but `untrained`."""

    def __init__(self, world, untrained: str):
        self.entries = {e.name: e for e in load_map(world)}
        self.variants = ["world"]
        self._submaps = {n: WorldSubmap(e) for n, e in self.entries.items() if n != untrained}

    def get(self, name, variant):
        return self._submaps.get(name) if variant == "world" else None


def test_registry_resolves_every_method_and_refuses_unknown_ones():
    assert (
        METHODS
        == tuple(ESTIMATORS)
        == (
            "6dgs-improved",
            "6dgs-paper",
            "pnp",
            "novel-pnp",
            "novel-pnp-textured",
            "6dgs-improved-refined",
            "pnp-refined",
            "novel-pnp-refined",
            "novel-pnp-textured-refined",
            "pnp-else-textured",
            "pnp-else-textured-refined",
        )
    )
    assert DEFAULT_METHODS == ("6dgs-improved", "6dgs-paper", "pnp", "pnp-else-textured")
    ctx = EstimatorContext(EvalConfig())
    built = {m: make_estimator(m, ctx) for m in METHODS}
    assert [built[m].mode for m in ("6dgs-improved", "6dgs-paper")] == ["improved", "paper"]
    assert isinstance(built["6dgs-paper"], SixDGSEstimator) and isinstance(built["pnp"], PnPEstimator)
    assert isinstance(built["novel-pnp"], NovelPnPEstimator) and "novel_pnp" in built["novel-pnp"].config_fields
    assert "texture" not in built["novel-pnp"].config_fields and not built["novel-pnp"].textured
    assert built["novel-pnp-textured"].textured and "texture" in built["novel-pnp-textured"].config_fields
    for method, base, cls in (
        ("6dgs-improved-refined", "6dgs-improved", SixDGSEstimator),
        ("pnp-refined", "pnp", PnPEstimator),
        ("novel-pnp-refined", "novel-pnp", NovelPnPEstimator),
        ("novel-pnp-textured-refined", "novel-pnp-textured", NovelPnPEstimator),
    ):
        refined = built[method]
        assert isinstance(refined, Refined) and isinstance(refined.base, cls) and refined.prior_method == base
        assert "refine" in refined.config_fields and refined.base.config_fields < refined.config_fields
    fallback = built["pnp-else-textured"]
    assert (
        isinstance(fallback, Fallback)
        and fallback.prior_method == "pnp"
        and fallback.names == ("pnp", "novel-pnp-textured")
    )
    assert isinstance(fallback.first, PnPEstimator) and fallback.then.textured
    assert isinstance(built["pnp-else-textured-refined"].base, Fallback)
    # A default's prior method comes before it (its records are reused), and none refines.
    for i, m in enumerate(DEFAULT_METHODS):
        assert built[m].prior_method in (None, *DEFAULT_METHODS[:i]) and "refine" not in built[m].config_fields
    with pytest.raises(
        ValueError,
        match=r"unknown pose estimation method 'pnp-fine'; registered: \['6dgs-improved', "
        r"'6dgs-paper', 'pnp', 'novel-pnp', 'novel-pnp-textured', '6dgs-improved-refined', 'pnp-refined', "
        r"'novel-pnp-refined', 'novel-pnp-textured-refined', 'pnp-else-textured', 'pnp-else-textured-refined'\]",
    ):
        make_estimator("pnp-fine", ctx)


def test_evaluate_refuses_an_unknown_method_before_writing(tmp_path):
    with pytest.raises(ValueError, match="unknown pose estimation method '6dgs'; registered: .*'pnp-refined'"):
        evaluate(tmp_path / "map", tmp_path / "ret.json", [], tmp_path / "out", EvalConfig(methods=("pnp", "6dgs")))
    assert not (tmp_path / "out" / "eval_config.json").exists()


def _retrieval(world, path, submaps):
    """A retrieval file ranking every submap for every query, the relevant ones first."""
    queries = load_queries(world)
    rows = []
    for q in queries:
        ranked = sorted(submaps.entries, key=lambda n: (n not in q.relevant_submaps, n))
        rows.append(
            {
                "query": q.name,
                "top_frames": [],
                "candidates": [{"rank": i + 1, "submap": n, "best_frame": "frame_00000"} for i, n in enumerate(ranked)],
            }
        )
    path.write_text(json.dumps({"queries": rows}))
    return queries


def test_registered_estimators_run_through_evaluate(tiny_world, tmp_path, monkeypatch):
    """Methods added by one registry line each: one that knows the true pose, one that always
    fails and a refined one on top of it. Records keep their fields; the failing method's
    candidates are failures that count against recall; the refined method takes its base's
    recorded results instead of running the base again."""
    submaps = WorldSubmaps(tiny_world, untrained="submap_001")
    queries = _retrieval(tiny_world, tmp_path / "retrieval.json", submaps)
    truth = {q.name: c2w_cv_from_gl(q.c2w_gl_world) for q in queries}
    truth_calls, blind_calls = [], []
    monkeypatch.setitem(
        ESTIMATORS,
        "truth",
        lambda ctx: Counted(lambda name, entry: invert_rigid(entry.T_world_submap) @ truth[name], truth_calls),
    )
    monkeypatch.setitem(ESTIMATORS, "blind", lambda ctx: Counted(lambda name, entry: None, blind_calls))
    monkeypatch.setitem(ESTIMATORS, "blind-refined", lambda ctx: Refined(ctx, "blind"))
    top_k = 3
    cfg = EvalConfig(methods=("truth", "blind", "blind-refined"), top_k=top_k)
    records = evaluate(tiny_world, tmp_path / "retrieval.json", [], tmp_path / "out", cfg, submaps=submaps)

    assert len(records) == 3 * len(queries)
    n_candidates = sum(min(top_k, len(submaps.entries)) for _ in queries)
    trained = [c for r in records if r["method"] == "truth" for c in r["candidates"] if c["submap"] != "submap_001"]
    assert len(truth_calls) == len(trained) > 0  # once per trained candidate
    assert len(blind_calls) == len(truth_calls)  # the refined method reused every one of them
    by_key = {(r["method"], r["query"]): r for r in records}
    for r in records:
        assert set(r) == {"variant", "method", "query", "revisit", "relevant_submaps", "candidates"}
        assert len(r["candidates"]) == min(top_k, len(submaps.entries))
        for c in r["candidates"]:
            assert set(c) == CANDIDATE_FIELDS  # no `refine`: nothing was refined
            if c["submap"] == "submap_001":
                assert not c["ok"] and c["failure"] == "no world run of submap_001" and c["ms"] is None
            elif r["method"] == "truth":
                assert c["ok"] and c["failure"] == "" and c["confidence"] == 0.5 and c["ms"] >= 0.0
                assert c["t_err_m"] < 1e-9 and c["r_err_deg"] < 1e-6
                T_world_submap = submaps.entries[c["submap"]].T_world_submap
                np.testing.assert_allclose(np.array(c["c2w_cv"]), invert_rigid(T_world_submap) @ truth[r["query"]])
            else:
                assert not c["ok"] and c["failure"] == "sees nothing" and c["confidence"] == 0.0
                assert c["c2w_cv"] is None and c["t_err_m"] is None and c["ms"] >= 0.0
        if r["method"] == "blind-refined":  # its base's failures, and their time
            base = by_key[("blind", r["query"])]["candidates"]
            assert [c["failure"] for c in r["candidates"]] == [c["failure"] for c in base]
            assert all(c["ms"] >= b["ms"] for c, b in zip(r["candidates"], base, strict=True) if b["ms"] is not None)
    summary = summarise(records, top_k)
    assert summary["queries"] > 0
    for key in summary["thresholds"]:
        assert summary["recall"]["world"]["truth"][key] == 1.0
        assert summary["recall"]["world"]["blind"][key] == summary["recall"]["world"]["blind-refined"][key] == 0.0
    untrained_share = 1 - len(trained) / n_candidates
    assert summary["failures"]["world"]["blind"] == 1.0
    assert summary["failures"]["world"]["truth"] == pytest.approx(untrained_share)
    settings = json.loads((tmp_path / "out" / "eval_config.json").read_text())
    assert "refine" in settings["config"]  # a method reads it


def test_fallback_keeps_the_first_methods_poses_and_asks_the_second_only_where_it_has_none(
    tiny_world, tmp_path, monkeypatch
):
    """`Fallback(first, then)` through `evaluate`: where `first` places the query (here: in
    `submap_000` only) its pose and confidence are the result, `then` never runs and `first`'s
    recorded results are reused, not made again; elsewhere `then`'s pose is the result, with
    `first`'s failure kept."""
    submaps = WorldSubmaps(tiny_world, untrained="")
    queries = _retrieval(tiny_world, tmp_path / "retrieval.json", submaps)
    truth = {q.name: c2w_cv_from_gl(q.c2w_gl_world) for q in queries}
    in_submap = lambda name, entry: invert_rigid(entry.T_world_submap) @ truth[name]
    shifted = lambda name, entry: in_submap(name, entry) @ rigid(np.eye(3), np.array([0.0, 0.0, 5.0]))
    first_calls, then_calls = [], []
    monkeypatch.setitem(
        ESTIMATORS,
        "first",
        lambda ctx: Counted(lambda n, e: in_submap(n, e) if e.name == "submap_000" else None, first_calls, 0.7),
    )
    monkeypatch.setitem(ESTIMATORS, "then", lambda ctx: Counted(shifted, then_calls, 0.2))
    monkeypatch.setitem(ESTIMATORS, "first-else-then", lambda ctx: Fallback(ctx, "first", "then"))
    cfg = EvalConfig(methods=("first", "first-else-then"), top_k=3)
    records = evaluate(tiny_world, tmp_path / "retrieval.json", [], tmp_path / "out", cfg, submaps=submaps)

    tried = [(r["query"], c["submap"]) for r in records if r["method"] == "first" for c in r["candidates"]]
    assert sorted(first_calls) == sorted(tried)  # the fallback reused every recorded result
    assert sorted(then_calls) == sorted((q, s) for q, s in tried if s != "submap_000") != []
    first = {(r["query"], c["submap"]): c for r in records if r["method"] == "first" for c in r["candidates"]}
    for r in (r for r in records if r["method"] == "first-else-then"):
        for c in r["candidates"]:
            expected = (in_submap if c["submap"] == "submap_000" else shifted)(r["query"], submaps.entries[c["submap"]])
            np.testing.assert_allclose(np.array(c["c2w_cv"]), expected)
            assert c["confidence"] == (0.7 if c["submap"] == "submap_000" else 0.2)
            assert c["ms"] >= first[(r["query"], c["submap"])]["ms"]  # the first's time counts
            assert c["t_err_m"] == pytest.approx(0.0 if c["submap"] == "submap_000" else 5.0, abs=1e-9)
    # Called alone, it runs `first` itself and keeps the evidence of both.
    fallback = make_estimator("first-else-then", EstimatorContext(cfg))
    assert fallback.prior_method == "first" and fallback.names == ("first", "then")
    q = queries[0]
    query = QueryImage(q.name, np.zeros((2, 2, 3), np.uint8), np.eye(3))
    res = fallback.estimate(query, Candidate(submaps.get("submap_001", "world"), (), "frame_00000"))
    assert res.diagnostics == {"chosen": "then", "first_failure": "sees nothing"}
    assert set(res.timings) == {"guess"}
    res = fallback.estimate(query, Candidate(submaps.get("submap_000", "world"), (), "frame_00000"))
    assert res.diagnostics == {"chosen": "first"} and res.confidence == 0.7


def test_refine_settings_stay_out_of_an_evaluation_that_reads_none(tiny_world, tmp_path, monkeypatch):
    submaps = WorldSubmaps(tiny_world, untrained="")
    _retrieval(tiny_world, tmp_path / "retrieval.json", submaps)
    monkeypatch.setitem(ESTIMATORS, "blind", lambda ctx: Counted(lambda name, entry: None, []))
    evaluate(
        tiny_world,
        tmp_path / "retrieval.json",
        [],
        tmp_path / "out",
        EvalConfig(methods=("blind",), top_k=1),
        submaps=submaps,
    )
    config = json.loads((tmp_path / "out" / "eval_config.json").read_text())["config"]
    assert "refine" not in config and config["methods"] == ["blind"]
    assert "retrieval" not in config and "map" not in config  # defaults: evaluations from before them resume


def test_oracle_candidates_are_the_relevant_submaps_covisible_keyframes_first(small_world):
    """Perfect retrieval: the relevant submaps in queries.json's order, each with all its keyframes,
    the query's covisible ones first, each group nearest first; centres in the world frame."""
    entries = load_map(small_world)
    centres = {e.name: keyframe_centres(e) for e in entries}
    for e in entries:  # world centre = T_world_submap @ camera-to-submap (transforms.json)
        frames = json.loads((e.path / "transforms.json").read_text())["frames"]
        for f in frames:
            expected = (e.T_world_submap @ np.asarray(f["transform_matrix"]))[:3, 3]
            np.testing.assert_allclose(centres[e.name][Path(f["file_path"]).stem], expected)
    queries = load_queries(small_world, submaps=entries)
    raw = {r["name"]: r for r in json.loads((small_world / "queries.json").read_text())["queries"]}
    assert all(list(q.covisible_keyframes) == raw[q.name]["covisible_keyframes"] for q in queries)
    assert any(q.covisible_keyframes for q in queries if q.revisit == "repeat")
    for q in queries:
        got = oracle_candidates(q, centres)
        assert [c["submap"] for c in got["candidates"]] == list(q.relevant_submaps)
        assert [c["rank"] for c in got["candidates"]] == list(range(1, len(q.relevant_submaps) + 1))
        for c in got["candidates"]:
            frames = [f["frame"] for f in got["top_frames"] if f["submap"] == c["submap"]]
            assert sorted(frames) == sorted(centres[c["submap"]]) and c["best_frame"] == frames[0]
            covisible = [f"{c['submap']}/{f}" in q.covisible_keyframes for f in frames]
            assert covisible == sorted(covisible, reverse=True)  # covisible ones first
            d = [float(np.linalg.norm(centres[c["submap"]][f] - q.c2w_gl_world[:3, 3])) for f in frames]
            n = sum(covisible)
            assert d[:n] == sorted(d[:n]) and d[n:] == sorted(d[n:])


def test_oracle_retrieval_tries_exactly_the_relevant_submaps(small_world, tmp_path, monkeypatch):
    """`--eval.retrieval oracle`: no retrieval file; each query is tried against its relevant
    submaps only (the top K of them), with the oracle's keyframes; a retrieval file given with the
    oracle, or none without it, is refused before anything is written."""
    submaps = WorldSubmaps(small_world, untrained="")
    seen = []

    class Recording(Counted):
        def estimate(self, query, candidate, prior=None):
            seen.append((query.name, candidate.submap.entry.name, candidate.top_frames, candidate.best_frame))
            return super().estimate(query, candidate, prior)

    monkeypatch.setitem(ESTIMATORS, "blind", lambda ctx: Recording(lambda name, entry: None, []))
    cfg = EvalConfig(methods=("blind",), top_k=2, retrieval="oracle")
    for retrieval, config in ((tmp_path / "ret.json", cfg), (None, EvalConfig(methods=("blind",)))):
        with pytest.raises(ValueError, match=r"--retrieval FILE .* only needed, with --eval.retrieval retrieved"):
            evaluate(small_world, retrieval, [], tmp_path / "out", config, submaps=submaps)
        assert not (tmp_path / "out").exists()
    records = evaluate(small_world, None, [], tmp_path / "out", cfg, submaps=submaps)
    queries = {q.name: q for q in load_queries(small_world, submaps=load_map(small_world))}
    assert len(records) == len(queries)
    centres = {e.name: keyframe_centres(e) for e in submaps.entries.values()}
    for r in records:
        q = queries[r["query"]]
        assert [c["submap"] for c in r["candidates"]] == list(q.relevant_submaps[:2])
        assert all(c["relevant"] for c in r["candidates"])
    oracle = {q: oracle_candidates(queries[q], centres) for q in queries}
    assert len(seen) == sum(len(r["candidates"]) for r in records) > 0
    for name, submap, frames, best in seen:
        expected = oracle[name]
        assert frames == tuple(f["frame"] for f in expected["top_frames"] if f["submap"] == submap)
        assert best == next(c["best_frame"] for c in expected["candidates"] if c["submap"] == submap)
    settings = json.loads((tmp_path / "out" / "eval_config.json").read_text())
    assert settings["retrieval"] == "oracle" and settings["config"]["retrieval"] == "oracle"


@pytest.fixture(scope="module")
def terrain(small_world):
    """`(submap of the world's renderer, query, its true c2w_cv in that submap, K)` at twice the
    `small` world's keyframe resolution, so that SIFT finds enough on its terrain."""
    entry = load_map(small_world)[0]
    c2w_world, K, (w, h) = keyframe_in_world(small_world)
    render = terrain_renderer(PRESETS["small"][1], c2w_world[:2, 3])
    K = np.diag([2.0, 2.0, 1.0]) @ K
    image, _ = render(c2w_world, K, 2 * w, 2 * h, seed=1)  # another noise draw than the renders it is matched to
    return WorldSubmap(entry, render), QueryImage("q", image, K), invert_rigid(entry.T_world_submap) @ c2w_world


def test_refined_wraps_its_base_and_refines_a_given_prior(terrain, monkeypatch):
    submap, query, gt = terrain
    candidate = Candidate(submap, (), "frame_00000")
    start = gt @ rigid(yaw_pitch_roll_matrix(*np.radians([2.0, -1.5, 1.0])), np.array([0.3, -0.2, 0.25]))
    calls = []
    monkeypatch.setitem(ESTIMATORS, "start", lambda ctx: Counted(lambda name, entry: start, calls, confidence=0.4))
    refined = Refined(EstimatorContext(EvalConfig(pnp=PnPConfig(matcher="sift"))), "start")
    assert refined.base.calls is calls and refined.prior_method == "start"

    # Given its base's result, it refines that and never runs the base.
    prior = PoseResult(start, 0.4, timings={"total": 12.5}, diagnostics={"from": "the record"})
    res = refined.estimate(query, candidate, prior)
    assert calls == [] and submap.renders == len(res.diagnostics["rounds"]) >= 1
    t = float(np.linalg.norm(res.c2w_cv[:3, 3] - gt[:3, 3]))
    r = float(rotation_angle_deg(res.c2w_cv[:3, :3], gt[:3, :3]))
    assert res.verified and res.confidence > 1.0 and t < 0.05 and r < 0.2, (t, r, res.diagnostics["rounds"])
    assert res.timings["total"] == 12.5 and res.timings["refine"] > 0 and res.diagnostics["base"] == prior.diagnostics
    # Without one, it runs its base once and refines the same start to the same pose.
    again = refined.estimate(query, candidate)
    assert calls == [("q", submap.entry.name)] and np.array_equal(again.c2w_cv, res.c2w_cv)
    assert again.timings["guess"] == 0.0 and again.confidence == res.confidence
    # A start its render cannot verify stays, with the base's confidence: nothing outranks it.
    away = PoseResult(gt @ rigid(np.diag([-1.0, 1.0, -1.0]), np.zeros(3)), 0.4)
    kept = refined.estimate(query, candidate, away)
    assert kept.ok and not kept.verified and np.array_equal(kept.c2w_cv, away.c2w_cv) and kept.confidence == 0.4
    # A failed base is the result: nothing to render from.
    renders = submap.renders
    failed = PoseResult.failed("no pose")
    assert refined.estimate(query, candidate, failed) is failed and submap.renders == renders


def test_a_result_has_a_pose_or_a_failure():
    assert PoseResult(np.eye(4)).ok and not PoseResult.failed("why").ok
    with pytest.raises(ValueError, match="a pose or a failure reason"):
        PoseResult(None)
    with pytest.raises(ValueError, match="a pose or a failure reason"):
        PoseResult(np.eye(4), failure="both")
