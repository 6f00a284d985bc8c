"""Differentiable Gaussian rasterization: `rasterization` dispatches to gsplat (CUDA) or the
pure-PyTorch reference (`rasterization_torch`), which follows gsplat 1.4.0's semantics."""

from .dispatch import rasterization, resolve_backend
from .reference import rasterization_torch

__all__ = ["rasterization", "rasterization_torch", "resolve_backend"]
