"""Build gsplat's CUDA extension once and make an installed gsplat use it instead of JIT-compiling (~4 min).

    python benchmarks/gpu/prebuilt_gsplat.py build OUT.so              # JIT-build (timed), copy the .so to OUT.so
    python benchmarks/gpu/prebuilt_gsplat.py use SITE_PACKAGES path/to/gsplat_cuda.so

`build` imports gsplat's extension, which JIT-compiles it on first use (into TORCH_EXTENSIONS_DIR) and
loads it against torch's libraries, so a `.so` that comes out also links. `use`: gsplat first tries
`from gsplat import csrc` (its ahead-of-time build); this writes a `gsplat/csrc` package that loads the
given .so (built for the same torch and CUDA) under its own module name, `gsplat_cuda`.
"""

import shutil
import sys
import time
from pathlib import Path

SHIM = '''import importlib.util
import torch  # noqa: F401  (the extension links against torch's libraries)
_spec = importlib.util.spec_from_file_location("gsplat_cuda", {so!r})
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
globals().update({{k: getattr(_mod, k) for k in dir(_mod) if not k.startswith("__")}})
'''


def build(out: Path) -> None:
    t0 = time.time()
    from gsplat.cuda._backend import _C

    if _C is None:
        raise SystemExit("gsplat's CUDA extension did not build: its compiler output is above")
    if not _C.__file__.endswith(".so"):  # gsplat found a `gsplat/csrc` package (ours from `use`, or its own)
        raise SystemExit(f"gsplat loaded {_C.__file__}, not a JIT build: nothing to copy")
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(_C.__file__, out)
    print(f"gsplat build: {time.time() - t0:.0f} s; {_C.__file__} -> {out} ({out.stat().st_size / 2**20:.1f} MiB)")


def use(site: Path, so: Path) -> None:
    pkg = site / "gsplat" / "csrc"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text(SHIM.format(so=str(so.resolve())))
    print(f"gsplat will load {so.resolve()}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "build":
        build(Path(sys.argv[2]))
    elif len(sys.argv) == 4 and sys.argv[1] == "use":
        use(Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        raise SystemExit(__doc__)
