"""Time per step of the geometric losses through CUDA graphs (regsplatfacto/graphs.py) and eagerly (their
parity is asserted by tests/cuda/test_loss_graphs.py).

    python -m benchmarks.loss_graph_parity [--json timing.json]

The MVS depth, normal and Chamfer terms at the benchmark submap's 688x512 with 4,096 samples
(`benchmarks.scenes.plane_view`), forward and backward, 200 steps with one sync at the end (as in
training).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from benchmarks.scenes import plane_view
from regsplatfacto import losses
from regsplatfacto.graphs import GraphCache
from splatmap.lidar import LidarCloud


def timing(device: str, steps: int = 200) -> dict:
    width, height = 688, 512
    terms = losses.GeometricTerms(depth_weight=0.05, normal_weight=0.1, chamfer=True, factor=1)
    args, cloud = plane_view(width, height, 1, 190_000, 0, device)
    lidar = LidarCloud(cloud)
    out = {}
    for name, cache in (("eager", GraphCache(enabled=False)), ("graph", GraphCache())):
        depth = args[0].detach().clone().requires_grad_(True)

        def step(cache=cache, depth=depth):
            values = cache(terms, lambda *a: losses.geometric_losses(terms, lidar, *a), depth, *args[1:])
            sum(values).backward()

        for _ in range(5):
            step()
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        torch.cuda.synchronize()
        out[name + "_ms"] = 1e3 * (time.perf_counter() - t0) / steps
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("loss_graph_parity needs a CUDA GPU (it times CUDA graphs)")
    result = {"device": torch.cuda.get_device_name(), "torch": torch.__version__, "timing_688x512": timing("cuda")}
    t = result["timing_688x512"]
    print(
        f"{result['device']}, 688x512, MVS depth + normals + Chamfer, forward + backward: "
        f"eager {t['eager_ms']:.2f} ms, graph {t['graph_ms']:.2f} ms per step"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
