"""Geometric core of pose estimation (reloc.pose): Ellicell ray casting, centre and rotation solvers.

Truths are independent of the code under test: scipy rotations for the quaternion frames, surface
areas from fine triangulation and from Monte-Carlo uniform surface samples, synthetic cameras.
"""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from reloc.pose import (
    DegenerateLinesError,
    DegenerateRotationError,
    c2w_from_rotation_centre,
    centre_from_lines,
    ellicell_layout,
    ellicell_rays,
    frustum_view_counts,
    kabsch_rotation,
    line_distances,
    lines_condition,
    robust_centre_from_lines,
    rotation_from_correspondences,
    select_casting_gaussians,
)

D = torch.float64
QUAT_WXYZ = [0.3, -0.5, 0.7, 0.4]  # deliberately not unit
SCALES = [1.0, 0.3, 0.05]  # strongly non-spherical, shortest axis = local z


def _scipy_rot(q_wxyz):
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()  # scipy normalises, xyzw order


def _cell_param_points(lay, n, r, s, sub):
    """Local points of cell r of Gaussian n on a (sub+1)^2 grid of its (theta, phi) rectangle."""
    ring = int(lay.ring[r])
    t0, t1 = float(lay.theta_bounds[n, ring]), float(lay.theta_bounds[n, ring + 1])
    p0, p1 = (float(v) for v in lay.phi_bounds[n, r])
    th, ph = np.meshgrid(np.linspace(t0, t1, sub + 1), np.linspace(p0, p1, sub + 1), indexing="ij")
    k = int(lay.polar_axis[n])
    i, j = (k + 1) % 3, (k + 2) % 3
    u = np.zeros(th.shape + (3,))
    u[..., k] = s[k] * np.cos(th)
    u[..., i] = s[i] * np.sin(th) * np.cos(ph)
    u[..., j] = s[j] * np.sin(th) * np.sin(ph)
    return u


def _grid_area(x):
    """Area of a triangulated [a, b, 3] grid surface."""
    p00, p10, p01, p11 = x[:-1, :-1], x[1:, :-1], x[:-1, 1:], x[1:, 1:]
    t1 = np.linalg.norm(np.cross(p10 - p00, p11 - p00), axis=-1)
    t2 = np.linalg.norm(np.cross(p11 - p00, p01 - p00), axis=-1)
    return 0.5 * (t1 + t2).sum()


@pytest.mark.parametrize("cells", [50, 120])
def test_ellicell_cells_equal_area_by_triangulation(cells):
    s = np.array(SCALES)
    Rg = _scipy_rot(QUAT_WXYZ)
    lay = ellicell_layout(torch.tensor([SCALES], dtype=D), cells)
    assert lay.phi_bounds.shape == (1, cells, 2) and int(lay.polar_axis[0]) == 2
    areas = np.array([_grid_area(_cell_param_points(lay, 0, r, s, 40) @ Rg.T) for r in range(cells)])
    total = areas.sum()
    # the cells tile the whole surface: compare with a fine triangulation of the whole ellipsoid
    th, ph = np.meshgrid(np.linspace(0, np.pi, 801), np.linspace(0, 2 * np.pi, 801), indexing="ij")
    whole = np.stack([s[0] * np.sin(th) * np.cos(ph), s[1] * np.sin(th) * np.sin(ph), s[2] * np.cos(th)], -1)
    assert total == pytest.approx(_grid_area(whole), rel=2e-3)
    assert float(lay.total_area[0]) == pytest.approx(_grid_area(whole), rel=2e-3)
    p = 1.6075  # Knud Thomsen's approximation, max error ~1.06 %
    a, b, c = s
    thomsen = 4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
    assert total == pytest.approx(thomsen, rel=0.015)
    assert np.abs(areas / (total / cells) - 1).max() < 0.01


