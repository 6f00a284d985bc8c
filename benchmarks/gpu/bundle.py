"""Pack one submap of a synthetic world, with the world's queries relevant to it, into a compact bundle
for the GPU machine (a wheelhouse's bundles/); unpack one or more bundles there as one world.

    python -m benchmarks.gpu.bundle pack WORLD submap_010 WHEELHOUSE/bundles/submap_010
    python -m benchmarks.gpu.bundle unpack WHEELHOUSE/bundles/submap_010 /tmp/world   # -> /tmp/world/submap_010
    python -m benchmarks.gpu.bundle unpack B/submap_010 B/submap_018 /tmp/map         # a two-submap world
    python -m benchmarks.gpu.bundle submap WHEELHOUSE/bundles/submap_010              # prints the submap's name
    python -m benchmarks.gpu.bundle module RUN/sixdgs/effnet_lite0.pt WHEELHOUSE/demo/effnet_lite0_paper.pt

Packing keeps the submap's images (PNGs as lossless WebP, ~0.6 of the size), LiDAR and
transforms.json (without links to MVS priors), and stores its exact depth as millimetres in two
16-bit PNGs, the low and the high half (~220 KB instead of 1.4 MB a frame at 688x512; the high half
is zero but beyond 65.5 m, the far terrain). It also keeps the submap's entry of map.json and the
queries whose `relevant_submaps` name it (images only). Unpacking restores the PNGs (the same
pixels), float32 depth (1 mm steps), writes oracle MVS priors from it
(reloc.mvs.priors.write_exact_priors), and adds the bundles' submaps to the world's map.json (in
the order given, after those it holds) and their queries to its queries.json, each query once, its
`relevant_submaps` the packed world's (kept as `world_relevant_submaps`) cut to the world's. So
`train_timing --data /tmp/world/submap_010`, `sixdgs_pose --world /tmp/world` and
`reloc-train --map /tmp/map` all run.

`module` copies a trained 6DGS module without its optimizer state (a paper-sized one: 20 MB -> 8 MB),
which `load_sixdgs` reads for inference; training cannot resume from the copy.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
from PIL import Image


def _pack_image(src: Path, dst: Path) -> None:
    """A PNG as lossless WebP (~0.6 of its size; the same pixels), any other image as it is."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if src.suffix.lower() == ".png":
        Image.open(src).save(dst.with_suffix(".webp"), "WEBP", lossless=True, quality=100, method=4)
    else:
        shutil.copy(src, dst)


def _unpack_images(folder: Path) -> None:
    """Every packed WebP under `folder` back as the PNG it was packed from."""
    for webp in sorted(folder.rglob("*.webp")):
        Image.open(webp).save(webp.with_suffix(".png"))
        webp.unlink()


def pack(world: Path, submap: str, dst: Path) -> None:
    src = world / submap
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(src / "lidar.ply", dst / "lidar.ply")
    meta = json.loads((src / "transforms.json").read_text())
    (dst / "depth_mm").mkdir(exist_ok=True)
    for f in meta["frames"]:
        _pack_image(src / f["file_path"], dst / f["file_path"])
        # MVS priors linked by reloc-mvs are not packed: unpacking writes oracle priors in their place.
        for link in ("depth_file_path", "normal_file_path"):
            f.pop(link, None)
        depth_path = src / f.pop("gt_depth_file_path")
        depth = np.load(depth_path)
        if not np.isfinite(depth).all() or depth.min() < 0 or depth.max() >= 2**32 / 1000.0:
            raise SystemExit(f"{depth_path}: depth outside [0, {2**32 / 1000.0:.0f} m) (0 = none)")
        mm = np.round(depth.astype(np.float64) * 1000.0).astype(np.uint32)
        name = Path(f["file_path"]).stem
        # Millimetres as two 16-bit PNGs: the low half, and the high one (zero but beyond 65.5 m).
        Image.fromarray((mm & 0xFFFF).astype(np.uint16)).save(dst / "depth_mm" / f"{name}.png")
        Image.fromarray((mm >> 16).astype(np.uint16)).save(dst / "depth_mm" / f"{name}_hi.png")
    (dst / "transforms.json").write_text(json.dumps(meta, indent=1))

    world_map = json.loads((world / "map.json").read_text())
    entries = [s for s in world_map["submaps"] if s["name"] == submap]
    if not entries:
        raise SystemExit(f"{world / 'map.json'} lists no submap {submap!r}")
    queries = json.loads((world / "queries.json").read_text())
    keep = []
    for q in queries["queries"]:
        if submap in q.get("relevant_submaps", []):
            q = {k: v for k, v in q.items() if k != "gt_depth_file_path"}
            _pack_image(world / q["file_path"], dst / "queries" / q["file_path"])
            keep.append(q)
    world_meta = {
        "map": {**world_map, "submaps": [{**entries[0], "path": submap}]},
        "queries": {**queries, "queries": keep, "bundle_subset": f"queries relevant to {submap}"},
    }
    (dst / "world.json").write_text(json.dumps(world_meta, indent=1))
    print(f"{submap}: {len(meta['frames'])} keyframes, {len(keep)} queries -> {dst}")


