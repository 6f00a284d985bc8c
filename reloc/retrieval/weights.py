"""Finding and reading model weights on this machine only: nothing is ever downloaded.

Lookup order for a weights file: an explicit path, then an environment variable (a file, or a
folder holding the file), then the torch hub cache (`$TORCH_HOME/hub/checkpoints/`, default
`~/.cache/torch/hub/checkpoints/`), where a machine that once ran torch.hub keeps it. Copying that
folder from an online machine is the offline install.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch

# Keys a checkpoint may hold that inference does not use (DINOv2's masked-training token).
BENIGN_EXTRA_KEYS = ("backbone.model.mask_token",)


class MissingWeightsError(FileNotFoundError):
    """A weights file is not on this machine; the message lists every place looked."""


class WeightsFormatError(ValueError):
    """A weights file exists but does not hold the expected state dict."""


def hub_checkpoint_dir() -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints"


def find_weights(filename: str, what: str, explicit: Path | None, env_var: str, hint: str) -> Path:
    """The weights file `filename`, looked up in order: `explicit`, `$env_var` (file or folder),
    the torch hub cache. Raises `MissingWeightsError` naming each place and `hint` (what to do)."""
    looked = []
    if explicit is not None:
        path = Path(explicit).expanduser()
        if path.is_file():
            return path
        # An explicit path that is wrong is an error of its own: never fall through to other places.
        raise MissingWeightsError(f"{what}: the weights file given, {path}, does not exist.\n{hint}")
    looked.append("explicit path (--weights): not given")
    env = os.environ.get(env_var)
    if env:
        path = Path(env).expanduser()
        path = path / filename if path.is_dir() else path
        if path.is_file():
            return path
        looked.append(f"${env_var}: {path} (missing)")
    else:
        looked.append(f"${env_var}: not set")
    cached = hub_checkpoint_dir() / filename
    if cached.is_file():
        return cached
    looked.append(f"torch hub cache: {cached} (missing)")
    places = "\n".join(f"  - {line}" for line in looked)
    raise MissingWeightsError(
        f"{what} needs the weights file '{filename}', which is never downloaded. Looked in:\n{places}\n{hint}"
    )


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A plain state dict from `path`; a Lightning checkpoint's `state_dict` is unwrapped and its
    `model.` prefix removed (what a local training run of SALAD writes)."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise WeightsFormatError(f"{path}: cannot be read as a torch state dict ({err})") from err
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = {k.removeprefix("model."): v for k, v in obj["state_dict"].items()}
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise WeightsFormatError(f"{path}: not a state dict of tensors")
    return obj


def load_into(model: torch.nn.Module, state: dict[str, torch.Tensor], path: Path) -> None:
    """Load `state` into `model` strictly, except for `BENIGN_EXTRA_KEYS`; names the missing,
    unexpected and mis-shaped keys on failure."""
    state = {k: v for k, v in state.items() if k not in BENIGN_EXTRA_KEYS}
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in state and state[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        show = lambda keys: ", ".join(keys[:8]) + (f" … ({len(keys)} in all)" if len(keys) > 8 else "")
        raise WeightsFormatError(
            f"{path}: does not match the model: missing [{show(missing)}], "
            f"unexpected [{show(unexpected)}], shape mismatches [{show(shapes)}]"
        )
    model.load_state_dict(state)