def test_ellicell_cells_equal_area_monte_carlo():
    """Uniform surface samples (rejection from the sphere map) fall equally into the cells."""
    cells = 20
    s = np.array(SCALES)
    rng = np.random.default_rng(1)
    v = rng.normal(size=(1_200_000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    accept = rng.random(len(v)) < s.min() * np.linalg.norm(v / s, axis=1)  # area Jacobian / its max
    u = v[accept] * s  # uniform on the ellipsoid surface, local frame
    mu = np.array([2.0, -1.0, 0.5])
    Rg = _scipy_rot(QUAT_WXYZ)
    x = u @ Rg.T + mu  # world samples
    lay = ellicell_layout(torch.tensor([SCALES], dtype=D), cells)
    ul = (x - mu) @ Rg  # back to local with the independent rotation
    theta = np.arccos(np.clip(ul[:, 2] / s[2], -1, 1))
    phi = np.mod(np.arctan2(ul[:, 1] / s[1], ul[:, 0] / s[0]), 2 * np.pi)
    tb = lay.theta_bounds[0].numpy()
    ring = np.clip(np.searchsorted(tb, theta, side="right") - 1, 0, len(tb) - 2)
    ring_of = lay.ring.numpy()
    pb = lay.phi_bounds[0].numpy()
    hit = (ring[:, None] == ring_of[None]) & (phi[:, None] >= pb[None, :, 0]) & (phi[:, None] < pb[None, :, 1])
    assert (hit.sum(1) == 1).all()  # the cells partition the surface
    frac = hit.mean(0)
    n = len(x)
    sigma = math.sqrt((1 / cells) * (1 - 1 / cells) / n)
    assert np.abs(frac - 1 / cells).max() < 5 * sigma + 0.002 / cells


def test_ellicell_rays_on_surface_and_on_own_axes():
    scales = torch.tensor([SCALES, [0.2, 0.2, 0.2], [0.04, 0.5, 0.9]], dtype=D)
    quats = torch.tensor([QUAT_WXYZ, [1.0, 0, 0, 0], [0.1, 0.9, -0.2, 0.3]], dtype=D)
    means = torch.tensor([[2.0, -1.0, 0.5], [0.0, 0.0, 0.0], [-3.0, 4.0, 10.0]], dtype=D)
    cells = 50
    o, d = ellicell_rays(means, quats, scales, cells)
    assert o.shape == d.shape == (3, cells, 3)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(3, cells, dtype=D))
    lay = ellicell_layout(scales, cells)
    for n in range(3):
        Rg, s = _scipy_rot(quats[n].tolist()), scales[n].numpy()
        ul = (o[n].numpy() - means[n].numpy()) @ Rg  # local frame, independent rotation
        # origins are the cell centres on the Gaussian's own 1-sigma ellipsoid (no axis permutation)
        np.testing.assert_allclose(((ul / s) ** 2).sum(-1), 1.0, atol=1e-9)
        # radial direction: the supporting line passes through the mean
        np.testing.assert_allclose(d[n].numpy(), ul @ Rg.T / np.linalg.norm(ul, axis=1, keepdims=True), atol=1e-9)
        # the cells reach each axis' own extent: the longest local axis carries the longest extent
        ext = np.abs(ul).max(0) / s
        assert (ext > 0.8).all() and (ext <= 1 + 1e-9).all()
        # the polar (shortest) axis: each centre's polar angle, measured on the independent local
        # frame, lies in its ring's zone; ring 0 is on the + side of that axis
        k = int(np.argmin(s))
        theta = np.arccos(np.clip(ul[:, k] / s[k], -1, 1))
        tb = lay.theta_bounds[n].numpy()[lay.ring.numpy()]
        tb_hi = lay.theta_bounds[n].numpy()[lay.ring.numpy() + 1]
        assert ((theta >= tb - 1e-9) & (theta <= tb_hi + 1e-9)).all()
        assert (d[n][lay.ring == 0].numpy() @ Rg[:, k] > 0).all()
    # sphere: equal areas 4 pi r^2 / cells and directions balanced over the sphere
    assert torch.allclose(lay.areas[1], torch.full((cells,), 4 * math.pi * 0.04 / cells, dtype=D), rtol=1e-3)
    assert d[1].mean(0).norm() < 0.05
    # "normal" option: outward normals, parallel to R (u / s^2)
    _, dn = ellicell_rays(means, quats, scales, cells, direction="normal")
    Rg, s = _scipy_rot(QUAT_WXYZ), np.array(SCALES)
    ul = (o[0].numpy() - means[0].numpy()) @ Rg
    nrm = (ul / s**2) @ Rg.T
    np.testing.assert_allclose(dn[0].numpy(), nrm / np.linalg.norm(nrm, axis=1, keepdims=True), atol=1e-9)


def test_select_casting_gaussians_and_view_counts():
    N = 8
    opac = torch.tensor([0.9, 0.05, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9])
    scales = torch.tensor([[0.1, 0.1, 0.01]] * N)
    scales[2] = torch.tensor([1.0, 0.02, 0.02])  # needle
    scales[3, 0] = float("nan")
    means = torch.tensor(
        [[0.0, 0, 5], [0, 0, 5], [0, 0, 5], [0, 0, 5], [0.0, 0, -5], [0.01, 0, 5], [0.5, 0.5, 5], [1.0, 0, 5]]
    )
    # one camera at the origin looking down +z, 100x100, f=100: only means with z>0 in view
    c2w = torch.eye(4)[None]
    K = torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    views = frustum_view_counts(means, c2w, K, 100, 100)
    assert views.tolist() == [1, 1, 1, 1, 0, 1, 1, 1]
    idx = select_casting_gaussians(opac, scales, views, means=means, min_views=1)
    assert idx.tolist() == [0, 5, 6, 7]  # 1 transparent, 2 needle, 3 NaN scale, 4 unseen
    idx = select_casting_gaussians(opac, scales, views, means=means, min_views=1, voxel_size=0.25)
    assert idx.tolist() == [0, 6, 7]  # 0 and 5 share a voxel
    g = torch.Generator().manual_seed(0)
    idx = select_casting_gaussians(opac, scales, views, means=means, min_views=1, max_count=2, generator=g)
    assert len(idx) == 2 and set(idx.tolist()) <= {0, 5, 6, 7}
    with pytest.raises(ValueError):
        select_casting_gaussians(opac, scales, views, means=means, min_views=5)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _noisy_lines(c, M, sigma, rng):
    d = _unit(rng.normal(size=(M, 3)))
    t = 5 + 45 * rng.random((M, 1))
    o = c + sigma * rng.normal(size=(M, 3)) + t * d
    return o, d


def test_centre_from_noisy_weighted_lines():
    rng = np.random.default_rng(3)
    c = np.array([3.0, -2.0, 10.0])
    sigma, M = 0.05, 300
    o, d = _noisy_lines(c, M, sigma, rng)
    # ĉ - c ~ N(0, sigma^2 A^-1) with A = sum (I - d d^T): a 5-sigma bound on the error norm
    A = M * np.eye(3) - d.T @ d
    bound = 5 * sigma * math.sqrt(float(np.trace(np.linalg.inv(A))))
    err = float(np.linalg.norm(centre_from_lines(o, d) - c))
    assert err < bound
    # planted outliers: 40 % of lines miss c by 2-5 m; confidences down-weight them
    n_out = 200
    od, dd = _noisy_lines(c, n_out, 0.0, rng)
    miss = _unit(np.cross(dd, rng.normal(size=(n_out, 3))))
    od = od + (2 + 3 * rng.random((n_out, 1))) * miss
    oo, do = np.concatenate([o, od]), np.concatenate([d, dd])
    w = np.concatenate([np.ones(M), np.full(n_out, 0.01)])
    err_u = float(np.linalg.norm(centre_from_lines(oo, do) - c))
    err_w = float(np.linalg.norm(centre_from_lines(oo, do, w) - c))
    assert err_w < err_u / 5 and err_w < bound + 0.1
    # robust IRLS without any prior weights rejects the outliers
    rob = robust_centre_from_lines(oo, do, threshold=3 * sigma)
    assert float(np.linalg.norm(rob.centre - c)) < bound
    assert rob.inliers[:M].mean() > 0.97 and not rob.inliers[M:].any()
    assert rob.inlier_fraction == pytest.approx(float(rob.inliers.mean()))
    # its distances (quadratic forms, expanded) are the plain perpendicular distances
    np.testing.assert_allclose(rob.distances, line_distances(oo, do, rob.centre), rtol=1e-7, atol=1e-9)
    # batched: two problems at once
    cb = centre_from_lines(np.stack([o, o + 1]), np.stack([d, d]))
    np.testing.assert_allclose(cb[1] - cb[0], np.ones(3), rtol=0, atol=1e-9)
    # far from the origin (a submap kilometres out) the answer moves with the lines
    far = robust_centre_from_lines(oo + 5000.0, do, threshold=3 * sigma)
    np.testing.assert_allclose(far.centre - 5000.0, rob.centre, rtol=0, atol=1e-6)


def test_centre_degenerate_lines():
    rng = np.random.default_rng(4)
    o = rng.normal(size=(20, 3))
    d = np.broadcast_to(np.array([[0.0, 0.0, 1.0]]), (20, 3))
    with pytest.raises(DegenerateLinesError) as ei:
        centre_from_lines(o, d)
    assert ei.value.condition < 1e-6
    assert float(lines_condition(d)) < 1e-12
    with pytest.raises(DegenerateLinesError):  # all weights zero
        centre_from_lines(o, rng.normal(size=(20, 3)), np.zeros(20))
    with pytest.raises(DegenerateLinesError):  # the robust solve refuses them too
        robust_centre_from_lines(o, d, threshold=0.1)
    out = centre_from_lines(np.stack([o, o]), np.stack([d, rng.normal(size=(20, 3))]), on_degenerate="nan")
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()
    # the criterion is scale-free: metre-scale and kilometre-scale origins give the same answer
    d2 = _unit(d + 1e-4 * rng.normal(size=(20, 3)))
    for scale in (1.0, 1000.0):
        with pytest.raises(DegenerateLinesError):
            centre_from_lines(scale * o, d2, min_condition=1e-6)
        centre_from_lines(scale * o, d2, min_condition=1e-12)


def _camera_problem(M, out_frac, rng, px_sigma=0.3):
    R = Rotation.random(random_state=7).as_matrix()  # c2w
    c = np.array([1.0, 2.0, -3.0])
    K = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    W, H = 640, 480
    px = rng.random((M, 2)) * [W, H]
    depth = 5 + 35 * rng.random((M, 1))
    ray = np.concatenate([px, np.ones((M, 1))], -1) @ np.linalg.inv(K).T
    X = c + depth * (ray @ R.T)  # world points seen at px (z-depth = depth)
    obs = px + px_sigma * rng.normal(size=(M, 2))
    n_out = int(round(out_frac * M))
    obs[:n_out] = rng.random((n_out, 2)) * [W, H]
    return R, c, K, X, obs, n_out


def _rot_err_deg(Ra, Rb):
    cos = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, float(cos)))))


