"""The geometric losses through CUDA graphs (regsplatfacto/graphs.py) against the eager call. Needs a CUDA
GPU: `RELOC_TEST_CUDA=1 pytest tests/cuda`.

A slanted plane seen by a 128x96 camera, its LiDAR cloud, MVS priors at twice the resolution (`factor` 2),
a random coverage mask (`benchmarks.scenes.plane_view`); the Chamfer terms sample every covered pixel and
every LiDAR point in view (`chamfer_samples` >= both), so their sums do not depend on which random draw a
replay makes.
"""

from __future__ import annotations

import pytest
import torch

from benchmarks.scenes import plane_view
from regsplatfacto import losses
from regsplatfacto.graphs import GraphCache
from splatmap.lidar import LidarCloud

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA GPU: RELOC_TEST_CUDA=1 pytest tests/cuda"
)


def test_graphed_losses_equal_the_eager_ones_on_fresh_inputs():
    """The same loss values (to float32 rounding of the summation order: relative 1e-6) and depth
    gradients at every call, each on new inputs: the replay reads them, not those it was captured with."""
    width, height, factor = 128, 96, 2
    terms = losses.GeometricTerms(
        depth_weight=0.05, normal_weight=0.1, chamfer=True, factor=factor, chamfer_samples=width * height
    )
    _, cloud = plane_view(width, height, factor, 6000, 0, "cpu")
    lidar = LidarCloud(cloud)
    cache = GraphCache()

    def fn(*args):
        return losses.geometric_losses(terms, lidar, *args)

    for call in range(3):
        args, _ = plane_view(width, height, factor, 6000, 1 + call, "cuda")
        results = {}
        for name in ("eager", "graph"):
            depth = args[0].detach().clone().requires_grad_(True)
            values = fn(depth, *args[1:]) if name == "eager" else cache(terms, fn, depth, *args[1:])
            sum(values).backward()
            results[name] = (torch.stack([v.detach() for v in values]), depth.grad.clone())
        (eager, eager_grad), (graph, graph_grad) = results["eager"], results["graph"]
        assert len(eager) == len(terms.names) == 3 and (eager > 0).all()
        torch.testing.assert_close(graph, eager, rtol=1e-6, atol=0.0)
        torch.testing.assert_close(graph_grad, eager_grad, rtol=1e-6, atol=1e-12)
        assert eager_grad.abs().sum() > 0
    assert len(cache) == 1, f"expected one captured graph, got {len(cache)}: {cache.failed}"
