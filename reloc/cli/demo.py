"""`reloc-demo --out DIR`: the whole pipeline, end to end: by default on the CPU in a few minutes,
the README's main job. The stages run in this process (reloc/pipeline.py, the functions behind the
`reloc-*` commands), each announced with its outputs under DIR; only training runs as a child
process (`ns-train`). A stage whose outputs exist is skipped, so a rerun resumes.

1. `synth` of the `small` world (or another --preset, e.g. `demo`: `small` at 320x240 px; or
   `--world DIR`, an existing map) and `validate`;
2. `mvs`: plane-sweep priors for the submaps to train (long side at most the profile's `max_train_side`);
3. `reloc-train` of the photometric baseline and the full method on them (or --methods), the runs
   at once on the CPU's cores (or one after the other on a GPU), each with its 6DGS module;
4. `recon` (Table I), `index` + `retrieve` (candidate submaps per query);
5. `eval` (`reloc-eval`'s default methods: 6DGS in both modes, PnP, and PnP else keyframe-textured
   views) over the queries relevant to the trained submaps; then the recall table and
   DIR/eval/report.md.

--profile names the training schedule and the 6DGS module (reloc/presets.py): `cpu` (default:
CPU-sized, 300 steps) or `paper` (the paper's 20,000-step schedule and 6DGS module, for a GPU);
--steps and --sixdgs-steps rescale the profile's.

Only the trained submaps can be localized against, so the evaluation keeps the queries that
overlap one of them (written to DIR/queries_eval.json); a query whose retrieval misses it still
counts as a failure. Stage timings and the settings go to DIR/demo.json. Other experiments are
config files: `reloc-demo --config configs/demo/ablation_cpu.yaml` (Table I's six variants on the
CPU), `configs/demo/s3li_gpu.yaml` (the paper's setting on a GPU).
"""

from __future__ import annotations

import copy
import json
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

from rich.console import Console
from rich.table import Table

from reloc.cli import config_file
from reloc.cli import eval as eval_cli
from reloc.cli import index as index_cli
from reloc.cli import mvs as mvs_cli
from reloc.cli import recon as recon_cli
from reloc.cli import retrieve as retrieve_cli
from reloc.cli import synth as synth_cli
from reloc.cli import train as train_cli
from reloc.cli import validate as validate_cli
from reloc.eval.localize import DEFAULT_METHODS, EvalConfig
from reloc.mvs.planesweep import PlaneSweepConfig
from reloc.mvs.views import NotEnoughSourceViews
from reloc.pipeline import (
    EvalStage,
    IndexStage,
    MVSStage,
    ReconStage,
    RetrieveStage,
    StageError,
    SynthStage,
    ValidateStage,
    check_methods,
    evaluate,
    index,
    recon,
    retrieve,
    synth,
    validate,
)
from reloc.pose.estimators import ESTIMATORS
from reloc.pose.textured import TextureConfig
from reloc.presets import PROFILES, Profile, ProfileName
from reloc.retrieval.descriptors import DEFAULT_DESCRIPTOR, DescriptorName
from reloc.retrieval.index import IndexFormatError
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError
from reloc.train.map import TrainMapStage, image_long_side, plan, train_map
from reloc.train.runs import done, read_index
from reloc.world.config import PRESETS
from splatmap.mapdata import load_map
from splatmap.submap import SubmapFormatError

STAGE_ERRORS = (
    StageError,
    SubmapFormatError,
    NotEnoughSourceViews,
    IndexFormatError,
    MissingWeightsError,
    WeightsFormatError,
    ValueError,
    FileNotFoundError,
)
"""What a stage raises for bad inputs: reported as the commands report them, without a traceback."""


