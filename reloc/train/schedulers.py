"""Where `reloc-train`'s jobs run: a registry of schedulers behind one protocol.

- `local` (`LocalScheduler`): slots on this machine, one job at a time per slot, each job's work in
  child processes (`reloc.train.worker`): `jobs_per_gpu` slots per visible GPU (a second run on a
  GPU starts only when the GPU has the memory the runs so far peaked at), or `jobs` slots on a CPU,
  the cores shared between them. Failed attempts are retried here.
- `ray` (`RayScheduler`): one Ray task per job (`num_gpus = 1 / jobs_per_gpu`) on the cluster at
  `ray_address`, or on a local one started for the call; retries are Ray's task retries; progress
  comes back through an actor and each attempt's log with its result. The RUNS folder must be on
  storage every node sees. Ray is an optional extra (`pip install .[ray]`).

Either way the driver (`Board`) owns the index: it records each event of each attempt, rewrites
`RUNS/index.json` when a run starts, ends or fails, and keeps the rows of the live table.
"""

from __future__ import annotations

import os
import queue
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from reloc.train.runs import Job, RunIndex
from reloc.train.worker import AttemptFailed, Interrupted, Placement, log_tail, node_name, prepare_node, run_attempt


@dataclass
class SchedulerConfig:
    """How many runs at once, and where (`reloc-train`'s options; its stage extends this)."""

    jobs: int = 1
    """Runs at once on a CPU (the cores are shared between them)."""
    jobs_per_gpu: int = 1
    """Runs packed on each GPU (local: a further one starts only when the GPU's free memory allows)."""
    threads: int | None = None
    """Threads per run (default: the cores shared between the runs at once)."""
    retries: int = 1
    """Further attempts of a failed run, each resuming from its latest checkpoint."""
    gpu_memory_mb: float = 8000.0
    """Free GPU memory a packed run needs before any run has reported its peak (local scheduler)."""
    ray_address: str | None = None
    """--scheduler ray: auto (the running cluster), HOST:PORT, or none (a local cluster for the call)."""


class Board:
    """The driver's view of the jobs: index records, live rows, and when to rewrite the index."""

    def __init__(self, index: RunIndex, jobs: list[Job]):
        self.index, self.jobs = index, {j.key: j for j in jobs}
        self.lock = threading.Lock()
        self.live: dict[str, dict] = {j.key: {"status": "pending"} for j in jobs}
        self.peak_memory_mb = 0.0

    def skipped(self, job: Job, record: dict) -> None:
        """A finished run: its record keeps what an earlier call measured of it (same run folder)."""
        with self.lock:
            earlier = self.index.previous.get(job.key)
            if earlier is not None and earlier.config == self._paths(job)["config"]:
                kept = ("timings", "peak_memory_mb", "node", "device", "resumed_from_step")
                self.index.update(job.key, **{k: getattr(earlier, k) for k in kept})
            self.index.update(job.key, status="done", **self._paths(job), **record)
            self.live[job.key] = {"status": "done", "gaussians": record.get("gaussians")}
            self.index.write()

    def started(self, job: Job, node: str, device: str) -> None:
        with self.lock:
            r = self.index.records[job.key]
            self.index.update(
                job.key,
                status="running",
                attempts=r.attempts + 1,
                node=node,
                device=device,
                error=None,
                log=self._paths(job)["log"],
            )
            self.live[job.key] = {"status": "running", "node": f"{node} {device}", "attempt": r.attempts}
            self.index.write()

    def event(self, job: Job, kind: str, data: dict) -> None:
        with self.lock:
            row = self.live[job.key]
            if kind == "stage":
                row["stage"] = data["stage"]
                step = data.get("resumed_from_step")
                if step is not None:
                    self.index.records[job.key].resumed_from_step.append(step)
            elif kind == "progress":
                row.update({k: data.get(k) for k in ("step", "steps", "ms_per_iter", "gaussians")})
                if data.get("peak_memory_mb"):
                    row["peak_memory_mb"] = data["peak_memory_mb"]
                    self.peak_memory_mb = max(self.peak_memory_mb, data["peak_memory_mb"])

    def finished(self, job: Job, result: dict) -> None:
        with self.lock:
            r = self.index.records[job.key]
            timings = {
                "train_s": round(r.timings.get("train_s", 0.0) + result["train_s"], 1),
                "sixdgs_s": round(r.timings.get("sixdgs_s", 0.0) + result["sixdgs_s"], 1),
                "ms_per_iter": result["ms_per_iter"],
            }
            self.index.update(
                job.key,
                status="done",
                gaussians=result["gaussians"],
                peak_memory_mb=result["peak_memory_mb"],
                timings=timings,
                **self._paths(job),
            )
            self.live[job.key].update(status="done", gaussians=result["gaussians"], stage=None)
            self.index.write()

    def failed(self, job: Job, error: str, final: bool, interrupted: bool = False) -> None:
        """An attempt failed; `final`: no retry follows."""
        with self.lock:
            status = "interrupted" if interrupted else ("failed" if final else "running")
            self.index.update(job.key, status=status, error=error)
            self.live[job.key].update(status=status if final or interrupted else "retrying")
            self.index.write()

    def _paths(self, job: Job) -> dict:
        rel = lambda p: None if p is None else str(p.relative_to(job.runs))
        return {"config": rel(job.config), "sixdgs": rel(job.sixdgs_module), "log": rel(job.log)}


