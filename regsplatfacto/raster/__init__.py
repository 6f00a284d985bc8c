"""Differentiable Gaussian rasterization: `rasterization` dispatches to gsplat (CUDA) or the
pure-PyTorch reference (`rasterization_torch`), which follows gsplat 1.4.0's semantics;
`render_expected_depth` renders an earlier call's depth in a pass of its own."""

from .dispatch import rasterization, render_expected_depth, resolve_backend
from .reference import rasterization_torch

__all__ = ["rasterization", "rasterization_torch", "render_expected_depth", "resolve_backend"]
