"""reloc/retrieval/adapt.py: the map-adapted descriptor (`effnet_salad`). Trained on a `tiny` world
of a seed never used in development, it retrieves that world's revisit queries (never seen in
training) better than the unadapted `effnet_gem`; the saved head reloads to the same descriptors;
a head adapted to one map is refused for another, naming both."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from reloc.pipeline import IndexStage, RetrieveStage, index, retrieve
from reloc.retrieval.adapt import (
    HEAD_FILE,
    AdaptConfig,
    Backbone,
    adapt_head,
    describe,
    map_fingerprint,
    save_head,
)
from reloc.retrieval.descriptors import load_images, make_descriptor
from reloc.retrieval.mapindex import map_keyframes

ADAPT = AdaptConfig(depth="gt")  # generated worlds have exact depth; reloc-mvs is tested elsewhere


@pytest.fixture(scope="module")
def other_seed(tmp_path_factory):
    """A `tiny` world of seed 1 (the suite's `tiny_world` is seed 0)."""
    out = tmp_path_factory.mktemp("worlds") / "tiny_seed1"
    subprocess.run(
        [sys.executable, "-m", "reloc.cli.synth", "tiny", "--out", str(out), "--seed", "1"],
        check=True,
        capture_output=True,
    )
    return out


def test_the_adapted_head_retrieves_revisits_better_than_the_unadapted_descriptor(other_seed, tmp_path):
    world = tmp_path / "world"
    shutil.copytree(other_seed, world)
    recall = {}
    for name, stage in {
        "effnet_gem": IndexStage(world),
        "effnet_salad": IndexStage(world, adapt=True, adaptation=ADAPT),
    }.items():
        folder, meta = index(stage)
        assert meta["descriptor"] == name and folder == world / "retrieval" / name
        out = retrieve(RetrieveStage(world, world / "queries.json", tmp_path / f"{name}.json", descriptor=name))
        recall[name] = out["recall@1"]
    adaptation = meta["adaptation"]
    assert adaptation["positive_pairs"] > 0 and adaptation["negative_pairs"] > 0
    assert adaptation["losses"][-1] < adaptation["losses"][0]
    assert (folder / HEAD_FILE).is_file()
    # Measured: 0.2 -> 0.6 of the world's 5 revisit queries with a relevant submap.
    assert recall["effnet_salad"] > recall["effnet_gem"], recall


def test_a_saved_head_reloads_to_the_same_descriptors(tiny_world, tmp_path):
    cfg = AdaptConfig(depth="gt", epochs=2)
    head, report, described = adapt_head(tiny_world, cfg)
    save_head(head, report, cfg, tmp_path / HEAD_FILE)
    _, paths = map_keyframes(tiny_world)
    images = load_images(paths[:4], cfg.image_size)
    with torch.no_grad():
        expected = describe(head, Backbone(cfg.image_size)(images)).numpy()
    reloaded = make_descriptor("effnet_salad", tmp_path / HEAD_FILE)
    got = reloaded.describe_batch(images)
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)
    assert reloaded.dim == got.shape[1] == 16 * 32 + 64
    assert reloaded.settings()["adapted_to"] == report["map_fingerprint"] == map_fingerprint(tiny_world)
    # What adapting hands the index is what the reloaded descriptor gives every keyframe.
    np.testing.assert_allclose(described, reloaded.describe(paths), atol=1e-5)


def test_a_head_adapted_to_another_map_is_refused_naming_both(tiny_world, tmp_path):
    cfg = AdaptConfig(depth="gt", epochs=1)
    head, report, _ = adapt_head(tiny_world, cfg)
    save_head(head, report, cfg, tmp_path / HEAD_FILE)
    other = tmp_path / "moved"
    shutil.copytree(tiny_world, other)
    meta = json.loads((other / "map.json").read_text())
    meta["submaps"][0]["T_world_submap"][0][3] += 1.0  # the same keyframes, one submap a metre off
    (other / "map.json").write_text(json.dumps(meta))
    assert map_fingerprint(other) != map_fingerprint(tiny_world)
    with pytest.raises(ValueError, match=rf"adapted to the map {tiny_world}.*not to {other}"):
        index(IndexStage(other, descriptor="effnet_salad", weights=tmp_path / HEAD_FILE))
    with pytest.raises(FileNotFoundError, match="reloc-index --map MAP --adapt"):
        make_descriptor("effnet_salad")
    with pytest.raises(ValueError, match="--adapt trains effnet_salad's head"):
        index(IndexStage(other, descriptor="gist", adapt=True))