class Scheduler(Protocol):
    """`setup()` in the driver's main thread (connections, builds), then `run` in a thread of its
    own: every job to its end, or until `stop` is set, reporting to `board`."""

    def setup(self) -> None: ...

    def run(self, jobs: list[Job], board: Board, stop: threading.Event) -> None: ...


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def visible_gpus() -> list[str]:
    """The GPUs this process may use, as CUDA_VISIBLE_DEVICES names them."""
    import torch

    count = torch.cuda.device_count()
    names = [n for n in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if n.strip()]
    return names[:count] if names else [str(i) for i in range(count)]


def free_gpu_memory_mb(gpu: str) -> float | None:
    """Free memory of GPU `gpu` (nvidia-smi's index or UUID), None when nvidia-smi cannot tell."""
    smi = shutil.which("nvidia-smi")
    if smi is None:
        return None
    proc = subprocess.run(
        [smi, f"--id={gpu}", "--query-gpu=memory.free", "--format=csv,noheader,nounits"], capture_output=True, text=True
    )
    try:
        return float(proc.stdout.strip().splitlines()[0])
    except (ValueError, IndexError):
        return None


class LocalScheduler:
    """Slots on this machine (see the module's docstring)."""

    def __init__(
        self, cfg: SchedulerConfig, device: str, free_memory_mb: Callable[[str], float | None] = free_gpu_memory_mb
    ):
        self.cfg, self.device, self.free_memory_mb = cfg, device, free_memory_mb

    def slots(self) -> list[Placement]:
        cfg = self.cfg
        if self.device == "cuda":
            gpus = visible_gpus()
            if not gpus:
                raise RuntimeError("--device cuda: no GPU is visible to this process")
            n = len(gpus) * cfg.jobs_per_gpu
            threads = cfg.threads or max(1, cpu_count() // n)
            return [Placement("cuda", threads, g) for _ in range(cfg.jobs_per_gpu) for g in gpus]
        threads = cfg.threads or max(1, cpu_count() // cfg.jobs)
        return [Placement("cpu", threads) for _ in range(cfg.jobs)]

    def setup(self) -> None:
        prepare_node(self.device)

    def run(self, jobs: list[Job], board: Board, stop: threading.Event) -> None:
        todo: queue.Queue[Job] = queue.Queue()
        for job in jobs:
            todo.put(job)
        busy: dict[str, int] = {}  # GPU -> runs on it now
        busy_lock = threading.Condition()

        def claim(place: Placement) -> None:
            """Wait until the slot's GPU has room for one more run."""
            if place.gpu is None:
                return
            with busy_lock:
                while busy.get(place.gpu, 0) > 0 and not stop.is_set():
                    need = max(board.peak_memory_mb * 1.25, self.cfg.gpu_memory_mb)
                    free = self.free_memory_mb(place.gpu)
                    if free is None or free >= need:
                        break
                    busy_lock.wait(timeout=2.0)
                busy[place.gpu] = busy.get(place.gpu, 0) + 1

        def release(place: Placement) -> None:
            if place.gpu is not None:
                with busy_lock:
                    busy[place.gpu] -= 1
                    busy_lock.notify_all()

        def slot(place: Placement) -> None:
            while not stop.is_set():
                try:
                    job = todo.get_nowait()
                except queue.Empty:
                    return
                claim(place)
                try:
                    self._attempts(job, place, board, stop)
                finally:
                    release(place)

        threads = [threading.Thread(target=slot, args=(p,), daemon=True) for p in self.slots()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def _attempts(self, job: Job, place: Placement, board: Board, stop: threading.Event) -> None:
        for attempt in range(self.cfg.retries + 1):
            board.started(job, node_name(), place.describe())
            try:
                result = run_attempt(job, place, job.log, lambda k, d: board.event(job, k, d), stop)
            except Interrupted as err:
                board.failed(job, str(err), final=True, interrupted=True)
                return
            except AttemptFailed as err:
                board.failed(job, str(err), final=attempt == self.cfg.retries)
                continue
            board.finished(job, result)
            return


# --- Ray -----------------------------------------------------------------------------------------------


def _ray_attempt(job: Job, device: str, threads: int, board_actor) -> dict:
    """One Ray task: an attempt of `job` on whatever node and GPU Ray gave it. Its log goes to a
    node-local file and comes back to the driver with the result (or in the failure's message)."""
    import ray

    gpus = ray.get_gpu_ids()
    place = Placement(device, threads, ",".join(str(g) for g in gpus) if gpus else None)
    ray.get(board_actor.put.remote(job.key, "started", {"node": node_name(), "device": place.describe()}))
    log = Path(tempfile.mkdtemp(prefix="reloc-train-")) / "attempt.log"
    try:
        result = run_attempt(job, place, log, lambda k, d: board_actor.put.remote(job.key, k, d))
    except AttemptFailed as err:
        board_actor.put.remote(job.key, "log", {"text": log_tail(log, chars=1 << 20)})
        raise AttemptFailed(str(err)) from None
    finally:
        text = log.read_text(errors="replace") if log.is_file() else ""
        shutil.rmtree(log.parent, ignore_errors=True)
    return {**result, "log": text}


class _RayBoard:
    """A Ray actor: the tasks' events, queued for the driver to drain."""

    def __init__(self):
        self.events: list[tuple[str, str, dict]] = []

    def put(self, key: str, kind: str, data: dict) -> None:
        self.events.append((key, kind, data))

    def drain(self) -> list[tuple[str, str, dict]]:
        events, self.events = self.events, []
        return events


class RayScheduler:
    """One Ray task per job (see the module's docstring)."""

    def __init__(self, cfg: SchedulerConfig, device: str):
        self.cfg, self.device = cfg, device

    def setup(self) -> None:
        """Connect to the cluster (or start a local one; an initialised Ray is used as it is) and
        run `prepare_node` once on every alive node."""
        try:
            import ray
        except ImportError:
            raise RuntimeError("--scheduler ray needs Ray: pip install '.[ray]'") from None
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        if not ray.is_initialized():
            if self.cfg.ray_address:
                ray.init(address=self.cfg.ray_address, log_to_driver=False)
            else:
                ray.init(num_cpus=cpu_count(), include_dashboard=False, log_to_driver=False)
        prepare = ray.remote(prepare_node)
        nodes = [n["NodeID"] for n in ray.nodes() if n["Alive"]]
        on = lambda node: NodeAffinitySchedulingStrategy(node, soft=False)
        ray.get([prepare.options(num_cpus=0, scheduling_strategy=on(n)).remote(self.device) for n in nodes])

    def run(self, jobs: list[Job], board: Board, stop: threading.Event) -> None:
        import ray

        cfg = self.cfg
        nodes = sum(n["Alive"] for n in ray.nodes())
        cpus = int(ray.cluster_resources().get("CPU", 1))
        per_node = cfg.jobs_per_gpu if self.device == "cuda" else cfg.jobs
        threads = cfg.threads or max(1, cpus // max(1, per_node * nodes))
        options = {
            "num_cpus": threads,
            "num_gpus": 1 / cfg.jobs_per_gpu if self.device == "cuda" else 0,
            "max_retries": cfg.retries,
            "retry_exceptions": [AttemptFailed],
        }
        task = ray.remote(_ray_attempt).options(**options)
        actor = ray.remote(_RayBoard).options(num_cpus=0).remote()
        pending = {task.remote(job, self.device, threads, actor): job for job in jobs}
        logs: dict[str, str] = {}
        while pending and not stop.is_set():
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            self._drain(ray, actor, board, logs)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as err:  # the task's last attempt: its error, or Ray's (a lost worker)
                    self._drain(ray, actor, board, logs)
                    self._write_log(job, logs.pop(job.key, ""))
                    board.failed(job, _task_error(err), final=True)
                    continue
                self._write_log(job, logs.pop(job.key, "") + result.pop("log"))
                board.finished(job, result)
        for ref, job in pending.items():  # stopped: the workers die, and their children with them
            ray.cancel(ref, force=True)
            board.failed(job, "interrupted", final=True, interrupted=True)
        ray.kill(actor)

    def _drain(self, ray, actor, board: Board, logs: dict[str, str]) -> None:
        for key, kind, data in ray.get(actor.drain.remote()):
            job = board.jobs[key]
            if kind == "started":
                board.started(job, data["node"], data["device"])
            elif kind == "log":
                logs[key] = logs.get(key, "") + data["text"]
            else:
                board.event(job, kind, data)

    @staticmethod
    def _write_log(job: Job, text: str) -> None:
        job.log.parent.mkdir(parents=True, exist_ok=True)
        with job.log.open("a") as f:
            f.write(text)


def _task_error(err: Exception) -> str:
    """The failure a Ray task's error carries: our message when the task raised it."""
    cause = getattr(err, "cause", None)
    return str(cause) if isinstance(cause, AttemptFailed) else f"{type(err).__name__}: {err}"


SCHEDULERS: dict[str, Callable[[SchedulerConfig, str], Scheduler]] = {"local": LocalScheduler, "ray": RayScheduler}
"""`--scheduler` name → scheduler."""