def test_rotation_with_outliers():
    rng = np.random.default_rng(5)
    R, c, K, X, obs, n_out = _camera_problem(200, 0.35, rng)
    sol = rotation_from_correspondences(c, X, obs, K, threshold_deg=2.0)
    assert _rot_err_deg(sol.rotation, R) < 0.5
    # inliers = exactly the matches whose true angular residual is under the threshold
    b = _unit(np.concatenate([obs, np.ones((len(obs), 1))], -1) @ np.linalg.inv(K).T)
    w = _unit(X - c)
    true_ang = np.degrees(np.arccos(np.clip(((b @ R.T) * w).sum(-1), -1, 1)))
    np.testing.assert_array_equal(sol.inliers, true_ang < 2.0)
    assert sol.inliers[n_out:].all()  # every genuine match is kept
    assert int(sol.inliers[:n_out].sum()) <= 2  # random pixels rarely land within 2 degrees
    assert sol.residual_deg < 0.1
    assert sol.inlier_fraction == pytest.approx(sol.num_inliers / 200)
    # pose assembly: the camera centre and the reprojection of the inlier points
    c2w = c2w_from_rotation_centre(sol.rotation, c)
    np.testing.assert_array_equal(c2w[3], [0, 0, 0, 1.0])
    w2c = np.linalg.inv(c2w)
    pc = X @ w2c[:3, :3].T + w2c[:3, 3]
    uv = pc @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    assert float(np.median(np.linalg.norm(uv[n_out:] - obs[n_out:], axis=-1))) < 1.0


