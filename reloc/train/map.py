"""`train_map`: the `reloc-train` stage (reloc/train/__init__.py says what it does)."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from reloc.presets import PROFILES, ProfileName, Schedule
from reloc.train.runs import Job, RunIndex, done, progress, read_index
from reloc.train.schedulers import SCHEDULERS, Board, SchedulerConfig
from splatmap.mapdata import load_map
from splatmap.submap import SubmapFormatError, load_submap

ScheduleChanges = dataclasses.make_dataclass(
    "ScheduleChanges",
    [(f.name, int | None, field(default=None)) for f in dataclasses.fields(Schedule) if f.name != "steps"],
    frozen=True,
)
ScheduleChanges.__module__ = __name__
ScheduleChanges.__doc__ = "Fields of the profile's `Schedule` (reloc/presets.py) to replace, after it is rescaled."


@dataclass(kw_only=True)
class TrainMapStage(SchedulerConfig):
    """`reloc-train`: every (submap, method) of a map, then its 6DGS module."""

    map: Path
    """The map folder (map.json)."""
    methods: list[str]
    """ns-train methods (regsplatfacto/method_configs.py)."""
    out: Path
    """The RUNS folder: RUNS/<submap>/<method>/<steps>steps-<hash>/, RUNS/logs/, RUNS/index.json."""
    submaps: list[str] | None = None
    """Only these submaps (names in map.json; default: all)."""
    profile: ProfileName = "cpu"
    """Schedule and 6DGS module (reloc/presets.py): cpu (CPU-sized) or paper (the paper's, for a GPU)."""
    steps: int | None = None
    """Training steps; the profile's schedule scales with them (default: the profile's)."""
    schedule: ScheduleChanges = field(default_factory=ScheduleChanges)
    sixdgs: bool = True
    """Train each run's 6DGS module (the profile's) after it."""
    sixdgs_steps: int | None = None
    """6DGS training steps (default: the profile's)."""
    checkpoints: int = 10
    """Checkpoints per run (the latest is kept): an interrupted run loses at most steps / checkpoints."""
    seed: int = 42
    """ns-train's seed: the same seed gives the same Gaussians under every scheduler."""
    scheduler: Literal["local", "ray"] = "local"
    """local: this machine. ray: one Ray task per run (pip install '.[ray]')."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where the runs train (auto: CUDA when this process sees a GPU)."""

    def torch_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"


def image_long_side(submap_dir: Path) -> int:
    """The longer side, in pixels, of the largest keyframe of the submap at `submap_dir`."""
    keyframes = load_submap(submap_dir, check_images=False).keyframes
    return max(max(k.intrinsics.width, k.intrinsics.height) for k in keyframes)


def plan(cfg: TrainMapStage) -> list[Job]:
    """The jobs of `cfg`, submap-major; raises naming map.json or the method when one is unknown."""
    from reloc.pipeline import check_methods

    check_methods(cfg.methods)
    entries = {e.name: e for e in load_map(cfg.map)}
    submaps = cfg.submaps or list(entries)
    unknown = [s for s in submaps if s not in entries]
    if unknown:
        raise SubmapFormatError(f"--submaps {unknown}: not in {cfg.map / 'map.json'} (it has {sorted(entries)})")
    if cfg.checkpoints < 1 or cfg.jobs < 1 or cfg.jobs_per_gpu < 1 or cfg.retries < 0:
        raise ValueError("--checkpoints, --jobs and --jobs-per-gpu must be at least 1, --retries at least 0")
    profile = PROFILES[cfg.profile].at(cfg.steps, cfg.sixdgs_steps)
    changes = {k: v for k, v in dataclasses.asdict(cfg.schedule).items() if v is not None}

    def schedule(submap: str) -> Schedule:
        """The profile's schedule at the submap's image size, then the changes asked for."""
        factor = profile.train_downscale(image_long_side(entries[submap].path))
        return dataclasses.replace(profile.schedule.downscaled(factor), **changes)

    steps_per_save = max(1, -(-profile.schedule.steps // cfg.checkpoints))
    runs = Path(cfg.out).resolve()
    schedules = {s: schedule(s) for s in submaps}
    return [
        Job(
            submap=s,
            method=m,
            data=entries[s].path.resolve(),
            runs=runs,
            schedule=schedules[s],
            steps_per_save=steps_per_save,
            seed=cfg.seed,
            sixdgs=profile.sixdgs if cfg.sixdgs else None,
            sixdgs_train=profile.sixdgs_train,
        )
        for s in submaps
        for m in cfg.methods
    ]


def settings(cfg: TrainMapStage, jobs: list[Job], device: str) -> dict:
    """What the index records of the call (besides the runs)."""
    return {
        "map": str(Path(cfg.map).resolve()),
        "methods": list(cfg.methods),
        "submaps": sorted({j.submap for j in jobs}),
        "profile": cfg.profile,
        "schedule": dataclasses.asdict(jobs[0].schedule) if jobs else None,
        "steps_per_save": jobs[0].steps_per_save if jobs else None,
        "sixdgs": jobs[0].sixdgs.to_dict() if jobs and jobs[0].sixdgs else None,
        "seed": cfg.seed,
        "scheduler": cfg.scheduler,
        "device": device,
    }


def train_map(
    cfg: TrainMapStage, watch: Callable[[Board], None] = lambda board: None, stop: threading.Event | None = None
) -> dict:
    """Train every job of `cfg` not finished yet; returns the index written to `cfg.out/index.json`.
    `watch(board)` is called about four times a second while runs are going (a live table); setting
    `stop` (or Ctrl-C in this thread) ends the attempts under way, which are recorded as
    interrupted."""
    jobs = plan(cfg)
    device = cfg.torch_device()
    board = Board(RunIndex(Path(cfg.out).resolve(), settings(cfg, jobs, device), jobs), jobs)
    todo = []
    for job in jobs:
        if done(job):
            final = progress(job) or {}
            board.skipped(job, {"gaussians": final.get("gaussians"), "peak_memory_mb": final.get("peak_memory_mb")})
        else:
            todo.append(job)
    board.index.write()
    if todo:
        scheduler = SCHEDULERS[cfg.scheduler](cfg, device)
        scheduler.setup()
        stop, finished = stop or threading.Event(), threading.Event()

        def run() -> None:
            try:
                scheduler.run(todo, board, stop)
            finally:
                finished.set()

        threading.Thread(target=run, daemon=True).start()
        # Waiting on an Event, not Thread.join: a Ctrl-C during Python 3.11's join(timeout) marks
        # the thread as ended while it still runs, and the next join returns at once.
        try:
            while not finished.wait(timeout=0.25):
                watch(board)
        except KeyboardInterrupt:
            stop.set()
            finished.wait()
            raise
    return read_index(Path(cfg.out))