@dataclass
class DemoCommand:
    out: Path = Path("outputs/demo")
    """Everything the demo writes (the world too, unless --world)."""
    world: Path | None = None
    """Run on this existing map folder instead of generating the --preset world into OUT/world."""
    preset: str = "small"
    """The reloc-synth preset generated when --world is not given."""
    submaps: list[str] | None = None
    """Submaps to train and localize against (default: the one most queries overlap and its
    neighbour sharing the most queries with it, `pick_submaps`)."""
    methods: list[str] = field(default_factory=lambda: ["regsplatfacto-photo", "regsplatfacto"])
    """ns-train methods to train and compare."""
    profile: ProfileName = "cpu"
    """Training schedule and 6DGS module (reloc/presets.py): cpu (CPU-sized) or paper (the paper's, for a GPU)."""
    steps: int | None = None
    """Training steps per method and submap; the profile's schedule scales with them (default: the profile's)."""
    sixdgs_steps: int | None = None
    """Training steps of each 6DGS module (default: the profile's)."""
    descriptor: DescriptorName = DEFAULT_DESCRIPTOR
    """reloc-index's global descriptor (salad needs your dino_salad.ckpt; effnet_salad adapts its head to
    the world first, `reloc-index --adapt`, with MVS priors for every submap)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where training, MVS, descriptors and evaluation run (auto: CUDA when there is a GPU)."""
    top_k: int = 3
    """Candidate submaps per query."""
    pose_methods: tuple[str, ...] = DEFAULT_METHODS
    """Pose methods the evaluation runs (`reloc-eval --eval.methods`; default: its defaults)."""
    panels: int = 3
    """Qualitative panels per (method, pose estimator)."""

    def torch_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def settings(self) -> Profile:
        """The named profile at this command's step counts."""
        return PROFILES[self.profile].at(self.steps, self.sixdgs_steps)


def train_stage(cmd: DemoCommand, world: Path, submaps: list[str], runs: Path, device: str) -> TrainMapStage:
    """`reloc-train` of every method on `submaps`, with the profile's 6DGS modules, under `runs`: on
    a CPU the runs share its cores, all at once (two single-threaded runs finish ~1.7x sooner than
    the same two one after the other: a fifth of a run is nerfstudio's import, on one core)."""
    from reloc.train.schedulers import cpu_count

    runs_at_once = max(1, min(len(submaps) * len(cmd.methods), cpu_count()))
    return TrainMapStage(
        map=world,
        methods=list(cmd.methods),
        out=runs,
        submaps=list(submaps),
        profile=cmd.profile,
        steps=cmd.steps,
        sixdgs_steps=cmd.sixdgs_steps,
        device=device,
        jobs=runs_at_once if device == "cpu" else 1,
    )


def trained_runs(cfg: TrainMapStage) -> list[Path]:
    """config.yml of every run of `cfg`, which must all be done (raises with the failures' errors)."""
    runs = read_index(cfg.out)["runs"]
    keys = [f"{s}/{m}" for s in cfg.submaps for m in cfg.methods]
    failed = {k: runs[k]["error"] for k in keys if runs[k]["status"] != "done"}
    if failed:
        raise StageError("training failed: " + "; ".join(f"{k}: {e}" for k, e in failed.items()))
    return [cfg.out / runs[k]["config"] for k in keys]


def eval_config(cmd: DemoCommand, device: str, train_downscale: int = 1) -> EvalConfig:
    """The evaluation's settings: candidates, device, the profile's 6DGS modules trained on the
    way, and the textured views' map rendered at the resolution it was trained at
    (`train_downscale`, `TextureConfig.map_downscale`)."""
    profile = cmd.settings()
    return EvalConfig(
        methods=tuple(cmd.pose_methods),
        top_k=cmd.top_k,
        device=device,
        train_missing=True,
        sixdgs=copy.deepcopy(profile.sixdgs),
        sixdgs_train=copy.deepcopy(profile.sixdgs_train),
        texture=TextureConfig(map_downscale=train_downscale),
    )


