"""Test-session settings: CPU only, no torch.compile (nerfstudio's @torch_compile costs ~15 s per
process on a CPU), deterministic seeds."""

import os

os.environ.setdefault("TORCH_COMPILE_DISABLE", "1")
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")

import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402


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
