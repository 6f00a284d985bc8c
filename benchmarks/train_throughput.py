"""Aggregate training throughput of `reloc-train` with K runs at once on one device.

    python -m benchmarks.train_throughput --map WORLD --submaps S1 S2 S3 S4 --ks 1 2 3 4 \\
        --method regsplatfacto --profile paper --out OUT          # one GPU: --jobs-per-gpu K
    python -m benchmarks.train_throughput --map world --submaps submap_000 submap_001 --ks 1 2 \\
        --steps 40 --device cpu --out /tmp/tp                      # the same on a CPU: --jobs K

For each K, the first K submaps train at once (`reloc-train --jobs-per-gpu K`, or `--jobs K` on a
CPU, without 6DGS modules) into OUT/k<K>/. Reported per K: steps per second summed over the runs
(all steps over the wall time from the first start to the last end), each run's ms/iter, peak
memory and final Gaussian count, and Table I (`reloc-recon`) of the first submap's run, which every
K trains with the same seed: packing runs must not change what they learn. OUT/throughput.json
(and --json) holds everything, written after each K; the table is printed.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro
from rich.console import Console
from rich.table import Table

from reloc.pipeline import ReconStage, recon
from reloc.presets import ProfileName
from reloc.train.map import TrainMapStage, train_map


@dataclass
class Throughput:
    map: Path
    submaps: list[str]
    """At least max(ks) submaps; K runs train the first K."""
    out: Path
    ks: list[int] = field(default_factory=lambda: [1, 2, 3, 4])
    method: str = "regsplatfacto"
    profile: ProfileName = "paper"
    steps: int | None = None
    """Training steps (default: the profile's)."""
    device: Literal["cpu", "cuda"] = "cuda"
    json: Path | None = None
    """A copy of OUT/throughput.json; both are written after each K, so a cut run keeps what it measured."""


def measure(cfg: Throughput, k: int) -> dict:
    stage = TrainMapStage(
        map=cfg.map,
        methods=[cfg.method],
        out=cfg.out / f"k{k}",
        submaps=cfg.submaps[:k],
        profile=cfg.profile,
        steps=cfg.steps,
        sixdgs=False,
        device=cfg.device,
        jobs=k if cfg.device == "cpu" else 1,
        jobs_per_gpu=k if cfg.device == "cuda" else 1,
        retries=0,
    )
    start = time.perf_counter()
    index = train_map(stage)
    wall = time.perf_counter() - start
    runs = [index["runs"][f"{s}/{cfg.method}"] for s in cfg.submaps[:k]]
    failed = [r for r in runs if r["status"] != "done"]
    if failed:
        raise SystemExit(f"K={k}: {failed[0]['submap']} failed:\n{failed[0]['error']}")
    steps = sum(r["steps"] for r in runs)
    first = stage.out / runs[0]["config"]
    table_i = recon(ReconStage([first], cfg.out / f"k{k}" / "recon.json"))[str(first)]
    return {
        "k": k,
        "wall_s": round(wall, 1),
        "steps_per_s": round(steps / wall, 2),
        "runs": [
            {k_: r[k_] for k_ in ("submap", "gaussians", "peak_memory_mb", "device")} | r["timings"] for r in runs
        ],
        "table_i_first_submap": {m: table_i.get(m) for m in ("chamfer", "psnr", "ssim", "gaussians")},
    }


def main() -> None:
    cfg = tyro.cli(Throughput, description=__doc__)
    if len(cfg.submaps) < max(cfg.ks):
        raise SystemExit(f"--submaps: {len(cfg.submaps)} given, K up to {max(cfg.ks)} needs as many")
    results = []
    for k in cfg.ks:
        results.append(measure(cfg, k))
        text = json.dumps({"settings": vars(cfg), "results": results}, default=str)
        for path in filter(None, (cfg.out / "throughput.json", cfg.json)):
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    table = Table(title=f"reloc-train throughput: {cfg.method}, {cfg.device}")
    for col in ("K", "steps/s", "wall s", "ms/iter per run", "peak MB", "Gaussians", "Chamfer", "PSNR"):
        table.add_column(col, justify="right")
    for r in results:
        t = r["table_i_first_submap"]
        table.add_row(
            str(r["k"]),
            f"{r['steps_per_s']:.2f}",
            f"{r['wall_s']:.0f}",
            " ".join(f"{x['ms_per_iter']:.1f}" for x in r["runs"]),
            " ".join("–" if x["peak_memory_mb"] is None else f"{x['peak_memory_mb']:.0f}" for x in r["runs"]),
            " ".join(f"{x['gaussians']:,}" for x in r["runs"]),
            f"{t['chamfer']:.3f}",
            f"{t['psnr']:.2f}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
