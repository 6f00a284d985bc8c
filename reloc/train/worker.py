"""One attempt at one job, wherever a scheduler placed it: `ns-train` (resuming from the run's latest
checkpoint when there is one), then the 6DGS module, in one child process (`reloc.train.job`) with
the placement's threads and GPU, its output appended to the run's log, the trainer's progress file
forwarded as events. The same function runs under every scheduler (`reloc.train.schedulers`).

The child runs in a session of their own (a terminal's Ctrl-C reaches the scheduler, which stops
them itself) and die with the thread that started them (Linux `PR_SET_PDEATHSIG`), so no training
outlives a killed scheduler or Ray worker.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from reloc.pipeline import TrainStage, ns_train_argv
from reloc.train.runs import Job, checkpoint_step, progress, set_aside_incomplete, sixdgs_done, trained

POLL_S = 0.5
"""How often a running attempt reads its trainer's progress file."""
STOP_GRACE_S = 15.0
"""How long a child stopped with SIGINT gets before SIGKILL."""
LOG_TAIL = 4000
"""Characters of the log that a failure carries."""


@dataclass(frozen=True)
class Placement:
    """Where an attempt runs, as its scheduler decided."""

    device: Literal["cpu", "cuda"]
    threads: int
    """OpenMP/MKL threads of the child processes."""
    gpu: str | None = None
    """CUDA_VISIBLE_DEVICES for the children; None keeps the environment's (Ray sets it per task)."""

    def env(self) -> dict[str, str]:
        env = dict(os.environ, OMP_NUM_THREADS=str(self.threads), MKL_NUM_THREADS=str(self.threads))
        if self.gpu is not None:
            env["CUDA_VISIBLE_DEVICES"] = self.gpu
        return env

    def describe(self) -> str:
        return "cpu" if self.device == "cpu" else f"cuda:{self.gpu or os.environ.get('CUDA_VISIBLE_DEVICES', '0')}"


class AttemptFailed(RuntimeError):
    """A child process failed; the message ends with the tail of the run's log."""


class Interrupted(RuntimeError):
    """The attempt was stopped (Ctrl-C, a cancelled task)."""


Event = Callable[[str, dict], None]
"""`on_event(kind, data)`: "progress" (the trainer's record) and "stage" (`{"stage": "train" |
"sixdgs"}`), from the attempt's thread."""


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when the thread that started it exits (Linux only)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def log_tail(log: Path, chars: int = LOG_TAIL) -> str:
    text = log.read_text(errors="replace") if log.is_file() else ""
    return text[-chars:]


def _run_child(
    argv: list[str], place: Placement, log: Path, stop: threading.Event, poll: Callable[[], None] = lambda: None
) -> int:
    """Run `argv` to its end (or until `stop`), appending its output to `log`; returns its exit code
    (negative: the signal that killed it). `poll()` runs every `POLL_S` while it runs."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as out:
        out.write(f"\n$ {' '.join(argv)}\n")
        out.flush()
        child = subprocess.Popen(
            argv,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=place.env(),
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        try:
            while child.poll() is None:
                if stop.is_set():
                    _stop(child)
                    raise Interrupted("stopped before its end; the next call resumes it from its latest checkpoint")
                poll()
                time.sleep(POLL_S)
        finally:
            if child.poll() is None:
                _stop(child)
        poll()
        return child.returncode


def _stop(child: subprocess.Popen) -> None:
    """SIGINT to the child's session (nerfstudio stops between steps), SIGKILL after the grace."""
    for sig, wait in ((signal.SIGINT, STOP_GRACE_S), (signal.SIGKILL, None)):
        try:
            os.killpg(child.pid, sig)
        except ProcessLookupError:
            return
        try:
            child.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def attempt_spec(job: Job, place: Placement) -> dict:
    """The `reloc.train.job` spec of the job's unfinished steps: `ns-train` (resuming its latest
    checkpoint) unless trained, the 6DGS module unless done."""
    ns_train = None
    if not trained(job):
        set_aside_incomplete(job.run_dir)  # a save cut short would stop every resume
        step = checkpoint_step(job.run_dir)
        stage = TrainStage(
            job.method,
            job.data,
            job.runs,
            job.schedule,
            place.device,
            timestamp=job.tag,
            steps_per_save=job.steps_per_save,
            seed=job.seed,
            load_dir=None if step is None else job.run_dir / "nerfstudio_models",
        )
        ns_train = ns_train_argv(stage)
    sixdgs = None
    if not sixdgs_done(job):
        sixdgs = {"model": job.sixdgs.to_dict(), "train": job.sixdgs_train.to_dict(), "device": place.device}
    spec = {
        "ns_train": ns_train,
        "data": str(job.data),
        "run": str(job.config),
        "sixdgs": sixdgs,
        "final_step": job.schedule.steps - 1,
    }
    return json.loads(json.dumps(spec))


