"""How much margin the learning assertions of `tests/test_training.py` have: trains every variant
with that test's schedule (`TRAIN_SCHEDULE`, imported from tests/conftest.py so the two never drift) on a `tiny`
world's `submap_001`, two runs at a time, and prints the held-out PSNR and Chamfer of the untrained
start and of the trained model, with the Gaussian count.

    python -m benchmarks.training_test_margins --world TINY_WORLD --out /tmp/margins [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from regsplatfacto.method_configs import VARIANTS
from reloc.checkpoints import load_pipeline
from reloc.eval.recon import reconstruction_metrics
from reloc.mvs.priors import write_exact_priors


def _test_schedule() -> list[str]:
    from tests.conftest import TRAIN_SCHEDULE

    return TRAIN_SCHEDULE.ns_train_args()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", type=Path, required=True, help="a `tiny` world (reloc-synth tiny)")
    ap.add_argument("--out", type=Path, required=True, help="scratch folder (replaced)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    shutil.rmtree(args.out, ignore_errors=True)
    world = args.out / "world"
    shutil.copytree(args.world, world)
    write_exact_priors(world / "submap_001")
    short, bin_dir = _test_schedule(), Path(sys.executable).parent
    env = dict(os.environ, TORCH_COMPILE_DISABLE="1", OMP_NUM_THREADS="1")

    def train(method: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [
                str(bin_dir / "ns-train"),
                method,
                "--output-dir",
                str(args.out / "outputs"),
                *short,
                "metric-submap",
                "--data",
                str(world / "submap_001"),
            ],
            capture_output=True,
            text=True,
            env=env,
        )

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=2) as pool:
        procs = dict(zip(VARIANTS, pool.map(train, VARIANTS), strict=True))
    wall = time.perf_counter() - t0
    rows = []
    for method, proc in procs.items():
        if proc.returncode != 0:
            raise SystemExit(f"ns-train {method} failed:\n{proc.stderr[-3000:]}")
        (config_path,) = (args.out / "outputs" / "submap_001" / method).glob("*/config.yml")
        config, pipeline, _ = load_pipeline(config_path)
        torch.manual_seed(42)  # the test's untrained start: the same config and seed, no steps
        fresh = config.pipeline.setup(device="cpu", test_mode="val")
        fresh.eval()
        before, after = reconstruction_metrics(fresh), reconstruction_metrics(pipeline)
        rows.append(
            {
                "method": method,
                "psnr": [before["psnr"], after["psnr"]],
                "chamfer": [before["chamfer"], after["chamfer"]],
                "gaussians": int(pipeline.model.num_points),
            }
        )
    table = Table(title=f"tests/test_training.py's schedule: untrained -> trained ({wall:.0f} s for the six trainings)")
    for col in ("variant", "PSNR", "Chamfer (m)", "Gaussians"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["method"],
            "{:.2f} -> {:.2f}".format(*r["psnr"]),
            "{:.3f} -> {:.3f}".format(*r["chamfer"]),
            f"{r['gaussians']:,}",
        )
    Console().print(table)
    if args.json:
        args.json.write_text(json.dumps({"training_wall_s": wall, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
