"""`salad`: the SALAD model (reloc.retrieval.salad) with the published `dino_salad.ckpt`, which the
user supplies: explicit path > $RELOC_SALAD_WEIGHTS > torch hub cache. Never downloads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from reloc.retrieval.descriptors import GlobalDescriptor, to_tensor
from reloc.retrieval.salad import EVAL_SIZE, IMAGENET_MEAN, IMAGENET_STD, Salad
from reloc.retrieval.weights import find_weights, load_into, read_state_dict, sha256

SALAD_FILE = "dino_salad.ckpt"
SALAD_ENV = "RELOC_SALAD_WEIGHTS"
SALAD_HINT = (
    "This machine cannot download it. Copy dino_salad.ckpt (version v1.0.0 of the SALAD project, "
    "serizba/salad, or a torch hub cache where it was fetched before) from a machine with internet, then "
    f"pass --weights PATH or set ${SALAD_ENV} (file or folder), or put it in the torch hub cache. "
    "Without it, use an offline descriptor: --descriptor effnet_gem (package-shipped weights) or "
    "--descriptor gist (weights-free); both have lower recall."
)


def find_salad_weights(explicit: Path | None = None) -> Path:
    """Where `dino_salad.ckpt` is; raises MissingWeightsError listing the places looked."""
    return find_weights(
        SALAD_FILE, "The SALAD descriptor (DINOv2 ViT-B/14 + SALAD, 8448-d)", explicit, SALAD_ENV, SALAD_HINT
    )


def load_salad(path: Path) -> Salad:
    """A SALAD model in eval mode with the state dict at `path` (public or Lightning layout)."""
    model = Salad()
    load_into(model, read_state_dict(path), path)
    return model.eval()


class SaladDescriptor(GlobalDescriptor):
    name = "salad"

    def __init__(self, model: Salad, weights: Path, device: str = "cpu", image_size: int = EVAL_SIZE):
        self.model, self.weights, self.device = model.to(device).eval(), weights, device
        self.image_size = (image_size, image_size)  # square, aspect not kept: as SALAD's evaluation
        self.dim = model.dim
        self._sha256: str | None = None

    @classmethod
    def from_weights(cls, weights: Path | None, device: str = "cpu") -> SaladDescriptor:
        path = find_salad_weights(weights)
        return cls(load_salad(path), path, device)

    def settings(self) -> dict:
        if self._sha256 is None:
            self._sha256 = sha256(self.weights)
        return {**super().settings(), "weights": str(self.weights), "weights_sha256": self._sha256}

    @torch.no_grad()
    def describe_batch(self, images: np.ndarray) -> np.ndarray:
        return self.model(to_tensor(images, IMAGENET_MEAN, IMAGENET_STD, self.device)).cpu().numpy()
