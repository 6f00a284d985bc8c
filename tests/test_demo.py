"""The pipeline end to end on the tiny world with a CI-sized schedule. `reloc-demo`: the stages chain
in one process (only training in a child process), the evaluation covers exactly the queries that
overlap the trained submap, a rerun skips every stage that has its outputs. A stage run in process
writes what its command writes. `reloc-index` → `reloc-retrieve` → `reloc-eval` as commands, on the
session's shared runs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from reloc.cli import demo
from reloc.cli.config_file import cli
from reloc.cli.demo import DemoCommand, pick_submaps, run_demo, write_eval_queries
from reloc.eval.localize import METHODS
from reloc.eval.view_quality import TEXTURED
from reloc.pipeline import IndexStage, ReconStage, RetrieveStage, StageError, index, recon, retrieve

BIN = Path(sys.executable).parent
TIMES = {"ms", "ms_per_query", "build_seconds", "describe_seconds", "created"}
"""Keys of the retrieval files that hold times (of the run, not of its result)."""
ENV = dict(os.environ, TORCH_COMPILE_DISABLE="1", COLUMNS="200")


def test_pick_submaps_and_eval_subset(tmp_path):
    queries = tmp_path / "queries.json"
    rows = [
        {"name": "a", "relevant_submaps": ["s1"]},
        {"name": "b", "relevant_submaps": ["s2", "s1"]},
        {"name": "c", "relevant_submaps": ["s2"]},
        {"name": "d", "relevant_submaps": []},
    ]
    queries.write_text(json.dumps({"frame": "world", "queries": rows}))
    assert pick_submaps(queries, 1) == ["s1"]  # 2 votes each: the tie goes to the first name
    assert pick_submaps(queries) == ["s1", "s2"]
    assert pick_submaps(queries, 3) == ["s1", "s2"]  # no third submap has a query
    assert write_eval_queries(queries, ["s2"], tmp_path / "subset.json") == 2
    subset = json.loads((tmp_path / "subset.json").read_text())
    assert [q["name"] for q in subset["queries"]] == ["b", "c"] and subset["frame"] == "world"
    with pytest.raises(StageError, match="no query lists any of"):
        write_eval_queries(queries, ["s3"], tmp_path / "none.json")


def test_the_second_submap_is_the_first_ones_neighbour(tmp_path):
    queries = tmp_path / "queries.json"
    route = [["s1"]] * 3 + [["s1", "s2"]] + [["s3"]] * 3 + [["s4"]]  # s3 overlaps more queries than s2
    rows = [{"name": str(i), "relevant_submaps": r} for i, r in enumerate(route)]
    queries.write_text(json.dumps({"frame": "world", "queries": rows}))
    assert pick_submaps(queries) == ["s1", "s2"]  # s2 shares a query with s1, s3 none
    assert pick_submaps(queries, 4) == ["s1", "s2", "s3", "s4"]  # then by relevance alone


def test_unknown_method_fails_before_any_stage(tmp_path):
    out = tmp_path / "demo"
    message = r"--methods \['regsplatfacto-fotometric'\]: not ns-train methods; .*regsplatfacto-photo"
    with pytest.raises(StageError, match=message):
        run_demo(DemoCommand(out=out, methods=["regsplatfacto", "regsplatfacto-fotometric"]), console=None)
    with pytest.raises(StageError, match=r"--pose-methods: unknown pose estimation methods \['pnp-fine'\]"):
        run_demo(DemoCommand(out=out, pose_methods=("pnp", "pnp-fine")), console=None)
    assert not out.exists()


@pytest.mark.timeout(1200)
def test_demo_end_to_end(tiny_world, tmp_path, monkeypatch, capsys):
    """Every stage chains: the full method trains on the MVS priors the demo's own `mvs` stage
    writes, beside the LiDAR-seeded photometric variant, both at once through `reloc-train` (40
    steps: after 20, no Gaussian is opaque enough yet to cast 6DGS rays; the photometric baseline's
    random seeds need more)."""
    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)  # no MVS priors yet
    out = tmp_path / "demo"
    args = [
        "--out",
        str(out),
        "--world",
        str(world),
        "--submaps",
        "submap_001",
        "--methods",
        "regsplatfacto-lidar",
        "regsplatfacto",
        "--steps",
        "40",
        "--sixdgs-steps",
        "10",
        "--panels",
        "1",
        # The paper's three: the default pnp-else-textured runs end to end in test_reloc_eval_end_to_end,
        # and its references would double this test's time.
        "--pose-methods",
        "6dgs-improved",
        "6dgs-paper",
        "pnp",
    ]
    record = run_demo(cli(DemoCommand, "", args), Console())
    assert record["submaps"] == ["submap_001"] and record["steps"] == 40
    assert set(record["stage_seconds"]) == {
        "validate",
        "mvs",
        "train",
        "recon",
        "index",
        "retrieve",
        "eval",
    }
    assert (world / "submap_001" / "mvs").is_dir()
    index = json.loads((out / "runs" / "index.json").read_text())
    assert [r["status"] for r in index["runs"].values()] == ["done", "done"] and index["device"] == "cpu"
    assert all((out / "runs" / r["sixdgs"]).is_file() for r in index["runs"].values())
    (trained,) = (out / "runs" / "submap_001" / "regsplatfacto").glob("*/nerfstudio_models/step-000000039.ckpt")
    all_queries = json.loads((world / "queries.json").read_text())["queries"]
    expected = [q["name"] for q in all_queries if "submap_001" in q["relevant_submaps"]]
    summary = json.loads((out / "eval" / "summary.json").read_text())
    assert summary["queries"] == len(expected) == record["eval_queries"] > 0
    assert set(summary["recall"]) == {"regsplatfacto", "regsplatfacto-lidar"}
    assert all(list(methods) == ["6dgs-improved", "6dgs-paper", "pnp"] for methods in summary["recall"].values())
    assert [r["method"] for r in summary["table_i"]] == ["regsplatfacto-lidar", "regsplatfacto"]
    assert (out / "eval" / "report.md").is_file()
    # A rerun, through the command: every stage with outputs is skipped; only validation and the
    # (resuming) evaluation run, and the recall table is printed.
    capsys.readouterr()
    monkeypatch.setenv("COLUMNS", "200")
    monkeypatch.setattr(sys, "argv", ["reloc-demo", *args])
    demo.main()
    printed = capsys.readouterr().out
    assert set(json.loads((out / "demo.json").read_text())["stage_seconds"]) == {"validate", "eval"}
    assert f"{len(expected)} queries, top-3 retrieved submaps" in printed and "train: every run" in printed
    assert json.loads((out / "eval" / "summary.json").read_text())["recall"] == summary["recall"]


def test_stages_in_process_write_what_their_commands_write(tiny_world, tmp_path):
    """`index` and `retrieve` called after each other in one process give the files that
    `reloc-index` and `reloc-retrieve`, each in a fresh process, give (timings aside)."""
    cli_index, cli_ret = tmp_path / "cli_index", tmp_path / "cli.json"
    for argv in (
        ["reloc-index", "--map", str(tiny_world), "--descriptor", "gist", "--out", str(cli_index)],
        [
            "reloc-retrieve",
            "--map",
            str(tiny_world),
            "--queries",
            str(tiny_world / "queries.json"),
            "--index",
            str(cli_index),
            "--out",
            str(cli_ret),
        ],
    ):
        proc = subprocess.run([str(BIN / argv[0]), *argv[1:]], capture_output=True, text=True, env=ENV)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out, meta = index(IndexStage(tiny_world, "gist", out=tmp_path / "index"))
    got = retrieve(RetrieveStage(tiny_world, tiny_world / "queries.json", tmp_path / "retrieval.json", index=out))

    def untimed(value):
        if isinstance(value, dict):
            return {k: untimed(v) for k, v in value.items() if k not in TIMES and k != "index"}
        return [untimed(v) for v in value] if isinstance(value, list) else value

    assert (out / "ids.json").read_text() == (cli_index / "ids.json").read_text()
    assert untimed(meta) == untimed(json.loads((cli_index / "meta.json").read_text()))
    assert untimed(got) == untimed(json.loads(cli_ret.read_text())) and len(got["queries"]) > 0
    assert json.loads((tmp_path / "retrieval.json").read_text()) == got


@pytest.mark.timeout(1500)  # ~280 s idle, ~420 s when this worker trains the shared runs
def test_reloc_eval_end_to_end(shared_runs, tmp_path):
    """index → retrieve → reloc-eval (6DGS trained on the fly, both modes, refined, and PnP) over two
    variants on the tiny world: every output (with Table I from reloc-recon's metrics, and the
    qualitative panels), a consistent summary, and a rerun that resumes."""
    world, runs = shared_runs
    shared = runs["regsplatfacto"].parents[3]
    outputs = tmp_path / "outputs"  # the 6DGS modules are written next to the runs: a copy of the shared ones
    shutil.copytree(shared, outputs)
    recon_results = recon(ReconStage([runs["regsplatfacto"], runs["regsplatfacto-photo"]], tmp_path / "recon.json"))
    recon_file = tmp_path / "recon.json"
    ret = tmp_path / "retrieval.json"
    for cmd in (
        ["reloc-index", "--map", str(world), "--descriptor", "gist", "--out", str(tmp_path / "index")],
        [
            "reloc-retrieve",
            "--map",
            str(world),
            "--queries",
            str(world / "queries.json"),
            "--index",
            str(tmp_path / "index"),
            "--out",
            str(ret),
        ],
    ):
        proc = subprocess.run([str(BIN / cmd[0]), *cmd[1:]], capture_output=True, text=True, env=ENV)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = tmp_path / "eval"
    cmd = [
        str(BIN / "reloc-eval"),
        "--map",
        str(world),
        "--retrieval",
        str(ret),
        "--runs",
        str(outputs),
        "--out",
        str(out),
        "--variants",
        "regsplatfacto",
        "regsplatfacto-photo",
        "--eval.top-k",
        "2",
        "--eval.train-missing",
        "--eval.sixdgs.short-side",
        "128",
        "--eval.sixdgs.width",
        "64",
        "--eval.sixdgs.rays.cells",
        "12",
        "--eval.sixdgs.rays.max-gaussians",
        "200",
        "--eval.sixdgs-train.steps",
        "10",
        "--eval.novel-pnp.headings",
        "4",
        "--eval.novel-pnp.lateral-m",
        "0",
        "--eval.pnp-frames",
        "voted",  # `reloc-demo` (test_demo_end_to_end) runs the default, retrieved
        "--recon",
        str(recon_file),
        "--panels",
        "2",
        "--eval.methods",
        *METHODS,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in (
        "summary.json",
        "per_query.csv",
        "report.md",
        "pose_errors_per_rank.png",
        "results.jsonl",
        "table_i.png",
        "psnr_vs_chamfer.png",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    n_queries = len(json.loads((world / "queries.json").read_text())["queries"])
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 2 * len(METHODS) * n_queries  # variants x methods x queries
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["recall"]) == {"regsplatfacto", "regsplatfacto-photo"}
    for methods in summary["recall"].values():
        assert set(methods) == set(METHODS)
        for m in methods.values():
            assert set(m) == {"10m_15deg", "2m_10deg"} and all(0.0 <= v <= 1.0 for v in m.values())
            assert m["2m_10deg"] <= m["10m_15deg"]
    run = outputs / runs["regsplatfacto"].relative_to(shared)
    assert (run.parent / "sixdgs" / "effnet_lite0.pt").is_file()  # saved next to the checkpoint
    # The novel-view references too: novel-pnp's and novel-pnp-textured's.
    assert len(list(run.parent.glob("novel_views_*.npz"))) == 2
    quality = summary["view_quality"]
    variants = {"regsplatfacto", "regsplatfacto-photo"}
    assert set(quality) == variants | {v + TEXTURED for v in variants}
    for kinds in quality.values():
        assert sum(k["queries"] for k in kinds.values()) == summary["queries"]
        assert all(k["coverage"] is None or 0.0 <= k["coverage"] <= 1.0 for k in kinds.values())
        # The generated world's queries have true depth: the map's is checked against it.
        assert all(k["depth_ok"] is None or 0.0 <= k["depth_ok"] <= k["coverage"] for k in kinds.values())
        assert any(k["depth_rel_err"] is not None for k in kinds.values())
    assert [r["method"] for r in summary["table_i"]] == ["regsplatfacto-photo", "regsplatfacto"]  # the paper's order
    assert summary["table_i"][1]["chamfer"] == pytest.approx(recon_results[str(runs["regsplatfacto"])]["chamfer"])
    for variant in ("regsplatfacto", "regsplatfacto-photo"):
        for method in METHODS:
            (panel,) = summary["panels"][variant][method]
            assert (out / "panels" / panel).stat().st_size > 0 and f"panels/{panel}" in (out / "report.md").read_text()
    ok = [c for line in lines for c in json.loads(line)["candidates"] if c["ok"]]
    assert ok and all(np.array(c["c2w_cv"]).shape == (4, 4) for c in ok)  # estimates are kept for the panels
    # Refinement starts from its method's pose and keeps it exactly unless a round verified another.
    records = {(r["variant"], r["method"], r["query"]): r for r in map(json.loads, lines)}
    for (variant, method, query), r in records.items():
        if not method.endswith("-refined"):
            continue
        coarse_rows = records[(variant, method.removesuffix("-refined"), query)]["candidates"]
        for refined, coarse in zip(r["candidates"], coarse_rows, strict=True):
            assert refined["ok"] == coarse["ok"]
            if refined["ok"] and not any(step["verified"] for step in refined["refine"]):
                assert refined["c2w_cv"] == coarse["c2w_cv"] and refined["confidence"] == coarse["confidence"]
    # A rerun finds every record and adds none.
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert len((out / "results.jsonl").read_text().splitlines()) == len(lines)
