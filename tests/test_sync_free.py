"""The sync-free stand-ins against the originals they replace (gsplat's strategy, torchmetrics' PSNR)."""

import torch
from gsplat.strategy import DefaultStrategy
from torchmetrics.image import PeakSignalNoiseRatio

from regsplatfacto.sync_free import PSNR, SyncFreeDefaultStrategy


def test_sync_free_strategy_matches_gsplat():
    """The masked statistics equal gsplat's own `DefaultStrategy._update_state` (the oracle). With
    several cameras gsplat keeps the radius of whichever camera writes last (its code says a
    scatter-max is meant); ours is that max, so there it is compared as >=."""
    g = torch.Generator().manual_seed(0)
    reference = DefaultStrategy(refine_scale2d_stop_iter=100, absgrad=False)
    ours = SyncFreeDefaultStrategy.from_strategy(reference)
    assert ours.refine_scale2d_stop_iter == 100 and isinstance(ours, DefaultStrategy)
    params = {"means": torch.zeros(500, 3)}
    for cameras in (1, 2):
        states = [reference.initialize_state(), ours.initialize_state()]
        for _ in range(3):  # several steps accumulate
            means2d = torch.zeros(cameras, 500, 2, requires_grad=True)
            means2d.grad = torch.randn(cameras, 500, 2, generator=g)
            shape = (cameras, 500)
            radii = torch.randint(0, 30, shape, generator=g, dtype=torch.int32) * (torch.rand(shape, generator=g) > 0.4)
            info = {"width": 640, "height": 480, "n_cameras": cameras, "radii": radii, "gaussian_ids": None,
                    "means2d": means2d}  # fmt: skip
            for strategy, state in zip((reference, ours), states):
                strategy._update_state(params, state, info, packed=False)
        for key in ("grad2d", "count"):
            assert torch.allclose(states[0][key], states[1][key], atol=1e-5), key
        if cameras == 1:
            assert torch.equal(states[0]["radii"], states[1]["radii"])
        else:
            assert (states[1]["radii"] >= states[0]["radii"]).all()
        assert states[1]["count"].max() > 1 and (states[1]["count"] == 0).any()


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
