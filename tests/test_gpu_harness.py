"""The GPU benchmark harness (benchmarks/gpu/): its offline install and its guard on a prebuilt gsplat.

A gsplat `.so` built on another machine (build_gsplat.sh) has never run on the GPU machine before; if
it does not load or render there, `prebuilt_gsplat.py use` must leave no shim behind, so that gsplat
JIT-builds from its sources, or stop with a message naming the fix when the installed gsplat has
none. On this CPU machine no `.so` can render, which is exactly the failing case. install.sh must
install a wheelhouse with pip alone (`--no-index --find-links`), and run.sh must refuse steps it does
not know. Submap bundles unpack, alone or several together, as a world the pipeline validates.
"""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import gsplat
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
GPU = ROOT / "benchmarks" / "gpu"
SCRIPT = GPU / "prebuilt_gsplat.py"


def _use_broken_so(tmp_path: Path, sources: bool) -> tuple[Path, subprocess.CompletedProcess]:
    site = tmp_path / "site"
    shutil.copytree(
        Path(gsplat.__file__).parent, site / "gsplat", ignore=None if sources else shutil.ignore_patterns("*.cu")
    )
    bad = tmp_path / "gsplat_cuda.so"
    bad.write_bytes(b"not an ELF file")
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "use", str(site), str(bad)],
        check=False,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(site)},
    )
    return site, out


def test_a_broken_so_is_undone_when_gsplat_can_jit_build(tmp_path):
    site, out = _use_broken_so(tmp_path, sources=True)
    assert out.returncode == 0, out.stderr
    assert "JIT-build" in out.stdout
    assert not (site / "gsplat" / "csrc").exists()  # gsplat's own fallback applies again


def test_a_broken_so_stops_with_the_fix_when_gsplat_has_no_sources(tmp_path):
    site, out = _use_broken_so(tmp_path, sources=False)
    assert out.returncode == 1
    assert "install the full gsplat wheel" in out.stderr
    assert not (site / "gsplat" / "csrc").exists()


def _wheelhouse(tmp_path: Path, name: str = "tinypkg", value: int = 42) -> Path:
    """A wheelhouse as wheelhouse.sh lays it out, holding one pure-Python wheel `name` 0.1."""
    wh = tmp_path / f"wheelhouse_{name}"
    (wh / "wheels").mkdir(parents=True)
    files = {
        f"{name}/__init__.py": f"VALUE = {value}\n",
        f"{name}-0.1.dist-info/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n",
        f"{name}-0.1.dist-info/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\n"
        "Tag: py3-none-any\n",
    }
    files[f"{name}-0.1.dist-info/RECORD"] = "".join(f"{n},,\n" for n in [*files, f"{name}-0.1.dist-info/RECORD"])
    with zipfile.ZipFile(wh / "wheels" / f"{name}-0.1-py3-none-any.whl", "w") as z:
        for path, text in files.items():
            z.writestr(path, text)
    (wh / "requirements.txt").write_text(f"# a comment, as in benchmarks/gpu/requirements.txt\n{name}==0.1\n")
    return wh


def _bash(script: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", "-c", script],
        check=False,
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "PY": sys.executable, **env},
    )


def test_install_puts_the_wheelhouse_on_the_path_without_an_index(tmp_path):
    wh, work = _wheelhouse(tmp_path), tmp_path / "work"
    check = '. benchmarks/gpu/install.sh && "$PY" -c "import tinypkg; print(tinypkg.VALUE, tinypkg.__file__)"'
    out = _bash(check, WHEELHOUSE=str(wh), WORK=str(work), PIP_INDEX_URL="http://127.0.0.1:9/unreachable")
    assert out.returncode == 0, out.stderr
    value, path = out.stdout.split()
    assert value == "42" and Path(path).resolve().is_relative_to((work / "site").resolve())
    (wh / "wheels" / "tinypkg-0.1-py3-none-any.whl").unlink()  # sourced again, it installs nothing
    assert _bash(check, WHEELHOUSE=str(wh), WORK=str(work)).returncode == 0


def test_a_second_wheelhouse_adds_its_packages_to_the_site(tmp_path):
    """Packages split over wheelhouses: each wheelhouse installs once, and
    what an earlier one installed stays importable."""
    work = tmp_path / "work"
    first, second = _wheelhouse(tmp_path), _wheelhouse(tmp_path, "otherpkg", 7)
    assert _bash(". benchmarks/gpu/install.sh", WHEELHOUSE=str(first), WORK=str(work)).returncode == 0
    both = '. benchmarks/gpu/install.sh && "$PY" -c "import tinypkg, otherpkg; print(tinypkg.VALUE, otherpkg.VALUE)"'
    out = _bash(both, WHEELHOUSE=str(second), WORK=str(work), PIP_INDEX_URL="http://127.0.0.1:9/unreachable")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["42", "7"]


def test_install_names_wheelhouse_sh_when_there_is_no_wheelhouse(tmp_path):
    out = _bash(". benchmarks/gpu/install.sh", WHEELHOUSE=str(tmp_path), WORK=str(tmp_path / "work"))
    assert out.returncode != 0
    assert "benchmarks/gpu/wheelhouse.sh" in out.stderr
    assert not (tmp_path / "work" / "site").exists()