def pick_submaps(queries_file: Path, count: int = 2) -> list[str]:
    """`count` submaps to train: the one relevant to the most queries, then in turn the one that
    most queries relevant to those already picked also overlap (their neighbour along the route: a
    query near a seam is localized against either side, so training one side alone loses the
    queries that see more of the other). Without such a neighbour, the next most relevant one.
    Ties: the first by name."""
    relevant = [q.get("relevant_submaps", []) for q in json.loads(queries_file.read_text())["queries"]]
    if not any(relevant):
        raise StageError(f"{queries_file}: no query overlaps any submap, so there is nothing to localize")
    picked: list[str] = []
    while len(picked) < count:
        near = [r for r in relevant if set(r) & set(picked)]
        votes = Counter(s for r in near for s in r if s not in picked) or Counter(
            s for r in relevant for s in r if s not in picked
        )
        if not votes:
            break
        picked.append(min(votes, key=lambda s: (-votes[s], s)))
    return picked


def write_eval_queries(queries_file: Path, submaps: list[str], out: Path) -> int:
    """Write the queries relevant to any of `submaps` to `out` (same format); returns their count."""
    meta = json.loads(queries_file.read_text())
    keep = [q for q in meta["queries"] if set(q.get("relevant_submaps", [])) & set(submaps)]
    if not keep:
        raise StageError(
            f"{queries_file}: no query lists any of {submaps} in its relevant_submaps, so none can be "
            "localized against them; choose other --submaps"
        )
    out.write_text(json.dumps({**meta, "queries": keep, "demo_subset": f"queries relevant to {submaps}"}, indent=1))
    return len(keep)


class Stages:
    """Runs the stages in this process, skipping those whose output exists, and keeps their timings."""

    def __init__(self, console: Console):
        self.console, self.timings = console, {}

    def run(self, name: str, stage: Callable[[], object], done: Path | None = None, show: str = "") -> None:
        """`stage()` unless `done` exists; `show`: what it does, printed before it runs."""
        if done is not None and done.exists():
            self.console.print(f"[dim]· {name}: {done} exists, skipped")
            return
        self.console.rule(f"[bold]{name}")
        if show:
            self.console.print(show, soft_wrap=True, highlight=False)
        start = time.perf_counter()
        stage()
        self.timings[name] = round(time.perf_counter() - start, 1)


