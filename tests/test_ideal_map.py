"""The ideal map (`reloc-eval --eval.map ideal`): a world's config read back from its manifest, the
world's renderer standing in for Gaussians in each submap's frame, and the evaluation settings it
adds, refuses or leaves out."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from reloc.eval.ideal_map import IDEAL, IdealSubmaps
from reloc.eval.localize import EvalConfig, evaluate
from reloc.pose.estimator import PoseResult
from reloc.pose.estimators import ESTIMATORS
from reloc.world.config import PRESETS, WorldConfig, from_dict, to_dict, world_config
from splatmap.camera import c2w_cv_from_gl, invert_rigid
from splatmap.mapdata import load_map, load_queries
from splatmap.submap import load_submap


def test_world_config_round_trips_and_names_unknown_fields(tiny_world, tmp_path):
    for _, cfg in PRESETS.values():
        assert from_dict(WorldConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg
    assert world_config(tiny_world) == PRESETS["tiny"][1]
    data = to_dict(PRESETS["tiny"][1])
    data["sun"]["colour"] = 1.0
    with pytest.raises(ValueError, match=r"here\.sun: SunConfig has no fields \['colour'\]"):
        from_dict(WorldConfig, data, "here")
    with pytest.raises(FileNotFoundError, match="manifest.json: no manifest"):
        world_config(tmp_path)


def test_ideal_submap_draws_the_world_in_the_submap_frame(tiny_world):
    """A keyframe's render from its own submap-frame pose has the world's exact depth there (the
    keyframe's ground-truth depth; boulders, which the terrain renderer leaves out, excepted), and
    its reference is the keyframe's image with that depth."""
    submaps = IdealSubmaps(tiny_world)
    assert submaps.variants == [IDEAL]
    name = sorted(submaps.entries)[1]
    submap = submaps.get(name, IDEAL)
    assert submaps.get(name, "regsplatfacto") is None and submaps.get("submap_999", IDEAL) is None
    assert submap.pipeline is None and submap.cache_dir is None
    kf = load_submap(submaps.entries[name].path).keyframes[2]
    ref = submap.reference(kf.name)
    truth = np.load(kf.gt_depth_path)
    assert ref.depth.shape == truth.shape and ref.image.shape[:2] == truth.shape
    np.testing.assert_allclose(ref.c2w_cv, c2w_cv_from_gl(kf.c2w_gl))
    both = (ref.depth > 0) & (truth > 0)
    assert both.mean() > 0.3
    close = np.abs(ref.depth[both] - truth[both]) < 0.02 * truth[both]
    assert close.mean() > 0.9  # boulders stand on the terrain in the truth only
    with pytest.raises(KeyError, match="no keyframe 'kf_9999'"):
        submap.reference("kf_9999")


class Truth:
    """The query's true pose in the candidate submap (no estimate): what the ideal map's records
    are checked by."""

    config_fields = frozenset()
    prior_method = None

    def __init__(self, truth):
        self.truth = truth

    def prepare(self, submap):
        return None

    def estimate(self, query, candidate, prior=None):
        T = candidate.submap.entry.T_world_submap
        return PoseResult(invert_rigid(T) @ self.truth[query.name], 0.5)


def test_ideal_map_evaluation_settings(tiny_world, tmp_path, monkeypatch):
    """6DGS is refused before anything is written (no Gaussians); other methods run with one
    variant `ideal`, and the setting is kept in eval_config.json only when not the default."""
    cfg = EvalConfig(methods=("6dgs-improved",), retrieval="oracle", map="ideal")
    with pytest.raises(ValueError, match=r"--eval.map ideal has no Gaussians for \['6dgs-improved'\]"):
        evaluate(tiny_world, None, [], tmp_path / "out", cfg)
    assert not (tmp_path / "out").exists()

    truth = {q.name: c2w_cv_from_gl(q.c2w_gl_world) for q in load_queries(tiny_world, submaps=load_map(tiny_world))}
    monkeypatch.setitem(ESTIMATORS, "truth", lambda ctx: Truth(truth))
    cfg = dataclasses.replace(cfg, methods=("truth",), top_k=1)
    records = evaluate(tiny_world, None, [], tmp_path / "out", cfg)
    assert records and {r["variant"] for r in records} == {IDEAL}
    assert all(c["ok"] and c["t_err_m"] < 1e-9 for r in records for c in r["candidates"])
    assert json.loads((tmp_path / "out" / "eval_config.json").read_text())["config"]["map"] == IDEAL
