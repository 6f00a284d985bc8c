"""The runs of a `reloc-train` call: one `Job` per (submap, method), the files that say how far each
got, and the index that records them (`RUNS/index.json`).

A job's run folder is `RUNS/<submap>/<method>/<tag>/`, nerfstudio's layout (`output_dir /
experiment_name / method_name / timestamp`) with a tag in place of the timestamp that names the
schedule (`300steps-1a2b3c4d`: steps and a hash of the schedule, checkpoint spacing and seed), so
that a rerun with the same settings finds the same folder and resumes or skips it, and other
settings get a folder of their own.

Whether a job is done is read from its files, never from the index (an index lost or written by an
interrupted call cannot make a run look finished): its last checkpoint is the schedule's final step,
and its 6DGS module (when asked for) has its summary beside it with the module's step count.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from reloc.pose.sixdgs import SixDGSConfig
from reloc.pose.sixdgs_train import TrainConfig, sixdgs_path
from reloc.presets import Schedule

INDEX = "index.json"
INDEX_FORMAT = "reloc-train/1"
PROGRESS = "progress.json"
"""Written by regsplatfacto's trainer into the run folder (`regsplatfacto.upstream.ResumingTrainer`)."""

Status = Literal["pending", "running", "done", "failed", "interrupted"]


@dataclass(frozen=True)
class Job:
    """One method trained on one submap, then (unless `sixdgs` is None) its 6DGS module."""

    submap: str
    """The submap's name in map.json."""
    method: str
    """An ns-train method."""
    data: Path
    """The submap folder (absolute)."""
    runs: Path
    """The RUNS folder (absolute)."""
    schedule: Schedule
    steps_per_save: int
    """Steps between nerfstudio checkpoints (only the latest is kept): what an interruption costs."""
    seed: int = 42
    """ns-train's `--machine.seed`."""
    sixdgs: SixDGSConfig | None = None
    sixdgs_train: TrainConfig = field(default_factory=TrainConfig)

    @property
    def key(self) -> str:
        return f"{self.submap}/{self.method}"

    @property
    def tag(self) -> str:
        """The run folder's name: steps and a hash of what else determines the Gaussians."""
        settings = {"schedule": dataclasses.asdict(self.schedule), "save": self.steps_per_save, "seed": self.seed}
        digest = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:8]
        return f"{self.schedule.steps}steps-{digest}"

    @property
    def run_dir(self) -> Path:
        return self.runs / self.submap / self.method / self.tag

    @property
    def config(self) -> Path:
        """The run's config.yml (what `reloc-eval`, `reloc-6dgs` and `ns-viewer` read)."""
        return self.run_dir / "config.yml"

    @property
    def sixdgs_module(self) -> Path | None:
        return None if self.sixdgs is None else sixdgs_path(self.config, self.sixdgs.backbone)

    @property
    def log(self) -> Path:
        """The run's log on the driver (every attempt's output, appended)."""
        return self.runs / "logs" / f"{self.submap}__{self.method}.log"


INCOMPLETE_DIR = "incomplete_checkpoints"
"""Where `set_aside_incomplete` moves checkpoints cut short, inside the run's folder."""


def _checkpoints(run_dir: Path) -> dict[int, Path]:
    """Step → file of every nerfstudio checkpoint in `run_dir`."""
    return {int(p.stem.split("-")[1]): p for p in (run_dir / "nerfstudio_models").glob("step-*.ckpt")}


def checkpoint_complete(path: Path) -> bool:
    """torch can read every tensor of the checkpoint at `path` (a zip archive, torch.save's). A save
    cut short leaves either no central directory at the file's end (the process killed while
    writing) or, when Python interrupted torch.save between two records (a Ctrl-C), a closed
    archive without the later tensors: torch's writer finishes the archive on the way out. The
    tensors are memory-mapped, not read; the file is one this package's trainer wrote (it holds
    numpy random states, which torch's weights-only loader refuses)."""
    if not zipfile.is_zipfile(path):
        return False
    try:
        torch.load(path, map_location="cpu", mmap=True, weights_only=False)
    except RuntimeError:  # "failed locating file data/N": a record the pickle names is missing
        return False
    except FileNotFoundError:  # replaced meanwhile by a later one (nerfstudio keeps the latest)
        return False
    return True


def checkpoint_step(run_dir: Path) -> int | None:
    """Step of the latest complete nerfstudio checkpoint in `run_dir` (`checkpoint_complete`),
    None without one."""
    steps = [step for step, path in _checkpoints(run_dir).items() if checkpoint_complete(path)]
    return max(steps) if steps else None


