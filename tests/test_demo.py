"""`reloc-demo` end to end on the tiny world with a CI-sized schedule: every stage runs through its
real command, the evaluation covers exactly the queries that overlap the trained submap, and a rerun
skips every stage that has its outputs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from reloc.cli.demo import DemoCommand, StageError, pick_submaps, run_demo, write_eval_queries

BIN = Path(sys.executable).parent
ENV = dict(os.environ, TORCH_COMPILE_DISABLE="1", COLUMNS="200")


def test_pick_submaps_and_eval_subset(tmp_path):
    queries = tmp_path / "queries.json"
    rows = [{"name": "a", "relevant_submaps": ["s1"]}, {"name": "b", "relevant_submaps": ["s2", "s1"]},
            {"name": "c", "relevant_submaps": ["s2"]}, {"name": "d", "relevant_submaps": []}]  # fmt: skip
    queries.write_text(json.dumps({"frame": "world", "queries": rows}))
    assert pick_submaps(queries) == ["s1"]  # 2 votes each: the tie goes to the first name
    assert pick_submaps(queries, 2) == ["s1", "s2"]
    assert write_eval_queries(queries, ["s2"], tmp_path / "subset.json") == 2
    subset = json.loads((tmp_path / "subset.json").read_text())
    assert [q["name"] for q in subset["queries"]] == ["b", "c"] and subset["frame"] == "world"
    with pytest.raises(StageError, match="no query lists any of"):
        write_eval_queries(queries, ["s3"], tmp_path / "none.json")


def test_unknown_method_fails_before_any_stage(tmp_path):
    out = tmp_path / "demo"
    message = r"--methods \['regsplatfacto-fotometric'\]: not ns-train methods; .*regsplatfacto-photo"
    with pytest.raises(StageError, match=message):
        run_demo(DemoCommand(out=out, methods=["regsplatfacto", "regsplatfacto-fotometric"]), console=None)
    assert not out.exists()


def test_demo_end_to_end(tiny_world, tmp_path):
    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)
    out = tmp_path / "demo"
    cmd = [str(BIN / "reloc-demo"), "--out", str(out), "--world", str(world), "--submaps", "submap_001",
           "--steps", "40", "--sixdgs-steps", "10", "--panels", "1"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    record = json.loads((out / "demo.json").read_text())
    assert record["submaps"] == ["submap_001"]
    assert {"mvs", "recon", "index", "retrieve", "eval", "train regsplatfacto submap_001",
            "train regsplatfacto-photo submap_001"} <= set(record["stage_seconds"])  # fmt: skip
    all_queries = json.loads((world / "queries.json").read_text())["queries"]
    expected = [q["name"] for q in all_queries if "submap_001" in q["relevant_submaps"]]
    summary = json.loads((out / "eval" / "summary.json").read_text())
    assert summary["queries"] == len(expected) == record["eval_queries"] > 0
    assert set(summary["recall"]) == {"regsplatfacto", "regsplatfacto-photo"}
    assert [r["method"] for r in summary["table_i"]] == ["regsplatfacto-photo", "regsplatfacto"]
    assert (out / "eval" / "report.md").is_file() and (world / "submap_001" / "mvs").is_dir()
    # A rerun resumes: every stage with outputs is skipped; only validation and the (resuming) evaluation run.
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert set(json.loads((out / "demo.json").read_text())["stage_seconds"]) == {"validate", "eval"}