def test_run_records_the_environment_and_refuses_an_unknown_step(tmp_path):
    out = _bash(
        "bash benchmarks/gpu/run.sh parity-typo",
        SKIP_INSTALL="1",
        OUT=str(tmp_path / "out"),
        WORK=str(tmp_path / "work"),
    )
    assert out.returncode == 2
    assert "unknown step parity-typo" in out.stderr
    env = (tmp_path / "out" / "environment.txt").read_text()
    assert env.startswith("date: ") and "\ncode: " in env and "torch" in env


def test_the_harness_scripts_parse():
    for script in sorted(GPU.glob("*.sh")):
        out = subprocess.run(["bash", "-n", str(script)], check=False, capture_output=True, text=True)
        assert out.returncode == 0, f"{script.name}: {out.stderr}"


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path))


def test_bundles_unpack_as_one_world_that_validates(tiny_world, tmp_path):
    from benchmarks.gpu.bundle import pack, unpack
    from reloc.pipeline import ValidateStage, validate

    names = ["submap_002", "submap_000"]
    for name in names:
        pack(tiny_world, name, tmp_path / "bundles" / name)
    world = tmp_path / "world"
    unpack([tmp_path / "bundles" / n for n in names], world)
    summary = validate(ValidateStage(world))  # the dataparser reads every submap, with its priors
    assert [s["submap"] for s in summary["submaps"]] == names
    assert all(set(s["priors"]) == {"depth", "normal", "gt_depth"} for s in summary["submaps"])
    original = {q["name"]: q for q in json.loads((tiny_world / "queries.json").read_text())["queries"]}
    kept = json.loads((world / "queries.json").read_text())["queries"]
    # Each query relevant to either submap, once, its relevance cut to those two in the packed order.
    expected = {n for n, q in original.items() if set(q["relevant_submaps"]) & set(names)}
    assert sorted(q["name"] for q in kept) == sorted(expected) and expected
    for q in kept:
        assert q["relevant_submaps"] == [s for s in original[q["name"]]["relevant_submaps"] if s in names]
    for q in kept:  # the same pixels after the lossless WebP
        assert np.array_equal(_pixels(world / q["file_path"]), _pixels(tiny_world / q["file_path"]))
    for name in names:  # depth survives the millimetre PNGs to within half a millimetre, beyond 65.5 m too
        frames = json.loads((tiny_world / name / "transforms.json").read_text())["frames"]
        for f in frames:
            assert np.array_equal(_pixels(world / name / f["file_path"]), _pixels(tiny_world / name / f["file_path"]))
        for f in frames[:3]:
            a = np.load(tiny_world / name / f["gt_depth_file_path"])
            b = np.load(world / name / "gt_depth" / f"{Path(f['file_path']).stem}.npy")
            assert np.abs(a - b).max() <= 0.0005 + 2e-5  # + float32 steps at 170 m
    # Unpacked one after the other into one world: the same world.
    apart = tmp_path / "apart"
    for name in names:
        unpack([tmp_path / "bundles" / name], apart)
    for f in ("map.json", "queries.json"):
        assert json.loads((apart / f).read_text()) == json.loads((world / f).read_text()), f
    with pytest.raises(SystemExit, match="a submap given twice"):
        unpack([tmp_path / "bundles" / names[0]] * 2, tmp_path / "again")


def test_a_slimmed_wheel_installs_with_pip_and_keeps_only_what_is_kept(tmp_path):
    from benchmarks.gpu.slim_wheel import slim

    wheel = tmp_path / "wh" / "tinypkg-0.1-py3-none-any.whl"
    wheel.parent.mkdir()
    with zipfile.ZipFile(wheel, "w") as z:
        z.writestr("tinypkg/__init__.py", "from pathlib import Path\nHERE = Path(__file__).parent\n")
        for name in ("a.bin", "b.bin", "c.bin"):
            z.writestr(f"tinypkg/weights/{name}", name * 1000)
        z.writestr("tinypkg-0.1.dist-info/METADATA", "Metadata-Version: 2.1\nName: tinypkg\nVersion: 0.1\n")
        z.writestr("tinypkg-0.1.dist-info/WHEEL", "Wheel-Version: 1.0\nRoot-Is-Purelib: true\nTag: py3-none-any\n")
        z.writestr("tinypkg-0.1.dist-info/RECORD", "stale,,\n")
    out = slim(wheel, tmp_path / "slim", drop=["tinypkg/weights/*"], keep=["tinypkg/weights/b.bin"])
    site = tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--target", str(site), str(out)]
    subprocess.run(pip, check=True, capture_output=True)
    assert sorted(p.name for p in (site / "tinypkg" / "weights").iterdir()) == ["b.bin"]
    assert (site / "tinypkg" / "weights" / "b.bin").read_text() == "b.bin" * 1000
    with pytest.raises(SystemExit, match="nothing matches --keep"):
        slim(wheel, tmp_path / "slim2", drop=["tinypkg/weights/*"], keep=["tinypkg/weights/z.bin"])
