"""Make an installed gsplat use an already-built CUDA extension instead of JIT-compiling (~4 min).

    python benchmarks/gpu/prebuilt_gsplat.py SITE_PACKAGES path/to/gsplat_cuda.so

gsplat first tries `from gsplat import csrc` (its ahead-of-time build); this writes a `gsplat/csrc`
package that loads the given .so (built earlier on the same image, torch and CUDA) under its own
module name, `gsplat_cuda`.
"""

import sys
from pathlib import Path

SHIM = '''import importlib.util
import torch  # noqa: F401  (the extension links against torch's libraries)
_spec = importlib.util.spec_from_file_location("gsplat_cuda", {so!r})
_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_mod)
globals().update({{k: getattr(_mod, k) for k in dir(_mod) if not k.startswith("__")}})
'''

if __name__ == "__main__":
    site, so = Path(sys.argv[1]), Path(sys.argv[2]).resolve()
    pkg = site / "gsplat" / "csrc"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text(SHIM.format(so=str(so)))
    print(f"gsplat will load {so}")