def submap_name(src: Path) -> str:
    """The name of the one submap that the bundle `src` holds."""
    return json.loads((src / "world.json").read_text())["map"]["submaps"][0]["name"]


def unpack(srcs: list[Path], world: Path) -> None:
    """Unpack the bundles `srcs` into the world `world`: their submaps join those it holds (one
    already there is replaced), and its map.json and queries.json list them all."""
    from reloc.mvs.priors import write_exact_priors

    metas = [json.loads((src / "world.json").read_text()) for src in srcs]
    names = [submap_name(src) for src in srcs]
    if len(set(names)) < len(names):
        raise SystemExit(f"bundles {', '.join(map(str, srcs))}: a submap given twice ({', '.join(names)})")
    for src, submap in zip(srcs, names, strict=True):
        dst = world / submap
        shutil.copytree(src, dst, dirs_exist_ok=True, ignore=shutil.ignore_patterns("queries", "world.json"))
        if (src / "queries").is_dir():
            shutil.copytree(src / "queries", world, dirs_exist_ok=True)
        _unpack_images(dst)
        meta = json.loads((dst / "transforms.json").read_text())
        (dst / "gt_depth").mkdir(exist_ok=True)
        for f in meta["frames"]:
            name = Path(f["file_path"]).stem
            lo, hi = (np.asarray(Image.open(dst / "depth_mm" / f"{n}.png"), np.uint32) for n in (name, f"{name}_hi"))
            depth = ((hi << 16) | lo).astype(np.float64) / 1000.0
            f["gt_depth_file_path"] = f"gt_depth/{name}.npy"
            np.save(dst / f["gt_depth_file_path"], depth.astype(np.float32))
        (dst / "transforms.json").write_text(json.dumps(meta, indent=1))
        write_exact_priors(dst)
    _unpack_images(world / "queries")
    held_map = json.loads((world / "map.json").read_text()) if (world / "map.json").is_file() else metas[0]["map"]
    held = json.loads((world / "queries.json").read_text())["queries"] if (world / "queries.json").is_file() else []
    entries = [e for e in held_map["submaps"] if e["name"] not in names] + [m["map"]["submaps"][0] for m in metas]
    present = [e["name"] for e in entries]
    queries = {q["name"]: q for q in held} | {
        q["name"]: {**q, "world_relevant_submaps": q["relevant_submaps"]}
        for m in metas
        for q in m["queries"]["queries"]
    }
    for q in queries.values():  # the packed world's relevance list, most-overlapping first, cut to the world's
        q["relevant_submaps"] = [s for s in q["world_relevant_submaps"] if s in present]
    (world / "map.json").write_text(json.dumps({**held_map, "submaps": entries}, indent=1))
    (world / "queries.json").write_text(
        json.dumps(
            {
                **metas[0]["queries"],
                "queries": list(queries.values()),
                "bundle_subset": f"queries relevant to {', '.join(present)}",
            },
            indent=1,
        )
    )


def strip_module(src: Path, dst: Path) -> None:
    import torch

    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or "optimizer" not in ckpt or "model" not in ckpt:
        raise SystemExit(f"{src}: not a 6DGS training checkpoint (no 'model' and 'optimizer' entries)")
    del ckpt["optimizer"]
    torch.save(ckpt, dst)


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "pack":
        pack(Path(sys.argv[2]), sys.argv[3], Path(sys.argv[4]))
    elif len(sys.argv) >= 4 and sys.argv[1] == "unpack":
        unpack([Path(a) for a in sys.argv[2:-1]], Path(sys.argv[-1]))
    elif len(sys.argv) == 3 and sys.argv[1] == "submap":
        print(submap_name(Path(sys.argv[2])))
    elif len(sys.argv) == 4 and sys.argv[1] == "module":
        strip_module(Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        raise SystemExit(__doc__)
