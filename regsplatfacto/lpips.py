"""LPIPS that never downloads: built on first use, and only when torchvision's AlexNet weights are
already in the torch hub cache (torchmetrics' LPIPS would otherwise fetch them at construction)."""

from __future__ import annotations

from pathlib import Path

import torch
from nerfstudio.utils.rich_utils import CONSOLE


def alexnet_weights_path() -> Path:
    """Where torchvision looks for the AlexNet weights LPIPS uses."""
    from torchvision.models import AlexNet_Weights

    return Path(torch.hub.get_dir()) / "checkpoints" / Path(AlexNet_Weights.IMAGENET1K_V1.url).name


class OfflineLPIPS:
    """Callable like torchmetrics' `LearnedPerceptualImagePatchSimilarity(normalize=True)`; returns NaN
    (with one notice) when the weights are absent. Not an `nn.Module`: its weights stay out of checkpoints."""

    def __init__(self, *args, **kwargs):
        self._metric = None
        self._missing = False

    def __call__(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        if self._metric is None and not self._missing:
            path = alexnet_weights_path()
            if path.is_file():
                from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

                self._metric = LearnedPerceptualImagePatchSimilarity(normalize=True)
            else:
                self._missing = True
                CONSOLE.print(
                    f"[yellow]LPIPS skipped: AlexNet weights not found at {path} (no download is "
                    "attempted; put alexnet-owt-7be5be79.pth there to enable it)"
                )
        if self._missing:
            return torch.tensor(float("nan"))
        return self._metric.to(a.device)(a, b)
