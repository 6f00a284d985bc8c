"""The fused stand-ins against the originals they replace: pytorch_msssim's SSIM (as splatfacto
builds it) and torch's default Adam."""

import contextlib

import pytest
import torch
from pytorch_msssim import SSIM

from regsplatfacto.fused import FusedAdamOptimizerConfig, FusedSSIM


@pytest.mark.parametrize("shape", [(1, 3, 128, 172), (2, 3, 18, 24), (1, 3, 8, 30)])
def test_fused_ssim_matches_pytorch_msssim(shape):
    """Value and gradient equal splatfacto's SSIM, also where an axis is shorter than the window
    (pytorch_msssim then skips filtering along it, with a warning)."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(shape, generator=g, requires_grad=True)
    y = (x.detach() + 0.2 * torch.randn(shape, generator=g)).clamp(0, 1)
    with pytest.warns(UserWarning) if min(shape[2:]) < 11 else contextlib.nullcontext():
        reference = SSIM(data_range=1.0, size_average=True, channel=shape[1])(x, y)
    (ref_grad,) = torch.autograd.grad(reference, x)
    ours = FusedSSIM(data_range=1.0)(x, y)
    (grad,) = torch.autograd.grad(ours, x)
    assert ours.dim() == 0 and abs(float(ours - reference)) < 1e-6 and 0.1 < float(ours) < 0.99
    assert float((grad - ref_grad).norm() / ref_grad.norm()) < 1e-5


def test_fused_ssim_rejects_mismatched_batches():
    with pytest.raises(ValueError, match="one shape"):
        FusedSSIM()(torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 17))


def test_fused_adam_takes_the_default_adams_steps():
    """splatfacto's settings (eps 1e-15) through the fused kernel: the same parameters after 20
    steps of random gradients as torch's single-tensor Adam."""
    g = torch.Generator().manual_seed(1)
    start = torch.randn(1000, 3, generator=g)
    p, q = torch.nn.Parameter(start.clone()), torch.nn.Parameter(start.clone())
    fused = FusedAdamOptimizerConfig(lr=1e-2, eps=1e-15).setup([p])
    plain = torch.optim.Adam([q], lr=1e-2, eps=1e-15, foreach=False)
    assert fused.defaults["fused"] is True
    for _ in range(20):
        grad = torch.randn(1000, 3, generator=g)
        p.grad, q.grad = grad.clone(), grad.clone()
        fused.step()
        plain.step()
    assert float((q.detach() - start).abs().max()) > 0.05  # the steps moved the parameters
    assert float((p - q).abs().max()) < 1e-5
