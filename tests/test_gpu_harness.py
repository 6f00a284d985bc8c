"""The device harness's guard on a carried gsplat extension (benchmarks/gpu/prebuilt_gsplat.py).

A `.so` built on the CPU VM has never run on the device before a call; if it does not load or render
there, `check` must undo `use` so that gsplat JIT-builds from its sources, or stop with a message
naming the fix when the installed wheel has none. On this CPU machine no `.so` can render, which is
exactly the failing case.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import gsplat

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu" / "prebuilt_gsplat.py"


def _run(*args: str, site: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(site)})  # fmt: skip


def _site_with_shim(tmp_path: Path, sources: bool) -> Path:
    site = tmp_path / "site"
    shutil.copytree(Path(gsplat.__file__).parent, site / "gsplat",
                    ignore=None if sources else shutil.ignore_patterns("*.cu"))  # fmt: skip
    bad = tmp_path / "gsplat_cuda.so"
    bad.write_bytes(b"not an ELF file")
    assert _run("use", str(site), str(bad), site=site).returncode == 0
    assert (site / "gsplat" / "csrc" / "__init__.py").exists()
    return site


def test_check_undoes_a_broken_so_when_gsplat_can_jit_build(tmp_path):
    site = _site_with_shim(tmp_path, sources=True)
    out = _run("check", str(site), site=site)
    assert out.returncode == 0, out.stderr
    assert "JIT-build" in out.stdout
    assert not (site / "gsplat" / "csrc").exists()  # gsplat's own fallback applies again


def test_check_stops_with_the_fix_when_the_wheel_has_no_sources(tmp_path):
    site = _site_with_shim(tmp_path, sources=False)
    out = _run("check", str(site), site=site)
    assert out.returncode == 1
    assert "carry the full gsplat wheel" in out.stderr
