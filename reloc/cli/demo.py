"""`reloc-demo --out DIR`: the whole pipeline, end to end: by default on the CPU in a few minutes,
the README's main job. Each stage is the command a user would run, printed before it runs, with its
outputs under DIR; a stage whose outputs exist is skipped, so a rerun resumes.

1. `reloc-synth small` (or another --preset, or `--world DIR`, an existing map) and `reloc-validate`;
2. `reloc-mvs` plane-sweep priors for the submaps to train;
3. `ns-train` of the photometric baseline and the full method on them (or --methods), with a
   CPU-sized schedule (or the paper's: --schedule paper);
4. `reloc-recon` (Table I), `reloc-index` + `reloc-retrieve` (candidate submaps per query);
5. `reloc-eval` (6DGS in both modes and PnP, 6DGS modules trained on the way) over the queries
   relevant to the trained submaps; then the recall table and DIR/eval/report.md.

Only the trained submaps can be localized against, so the evaluation keeps the queries that
overlap one of them (written to DIR/queries_eval.json); a query whose retrieval misses it still
counts as a failure. Stage timings and the settings go to DIR/demo.json. Other experiments are
config files: `reloc-demo --config configs/demo/ablation_cpu.yaml` (Table I's six variants on the
CPU), `configs/demo/s3li_gpu.yaml` (the paper's setting on a GPU).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Optional

from rich.console import Console
from rich.table import Table

from splatmap.submap import SubmapFormatError
from reloc.cli import config_file
from splatmap.mapdata import load_map
from reloc.retrieval.descriptors import DEFAULT_DESCRIPTOR, DescriptorName


def train_args(steps: int, schedule: Literal["scaled", "paper"] = "scaled") -> list[str]:
    """ns-train options for `steps` steps. `scaled`: CPU-sized, full resolution from the start;
    refinement, SH growth and the Chamfer ramp compressed to `steps` (the paper's 2k→8k ramp over
    20k steps, scaled). `paper`: the methods' own schedule (the paper's, for 20,000 steps)."""
    common = ["--vis", "tensorboard", "--max-num-iterations", str(steps), "--steps-per-eval-image", "0",
              "--steps-per-eval-all-images", "0", "--steps-per-eval-batch", "0"]  # fmt: skip
    if schedule == "paper":
        return common
    return [*common, "--pipeline.model.num-downscales", "0", "--pipeline.model.warmup-length", str(steps // 5),
            "--pipeline.model.refine-every", str(max(1, steps // 10)),
            "--pipeline.model.sh-degree-interval", str(steps // 5),
            "--pipeline.model.chamfer-start", str(steps // 10), "--pipeline.model.chamfer-end", str(2 * steps // 5),
            "--pipeline.model.num-random", "20000"]  # fmt: skip


def sixdgs_args(steps: int, size: Literal["cpu", "paper"] = "cpu") -> list[str]:
    """reloc-eval options for the 6DGS modules trained on the way. `paper`: the module's defaults
    (the paper's, sized for a GPU). `cpu`: 20 Ellicell cells instead of the paper's 50 keep the
    demo's evaluation at ~2.7 min instead of ~5.7 min (docs/benchmarks.md compares the two)."""
    args = ["--eval.sixdgs-train.steps", str(steps)]
    if size == "paper":
        return args
    return [*args, "--eval.sixdgs.width", "128", "--eval.sixdgs.rays.cells", "20",
            "--eval.sixdgs.rays.max-gaussians", "800", "--eval.sixdgs.short-side", "192",
            "--eval.sixdgs-train.batch", "4"]  # fmt: skip


@dataclass
class DemoCommand:
    out: Path = Path("outputs/demo")
    """Everything the demo writes (the world too, unless --world)."""
    world: Optional[Path] = None
    """Run on this existing map folder instead of generating the --preset world into OUT/world."""
    preset: str = "small"
    """The reloc-synth preset generated when --world is not given."""
    submaps: Optional[list[str]] = None
    """Submaps to train and localize against (default: the one most queries overlap)."""
    methods: list[str] = field(default_factory=lambda: ["regsplatfacto-photo", "regsplatfacto"])
    """ns-train methods to train and compare."""
    steps: int = 300
    """Training steps per method and submap."""
    schedule: Literal["scaled", "paper"] = "scaled"
    """scaled: the paper's schedule compressed to --steps at full resolution (CPU-sized); paper: the methods' own."""
    sixdgs_steps: int = 200
    """Training steps of each 6DGS module."""
    sixdgs_size: Literal["cpu", "paper"] = "cpu"
    """cpu: a smaller 6DGS module (width 128, 20 cells, 800 Gaussians, 192 px); paper: the module's defaults."""
    descriptor: DescriptorName = DEFAULT_DESCRIPTOR
    """reloc-index's global descriptor (salad needs your dino_salad.ckpt)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where training, MVS, descriptors and evaluation run (auto: CUDA when there is a GPU)."""
    top_k: int = 3
    """Candidate submaps per query."""
    panels: int = 3
    """Qualitative panels per (method, pose estimator)."""

    def torch_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"


def train_command(cmd: DemoCommand, method: str, data: Path, runs: Path, device: str) -> list[str]:
    """ns-train's arguments for one method on one submap folder, its run written under `runs`."""
    return [method, "--output-dir", str(runs), "--machine.device-type", device, *train_args(cmd.steps, cmd.schedule),
            "metric-submap", "--data", str(data)]  # fmt: skip


def eval_options(cmd: DemoCommand, device: str) -> list[str]:
    """reloc-eval's `--eval.*` options: candidates, device, and the 6DGS modules trained on the way."""
    return ["--eval.top-k", str(cmd.top_k), "--eval.device", device, "--eval.train-missing",
            *sixdgs_args(cmd.sixdgs_steps, cmd.sixdgs_size)]  # fmt: skip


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


def check_methods(methods: list[str]) -> None:
    """Fail before any stage runs when a method is not an ns-train method (a typo in --methods or in
    a config file would otherwise surface only after the world and MVS stages)."""
    from nerfstudio.configs.method_configs import all_methods  # ns-train's registry, plugins included

    unknown = [m for m in methods if m not in all_methods]
    if unknown:
        raise StageError(f"--methods {unknown}: not ns-train methods; these are: {', '.join(sorted(all_methods))}")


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
    check_methods(cmd.methods)
    out = cmd.out
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(console)
    start = time.perf_counter()
    world, device = cmd.world or out / "world", cmd.torch_device()
    if cmd.world is None:
        stages.run("world", [_tool("reloc-synth"), cmd.preset, "--out", str(world)], done=world / "manifest.json")
    elif not (world / "map.json").is_file():
        raise StageError(f"--world {world}: holds no map.json")
    stages.run("validate", [_tool("reloc-validate"), str(world)])
    names = [e.name for e in load_map(world)]
    submaps = cmd.submaps or pick_submaps(world / "queries.json")
    unknown = set(submaps) - set(names)
    if unknown:
        raise StageError(f"--submaps {sorted(unknown)} are not in {world / 'map.json'} (it has {names})")
    console.print(f"training and localizing against {', '.join(submaps)}")

    stages.run("mvs", [_tool("reloc-mvs"), "--map", str(world), "--submaps", *submaps, "--out", str(out / "mvs.json"),
                       "--planesweep.device", device], done=out / "mvs.json")  # fmt: skip
    runs = out / "runs"
    for s in submaps:
        for m in cmd.methods:
            existing = sorted((runs / s / m).glob("*/nerfstudio_models/*.ckpt"))
            stages.run(f"train {m} {s}", [_tool("ns-train"), *train_command(cmd, m, world / s, runs, device)],
                       done=existing[-1] if existing else None)  # fmt: skip
    configs = [str(p) for s in submaps for m in cmd.methods for p in sorted((runs / s / m).glob("*/config.yml"))[-1:]]
    stages.run("recon", [_tool("reloc-recon"), "--checkpoints", *configs, "--out", str(out / "recon.json")],
               done=out / "recon.json")  # fmt: skip
    stages.run("index", [_tool("reloc-index"), "--map", str(world), "--out", str(out / "index"),
                         "--descriptor", cmd.descriptor, "--device", device],
               done=out / "index" / "index.faiss")  # fmt: skip
    stages.run("retrieve", [_tool("reloc-retrieve"), "--map", str(world), "--queries", str(world / "queries.json"),
                            "--index", str(out / "index"), "--out", str(out / "retrieval.json"), "--device", device],
               done=out / "retrieval.json")  # fmt: skip
    n_eval = write_eval_queries(world / "queries.json", submaps, out / "queries_eval.json")
    stages.run("eval", [_tool("reloc-eval"), "--map", str(world), "--retrieval", str(out / "retrieval.json"),
                        "--runs", str(runs), "--out", str(out / "eval"), "--queries", str(out / "queries_eval.json"),
                        "--variants", *cmd.methods, "--recon", str(out / "recon.json"), "--panels", str(cmd.panels),
                        *eval_options(cmd, device)])  # fmt: skip
    record = {"world": str(world), "submaps": submaps, "methods": cmd.methods, "steps": cmd.steps, "device": device,
              "eval_queries": n_eval, "stage_seconds": stages.timings, "seconds": round(time.perf_counter() - start, 1),
              "settings": json.loads(json.dumps(asdict(cmd), default=str))}  # fmt: skip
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
    cmd = config_file.cli(DemoCommand, __doc__)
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
