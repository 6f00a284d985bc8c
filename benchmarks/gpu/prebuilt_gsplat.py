"""Build gsplat's CUDA extension once and make an installed gsplat use it instead of JIT-compiling it.

    python benchmarks/gpu/prebuilt_gsplat.py build OUT.so                          # JIT-build (timed), copy to OUT.so
    python benchmarks/gpu/prebuilt_gsplat.py use SITE_PACKAGES path/to/gsplat_cuda.so   # if it renders here

`build` imports gsplat's extension, which JIT-compiles it on first use (into TORCH_EXTENSIONS_DIR) and
loads it against torch's libraries, so a `.so` that comes out also links (build_gsplat.sh runs it on a
machine without a GPU; run.sh's `build` step on the GPU machine). `use`: gsplat first tries
`from gsplat import csrc` (its ahead-of-time build); this writes a `gsplat/csrc` package that loads a
copy of the given .so (built for the same torch and CUDA) under its own module name, `gsplat_cuda`, then renders a
few Gaussians with it. If that fails (a .so built elsewhere that does not load or run here), it removes
the `gsplat/csrc` package again so that gsplat falls back to its JIT build, and exits 1 when the
installed gsplat has no CUDA sources to build from.
"""

import shutil
import subprocess
import sys
import time
from pathlib import Path

SHIM = """import importlib.util
import torch  # noqa: F401  (the extension links against torch's libraries)
_spec = importlib.util.spec_from_file_location("gsplat_cuda", {so!r})
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
globals().update({{k: getattr(_mod, k) for k in dir(_mod) if not k.startswith("__")}})
"""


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


# Run in a child process: a .so that fails to load would leave this interpreter's gsplat half-imported.
RENDER_TEST = """
import torch
import gsplat.csrc  # the .so itself: if it does not load, fail here rather than let gsplat JIT-build
from gsplat import rasterization
g = torch.Generator(device="cuda").manual_seed(0)
n = 64
means = torch.randn(n, 3, device="cuda", generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0], device="cuda")
quats = torch.nn.functional.normalize(torch.randn(n, 4, device="cuda", generator=g), dim=-1)
scales = torch.full((n, 3), 0.05, device="cuda")
colors = torch.rand(n, 3, device="cuda", generator=g)
K = torch.tensor([[[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]]], device="cuda")
img, alpha, _ = rasterization(means, quats, scales, torch.ones(n, device="cuda"), colors,
                              torch.eye(4, device="cuda")[None], K, 64, 48)
assert torch.isfinite(img).all() and alpha.max() > 0.5, "the render is empty or not finite"
print(f"gsplat's extension renders: alpha max {alpha.max().item():.3f}")
"""


def use(site: Path, so: Path) -> None:
    pkg = site / "gsplat" / "csrc"
    pkg.mkdir(exist_ok=True)
    # A copy inside the site: the wheelhouse it came from need not outlive the installation.
    local = pkg / "gsplat_cuda.so"
    shutil.copy(so, local)
    (pkg / "__init__.py").write_text(SHIM.format(so=str(local.resolve())))
    if subprocess.run([sys.executable, "-c", RENDER_TEST], check=False).returncode == 0:
        print(f"gsplat will load {local.resolve()} (from {so})")
        return
    shutil.rmtree(pkg)
    if not list((site / "gsplat" / "cuda" / "csrc").glob("*.cu")):
        raise SystemExit(
            f"the prebuilt .so does not render, and {site}/gsplat has no CUDA sources to JIT-build "
            "from: install the full gsplat wheel (with gsplat/cuda/csrc)"
        )
    print("the prebuilt .so does not render: gsplat will JIT-build its extension instead (a few minutes)")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "build":
        build(Path(sys.argv[2]))
    elif len(sys.argv) == 4 and sys.argv[1] == "use":
        use(Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        raise SystemExit(__doc__)
