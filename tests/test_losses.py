"""The geometric losses against hand-computed values and analytic geometry."""

from __future__ import annotations

import math

import pytest
import torch

from regsplatfacto import losses
from splatmap.camera import normals_from_depth, project
from splatmap.lidar import LidarCloud


def test_depth_l1_over_valid_pixels_only():
    depth = torch.tensor([[[1.0], [2.0]], [[3.0], [4.0]]])
    prior = torch.tensor([[[1.5], [0.0]], [[2.0], [8.0]]])
    valid = prior > 0
    valid[1, 1] = False  # excluded although the prior is set
    # |1 - 1.5| + |3 - 2| over 2 valid pixels
    assert losses.depth_l1(depth, prior, valid).item() == pytest.approx(0.75)
    assert losses.depth_l1(depth, prior, torch.zeros_like(valid)).item() == 0.0


def _plane_depth(n_cam, offset, K, h, w):
    """z-depth of the plane n . p = offset (camera frame) through each pixel centre."""
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij"
    )
    rays = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)
    return (offset / (rays @ n_cam))[..., None]


@pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (0.3, -0.6, -0.74)])
def test_normals_of_a_plane(normal):
    K = torch.tensor([[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]], dtype=torch.float64)
    n = torch.nn.functional.normalize(torch.tensor(normal, dtype=torch.float64), dim=0)
    depth = _plane_depth(n, -5.0, K, 24, 32)  # n . p = -5: the plane faces the camera
    assert (depth > 0).all()
    est, ok = normals_from_depth(depth, K)
    assert ok.sum() == 22 * 30 and not ok[0].any() and not ok[:, 0].any()
    torch.testing.assert_close(est[ok[..., 0]], n.expand(22 * 30, 3), atol=1e-9, rtol=0)


def test_normal_cosine():
    a = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    b = torch.tensor([[[math.cos(0.5), math.sin(0.5), 0.0], [0.0, 1.0, 0.0]]])
    valid = torch.ones(1, 2, 1, dtype=torch.bool)
    assert losses.normal_cosine(a, b, valid).item() == pytest.approx(1 - (math.cos(0.5) + 1) / 2)
    valid[0, 0] = False
    assert losses.normal_cosine(a, b, valid).item() == pytest.approx(0.0, abs=1e-7)


def test_chamfer_terms_and_their_gradients():
    lidar = LidarCloud(torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]))
    pts = torch.tensor([[0.0, 3.0, 4.0], [9.0, 0.0, 0.0]], requires_grad=True)
    acc = losses.chamfer_accuracy(pts, lidar)
    assert acc.item() == pytest.approx((5.0 + 1.0) / 2)
    acc.backward()
    # d|p - q| / dp is the unit vector from q to p, halved by the mean.
    torch.testing.assert_close(pts.grad, torch.tensor([[0.0, 0.3, 0.4], [-0.5, 0.0, 0.0]]))
    assert losses.chamfer_accuracy(pts.detach(), lidar, "sum").item() == pytest.approx(6.0)
    # Completeness: each LiDAR point to its nearest rendered point.
    pts2 = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 7.0]], requires_grad=True)
    comp = losses.chamfer_completeness(lidar.xyz, pts2)
    assert comp.item() == pytest.approx((2.0 + math.hypot(10.0, 2.0)) / 2)
    comp.backward()
    assert pts2.grad[1].abs().sum() == 0, "the far rendered point is nobody's nearest"


def test_masked_chamfer_terms_ignore_placeholders():
    """With `weights`, unset entries change neither the value nor the matches (the fixed-size,
    sync-free form the model uses): the same numbers as on the kept entries alone."""
    lidar = LidarCloud(torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]))
    pts = torch.tensor([[0.0, 3.0, 4.0], [9.0, 0.0, 0.0], [0.0, 0.0, 0.5]])  # the last is a placeholder
    w = torch.tensor([True, True, False])
    for reduction, expected in (("mean", 3.0), ("sum", 6.0)):
        assert losses.chamfer_accuracy(pts, lidar, reduction, w).item() == pytest.approx(expected)
    # completeness: LiDAR point 0 must not match the placeholder at 0.5 m; LiDAR point 1 is unset
    lidar_w = torch.tensor([True, False])
    comp = losses.chamfer_completeness(lidar.xyz, pts, "sum", lidar_w, w)
    assert comp.item() == pytest.approx(5.0)
    none = losses.chamfer_completeness(lidar.xyz, pts, "sum", lidar_w, torch.zeros(3, dtype=torch.bool))
    assert none.item() == 0.0


def test_sample_where_draws_true_entries_uniformly_without_replacement():
    torch.manual_seed(0)
    mask = torch.zeros(1000, dtype=torch.bool)
    mask[::4] = True  # 250 true entries
    idx, ok = losses.sample_where(mask, 100)
    assert idx.shape == (100,) and ok.all() and mask[idx].all() and len(set(idx.tolist())) == 100
    idx, ok = losses.sample_where(mask, 400)  # more asked than there are: all 250, then placeholders
    assert ok.sum() == 250 and set(idx[ok].tolist()) == set(mask.nonzero()[:, 0].tolist())
    counts = torch.zeros(1000)
    for _ in range(400):
        counts[losses.sample_where(mask, 50)[0]] += 1
    true_counts = counts[mask]  # each true entry drawn with probability 50/250 per round: 80 expected
    assert counts[~mask].sum() == 0 and true_counts.mean() == pytest.approx(80.0) and true_counts.std() < 15


def test_chamfer_weight_schedule():
    w = [losses.chamfer_weight(s, 2000, 8000, 5e-5) for s in (0, 1999, 2000, 5000, 8000, 20000)]
    assert w == pytest.approx([0.0, 0.0, 0.0, 2.5e-5, 5e-5, 5e-5])