def test_rotation_weights_and_degenerate():
    rng = np.random.default_rng(6)
    R, c, K, X, obs, n_out = _camera_problem(100, 0.6, rng)  # outliers are the majority ...
    w = np.ones(100)
    w[:n_out] = 0.05  # ... but have low confidence
    sol = rotation_from_correspondences(c, X, obs, K, w)
    assert _rot_err_deg(sol.rotation, R) < 0.5
    with pytest.raises(DegenerateRotationError):
        rotation_from_correspondences(c, X[:1], obs[:1], K)
    with pytest.raises(DegenerateRotationError):  # all points along one bearing
        rotation_from_correspondences(c, c + np.array([[0, 0, 1.0], [0, 0, 2.0]]), np.array([[320.0, 240.0]] * 2), K)


def test_kabsch_proper_rotation_on_planar_data():
    """Coplanar directions admit an exact reflection too; the solver must return the rotation."""
    R = Rotation.random(random_state=11).as_matrix()
    ang = np.linspace(0, 2 * math.pi, 7)[:-1]
    src = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1)
    R_hat = kabsch_rotation(src, src @ R.T)
    np.testing.assert_allclose(R_hat, R, rtol=0, atol=1e-12)
    assert float(np.linalg.det(R_hat)) == pytest.approx(1.0)


def test_pair_rotations_equal_kabsch():
    """RANSAC's closed-form rotation of a correspondence pair is Kabsch's optimum for it."""
    from reloc.pose.solvers import _pair_rotations

    rng = np.random.default_rng(12)
    b, t = _unit(rng.normal(size=(500, 2, 3))), _unit(rng.normal(size=(500, 2, 3)))
    R, ok = _pair_rotations(b[:, 0], b[:, 1], t[:, 0], t[:, 1])
    assert ok.all()
    np.testing.assert_allclose(R, kabsch_rotation(b, t), rtol=0, atol=1e-12)
    _, ok = _pair_rotations(b[:1, 0], b[:1, 0], t[:1, 0], t[:1, 1])  # a parallel pair fixes no rotation
    assert not ok.any()
