"""Test-session settings: CPU only, no torch.compile (nerfstudio's @torch_compile costs ~15 s per
process on a CPU), deterministic seeds."""

import os

os.environ.setdefault("TORCH_COMPILE_DISABLE", "1")
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """A `tiny` world, generated once per test session through the real console entry point."""
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("worlds") / "tiny"
    subprocess.run([sys.executable, "-m", "reloc.cli.synth", "tiny", "--out", str(out)], check=True,
                   capture_output=True)  # fmt: skip
    return out
