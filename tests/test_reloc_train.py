"""`reloc-train` on the tiny world: 3 submaps x 2 methods x 40 steps, each with its 6DGS module,
through the local scheduler and through Ray (one local cluster, `ray.init(num_cpus=2, num_gpus=0)`).

Truth: the same seed gives bit-identical Gaussians whichever scheduler trained them; in each
scheduler one run's `ns-train` is killed (SIGKILL) after its first checkpoint, is retried, resumes
from that checkpoint and still ends bit-identical to the other scheduler's uninterrupted run; a
submap whose keyframe image is missing fails every attempt, is reported with its log's tail, and
the other runs finish; a rerun starts nothing; `reloc-eval` takes only the runs the index records
as done; SIGINT to the command stops the run under way, recorded as interrupted, and leaves the
finished runs as they were."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path
from types import SimpleNamespace

import psutil
import pytest
import torch
from nerfstudio.engine.trainer import Trainer

from regsplatfacto.upstream import ResumingTrainer
from reloc.eval.localize import find_runs
from reloc.train.map import ScheduleChanges, TrainMapStage, plan, train_map
from reloc.train.runs import INCOMPLETE_DIR, checkpoint_complete, checkpoint_step, progress, set_aside_incomplete

METHODS = ["regsplatfacto-lidar", "regsplatfacto-chamfer-lidar"]
"""LiDAR-seeded, so that 40 steps leave Gaussians opaque enough for 6DGS rays; neither needs MVS priors."""
GOOD = ["submap_000", "submap_001", "submap_002"]
STEPS = 40


@pytest.fixture(scope="module")
def world(tiny_world, tmp_path_factory) -> Path:
    """The tiny world plus `submap_bad`: submap_000 with one keyframe image deleted."""
    root = tmp_path_factory.mktemp("train_world") / "world"
    shutil.copytree(tiny_world, root)
    bad = root / "submap_bad"
    shutil.copytree(root / "submap_000", bad)
    frame = json.loads((bad / "transforms.json").read_text())["frames"][0]["file_path"]
    (bad / frame).unlink()
    meta = json.loads((root / "map.json").read_text())
    meta["submaps"].append({**meta["submaps"][0], "name": "submap_bad", "path": "submap_bad"})
    (root / "map.json").write_text(json.dumps(meta))
    return root


def stage(world: Path, out: Path, submaps: list[str], scheduler: str = "local") -> TrainMapStage:
    return TrainMapStage(
        map=world,
        methods=METHODS,
        out=out,
        submaps=submaps,
        steps=STEPS,
        schedule=ScheduleChanges(warmup_length=10, refine_every=10, sh_degree_interval=10),
        sixdgs_steps=3,
        checkpoints=4,
        scheduler=scheduler,
        device="cpu",
        jobs=2,
        threads=1,
        retries=1,
    )


def kill_after_checkpoint(cfg: TrainMapStage, key: str, stop: threading.Event) -> dict:
    """In a thread: SIGKILL the attempt of run `key` (its `reloc.train.job` process, found by its
    spec file, so that neither the trainer's once-a-second progress record nor the scheduler's
    process tree matters) once it has saved a complete checkpoint before its last. The process is
    stopped (SIGSTOP) before the checkpoint is read, so that the step recorded is the one the retry
    must resume from. Returns what it killed: `{"pid", "checkpoint"}`."""
    (job,) = [j for j in plan(cfg) if j.key == key]
    spec = str(job.run_dir / "reloc-train-attempt.json")
    killed: dict = {}

    def attempt() -> psutil.Process | None:
        for proc in psutil.process_iter(["cmdline"]):
            if spec in (proc.info["cmdline"] or []):
                return proc
        return None

    def watch() -> None:
        proc = None
        while not stop.is_set():
            proc = proc or attempt()
            saved = checkpoint_step(job.run_dir)
            if proc is not None and saved is not None and saved < STEPS - 1:
                try:
                    proc.suspend()
                    saved = checkpoint_step(job.run_dir)  # the process is frozen: this is final
                    if saved < STEPS - 1:
                        proc.kill()
                        killed.update(pid=proc.pid, checkpoint=saved)
                        return
                    proc.resume()  # saved its last checkpoint meanwhile: too late to kill
                except psutil.NoSuchProcess:
                    pass
                return
            time.sleep(0.01)

    threading.Thread(target=watch, daemon=True).start()
    return killed


def gaussians(runs: Path, key: str) -> dict[str, torch.Tensor]:
    (ckpt,) = (runs / key).glob(f"*/nerfstudio_models/step-{STEPS - 1:09d}.ckpt")
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["pipeline"]
    return {k: v for k, v in state.items() if "gauss_params" in k}


COMPARED = ("status", "config", "sixdgs", "steps", "gaussians")


@pytest.fixture(scope="module")
def local_runs(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "runs"
    cfg = stage(world, out, [*GOOD, "submap_bad"])
    stop = threading.Event()
    killed = kill_after_checkpoint(cfg, "submap_001/regsplatfacto-lidar", stop)
    start = time.perf_counter()
    index = train_map(cfg)
    stop.set()
    return out, index, killed, time.perf_counter() - start


@pytest.fixture(scope="module")
def ray_runs(world, tmp_path_factory):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, num_gpus=0, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path_factory.mktemp("ray") / "runs"
        cfg = stage(world, out, GOOD, scheduler="ray")
        stop = threading.Event()
        killed = kill_after_checkpoint(cfg, "submap_002/regsplatfacto-chamfer-lidar", stop)
        index = train_map(cfg)
        stop.set()
    finally:
        ray.shutdown()
    return out, index, killed


def test_local_scheduler_trains_resumes_and_reports_failures(local_runs, world):
    out, index, killed, _ = local_runs
    runs = index["runs"]
    assert set(runs) == {f"{s}/{m}" for s in [*GOOD, "submap_bad"] for m in METHODS}
    for s in GOOD:
        for m in METHODS:
            r = runs[f"{s}/{m}"]
            assert r["status"] == "done", r["error"]
            assert (out / r["config"]).is_file() and (out / r["sixdgs"]).is_file()
            assert (out / r["sixdgs"]).with_suffix(".json").is_file()
            assert r["gaussians"] > 0 and r["timings"]["train_s"] > 0 and r["timings"]["sixdgs_s"] > 0
    # The killed run: retried once, resumed from the checkpoint it had saved.
    assert killed, "the run to kill finished before it could be killed"
    r = runs["submap_001/regsplatfacto-lidar"]
    assert r["attempts"] == 2 and r["resumed_from_step"] == [killed["checkpoint"]]
    assert all(runs[f"{s}/{m}"]["attempts"] == 1 for s in GOOD for m in METHODS if (s, m) != ("submap_001", METHODS[0]))
    # The broken submap: every attempt failed, each reported with the log's tail naming the problem.
    missing = json.loads((world / "submap_bad" / "transforms.json").read_text())["frames"][0]["file_path"]
    for m in METHODS:
        r = runs[f"submap_bad/{m}"]
        assert r["status"] == "failed" and r["attempts"] == 2 and r["config"] is None
        assert "ns-train submap_bad/" in r["error"] and f"{missing} does not exist" in r["error"]
        assert (out / r["log"]).read_text().count("-m reloc.train.job ") == 2  # both attempts, in one log


def test_rerun_after_completion_starts_nothing(local_runs, world):
    out, first, _, first_s = local_runs
    logs = {p: p.stat().st_mtime_ns for p in (out / "logs").glob("*.log")}
    start = time.perf_counter()
    index = train_map(stage(world, out, GOOD))
    assert time.perf_counter() - start < 0.1 * first_s
    assert index["runs"].keys() == first["runs"].keys()  # the failed runs, not in this call, stay recorded
    for key, r in index["runs"].items():
        if key.startswith("submap_bad/"):
            assert r == first["runs"][key]
        else:
            assert r["status"] == "done" and r["attempts"] == 0
            assert [r[f] for f in COMPARED + ("timings",)] == [first["runs"][key][f] for f in COMPARED + ("timings",)]
    assert {p: p.stat().st_mtime_ns for p in logs} == logs  # no attempt wrote to a log


def test_ray_gives_the_local_schedulers_index_and_gaussians(local_runs, ray_runs):
    local_out, local, _, _ = local_runs
    ray_out, ray_index, killed = ray_runs
    assert killed, "the run to kill finished before it could be killed"
    r = ray_index["runs"]["submap_002/regsplatfacto-chamfer-lidar"]
    assert r["attempts"] == 2 and r["resumed_from_step"] == [killed["checkpoint"]]
    assert ray_index["scheduler"] == "ray" and all(r["status"] == "done" for r in ray_index["runs"].values())
    for key, r in ray_index["runs"].items():
        assert [r[f] for f in COMPARED] == [local["runs"][key][f] for f in COMPARED], key
        log = (ray_out / r["log"]).read_text()  # the tasks' logs, collected on the driver
        assert "$ ns-train " in log and "6DGS module:" in log
        ours, theirs = gaussians(ray_out, key), gaussians(local_out, key)
        assert ours.keys() == theirs.keys()
        for name in ours:  # bit-identical, the resumed runs (one per scheduler) included
            assert torch.equal(ours[name], theirs[name]), (key, name)


def test_reloc_eval_takes_the_runs_the_index_records_as_done(local_runs):
    out, index, _, _ = local_runs
    assert (out / "submap_bad" / METHODS[0]).is_dir()  # a failed run leaves a folder behind
    found = find_runs([out])
    assert set(found) == {(s, m) for s in GOOD for m in METHODS}
    assert all(found[(s, m)] == out / index["runs"][f"{s}/{m}"]["config"] for s, m in found)


def test_ctrl_c_stops_the_runs_under_way_and_keeps_the_finished(local_runs, world):
    """`reloc-train` (the command) on finished runs plus a new one: SIGINT while the new one trains."""
    out, first, _, _ = local_runs
    new = "submap_000/regsplatfacto-photo"
    argv = [str(Path(sys.executable).parent / "reloc-train"), "--map", str(world), "--methods", *METHODS]
    argv += ["regsplatfacto-photo", "--submaps", "submap_000", "--out", str(out), "--steps", str(STEPS)]
    argv += ["--schedule.warmup-length", "10", "--schedule.refine-every", "10", "--schedule.sh-degree-interval", "10"]
    argv += ["--sixdgs-steps", "3", "--checkpoints", "4", "--device", "cpu", "--threads", "1"]
    cfg = stage(world, out, ["submap_000"])
    cfg.methods = [*METHODS, "regsplatfacto-photo"]
    (job,) = [j for j in plan(cfg) if j.key == new]
    assert all(j.tag == job.tag for j in plan(cfg))  # the same settings as the finished runs: they are skipped
    finished = {c: c.stat().st_mtime_ns for c in out.glob("submap_000/*/*/nerfstudio_models/*.ckpt")}
    assert len(finished) == len(METHODS)
    # SIGINT as a terminal's Ctrl-C delivers it (a test worker may run with SIGINT ignored, which a child inherits)
    restore = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=restore)
    deadline = time.monotonic() + 300
    while progress(job) is None and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    pid = progress(job)["pid"]
    proc.send_signal(signal.SIGINT)
    printed = proc.communicate(timeout=120)[0]
    assert proc.returncode == 130 and "stopped; finished runs are kept" in printed
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # the training stopped with it
    runs = json.loads((out / "index.json").read_text())["runs"]
    assert runs[new]["status"] == "interrupted" and "resumes it" in runs[new]["error"]
    for m in METHODS:
        assert runs[f"submap_000/{m}"]["status"] == "done" and runs[f"submap_000/{m}"]["attempts"] == 0
    assert {c: c.stat().st_mtime_ns for c in finished} == finished  # the finished runs untouched


def test_a_checkpoint_cut_short_is_set_aside_and_the_previous_one_resumed(tmp_path):
    models = tmp_path / "nerfstudio_models"
    models.mkdir()
    for step in (499, 999):
        torch.save({"step": step, "pipeline": {"w": torch.arange(4096.0)}}, models / f"step-{step:09d}.ckpt")
    cut = models / "step-000000999.ckpt"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])  # killed while saving
    assert checkpoint_step(tmp_path) == 499
    moved = set_aside_incomplete(tmp_path)
    assert moved == [tmp_path / INCOMPLETE_DIR / cut.name] and moved[0].is_file()
    assert [p.name for p in models.iterdir()] == ["step-000000499.ckpt"]
    assert torch.load(models / "step-000000499.ckpt", weights_only=True)["step"] == 499


@contextlib.contextmanager
def _ctrl_c_before_record(monkeypatch, record: str):
    """torch.save receives a real SIGINT (as a terminal's Ctrl-C delivers it, handled by Python's
    default handler) just before it writes the archive record `record`."""
    opener = torch.serialization._open_zipfile_writer

    class Signalling:  # torch's zip writer, signalled at `record`
        def __init__(self, writer):
            self.writer = writer

        def write_record(self, name, *args):
            if name == record:
                signal.raise_signal(signal.SIGINT)
            return self.writer.write_record(name, *args)

        def __getattr__(self, name):
            return getattr(self.writer, name)

    @contextlib.contextmanager
    def signalling_opener(f):
        with opener(f) as writer:
            yield Signalling(writer)

    monkeypatch.setattr(torch.serialization, "_open_zipfile_writer", signalling_opener)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_ctrl_c_while_saving_leaves_a_whole_checkpoint_and_a_cut_one_is_not_resumed(tmp_path, monkeypatch):
    trainer = object.__new__(ResumingTrainer)  # only what nerfstudio's save_checkpoint reads
    trainer.checkpoint_dir = tmp_path / "nerfstudio_models"
    trainer.pipeline = torch.nn.Linear(64, 64)  # two tensors: records data/0 and data/1
    trainer.optimizers = SimpleNamespace(optimizers={}, schedulers={})
    trainer.grad_scaler = torch.amp.GradScaler("cpu", enabled=False)
    trainer.config = SimpleNamespace(save_only_latest_checkpoint=False)
    Trainer.save_checkpoint(trainer, 499)
    # nerfstudio's own save, interrupted between the two tensors: torch closes the archive on the way
    # out, so the file is a zip, but the second tensor is missing and loading it fails
    with _ctrl_c_before_record(monkeypatch, "data/1"), pytest.raises(KeyboardInterrupt):
        Trainer.save_checkpoint(trainer, 999)
    cut = trainer.checkpoint_dir / "step-000000999.ckpt"
    assert zipfile.is_zipfile(cut) and "data/1" not in str(zipfile.ZipFile(cut).namelist())
    with pytest.raises(RuntimeError, match="data/1"):
        torch.load(cut, weights_only=True)
    assert not checkpoint_complete(cut) and checkpoint_step(tmp_path) == 499
    assert set_aside_incomplete(tmp_path) == [tmp_path / INCOMPLETE_DIR / cut.name]
    # the trainer's save finishes the file first, then stops
    with _ctrl_c_before_record(monkeypatch, "data/1"), pytest.raises(KeyboardInterrupt):
        trainer.save_checkpoint(1499)
    whole = trainer.checkpoint_dir / "step-000001499.ckpt"
    assert checkpoint_complete(whole) and checkpoint_step(tmp_path) == 1499
    saved = torch.load(whole, weights_only=True)["pipeline"]
    assert torch.equal(saved["weight"], trainer.pipeline.weight) and torch.equal(saved["bias"], trainer.pipeline.bias)
