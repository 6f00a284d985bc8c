"""The sync-free stand-ins against the originals they replace (torchmetrics' PSNR); the strategy's
are in tests/test_upstream.py, beside `SyncFreeDefaultStrategy`."""

import torch
from torchmetrics.image import PeakSignalNoiseRatio

from regsplatfacto.sync_free import PSNR


def test_psnr_matches_torchmetrics():
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(48, 64, 3, generator=g), torch.rand(48, 64, 3, generator=g)
    b = (a + 0.1 * (b - 0.5)).clamp(0, 1)
    ours, reference = PSNR()(b, a), PeakSignalNoiseRatio(data_range=1.0)(b, a)
    assert ours.dim() == 0 and torch.allclose(ours, reference, atol=1e-4)
