"""The device harness's guard on a carried gsplat extension (benchmarks/gpu/prebuilt_gsplat.py).

A `.so` built on the CPU VM has never run on the device before a call; if it does not load or render
there, `use` must leave no shim behind, so that gsplat JIT-builds from its sources, or stop with a
message naming the fix when the installed wheel has none. On this CPU machine no `.so` can render,
which is exactly the failing case.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import gsplat

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu" / "prebuilt_gsplat.py"


def _use_broken_so(tmp_path: Path, sources: bool) -> tuple[Path, subprocess.CompletedProcess]:
    site = tmp_path / "site"
    shutil.copytree(Path(gsplat.__file__).parent, site / "gsplat",
                    ignore=None if sources else shutil.ignore_patterns("*.cu"))  # fmt: skip
    bad = tmp_path / "gsplat_cuda.so"
    bad.write_bytes(b"not an ELF file")
    out = subprocess.run([sys.executable, str(SCRIPT), "use", str(site), str(bad)], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(site)})  # fmt: skip
    return site, out


def test_a_broken_so_is_undone_when_gsplat_can_jit_build(tmp_path):
    site, out = _use_broken_so(tmp_path, sources=True)
    assert out.returncode == 0, out.stderr
    assert "JIT-build" in out.stdout
    assert not (site / "gsplat" / "csrc").exists()  # gsplat's own fallback applies again


def test_a_broken_so_stops_with_the_fix_when_the_wheel_has_no_sources(tmp_path):
    site, out = _use_broken_so(tmp_path, sources=False)
    assert out.returncode == 1
    assert "carry the full gsplat wheel" in out.stderr
    assert not (site / "gsplat" / "csrc").exists()
