"""Copy a wheel without the files under some folders, its RECORD rewritten to match, so that a
carried wheel set fits the device call's 64 MiB.

    python benchmarks/gpu/slim_wheel.py SRC.whl DST_DIR gsplat/cuda/csrc/

The use: gsplat's wheel holds its CUDA sources (`gsplat/cuda/csrc/`, 5.9 MB) only for its JIT build;
a call that carries the extension built on the CPU VM (`build_gsplat_here.sh`) never reads them.
"""

from __future__ import annotations

import sys
import zipfile
from pathlib import Path


def slim_wheel(src: Path, dst_dir: Path, drop: list[str]) -> Path:
    """Write `dst_dir/src.name` holding `src`'s files except those whose path starts with one of `drop`."""
    dst = dst_dir / src.name
    if dst.resolve() == src.resolve():
        raise ValueError(f"{src}: the slim wheel would overwrite its source; give another folder")
    keep = lambda name: not any(name.startswith(d) for d in drop)  # noqa: E731
    with zipfile.ZipFile(src) as zin:
        names = zin.namelist()
        if all(map(keep, names)):
            raise ValueError(f"{src}: no file starts with any of {drop}")
        with zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
            for name in filter(keep, names):
                data = zin.read(name)
                if name.endswith(".dist-info/RECORD"):  # pip installs what RECORD lists: drop the removed files' rows
                    rows = data.decode().splitlines(keepends=True)
                    data = "".join(r for r in rows if keep(r.split(",", 1)[0])).encode()
                zout.writestr(zin.getinfo(name), data)
    return dst


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    out = slim_wheel(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:])
    print(f"{out}: {out.stat().st_size / 2**20:.1f} MiB (from {Path(sys.argv[1]).stat().st_size / 2**20:.1f})")
