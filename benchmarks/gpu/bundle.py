"""Pack a synthetic submap small enough to carry to the GPU machine, and unpack it there.

    python -m benchmarks.gpu.bundle pack WORLD/submap_010 .gpu/bench/submap_010
    python -m benchmarks.gpu.bundle unpack .gpu/bench/submap_010 /tmp/submap_010

Packing keeps images, LiDAR and transforms.json, and stores the exact depth as 16-bit PNG
millimetres (48 KB instead of 1.4 MB a frame at 688x512). Unpacking restores float32 depth (1 mm
steps) and writes oracle MVS priors from it (reloc.mvs.priors.write_exact_priors).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
from PIL import Image


def pack(src: Path, dst: Path) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src / "images", dst / "images", dirs_exist_ok=True)
    shutil.copy(src / "lidar.ply", dst / "lidar.ply")
    meta = json.loads((src / "transforms.json").read_text())
    (dst / "depth_mm").mkdir(exist_ok=True)
    for f in meta["frames"]:
        depth = np.load(src / f.pop("gt_depth_file_path"))
        name = Path(f["file_path"]).stem
        Image.fromarray(np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)).save(dst / "depth_mm" / f"{name}.png")
    (dst / "transforms.json").write_text(json.dumps(meta, indent=1))


def unpack(src: Path, dst: Path) -> None:
    from reloc.mvs.priors import write_exact_priors

    shutil.copytree(src, dst, dirs_exist_ok=True)
    meta = json.loads((dst / "transforms.json").read_text())
    (dst / "gt_depth").mkdir(exist_ok=True)
    for f in meta["frames"]:
        name = Path(f["file_path"]).stem
        depth = np.asarray(Image.open(dst / "depth_mm" / f"{name}.png"), dtype=np.float32) / 1000.0
        f["gt_depth_file_path"] = f"gt_depth/{name}.npy"
        np.save(dst / f["gt_depth_file_path"], depth)
    (dst / "transforms.json").write_text(json.dumps(meta, indent=1))
    write_exact_priors(dst)


if __name__ == "__main__":
    {"pack": pack, "unpack": unpack}[sys.argv[1]](Path(sys.argv[2]), Path(sys.argv[3]))