def run_demo(cmd: DemoCommand, console: Console) -> dict:
    check_methods(cmd.methods)
    unknown = [m for m in cmd.pose_methods if m not in ESTIMATORS]
    if unknown:  # before any stage, not after the training
        raise StageError(f"--pose-methods: unknown pose estimation methods {unknown}; registered: {list(ESTIMATORS)}")
    out = cmd.out
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(console)
    start = time.perf_counter()
    world, device = cmd.world or out / "world", cmd.torch_device()
    if cmd.world is None:
        if cmd.preset not in PRESETS:
            raise StageError(f"--preset {cmd.preset!r}: not a reloc-synth preset; these are: {', '.join(PRESETS)}")
        synth_cfg = SynthStage(world, copy.deepcopy(PRESETS[cmd.preset][1]), cmd.preset)
        stages.run(
            "world",
            lambda: synth_cli.show(synth(synth_cfg), synth_cfg, console),
            done=world / "manifest.json",
            show=f"reloc-synth {cmd.preset} --out {world}",
        )
    elif not (world / "map.json").is_file():
        raise StageError(f"--world {world}: holds no map.json")
    validate_cfg = ValidateStage(world)
    stages.run("validate", lambda: validate_cli.show(validate(validate_cfg), validate_cfg, console))
    paths = {e.name: e.path for e in load_map(world)}
    names = list(paths)
    submaps = cmd.submaps or pick_submaps(world / "queries.json")
    unknown = set(submaps) - set(names)
    if unknown:
        raise StageError(f"--submaps {sorted(unknown)} are not in {world / 'map.json'} (it has {names})")
    console.print(f"training and localizing against {', '.join(submaps)}")

    # The adapted descriptor mines every submap's keyframes by their MVS depth, not only the trained ones'.
    adapt = cmd.descriptor == "effnet_salad"
    # Swept with a long side of at most the profile's `max_train_side` (the priors supervise the
    # downscaled renders): the training size where one halving fits it (320x240 keyframes, 160 px).
    sweep = PlaneSweepConfig(device=device, max_side=cmd.settings().max_train_side or 0)
    mvs_cfg = MVSStage(world, submaps=None if adapt else submaps, out=out / "mvs.json", planesweep=sweep)
    stages.run("mvs", lambda: mvs_cli.show(mvs_cli.run_with_progress(mvs_cfg, console), console), done=mvs_cfg.out)
    runs = out / "runs"
    train_cfg = train_stage(cmd, world, submaps, runs, device)
    if not all(done(job) for job in plan(train_cfg)):
        stages.run(
            "train",
            lambda: console.print(train_cli.summary_table(train_map(train_cfg))),
            show=f"reloc-train --map {world} --methods {' '.join(cmd.methods)} --submaps {' '.join(submaps)} "
            f"--out {runs} --profile {cmd.profile} --jobs {train_cfg.jobs}"
            + (f" --steps {cmd.steps}" if cmd.steps else "")
            + (f" --sixdgs-steps {cmd.sixdgs_steps}" if cmd.sixdgs_steps else ""),
        )
    else:
        console.print(f"[dim]· train: every run under {runs} is done, skipped")
        train_map(train_cfg)  # refreshes the index only
    configs = trained_runs(train_cfg)
    recon_cfg = ReconStage(configs, out / "recon.json")
    stages.run("recon", lambda: console.print(recon_cli.table_i(recon(recon_cfg))), done=recon_cfg.out)
    index_cfg = IndexStage(world, cmd.descriptor, out=out / "index", device=device, adapt=adapt)
    stages.run("index", lambda: index_cli.show(*index(index_cfg), console), done=out / "index" / "index.faiss")
    retrieve_cfg = RetrieveStage(
        world, world / "queries.json", out / "retrieval.json", index=out / "index", device=device
    )
    stages.run(
        "retrieve", lambda: retrieve_cli.show(retrieve(retrieve_cfg), retrieve_cfg, console), done=retrieve_cfg.out
    )
    n_eval = write_eval_queries(world / "queries.json", submaps, out / "queries_eval.json")
    eval_cfg = EvalStage(
        world,
        out / "eval",
        runs=[runs],
        retrieval=retrieve_cfg.out,
        queries=out / "queries_eval.json",
        variants=list(cmd.methods),
        recon=recon_cfg.out,
        panels=cmd.panels,
        eval=eval_config(cmd, device, max(cmd.settings().train_downscale(image_long_side(paths[s])) for s in submaps)),
    )
    stages.run("eval", lambda: eval_cli.show(evaluate(eval_cfg), eval_cfg, console))
    record = {
        "world": str(world),
        "submaps": submaps,
        "methods": cmd.methods,
        "steps": cmd.settings().schedule.steps,
        "device": device,
        "eval_queries": n_eval,
        "stage_seconds": stages.timings,
        "seconds": round(time.perf_counter() - start, 1),
        "settings": json.loads(json.dumps(asdict(cmd), default=str)),
    }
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
            table.add_row(
                variant if i == 0 else "",
                f"{r['chamfer']:.3f}" if r and i == 0 else "",
                f"{r['psnr']:.2f}" if r and i == 0 else "",
                estimator,
                *(f"{rec[k]:.3f}" for k in keys),
                "–" if med["t_m"] is None else f"{med['t_m']:.2f}",
                "–" if med["r_deg"] is None else f"{med['r_deg']:.1f}",
            )
    return table


def main() -> None:
    cmd = config_file.cli(DemoCommand, __doc__)
    console = Console()
    try:
        record = run_demo(cmd, console)
    except STAGE_ERRORS as err:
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
