"""map.json / queries.json reading, and the `reloc-validate` command."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from splatmap.mapdata import load_map, load_queries
from splatmap.submap import SubmapFormatError


def test_load_map_and_queries(tiny_world):
    submaps = load_map(tiny_world)
    assert [s.name for s in submaps] == ["submap_000", "submap_001", "submap_002"]
    queries = load_queries(tiny_world, submaps=submaps)
    assert len(queries) == len(json.loads((tiny_world / "queries.json").read_text())["queries"])
    q = next(q for q in queries if q.relevant_submaps)
    assert q.image_path.is_file() and q.intrinsics.width == 96
    # A keyframe's world pose is T_world_submap @ camera-to-submap.
    meta = json.loads((submaps[0].path / "transforms.json").read_text())
    c2w_world = submaps[0].T_world_submap @ np.asarray(meta["frames"][0]["transform_matrix"])
    assert np.linalg.norm(c2w_world[:3, 3] - submaps[0].T_world_submap[:3, 3]) < 2.0  # on its mast above the origin


@pytest.fixture
def world_copy(tiny_world, tmp_path):
    dst = tmp_path / "world"
    shutil.copytree(tiny_world, dst)
    return dst


def test_map_errors(world_copy):
    meta = json.loads((world_copy / "map.json").read_text())
    meta["submaps"][1]["T_world_submap"][0][1] += 0.2
    (world_copy / "map.json").write_text(json.dumps(meta))
    with pytest.raises(
        SubmapFormatError, match=r"map.json submap 1 \(submap_001\) T_world_submap: the rotation is not orthonormal"
    ):
        load_map(world_copy)
    shutil.rmtree(world_copy / "submap_002")
    meta["submaps"][1]["T_world_submap"][0][1] -= 0.2
    (world_copy / "map.json").write_text(json.dumps(meta))
    with pytest.raises(SubmapFormatError, match=r"submap 2 \(submap_002\): .*holds no transforms.json"):
        load_map(world_copy)


def test_query_errors(world_copy):
    meta = json.loads((world_copy / "queries.json").read_text())
    meta["queries"][0]["relevant_submaps"] = ["submap_099"]
    (world_copy / "queries.json").write_text(json.dumps(meta))
    with pytest.raises(SubmapFormatError, match=r"query 0 .*\['submap_099'\] are not in map.json"):
        load_queries(world_copy, submaps=load_map(world_copy))
    meta["queries"][0]["relevant_submaps"] = []
    meta["queries"][0]["covisible_keyframes"] = ["submap_099/kf_0001", "kf_0002"]
    (world_copy / "queries.json").write_text(json.dumps(meta))
    with pytest.raises(SubmapFormatError, match=r"query 0 .*covisible_keyframes \['submap_099/kf_0001', 'kf_0002'\]"):
        load_queries(world_copy, submaps=load_map(world_copy))


def test_validate_command(tiny_world, world_copy):
    env = dict(os.environ, COLUMNS="1000")  # rich wraps to the terminal width; temporary paths are long
    run = lambda root: subprocess.run(
        [sys.executable, "-m", "reloc.cli.validate", str(root)],
        capture_output=True,
        text=True,
        env=env,
    )
    ok = run(tiny_world)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "3 submaps" in ok.stdout and "hard negatives" in ok.stdout
    (world_copy / "submap_001" / "images" / "kf_0002.png").write_bytes(b"broken")
    bad = run(world_copy)
    assert bad.returncode == 1 and "kf_0002.png cannot be read" in " ".join(bad.stdout.split())