def test_masked_mean_pool_ignores_invalid_pixels():
    d = torch.tensor([[1.0, 0.0, 4.0, 4.0], [3.0, 0.0, 4.0, 4.0]])[..., None]
    out, valid = losses.masked_mean_pool(d, d > 0, 2)
    torch.testing.assert_close(out[..., 0], torch.tensor([[2.0, 4.0]]))  # (1 + 3) / 2, not (1 + 3) / 4
    assert valid.all()


def test_project():
    K = torch.tensor([[100.0, 0, 50.0], [0, 100.0, 40.0], [0, 0, 1]])
    w2c = torch.eye(4)
    pts = torch.tensor([[0.0, 0.0, 2.0], [0.98, 0.4, 2.0], [0.0, 0.0, -2.0], [5.0, 0.0, 1.0]])
    inside, u, v, z = project(pts, w2c, K, 100, 80)
    assert inside.tolist() == [True, True, False, False]
    assert (u[:2].tolist(), v[:2].tolist()) == ([50, 99], [40, 60])


def test_grid_nearest_agrees_with_kdtree():
    """The CUDA matching (run here on the CPU) finds the exact neighbour for >99 % of the queries
    near the surface (the rest stay close); floaters get a neighbour within the documented bound of
    the exact one, and within a few per cent of its distance."""
    g = torch.Generator().manual_seed(0)
    u, v = torch.rand(40000, generator=g) * 20, torch.rand(40000, generator=g) * 20
    cloud = torch.stack([u, v, 0.3 * torch.sin(u) + 0.01 * torch.randn(40000, generator=g)], -1)
    lidar = LidarCloud(cloud, k=8)
    near = cloud[:3000] + 0.05 * torch.randn(3000, 3, generator=g)
    far = torch.rand(3000, 3, generator=g) * torch.tensor([20.0, 20.0, 6.0]) + torch.tensor([0.0, 0.0, 1.0])
    for q, exact_share, max_rel in ((near, 0.99, 5.0), (far, 0.4, 0.1)):
        exact = (q - lidar.nearest(q, "kdtree")).norm(dim=-1)
        grid = (q - lidar.nearest(q, "grid")).norm(dim=-1)
        assert (grid >= exact - 1e-6).all()
        assert (grid - exact <= lidar.coarse_bound).all()
        assert (grid - exact < 1e-6).float().mean() >= exact_share
        assert ((grid - exact) / exact).max() <= max_rel + 1e-6


def _plane_view(width=48, height=36, factor=2, offset=0.0):
    """A fronto-parallel-tilted plane z = 4 / (1 - 0.3 x) seen from the origin (OpenCV camera = submap
    frame): rendered depth (plus `offset` metres), full-resolution priors of the truth, and a dense
    LiDAR cloud on the plane."""
    f = 0.8 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    Kf = K.clone()
    Kf[:2] *= factor

    def plane(w, h, k):
        v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        return (4.0 / (1 - 0.3 * (u - k[0, 2]) / k[0, 0]))[..., None]

    prior = plane(width * factor, height * factor, Kf)
    normal = torch.nn.functional.normalize(torch.tensor([0.3, 0.0, -1.0]), dim=0).expand(*prior.shape[:2], 3)
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(20000, generator=g) - 0.5) * 1.2 * width / f
    y = (torch.rand(20000, generator=g) - 0.5) * 1.2 * height / f
    z = 4.0 / (1 - 0.3 * x)
    cloud = torch.stack([x * z, y * z, z], -1)
    depth = (plane(width, height, K) + offset).requires_grad_(True)
    covered = torch.ones(height, width, 1, dtype=torch.bool)
    return depth, covered, K, torch.eye(4), prior, normal.clone(), LidarCloud(cloud)


def test_geometric_losses_of_a_plane():
    """The composed terms against the geometry: the true depth costs nothing against its own priors
    (up to the pooling of a curved depth map and finite differences) and lies on its LiDAR cloud;
    a 10 cm offset costs 0.05 x 0.1 in depth L1, leaves the normals alone and puts every rendered
    point 0.1 x |n_z| = 0.096 m off the plane (the accuracy term, completeness weighted 0 here)."""
    terms = losses.GeometricTerms(
        depth_weight=0.05,
        normal_weight=0.1,
        chamfer=True,
        factor=2,
        chamfer_samples=512,
        chamfer_reduction="mean",
        completeness_weight=0.0,
    )
    assert terms.names == ("mvs_depth", "mvs_normal", "lidar_chamfer")
    depth, covered, K, w2c, prior, normal, lidar = _plane_view()
    d, n, c = (float(v) for v in losses.geometric_losses(terms, lidar, depth.detach(), covered, K, w2c, prior, normal))
    assert d < 0.05 * 2e-3 and n < 0.1 * 1e-4 and c < 0.03  # c: the cloud's spacing (~3.7 cm)
    depth, *_ = _plane_view(offset=0.1)
    d, n, c = losses.geometric_losses(terms, lidar, depth, covered, K, w2c, prior, normal)
    assert float(d) == pytest.approx(0.05 * 0.1, rel=0.03)
    assert float(n) < 0.1 * 1e-4
    assert float(c) == pytest.approx(0.1 / math.sqrt(1.09), abs=0.01)
    (d + n + c).backward()
    assert float(depth.grad.sum()) > 0  # descending it pulls the surface back towards the camera
    # Only the active terms are returned, and priors are needed only for the MVS ones.
    only = losses.GeometricTerms(chamfer=True, chamfer_samples=512)
    assert only.names == ("lidar_chamfer",)
    assert len(losses.geometric_losses(only, lidar, depth.detach(), covered, K, w2c)) == 1
