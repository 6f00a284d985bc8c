"""`reloc-demo --out DIR`: the whole pipeline on the CPU, end to end, in a few minutes — the
README's main job. Each stage is the command a user would run, printed before it runs, with its
outputs under DIR; a stage whose outputs exist is skipped, so a rerun resumes.

1. `reloc-synth small` (or `--world DIR`, an existing map) and `reloc-validate`;
2. `reloc-mvs` plane-sweep priors for the submaps to train;
3. `ns-train` of the photometric baseline and the full method on them, with a CPU-sized schedule;
4. `reloc-recon` (Table I), `reloc-index` + `reloc-retrieve` (candidate submaps per query);
5. `reloc-eval` (6DGS in both modes and PnP, CPU-sized 6DGS modules trained on the way) over the
   queries relevant to the trained submaps; then the recall table and DIR/eval/report.md.

Only the trained submaps can be localized against, so the evaluation keeps the queries that
overlap one of them (written to DIR/queries_eval.json); a query whose retrieval misses it still
counts as a failure. Stage timings go to DIR/demo.json.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import tyro
from rich.console import Console
from rich.table import Table

from regsplatfacto.data.submap import SubmapFormatError
from reloc.mapdata import load_map

def train_args(steps: int) -> list[str]:
    """A CPU-sized ns-train schedule: full resolution from the start; refinement, SH growth and the
    Chamfer ramp compressed to `steps` (the paper's 2k→8k ramp over 20k steps, scaled)."""
    return ["--vis", "tensorboard", "--max-num-iterations", str(steps), "--steps-per-eval-image", "0",
            "--steps-per-eval-all-images", "0", "--steps-per-eval-batch", "0",
            "--pipeline.model.num-downscales", "0", "--pipeline.model.warmup-length", str(steps // 5),
            "--pipeline.model.refine-every", str(max(1, steps // 10)),
            "--pipeline.model.sh-degree-interval", str(steps // 5),
            "--pipeline.model.chamfer-start", str(steps // 10), "--pipeline.model.chamfer-end", str(2 * steps // 5),
            "--pipeline.model.num-random", "20000"]  # fmt: skip


def sixdgs_args(steps: int) -> list[str]:
    """CPU-sized 6DGS modules (the defaults are the paper's, sized for a GPU). 20 Ellicell cells
    instead of the paper's 50 keep the demo's evaluation at ~2.7 min instead of ~5.7 min
    (docs/benchmarks.md compares the two)."""
    return ["--eval.sixdgs.width", "128", "--eval.sixdgs.rays.cells", "20", "--eval.sixdgs.rays.max-gaussians", "800",
            "--eval.sixdgs.short-side", "192", "--eval.sixdgs-train.steps", str(steps), "--eval.sixdgs-train.batch", "4"]  # fmt: skip


@dataclass
class DemoCommand:
    out: Path = Path("outputs/demo")
    """Everything the demo writes (the world too, unless --world)."""
    world: Optional[Path] = None
    """Run on this existing map folder instead of generating the `small` world into OUT/world."""
    submaps: Optional[list[str]] = None
    """Submaps to train and localize against (default: the one most queries overlap)."""
    methods: list[str] = field(default_factory=lambda: ["regsplatfacto-photo", "regsplatfacto"])
    """ns-train methods to train and compare."""
    steps: int = 300
    """Training steps per method and submap."""
    sixdgs_steps: int = 200
    """Training steps of each 6DGS module."""
    top_k: int = 3
    """Candidate submaps per query."""
    panels: int = 3
    """Qualitative panels per (method, pose estimator)."""


class StageError(RuntimeError):
    pass


def _tool(name: str) -> str:
    """The console script `name` of this environment."""
    here = Path(sys.executable).parent / name
    found = str(here) if here.is_file() else shutil.which(name)
    if found is None:
        raise StageError(f"`{name}` is not installed next to {sys.executable} nor on PATH; install the package "
                         "(scripts/setup_env.sh)")  # fmt: skip
    return found


def pick_submaps(queries_file: Path, count: int = 1) -> list[str]:
    """The `count` submaps relevant to the most queries (ties: the first by name)."""
    votes: dict[str, int] = {}
    for q in json.loads(queries_file.read_text())["queries"]:
        for s in q.get("relevant_submaps", []):
            votes[s] = votes.get(s, 0) + 1
    if not votes:
        raise StageError(f"{queries_file}: no query overlaps any submap, so there is nothing to localize")
    return sorted(votes, key=lambda s: (-votes[s], s))[:count]


def write_eval_queries(queries_file: Path, submaps: list[str], out: Path) -> int:
    """Write the queries relevant to any of `submaps` to `out` (same format); returns their count."""
    meta = json.loads(queries_file.read_text())
    keep = [q for q in meta["queries"] if set(q.get("relevant_submaps", [])) & set(submaps)]
    if not keep:
        raise StageError(f"{queries_file}: no query lists any of {submaps} in its relevant_submaps, so none can be "
                         "localized against them; choose other --submaps")  # fmt: skip
    out.write_text(json.dumps({**meta, "queries": keep, "demo_subset": f"queries relevant to {submaps}"}, indent=1))
    return len(keep)


class Stages:
    """Runs the stages' commands, skipping those whose output exists, and keeps their timings."""

    def __init__(self, console: Console):
        self.console, self.timings = console, {}

    def run(self, name: str, argv: list[str], done: Optional[Path] = None) -> None:
        if done is not None and done.exists():
            self.console.print(f"[dim]· {name}: {done} exists, skipped")
            return
        self.console.rule(f"[bold]{name}")
        self.console.print("$ " + " ".join(argv), soft_wrap=True, highlight=False)
        start = time.perf_counter()
        rc = subprocess.run(argv).returncode
        self.timings[name] = round(time.perf_counter() - start, 1)
        if rc != 0:
            raise StageError(f"stage {name!r} failed (exit {rc}): {' '.join(argv)}")


def run_demo(cmd: DemoCommand, console: Console) -> dict:
    out = cmd.out
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(console)
    start = time.perf_counter()
    world = cmd.world or out / "world"
    if cmd.world is None:
        stages.run("world", [_tool("reloc-synth"), "small", "--out", str(world)], done=world / "manifest.json")
    elif not (world / "map.json").is_file():
        raise StageError(f"--world {world}: holds no map.json")
    stages.run("validate", [_tool("reloc-validate"), str(world)])
    names = [e.name for e in load_map(world)]
    submaps = cmd.submaps or pick_submaps(world / "queries.json")
    unknown = set(submaps) - set(names)
    if unknown:
        raise StageError(f"--submaps {sorted(unknown)} are not in {world / 'map.json'} (it has {names})")
    console.print(f"training and localizing against {', '.join(submaps)}")

    stages.run("mvs", [_tool("reloc-mvs"), "--map", str(world), "--submaps", *submaps, "--out", str(out / "mvs.json")],
               done=out / "mvs.json")  # fmt: skip
    runs = out / "runs"
    for s in submaps:
        for m in cmd.methods:
            existing = sorted((runs / s / m).glob("*/nerfstudio_models/*.ckpt"))
            stages.run(f"train {m} {s}", [_tool("ns-train"), m, "--output-dir", str(runs), *train_args(cmd.steps),
                                          "metric-submap", "--data", str(world / s)],
                       done=existing[-1] if existing else None)  # fmt: skip
    configs = [str(p) for s in submaps for m in cmd.methods for p in sorted((runs / s / m).glob("*/config.yml"))[-1:]]
    stages.run("recon", [_tool("reloc-recon"), "--checkpoints", *configs, "--out", str(out / "recon.json")],
               done=out / "recon.json")  # fmt: skip
    stages.run("index", [_tool("reloc-index"), "--map", str(world), "--out", str(out / "index")],
               done=out / "index" / "index.faiss")  # fmt: skip
    stages.run("retrieve", [_tool("reloc-retrieve"), "--map", str(world), "--queries", str(world / "queries.json"),
                            "--index", str(out / "index"), "--out", str(out / "retrieval.json")],
               done=out / "retrieval.json")  # fmt: skip
    n_eval = write_eval_queries(world / "queries.json", submaps, out / "queries_eval.json")
    stages.run("eval", [_tool("reloc-eval"), "--map", str(world), "--retrieval", str(out / "retrieval.json"),
                        "--runs", str(runs), "--out", str(out / "eval"), "--queries", str(out / "queries_eval.json"),
                        "--variants", *cmd.methods, "--recon", str(out / "recon.json"), "--panels", str(cmd.panels),
                        "--eval.top-k", str(cmd.top_k), "--eval.train-missing", *sixdgs_args(cmd.sixdgs_steps)])  # fmt: skip
    record = {"world": str(world), "submaps": submaps, "methods": cmd.methods, "steps": cmd.steps,
              "eval_queries": n_eval, "stage_seconds": stages.timings,
              "seconds": round(time.perf_counter() - start, 1)}  # fmt: skip
    (out / "demo.json").write_text(json.dumps(record, indent=1) + "\n")
    return record


def results_table(summary: dict) -> Table:
    """Recall (by each estimator's confidence pick) and median errors per method, with its Table I row."""
    recon = {r["method"]: r for r in summary.get("table_i", [])}
    keys = list(summary["thresholds"])
    table = Table(title=f"{summary['queries']} queries, top-{summary['top_k']} retrieved submaps")
    for col in ["method", "Chamfer m", "PSNR", "pose", *(f"R@{k}" for k in keys), "median t m", "median R °"]:
        table.add_column(col, justify="right")
    for variant, estimators in summary["recall"].items():
        r = recon.get(variant, {})
        for i, (estimator, rec) in enumerate(estimators.items()):
            med = summary["median_errors"][variant][estimator]
            table.add_row(variant if i == 0 else "", f"{r['chamfer']:.3f}" if r and i == 0 else "",
                          f"{r['psnr']:.2f}" if r and i == 0 else "", estimator, *(f"{rec[k]:.3f}" for k in keys),
                          "–" if med["t_m"] is None else f"{med['t_m']:.2f}",
                          "–" if med["r_deg"] is None else f"{med['r_deg']:.1f}")  # fmt: skip
    return table


def main() -> None:
    cmd = tyro.cli(DemoCommand, description=__doc__)
    console = Console()
    try:
        record = run_demo(cmd, console)
    except (StageError, SubmapFormatError) as err:
        console.print(f"[red]reloc-demo: {err}")
        sys.exit(1)
    table = Table(title=f"reloc-demo stages ({record['seconds']:.0f} s in all this run)")
    table.add_column("stage")
    table.add_column("s", justify="right")
    for name, seconds in record["stage_seconds"].items():
        table.add_row(name, f"{seconds:.1f}")
    console.print(table)
    console.print(results_table(json.loads((cmd.out / "eval" / "summary.json").read_text())))
    console.print(f"report → {cmd.out / 'eval' / 'report.md'}")


if __name__ == "__main__":
    main()
