"""Test-session settings: CPU only (unless RELOC_TEST_CUDA=1, for tests/cuda), no torch.compile
(nerfstudio's @torch_compile costs ~15 s per process on a CPU), deterministic seeds, the cores shared
between pytest-xdist's workers, the slowest files scheduled first, and the trainings several files
use, run once per session."""

import os

os.environ.setdefault("TORCH_COMPILE_DISABLE", "1")
if os.environ.get("RELOC_TEST_CUDA") != "1":  # tests/cuda need the GPU: RELOC_TEST_CUDA=1 pytest tests/cuda
    os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
# Each xdist worker (and the commands it runs) gets its share of the cores: oversubscribed OpenMP
# threads spin against each other. Set before torch is imported.
THREADS = max(1, (os.cpu_count() or 1) // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
os.environ.setdefault("OMP_NUM_THREADS", str(THREADS))

import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from filelock import FileLock

from reloc.pipeline import TrainStage, latest_run, ns_train_argv
from reloc.presets import Schedule

TRAIN_SCHEDULE = Schedule(
    steps=200,
    num_downscales=0,
    warmup_length=50,
    refine_every=25,
    sh_degree_interval=50,
    chamfer_start=20,
    chamfer_end=80,
    num_random=20000,
)
"""The tests' training schedule: the `cpu` profile's (full resolution, 20,000 random Gaussians, the
Chamfer ramp over 10 %–40 % of the steps) with densification and SH growth every quarter of 200
steps instead of every fifth. The profile itself scaled to 200 steps leaves the photometric
variant's held-out PSNR below its start on the tiny world (22.57 → 21.43 dB, against 24.09 dB
here), failing test_every_variant_learns; fewer steps leave too little margin (docs/results.md)."""
SHARED_METHODS = ("regsplatfacto-photo", "regsplatfacto")
"""The runs that several test files use (test_training.py, test_demo.py): trained once per session."""


# Files in the order the workers should start them (the rest follow in collection order): they hold
# the trainings and the end-to-end runs, about half of the suite's CPU time, and `loadfile` keeps a
# file on one worker. The two start on different workers, which then train at the same time: the
# training module its own variants, the demo module the shared runs.
SLOWEST_FIRST = ("test_training.py", "test_demo.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order within a file kept


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


def _synth(preset: str, tmp_path_factory) -> Path:
    """A world of `preset`, generated through the real console entry point."""
    out = tmp_path_factory.mktemp("worlds") / preset
    subprocess.run(
        [sys.executable, "-m", "reloc.cli.synth", preset, "--out", str(out)], check=True, capture_output=True
    )
    return out


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A `tiny` world (96x72), generated once per test session."""
    return _synth("tiny", tmp_path_factory)


@pytest.fixture(scope="session")
def small_world(tmp_path_factory):
    """The `small` world (160x120), once per session: where `tiny`'s images are too small (SIFT)."""
    return _synth("small", tmp_path_factory)


def train_runs(methods, world: Path, out: Path) -> dict[str, Path]:
    """method → config.yml of a `TRAIN_SCHEDULE` run of each method on `world`/submap_001, under `out`.

    Two at a time, one thread each: a run spends a fifth of its time importing nerfstudio on one
    core, and two single-threaded runs finish ~1.7x sooner than the same two one after the other."""
    env = dict(os.environ, TORCH_COMPILE_DISABLE="1", OMP_NUM_THREADS="1")

    def train(method: str) -> subprocess.CompletedProcess:
        argv = ns_train_argv(TrainStage(method, world / "submap_001", out, TRAIN_SCHEDULE))
        return subprocess.run(
            [str(Path(sys.executable).parent / "ns-train"), *argv], capture_output=True, text=True, env=env
        )

    with ThreadPoolExecutor(max_workers=2) as pool:
        procs = dict(zip(methods, pool.map(train, methods), strict=True))
    for method, proc in procs.items():
        assert proc.returncode == 0, (method, proc.stdout[-3000:] + proc.stderr[-3000:])
    return {m: latest_run(out, "submap_001", m) for m in methods}


@pytest.fixture(scope="session")
def shared_runs(tiny_world, tmp_path_factory, worker_id):
    """`(world, {method: config.yml})`: `SHARED_METHODS` trained once per test session (whichever
    xdist worker asks first trains; the others wait for it) on a copy of the tiny world with oracle
    MVS priors (the world's exact depth and its normals) on submap_001. Read-only: a test that
    writes next to a run (6DGS modules, new runs) works on a copy."""
    from reloc.mvs.priors import write_exact_priors

    root = tmp_path_factory.getbasetemp()
    root = (root if worker_id == "master" else root.parent) / "shared_runs"  # the parent is the session's
    root.mkdir(exist_ok=True)
    done = root / "runs.json"
    with FileLock(str(root / "lock")):
        if not done.is_file():
            for partial in ("world", "outputs"):  # of a worker that failed halfway
                shutil.rmtree(root / partial, ignore_errors=True)
            shutil.copytree(tiny_world, root / "world")
            write_exact_priors(root / "world" / "submap_001")
            runs = train_runs(SHARED_METHODS, root / "world", root / "outputs")
            done.write_text(json.dumps({m: str(p) for m, p in runs.items()}))
    return root / "world", {m: Path(p) for m, p in json.loads(done.read_text()).items()}
