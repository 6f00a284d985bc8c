"""Test-session settings: CPU only (unless RELOC_TEST_CUDA=1, for tests/cuda), no torch.compile
(nerfstudio's @torch_compile costs ~15 s per process on a CPU), deterministic seeds, the cores shared
between pytest-xdist's workers, and the slowest files scheduled first."""

import os

os.environ.setdefault("TORCH_COMPILE_DISABLE", "1")
if os.environ.get("RELOC_TEST_CUDA") != "1":  # tests/cuda need the GPU: RELOC_TEST_CUDA=1 pytest tests/cuda
    os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
# Each xdist worker (and the commands it runs) gets its share of the cores: oversubscribed OpenMP
# threads spin against each other. Set before torch is imported.
THREADS = max(1, (os.cpu_count() or 1) // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
os.environ.setdefault("OMP_NUM_THREADS", str(THREADS))

import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402


# Files in the order the workers should start them (the rest follow in collection order): the
# training module alone is about half of the suite's CPU time, and `loadfile` keeps a file on one worker.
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
    subprocess.run([sys.executable, "-m", "reloc.cli.synth", preset, "--out", str(out)], check=True,
                   capture_output=True)  # fmt: skip
    return out


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A `tiny` world (96x72), generated once per test session."""
    return _synth("tiny", tmp_path_factory)


@pytest.fixture(scope="session")
def small_world(tmp_path_factory):
    """The `small` world (160x120), once per session: where `tiny`'s images are too small (SIFT)."""
    return _synth("small", tmp_path_factory)
