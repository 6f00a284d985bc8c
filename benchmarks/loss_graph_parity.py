"""The geometric losses through CUDA graphs (regsplatfacto/graphs.py) against the eager call: the
same loss values and depth gradients on fresh inputs at every call, and the time per step of both.

    python -m benchmarks.loss_graph_parity [--json parity.json]

Parity: a slanted plane seen by a 128x96 camera, its LiDAR cloud, MVS priors at twice the resolution
(`factor` 2), a random coverage mask; the Chamfer terms sample every covered pixel and every LiDAR
point in view (`chamfer_samples` >= both), so their sums do not depend on which random draw a
replay makes. Timing: the same terms at the benchmark submap's 688x512 with 4,096 samples, forward
and backward, 200 steps with one sync at the end (as in training).
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from rich.console import Console
from rich.table import Table

from regsplatfacto import losses
from splatmap.lidar import LidarCloud
from regsplatfacto.graphs import GraphCache


def _view(width: int, height: int, factor: int, lidar_points: int, seed: int, device: str):
    """A slanted plane z = 4 + 0.3 x (camera frame = submap frame) with noisy rendered depth."""
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    v, u = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    x = (u - K[0, 2]) / K[0, 0]
    z = 4.0 / (1 - 0.3 * x)  # ray (x, y, 1) * z meets the plane
    depth = (z + 0.05 * torch.randn(z.shape, generator=g))[..., None]
    covered = (torch.rand(z.shape, generator=g) > 0.1)[..., None]
    big = torch.nn.functional.interpolate(z[None, None], scale_factor=factor, mode="nearest")[0, 0]
    depth_prior = torch.where(torch.rand(big.shape, generator=g) > 0.2, big, torch.zeros(())).unsqueeze(-1)
    n = torch.nn.functional.normalize(torch.tensor([0.3, 0.0, -1.0]), dim=0)
    normal_prior = n.expand(*big.shape, 3).clone()
    xs = (torch.rand(lidar_points, generator=g) - 0.5) * 0.9 * width / f
    ys = (torch.rand(lidar_points, generator=g) - 0.5) * 0.9 * height / f
    zs = 4.0 / (1 - 0.3 * xs)
    cloud = torch.stack([xs * zs, ys * zs, zs], -1)
    inputs = (depth, covered, K, torch.eye(4), depth_prior, normal_prior)  # w2c: identity
    return tuple(t.to(device) for t in inputs), cloud


def parity(device: str, calls: int = 3) -> dict:
    width, height, factor = 128, 96, 2
    terms = losses.GeometricTerms(depth_weight=0.05, normal_weight=0.1, chamfer=True, factor=factor,
                                  chamfer_samples=width * height)  # fmt: skip
    _, cloud = _view(width, height, factor, 6000, 0, "cpu")
    lidar = LidarCloud(cloud)
    cache = GraphCache()
    rows = []
    for call in range(calls):  # fresh inputs each call: the replay must read them, not the captured ones
        args, _ = _view(width, height, factor, 6000, 1 + call, device)
        results = {}
        for name in ("eager", "graph"):
            depth = args[0].detach().clone().requires_grad_(True)
            fn = lambda *a: losses.geometric_losses(terms, lidar, *a)  # noqa: E731
            values = fn(depth, *args[1:]) if name == "eager" else cache(terms, fn, depth, *args[1:])
            sum(values).backward()
            results[name] = ([float(v.detach()) for v in values], depth.grad.clone())
        (ve, ge), (vg, gg) = results["eager"], results["graph"]
        rows.append({
            "call": call, "terms": list(terms.names), "eager": ve, "graph": vg,
            "value_rel": [abs(a - b) / max(abs(a), 1e-12) for a, b in zip(ve, vg)],
            "depth_grad_rel": float((gg - ge).norm() / ge.norm().clamp_min(1e-30)),
        })  # fmt: skip
    if len(cache) != 1:
        raise SystemExit(f"expected one captured graph, got {len(cache)}: {cache.failed}")
    return {"graphs": len(cache), "calls": rows}


def timing(device: str, steps: int = 200) -> dict:
    width, height = 688, 512
    terms = losses.GeometricTerms(depth_weight=0.05, normal_weight=0.1, chamfer=True, factor=1)
    args, cloud = _view(width, height, 1, 190_000, 0, device)
    lidar = LidarCloud(cloud)
    out = {}
    for name, cache in (("eager", GraphCache(enabled=False)), ("graph", GraphCache())):
        depth = args[0].detach().clone().requires_grad_(True)

        def step():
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
        raise SystemExit("loss_graph_parity needs a CUDA GPU (CUDA graphs are what it checks)")
    result = {"device": torch.cuda.get_device_name(), "torch": torch.__version__,
              "parity": parity("cuda"), "timing_688x512": timing("cuda")}  # fmt: skip
    table = Table(title=f"geometric losses: CUDA graph vs eager on {result['device']}")
    for col in ("call", "terms (eager)", "max value rel diff", "depth grad rel diff"):
        table.add_column(col)
    for r in result["parity"]["calls"]:
        table.add_row(str(r["call"]), " ".join(f"{v:.5g}" for v in r["eager"]), f"{max(r['value_rel']):.1e}",
                      f"{r['depth_grad_rel']:.1e}")  # fmt: skip
    Console(width=160).print(table)
    t = result["timing_688x512"]
    print(f"688x512, MVS depth + normals + Chamfer, forward + backward: eager {t['eager_ms']:.2f} ms, "
          f"graph {t['graph_ms']:.2f} ms per step")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