def set_aside_incomplete(run_dir: Path) -> list[Path]:
    """Move the checkpoints cut short (`checkpoint_step`) out of nerfstudio's folder into
    `run_dir / INCOMPLETE_DIR`, so that resuming loads the latest complete one (nerfstudio takes
    the highest step it finds); returns where they went."""
    moved = []
    for path in _checkpoints(run_dir).values():
        if not checkpoint_complete(path):
            (run_dir / INCOMPLETE_DIR).mkdir(exist_ok=True)
            moved.append(path.rename(run_dir / INCOMPLETE_DIR / path.name))
    return moved


def trained(job: Job) -> bool:
    """The run's checkpoint is at the schedule's last step (nerfstudio numbers steps from 0)."""
    return checkpoint_step(job.run_dir) == job.schedule.steps - 1


def sixdgs_done(job: Job) -> bool:
    """The 6DGS module is finished: its summary (written by `train_sixdgs` at the end) records the
    requested settings. True when no module is asked for."""
    if job.sixdgs is None:
        return True
    summary = job.sixdgs_module.with_suffix(".json")
    if not summary.is_file():
        return False
    saved = json.loads(summary.read_text())
    return saved["config"] == _plain(job.sixdgs.to_dict()) and saved["train"] == _plain(job.sixdgs_train.to_dict())


def done(job: Job) -> bool:
    return trained(job) and sixdgs_done(job)


def progress(job: Job) -> dict | None:
    """The trainer's latest progress record of the run (`PROGRESS`), None before its first."""
    path = job.run_dir / PROGRESS
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):  # not yet written; or replaced while read
        return None


def _plain(value: Any) -> Any:
    """`value` as JSON reads it back (tuples become lists)."""
    return json.loads(json.dumps(value))


@dataclass
class RunRecord:
    """One job's entry in the index. Paths are relative to RUNS, so the folder can move."""

    submap: str
    method: str
    status: Status = "pending"
    config: str | None = None
    """config.yml of the run (when trained)."""
    sixdgs: str | None = None
    """The 6DGS module (when trained)."""
    steps: int = 0
    gaussians: int | None = None
    attempts: int = 0
    """Attempts started by this call (0: skipped, already done)."""
    resumed_from_step: list[int] = field(default_factory=list)
    """The checkpoint step each resumed attempt started from."""
    timings: dict[str, float] = field(default_factory=dict)
    """train_s and sixdgs_s (this call's attempts), ms_per_iter (the trainer's, last attempt)."""
    peak_memory_mb: float | None = None
    node: str | None = None
    device: str | None = None
    """Where the last attempt ran: `cpu` or `cuda:<index on that node>`."""
    log: str | None = None
    error: str | None = None
    """The failure and the tail of the run's log."""


class RunIndex:
    """`RUNS/index.json`: the latest call's settings and one `RunRecord` per job, rewritten
    atomically; the records of runs that earlier calls made and this one does not touch are kept."""

    def __init__(self, runs: Path, settings: dict, jobs: list[Job]):
        self.path = runs / INDEX
        self.runs = runs
        self.settings = settings
        self.records = {j.key: RunRecord(j.submap, j.method, steps=j.schedule.steps) for j in jobs}
        self.previous: dict[str, RunRecord] = {}
        """The records of an earlier call (what a skipped run keeps: its timings, where it ran)."""
        if self.path.is_file():
            self.previous = {key: RunRecord(**r) for key, r in read_index(runs)["runs"].items()}
            for key, record in self.previous.items():
                self.records.setdefault(key, record)

    def update(self, key: str, **changes) -> RunRecord:
        record = self.records[key]
        for name, value in changes.items():
            setattr(record, name, value)
        return record

    def write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        data = {
            "format": INDEX_FORMAT,
            **self.settings,
            "runs": {k: dataclasses.asdict(r) for k, r in self.records.items()},
        }
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1) + "\n")
        os.replace(tmp, self.path)


def read_index(runs: Path) -> dict:
    """The index of RUNS, checked; raises naming the file."""
    path = runs / INDEX
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err}); rerun reloc-train to rewrite it") from None
    if data.get("format") != INDEX_FORMAT:
        raise ValueError(f"{path}: format {data.get('format')!r}, expected {INDEX_FORMAT!r} (written by reloc-train)")
    return data


def finished_runs(runs: Path) -> dict[tuple[str, str], Path]:
    """`{(submap, method): config.yml}` of the runs the index of RUNS records as done."""
    data = read_index(runs)
    found = {}
    for key, record in data["runs"].items():
        if record["status"] == "done":
            config = runs / record["config"]
            if not config.is_file():
                raise FileNotFoundError(f"{runs / INDEX}: run {key} is done but {config} is missing")
            found[(record["submap"], record["method"])] = config
    return found
