"""The sync-free stand-ins against the originals they replace (gsplat's strategy, torchmetrics' PSNR)."""

import torch
from gsplat.strategy import DefaultStrategy
from torchmetrics.image import PeakSignalNoiseRatio

from regsplatfacto.sync_free import PSNR, SyncFreeDefaultStrategy


def _blurred_conics(own: torch.Tensor, eps2d: float) -> torch.Tensor:
    """gsplat's conics `[..., 3]` (inverse of `own + eps2d I`, upper triangle) of covariances `own [..., 2, 2]`."""
    inv = torch.linalg.inv(own + eps2d * torch.eye(2))
    return torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], dim=-1)


def test_sync_free_strategy_matches_gsplat():
    """The masked gradient and view statistics equal gsplat's own `DefaultStrategy._update_state`
    (the oracle); the radius statistic is the largest own 3-sigma radius over the cameras that see a
    Gaussian, from the eigenvalues of the covariances the conics were made from."""
    g = torch.Generator().manual_seed(0)
    reference = DefaultStrategy(refine_scale2d_stop_iter=100, absgrad=False)
    ours = SyncFreeDefaultStrategy.from_strategy(reference)
    assert ours.refine_scale2d_stop_iter == 100 and isinstance(ours, DefaultStrategy)
    params = {"means": torch.zeros(500, 3)}
    for cameras in (1, 2):
        states = [reference.initialize_state(), ours.initialize_state()]
        expected = torch.zeros(500)
        for _ in range(3):  # several steps accumulate
            means2d = torch.zeros(cameras, 500, 2, requires_grad=True)
            means2d.grad = torch.randn(cameras, 500, 2, generator=g)
            shape = (cameras, 500)
            half = torch.randn(*shape, 2, 2, generator=g, dtype=torch.float64) * 4.0
            own = half @ half.transpose(-1, -2)  # [C, N, 2, 2] SPD, radii up to tens of px
            lam = torch.linalg.eigvalsh(own)[..., -1]
            seen = torch.rand(shape, generator=g) > 0.4
            radii = torch.ceil(3.0 * torch.sqrt(lam + ours.eps2d)).int() * seen  # gsplat's, blur included
            conics = torch.where(seen[..., None], _blurred_conics(own, ours.eps2d), torch.nan).float()
            info = {"width": 640, "height": 480, "n_cameras": cameras, "radii": radii, "gaussian_ids": None,
                    "means2d": means2d, "conics": conics}  # fmt: skip
            for strategy, state in zip((reference, ours), states):
                strategy._update_state(params, state, info, packed=False)
            expected = torch.maximum(expected, (3.0 * lam.sqrt() * seen).amax(0).float() / 640)
        for key in ("grad2d", "count"):
            assert torch.allclose(states[0][key], states[1][key], atol=1e-5), key
        assert torch.allclose(states[1]["radii"], expected, rtol=1e-4, atol=1e-7)
        assert (states[1]["radii"] < states[0]["radii"]).any()  # gsplat's include the blur, and round up
        assert states[1]["count"].max() > 1 and (states[1]["count"] == 0).any()


def test_screen_size_split_ignores_the_rasterizer_blur():
    """At 24x18 px (splatfacto's quarter resolution of a 96x72 image) gsplat's 2-px radius floor is
    8 % of the long side, past the 5 % split threshold: gsplat's rule splits every Gaussian in view
    at every refinement, whatever its size. Rendered by the reference rasterizer: sub-pixel
    Gaussians are no screen-size split candidates here, Gaussians of 1 px sigma (3 px, 12 %) are."""
    from regsplatfacto.raster import rasterization

    n = 40
    scales = torch.cat([torch.full((n, 3), 0.001), torch.full((n, 3), 0.1)])  # at 2 m, f = 20 px: 0.01 and 1 px sigma
    g = torch.Generator().manual_seed(3)
    means = torch.cat([0.1 * torch.rand(2 * n, 2, generator=g) - 0.05, torch.full((2 * n, 1), 2.0)], dim=1)  # near the axis
    means.requires_grad_()  # as in training: the conics carry a graph
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(2 * n, 4)
    K = torch.tensor([[[20.0, 0.0, 12.0], [0.0, 20.0, 9.0], [0.0, 0.0, 1.0]]])
    _, _, info = rasterization(means, quats, scales, torch.ones(2 * n), torch.rand(2 * n, 3, generator=g), torch.eye(4)[None], K,
                               24, 18, packed=False, backend="torch")  # fmt: skip
    info["means2d"].grad = torch.zeros_like(info["means2d"])
    assert (info["radii"] > 0).all()
    for strategy, splits_sub_pixel in ((DefaultStrategy(refine_scale2d_stop_iter=4000), True),
                                       (SyncFreeDefaultStrategy(refine_scale2d_stop_iter=4000), False)):  # fmt: skip
        state = strategy.initialize_state()
        strategy._update_state({"means": means.detach()}, state, info, packed=False)
        candidates = state["radii"] > strategy.grow_scale2d
        assert candidates[:n].all() if splits_sub_pixel else not candidates[:n].any()
        assert candidates[n:].all()
    assert torch.allclose(state["radii"] * 24, torch.cat([torch.full((n,), 0.03), torch.full((n,), 3.0)]), rtol=0.01, atol=0.005)


def test_psnr_matches_torchmetrics():
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(48, 64, 3, generator=g), torch.rand(48, 64, 3, generator=g)
    b = (a + 0.1 * (b - 0.5)).clamp(0, 1)
    ours, reference = PSNR()(b, a), PeakSignalNoiseRatio(data_range=1.0)(b, a)
    assert ours.dim() == 0 and torch.allclose(ours, reference, atol=1e-4)


def _gaussians(n: int, g: torch.Generator):
    params = torch.nn.ParameterDict({
        "means": torch.randn(n, 3, generator=g), "scales": torch.full((n, 3), -6.0),  # smaller than grow_scale3d: duplicated, not split
        "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        "opacities": torch.zeros(n, 1), "features_dc": torch.rand(n, 3, generator=g),
    })  # fmt: skip
    optimizers = {k: torch.optim.Adam([v], lr=1e-3) for k, v in params.items()}
    return params, optimizers


def test_gaussian_budget_grows_the_highest_gradients_only():
    """With `max_gaussians`, a refinement duplicates only the candidates of largest mean gradient
    that fit the budget; without it, all of them (gsplat's growth, which runs in both cases)."""
    g = torch.Generator().manual_seed(2)
    for budget, grown in ((0, 300), (1100, 100), (900, 0)):
        params, optimizers = _gaussians(1000, g)
        strategy = SyncFreeDefaultStrategy(max_gaussians=budget, grow_grad2d=2e-4)
        state = strategy.initialize_state(scene_scale=1.0)
        grads = torch.rand(1000, generator=g) * 1e-4  # below the threshold ...
        hot = torch.randperm(1000, generator=g)[:300]
        grads[hot] = 3e-4 + torch.rand(300, generator=g) * 1e-3  # ... but for 300 candidates
        state.update(grad2d=grads * 2, count=torch.full((1000,), 2.0))  # mean = grads
        before = params["means"].detach().clone()
        n_dupli, n_split = strategy._grow_gs(params, optimizers, state, step=600)
        assert (n_dupli, n_split) == (grown, 0) and len(params["means"]) == 1000 + grown
        copies = params["means"][1000:].detach()  # duplicates are appended as exact copies
        expected = before[hot[grads[hot].argsort(descending=True)[:grown]]]
        assert torch.equal(copies[copies[:, 0].argsort()], expected[expected[:, 0].argsort()])