def run_attempt(
    job: Job,
    place: Placement,
    log: Path,
    on_event: Event = lambda kind, data: None,
    stop: threading.Event | None = None,
) -> dict:
    """Train the job's run to its last step (resuming its latest checkpoint), then its 6DGS module,
    in one child process (`reloc.train.job`); skips what is done. Returns `{"resumed_from_step",
    "train_s", "sixdgs_s", "gaussians", "ms_per_iter", "peak_memory_mb"}`; raises `AttemptFailed`
    (naming the step that failed, with the log's tail) or `Interrupted`."""
    stop = stop or threading.Event()
    spec = attempt_spec(job, place)
    resumed = checkpoint_step(job.run_dir) if spec["ns_train"] is not None else None
    stage = "train" if spec["ns_train"] is not None else "sixdgs"
    on_event("stage", {"stage": stage, "resumed_from_step": resumed})
    job.run_dir.mkdir(parents=True, exist_ok=True)
    spec_file = job.run_dir / "reloc-train-attempt.json"
    spec_file.write_text(json.dumps(spec, indent=1))
    state = {"stage": stage, "progress_time": None, "trained_at": None if stage == "train" else time.time()}

    def poll() -> None:
        record = progress(job)
        if record is not None and record["time"] != state["progress_time"]:
            state["progress_time"] = record["time"]
            on_event("progress", record)
        if state["stage"] == "train" and trained(job) and spec["sixdgs"] is not None:
            state["stage"], state["trained_at"] = "sixdgs", time.time()
            on_event("stage", {"stage": "sixdgs"})

    start = time.time()
    rc = _run_child([sys.executable, "-m", "reloc.train.job", str(spec_file)], place, log, stop, poll)
    end = time.time()
    if rc != 0 or not (trained(job) and sixdgs_done(job)):
        why = f"killed by signal {-rc}" if rc < 0 else f"exit {rc}"
        what = "ns-train" if not trained(job) else "6DGS"
        raise AttemptFailed(
            f"{what} {job.key}: {why}, checkpoint at step {checkpoint_step(job.run_dir)}\n{log_tail(log)}"
        )
    final = progress(job) or {}
    trained_at = state["trained_at"] or final.get("time", end)
    return {
        "resumed_from_step": resumed,
        "train_s": round(trained_at - start, 1) if spec["ns_train"] is not None else 0.0,
        "sixdgs_s": round(end - trained_at, 1) if spec["sixdgs"] is not None else 0.0,
        "gaussians": final.get("gaussians"),
        "ms_per_iter": final.get("ms_per_iter_mean"),
        "peak_memory_mb": final.get("peak_memory_mb"),
    }


def node_name() -> str:
    return socket.gethostname()


def prepare_node(device: str) -> float:
    """Make gsplat's CUDA extension ready on this node, once, before any run starts here: gsplat
    1.4.0 JIT-compiles it on first use (minutes) and a build from scratch first deletes its build
    folder, so runs that start together would wreck each other's builds. Returns the seconds it
    took (0 on a CPU: nothing to build)."""
    if device != "cuda":
        return 0.0
    start = time.perf_counter()
    check = "from gsplat.cuda._backend import _C\nassert _C is not None, 'gsplat has no CUDA extension (nvcc missing?)'"
    proc = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True)
    if proc.returncode != 0:
        raise AttemptFailed(f"gsplat's CUDA extension did not build on {node_name()}:\n{proc.stderr[-LOG_TAIL:]}")
    return round(time.perf_counter() - start, 1)
