"""MVSAnywhere (Izquierdo et al., CVPR 2025) as a `reloc-mvs` backend.

MVSAnywhere (MVSA) is licensed for **non-commercial use only**. We neither vendor nor copy its
code: this module calls the `mvsanywhere` package that the user installed from their own checkout
of nianticlabs/mvsanywhere, with their own checkpoint. Nothing is ever downloaded: building the
model normally fetches DINOv2 (twice) and an antialiased ResNet-18 (all then overwritten by the
checkpoint), so construction runs with those loaders patched to build untrained networks locally,
and any other URL fetch raises `DownloadRefused`.

The API used was read at nianticlabs/mvsanywhere 798d25b (paths under `src/mvsanywhere/`):
- `options.OptionsHandler().parse_and_merge_options(config_filepaths=..., ignore_cl_args=True)`
  turns `configs/models/mvsanywhere_model.yaml` (the "hero" config) into an `Options`;
- `experiment_modules/sr_depth_model.py:DepthModel(opts)` builds the network, and its
  `forward(phase, cur_data, src_data, unbatched_matching_encoder_forward, return_mask,
  num_refinement_steps, estimate_depth_range)` runs it;
- `utils/model_utils.py:load_model_inference` is the upstream loader. It tries
  `DepthModel.load_from_checkpoint`, which builds the network from the training `Options` saved in
  the checkpoint, and falls back to `DepthModel(opts)` + `load_state_dict(ckpt["state_dict"])`.
  Either way it then calls `depth_decoder.set_prediction_scale` with the config's value. We do the
  same in our own code: the config's options, overlaid with the checkpoint's training options, then
  the weights and the config's prediction scale. The difference is that we call `torch.load` with
  `map_location="cpu"` and `weights_only=False` ourselves. Upstream's bare `torch.load` (and
  Lightning's loader, depending on versions) can fail on CPU-only machines or, since torch 2.6, on
  the pickled `Options`. We also skip the `DataParallel` wrapper.

Conventions (checked in the sources, so no half-pixel shifts anywhere):
- Pixels: MVSA back-projects pixel centres at `index + 0.5` (`utils/geometry_utils.py:
  BackprojectDepth`). It samples with `grid_sample(2 x / W - 1, align_corners=False)` (the cost
  volumes) and scales K row-wise by size ratios (`datasets/nerfstudio_dataset.py:load_intrinsics`).
  That is exactly our convention, so resizing an image by (sx, sy) with `align_corners=False`
  resampling maps K to diag(sx, sy, 1) K.
- Poses: `world_T_cam_b44` is camera-to-world and `cam_T_world_b44` its inverse, with OpenCV camera
  axes (MVSA's nerfstudio loader flips OpenGL to OpenCV). Our `c2w_cv` is already that, with the
  submap frame as MVSA's world. The SimpleRecon README that MVSA inherits asks for a ScanNet-like
  world frame "since we include ray information as part of metadata". At 798d25b, though, every
  input the network sees is relative: `src_cam_T_cur_cam`, `cur_cam_T_src_cam`, and rays expressed
  in the reference camera (`modules/view_agnostic_feature_volume.py`, `modules/feature_volume.py`).
  So any shared world frame works, our submap frame included. It must be **metric**: the depth
  comes out in the units of the pose translations, and the heuristic depth range
  (`get_heuristic_depth_range`) is built from the baselines.
- Sources: the view-agnostic volume of the hero model softmax-weights the source views and the dot
  volume averages them, so any number N >= 1 is accepted. The RMVD wrapper
  (`experiment_modules/rmvd_mvsa.py`) passes however many views a benchmark gives. We therefore pass
  the sources as given, with no repetition, capped at the 7 the model was trained with. Only the
  SimpleRecon-style `mlp_feature_volume`, which concatenates views into its MLP input, needs exactly
  `model_num_views - 1` sources; for it we repeat the sources cyclically.
- Outputs at `prediction_scale` 1 (hero config): `depth_pred_s0_b1hw` [B, 1, H, W] is the z-depth
  and `sky_pred_s0_b1hw` [B, 1, H, W] a sigmoid sky probability. `overall_mask_bhw` [B, H/4, W/4]
  marks reference pixels whose ray, at the far plane, lands in front of and inside (2 px margin) at
  least one source view. The dot cost volume returns `None` for it. There is no confidence map.

Install (the user's side; needs the checkout and the checkpoint from the MVSAnywhere README):
    pip install -e /path/to/mvsanywhere    # with kornia==0.6.7; DINOv2 code pinned at or before b48308a
    export RELOC_MVSA_CHECKPOINT=/path/to/mvsanywhere_hero.ckpt
    export RELOC_MVSA_DINOV2_REPO=/path/to/dinov2   # a local facebookresearch/dinov2 checkout
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
import torch.utils.model_zoo

from reloc.mvs.backend import DepthPrediction, SceneBounds, View, scale_intrinsics
from splatmap.camera import invert_rigid

ENV_CHECKPOINT = "RELOC_MVSA_CHECKPOINT"
ENV_CONFIG = "RELOC_MVSA_CONFIG"
ENV_DINOV2 = "RELOC_MVSA_DINOV2_REPO"
HERO_CONFIG = Path("configs") / "models" / "mvsanywhere_model.yaml"
DINOV2_HUB_REPO = "facebookresearch/dinov2"
DINOV2_LAST_GOOD_COMMIT = "b48308a"

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MATCHING_SCALE = 0.25
MAX_SOURCES = 7  # the hero model was trained on tuples of 1 reference + 7 sources
TRAINED_IMAGE_SIZE = (640, 480)  # (width, height) of the hero config

INSTALL_HINT = (
    "MVSAnywhere is licensed for non-commercial use only, so this project does not ship or "
    "install it. Install it from your own checkout of nianticlabs/mvsanywhere: "
    "`pip install -e /path/to/mvsanywhere`, with kornia 0.6.x (kornia>=0.7 breaks its "
    "torch.jit-scripted pyrdown). Its DINOv2 code must be facebookresearch/dinov2 at or before "
    f"{DINOV2_LAST_GOOD_COMMIT}: later commits make `Attention.attn_drop` a float, which MVSA's "
    "`use_memeffattn_in_model` cannot assign."
)

_GEOMETRY_BUFFERS = ("pix_coords_13N", "linear_ramp_1d11", ".eps")  # size-dependent constants, rebuilt by MVSA
_HUB_LOAD = torch.hub.load  # the real one, captured before any patching


class MVSAnywhereUnavailable(RuntimeError):
    """MVSAnywhere cannot run here: the package, its pinned dependencies, a checkpoint or local DINOv2
    code is missing."""


class MVSAnywhereCheckpointNotFound(MVSAnywhereUnavailable):
    """No MVSAnywhere checkpoint was given or found; none is ever downloaded."""


class DownloadRefused(MVSAnywhereUnavailable):
    """Something tried to fetch a URL while the MVSAnywhere model was being built."""


# --------------------------------------------------------------------------------------------
# Pure conversions between our views and MVSA's tensors (no mvsanywhere needed)
# --------------------------------------------------------------------------------------------


def image_size_of(view: View) -> tuple[int, int]:
    """(width, height) of a view's image."""
    h, w = view.image.shape[:2]
    return int(w), int(h)


def matching_intrinsics(
    K: np.ndarray, image_size: tuple[int, int], model_size: tuple[int, int], matching_scale: float = MATCHING_SCALE
) -> tuple[np.ndarray, np.ndarray]:
    """4x4 `K_matching_b44` and `invK_matching_b44`, float64, for the matching-feature grid.

    K `[3, 3]` belongs to an image of `image_size` (w, h). The model sees that image at `model_size`
    and matches at `model_size * matching_scale` (160x120 for the hero config), as in
    MVSA's `load_intrinsics`.
    """
    grid = (int(model_size[0] * matching_scale), int(model_size[1] * matching_scale))
    K44 = np.eye(4)
    K44[:3, :3] = scale_intrinsics(K, image_size, grid)
    return K44, np.linalg.inv(K44)


def mvsa_extrinsics(c2w_cv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(`cam_T_world_b44`, `world_T_cam_b44`), float64 `[4, 4]`, from our camera-to-submap pose.

    `c2w_cv` maps OpenCV camera coordinates (x right, y down, z forward) to the submap frame, which
    serves as MVSA's world. `cam_T_world` is its rigid inverse, so a point in front of the camera
    has z > 0 in `cam_T_world @ X_world`.
    """
    world_T_cam = np.asarray(c2w_cv, dtype=np.float64)
    return invert_rigid(world_T_cam), world_T_cam.copy()


def imagenet_normalize(image_b3hw: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] `[..., 3, H, W]` to ImageNet-normalised values (MVSA's `imagenet_normalize`)."""
    mean = image_b3hw.new_tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = image_b3hw.new_tensor(IMAGENET_STD).view(3, 1, 1)
    return (image_b3hw - mean) / std


def resize_image(image: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """`[H, W, 3]` float RGB in [0, 1] to a `[3, h, w]` float32 tensor at `size` (w, h).

    Bilinear with `align_corners=False`, which matches `scale_intrinsics`. The filter is
    antialiased when shrinking, like MVSA's PIL bilinear resize.
    """
    x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32)).permute(2, 0, 1)[None]
    if x.shape[-2:] != (size[1], size[0]):
        x = F.interpolate(x, size=(size[1], size[0]), mode="bilinear", align_corners=False, antialias=True)
    return x[0].clamp(0.0, 1.0)


def view_tensors(
    view: View, model_size: tuple[int, int], matching_scale: float = MATCHING_SCALE
) -> dict[str, torch.Tensor]:
    """One view as MVSA's per-frame tensors (unbatched, float32).

    Returns `image_b3hw` [3, h, w] (ImageNet-normalised, at `model_size` (w, h)),
    `K_matching_b44` / `invK_matching_b44` [4, 4] and `cam_T_world_b44` / `world_T_cam_b44` [4, 4].
    """
    K44, invK44 = matching_intrinsics(view.K, image_size_of(view), model_size, matching_scale)
    cam_T_world, world_T_cam = mvsa_extrinsics(view.c2w_cv)
    as_t = lambda a: torch.from_numpy(np.asarray(a, dtype=np.float32))
    return {
        "image_b3hw": imagenet_normalize(resize_image(view.image, model_size)),
        "K_matching_b44": as_t(K44),
        "invK_matching_b44": as_t(invK44),
        "cam_T_world_b44": as_t(cam_T_world),
        "world_T_cam_b44": as_t(world_T_cam),
    }


def build_mvsa_batch(
    ref: View, sources: Sequence[View], model_size: tuple[int, int], matching_scale: float = MATCHING_SCALE
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """`(cur_data, src_data)` for `DepthModel.forward`, batch size 1.

    `cur_data` holds the reference view's tensors with a leading batch dim: `image_b3hw` [1, 3, h, w]
    and the four matrices as [1, 4, 4]. `src_data` holds the same keys with the N sources stacked
    after the batch dim: `image_b3hw` [1, N, 3, h, w] and the matrices as [1, N, 4, 4]. This is the
    layout MVSA's dataloader collates (`GenericMVSDataset.stack_src_data`).
    """
    if not sources:
        raise ValueError(f"{ref.name}: MVSAnywhere needs at least one source view")
    cur = {k: v[None] for k, v in view_tensors(ref, model_size, matching_scale).items()}
    per_src = [view_tensors(s, model_size, matching_scale) for s in sources]
    src = {k: torch.stack([t[k] for t in per_src])[None] for k in cur}
    return cur, src


def cycle_sources(sources: Sequence[View], n: int) -> list[View]:
    """Exactly n sources: the first n, or all of them repeated cyclically (only for fixed-N volumes)."""
    if not sources:
        raise ValueError("no source views to repeat")
    return [sources[i % len(sources)] for i in range(n)]


def resize_nearest(x: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    """Nearest-neighbour resize of `[H, W]` to `size_hw` (h, w), pixel-centre aligned.

    This is `nearest-exact`: output pixel centre (i + 0.5) reads input index floor((i + 0.5) * H / h).
    Legacy `nearest`, which run_demo uses, reads floor(i * H / h) and shifts the map by up to half an
    output pixel.
    """
    if tuple(x.shape[-2:]) == tuple(size_hw):
        return x
    y = F.interpolate(x[None, None].float(), size=size_hw, mode="nearest-exact")[0, 0]
    return y.to(x.dtype) if x.dtype != torch.bool else y > 0.5


def prediction_from_outputs(
    outputs: dict[str, Any], size_hw: tuple[int, int], sky_threshold: float = 0.5
) -> DepthPrediction:
    """MVSA's output dict (batch element 0) to a `DepthPrediction` at `size_hw` (h, w), the reference's resolution.

    Depth (`depth_pred_s0_b1hw` [1, 1, h', w']), sky probability (`sky_pred_s0_b1hw`, same shape)
    and source coverage (`overall_mask_bhw` [1, h'/4, w'/4]) are each resized by nearest neighbour,
    so no depth is ever blended across an edge. Valid means covered, not sky, finite and > 0.
    Invalid pixels get depth 0. A missing sky map or coverage mask (decoders without a sky head, the
    dot cost volume) counts as "no sky" or "covered".
    """
    depth = resize_nearest(outputs["depth_pred_s0_b1hw"][0, 0].detach().float().cpu(), size_hw)
    valid = torch.isfinite(depth) & (depth > 0)
    sky = outputs.get("sky_pred_s0_b1hw")
    if sky is not None:
        valid &= resize_nearest(sky[0, 0].detach().float().cpu(), size_hw) < sky_threshold
    mask = outputs.get("overall_mask_bhw")
    if mask is not None:
        valid &= resize_nearest(mask[0].detach().cpu().bool(), size_hw)
    depth = torch.where(valid, depth, torch.zeros_like(depth))
    return DepthPrediction(depth=depth.numpy().astype(np.float32), valid=valid.numpy())


# --------------------------------------------------------------------------------------------
# Locating the user's installation (no import of mvsanywhere at module import time)
# --------------------------------------------------------------------------------------------


def resolve_checkpoint(checkpoint: Path | None) -> Path:
    """The checkpoint: the argument, else `$RELOC_MVSA_CHECKPOINT`. Raises
    `MVSAnywhereCheckpointNotFound`, listing both.

    An explicit argument that is not a file is an error, not a cue to look elsewhere.
    """
    env = os.environ.get(ENV_CHECKPOINT)
    chosen = checkpoint if checkpoint is not None else env
    if chosen and Path(chosen).expanduser().is_file():
        return Path(chosen).expanduser()
    arg_state = "not given" if checkpoint is None else f"{checkpoint} (not a file)"
    if not env:
        env_state = "unset"
    elif checkpoint is not None:
        env_state = f"{env} (ignored: the argument takes precedence)"
    else:
        env_state = f"{env} (not a file)"
    raise MVSAnywhereCheckpointNotFound(
        f"no MVSAnywhere checkpoint. Looked at: the `checkpoint` argument: {arg_state}; ${ENV_CHECKPOINT}: "
        f"{env_state}. Nothing is downloaded. Get mvsanywhere_hero.ckpt (non-commercial licence) as the "
        f"nianticlabs/mvsanywhere README says, then pass `checkpoint=` or set ${ENV_CHECKPOINT}."
    )


def _package_dirs(name: str = "mvsanywhere") -> list[Path]:
    """Directories of an installed (possibly namespace or editable) package, without importing it."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return []
    if spec is None or spec.submodule_search_locations is None:
        return []
    return [Path(p) for p in spec.submodule_search_locations]


def resolve_config(config_file: Path | None) -> Path:
    """The model config yaml: the argument, else `$RELOC_MVSA_CONFIG`, else the hero config of the installed checkout.

    The repository keeps `configs/models/mvsanywhere_model.yaml` at its root, next to `src/`. An
    editable install of the checkout therefore finds it two levels above the package directory
    `src/mvsanywhere`. A copy inside the package directory is also accepted.
    """
    looked = []
    for label, candidate in (("`config_file` argument", config_file), (f"${ENV_CONFIG}", os.environ.get(ENV_CONFIG))):
        if candidate:
            path = Path(candidate).expanduser()
            if path.is_file():
                return path
            raise MVSAnywhereUnavailable(f"the MVSAnywhere config from the {label} is not a file: {path}")
        looked.append(f"{label}: not given")
    packages = _package_dirs()
    if not packages:
        looked.append("the hero config of the installed mvsanywhere: package not importable")
    for pkg in packages:
        for path in (pkg / HERO_CONFIG, pkg.parent.parent / HERO_CONFIG):
            if path.is_file():
                return path
            looked.append(f"{path} (absent)")
    raise MVSAnywhereUnavailable("no MVSAnywhere model config. Looked at: " + "; ".join(looked))


@dataclass(frozen=True)
class _MVSA:
    """The parts of the installed mvsanywhere package that we call."""

    options: ModuleType
    DepthModel: type


def import_mvsanywhere() -> _MVSA:
    """Import the user's mvsanywhere, or raise `MVSAnywhereUnavailable` saying how to install it."""
    try:
        importlib.import_module("mvsanywhere")
    except ModuleNotFoundError as e:
        if (e.name or "mvsanywhere").split(".")[0] == "mvsanywhere":
            raise MVSAnywhereUnavailable(f"the `mvsanywhere` package is not importable. {INSTALL_HINT}") from e
        raise MVSAnywhereUnavailable(f"importing mvsanywhere failed: {e}. {INSTALL_HINT}") from e
    try:
        options = importlib.import_module("mvsanywhere.options")
        depth_model = importlib.import_module("mvsanywhere.experiment_modules.sr_depth_model").DepthModel
    except Exception as e:  # a missing dependency or a version trap (kornia, lightning, timm ...)
        raise MVSAnywhereUnavailable(
            f"mvsanywhere is importable but its model is not ({type(e).__name__}: {e}). {INSTALL_HINT}"
        ) from e
    return _MVSA(options=options, DepthModel=depth_model)


def dinov2_builder(dinov2_repo: Path | None = None) -> Callable[[str], torch.nn.Module]:
    """A function `name -> untrained DINOv2 backbone` that needs no network.

    It looks, in order, at the `dinov2_repo` argument, `$RELOC_MVSA_DINOV2_REPO` (a local checkout
    with hubconf.py), an importable `dinov2` package, and torch hub's cache of
    facebookresearch/dinov2. The weights do not matter, since the MVSA checkpoint overwrites them.
    The code does: use dinov2 at or before b48308a.
    """
    looked = []
    for label, candidate in (("`dinov2_repo` argument", dinov2_repo), (f"${ENV_DINOV2}", os.environ.get(ENV_DINOV2))):
        if candidate:
            repo = Path(candidate).expanduser()
            if not (repo / "hubconf.py").is_file():
                raise MVSAnywhereUnavailable(f"the DINOv2 checkout from the {label} has no hubconf.py: {repo}")
            return lambda name: _HUB_LOAD(str(repo), name, source="local", pretrained=False)
        looked.append(f"{label}: not given")
    if _package_dirs("dinov2"):
        return lambda name: getattr(importlib.import_module("dinov2.hub.backbones"), name)(pretrained=False)
    looked.append("an importable `dinov2` package: none")
    cached = Path(torch.hub.get_dir()) / "facebookresearch_dinov2_main"
    if (cached / "hubconf.py").is_file():
        return lambda name: _HUB_LOAD(str(cached), name, source="local", pretrained=False)
    looked.append(f"torch hub cache: {cached} (absent)")
    raise MVSAnywhereUnavailable(
        "MVSAnywhere builds two DINOv2 ViT-B/14 backbones, and we never download code or weights. "
        f"Point `dinov2_repo=` or ${ENV_DINOV2} at a local facebookresearch/dinov2 checkout "
        f"(at or before {DINOV2_LAST_GOOD_COMMIT}). Looked at: " + "; ".join(looked)
    )


@contextlib.contextmanager
def _patched(obj: Any, name: str, value: Any) -> Iterator[None]:
    original = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, original)


def _refuse_download(*args: Any, **kwargs: Any) -> Any:
    what = args[0] if args else kwargs.get("url", kwargs)
    raise DownloadRefused(f"refusing to download {what!r} while building MVSAnywhere: everything must be local")


def _without_pretrained(factory: Callable[..., Any]) -> Callable[..., Any]:
    """`factory` with its `pretrained` argument (first positional or keyword) forced to False."""

    def build(pretrained: bool = False, *args: Any, **kwargs: Any) -> Any:
        kwargs.pop("pretrained", None)
        return factory(False, *args, **kwargs)

    return build


@contextlib.contextmanager
def offline_model_construction(build_dinov2: Callable[[str], torch.nn.Module]) -> Iterator[None]:
    """Within this context, building an MVSA `DepthModel` touches no network.

    - `torch.hub.load('facebookresearch/dinov2', name)` (MVSA's `DINOv2` and `ViTCVEncoder`) calls
      `build_dinov2(name)`; loading from any other hub repository raises `DownloadRefused`;
    - `antialiased_cnns.resnet*` (MVSA's `ResnetMatchingEncoder`) are built with pretrained=False;
    - torch's URL loaders (`load_state_dict_from_url`, `download_url_to_file`, `model_zoo.load_url`
      and `torch.hub.urlopen`, which they all end in) raise `DownloadRefused`.
    Everything is restored on exit.
    """

    def hub_load(repo_or_dir: str, model: str, *args: Any, **kwargs: Any) -> Any:
        if str(repo_or_dir).split(":")[0].rstrip("/") == DINOV2_HUB_REPO:
            return build_dinov2(model)
        raise DownloadRefused(f"refusing torch.hub.load({repo_or_dir!r}, {model!r}) while building MVSAnywhere")

    patches = [
        (torch.hub, "load", hub_load),
        (torch.hub, "load_state_dict_from_url", _refuse_download),
        (torch.hub, "download_url_to_file", _refuse_download),
        (torch.hub, "urlopen", _refuse_download),
        (torch.utils.model_zoo, "load_url", _refuse_download),
    ]
    antialiased = sys.modules.get("antialiased_cnns")
    if antialiased is None and importlib.util.find_spec("antialiased_cnns") is not None:
        antialiased = importlib.import_module("antialiased_cnns")
    if antialiased is not None:
        for name in ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152"):
            if hasattr(antialiased, name):
                patches.append((antialiased, name, _without_pretrained(getattr(antialiased, name))))
    with contextlib.ExitStack() as stack:
        for obj, name, value in patches:
            if hasattr(obj, name):  # e.g. torch.hub.urlopen is an implementation detail
                stack.enter_context(_patched(obj, name, value))
        yield


def read_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any] | None]:
    """(weights, training options) of a Lightning checkpoint, or (weights, None) for a bare state_dict, on the CPU.

    The training options are the attributes of the `Options` that `DepthModel.save_hyperparameters()`
    stored under `hyper_parameters["opts"]`. Upstream's `load_from_checkpoint` builds the model
    from them. `weights_only=False` is needed to unpickle that `Options`, and it trusts the user's
    own file, as `load_model_inference` does.
    """
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else ckpt
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise MVSAnywhereUnavailable(f"{path}: not a checkpoint with a state_dict")
    hyper = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    trained = getattr(hyper.get("opts"), "__dict__", None) if isinstance(hyper, dict) else None
    return {k.removeprefix("module."): v for k, v in state.items()}, (dict(trained) if trained else None)


def load_weights(model: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Load `state` into `model`. Only MVSA's size-dependent geometry buffers may differ.

    Those buffers are pixel grids and depth ramps that the cost volume rebuilds when the input size
    changes. Any other missing or unexpected key means the config does not match the checkpoint.
    """
    own = model.state_dict()
    geometry = lambda k: k.endswith(_GEOMETRY_BUFFERS)
    state = {k: v for k, v in state.items() if not (geometry(k) and k in own and own[k].shape != v.shape)}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not geometry(k)]
    if missing or unexpected:
        raise MVSAnywhereUnavailable(
            f"{source} does not fit the model built from the config: {len(missing)} missing keys "
            f"(e.g. {missing[:3]}), {len(unexpected)} unexpected keys (e.g. {list(unexpected)[:3]}). "
            "Use the config that belongs to the checkpoint (hero: mvsanywhere_model.yaml, "
            "dot: mvsanywhere_dot_model.yaml)."
        )


# --------------------------------------------------------------------------------------------
# The backend
# --------------------------------------------------------------------------------------------


class MVSAnywhereBackend:
    """Metric z-depth of a reference keyframe from up to 7 posed source keyframes, by MVSAnywhere.

    Construction imports the user's `mvsanywhere` and builds the model offline. Then `predict`
    resizes the views to `image_size`, runs MVSA's `DepthModel.forward` (with its own depth-range
    heuristic and one refinement pass, as run_demo.py does) and maps depth, sky and coverage back to
    the reference's resolution.
    """

    name = "mvsanywhere"

    def __init__(
        self,
        checkpoint: Path | None = None,
        config_file: Path | None = None,
        device: str | None = None,
        image_size: tuple[int, int] = TRAINED_IMAGE_SIZE,
        *,
        dinov2_repo: Path | None = None,
        max_sources: int = MAX_SOURCES,
        fast_cost_volume: bool = True,
        num_refinement_steps: int = 1,
        use_depth_range: bool = False,
        sky_threshold: float = 0.5,
        amp_dtype: torch.dtype | None = None,
        model: torch.nn.Module | None = None,
    ) -> None:
        """
        checkpoint: MVSA Lightning checkpoint; default `$RELOC_MVSA_CHECKPOINT`.
        config_file: its model config yaml; default `$RELOC_MVSA_CONFIG`, else the hero config of
            the installed checkout.
        device: "cuda" when available, else "cpu".
        image_size: (width, height) the model sees; both must be multiples of 16, because DINOv2's
            tokens sit on a 1/16 grid. The hero model was trained at 640x480.
        dinov2_repo: a local facebookresearch/dinov2 checkout (see `dinov2_builder`).
        max_sources: sources used per reference, best first.
        fast_cost_volume: MVSA's batched cost volume. On an H200 (our probe) it took ~80 ms and
            ~20 GB per frame in fp32, against ~240 ms and ~4 GB without it.
        num_refinement_steps: extra passes that narrow the depth range to the predicted quantiles.
        use_depth_range: pass `predict`'s LiDAR depth range as the initial range instead of MVSA's
            baseline heuristic (off by default: MVSA was evaluated with its heuristic).
        sky_threshold: sky probability at or above which a pixel is invalid.
        amp_dtype: e.g. torch.bfloat16 for autocast (~5 GB instead of ~20 GB). Our own variant,
            not MVSA's evaluated setting.
        model: an already-built `DepthModel`, or a stand-in with its forward signature. When given,
            nothing is imported, resolved or loaded.
        """
        w, h = image_size
        if w % 16 or h % 16:
            raise ValueError(f"MVSAnywhere image_size must be multiples of 16, got {image_size}")
        self.image_size = (int(w), int(h))
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.max_sources = max_sources
        self.fast_cost_volume = fast_cost_volume
        self.num_refinement_steps = num_refinement_steps
        self.use_depth_range = use_depth_range
        self.sky_threshold = sky_threshold
        self.amp_dtype = amp_dtype
        self.matching_scale = MATCHING_SCALE
        self.fixed_num_sources: int | None = None  # set for volumes that need exactly N sources
        self.checkpoint: Path | None = None
        self.config_file: Path | None = None
        if model is None:
            model = self._build(checkpoint, config_file, dinov2_repo)
        self.model = model.to(self.device).eval()

    def _build(self, checkpoint: Path | None, config_file: Path | None, dinov2_repo: Path | None) -> torch.nn.Module:
        # Cheapest checks first: a missing checkpoint is reported without importing anything.
        self.checkpoint = resolve_checkpoint(checkpoint)
        mvsa = import_mvsanywhere()
        self.config_file = resolve_config(config_file)
        handler = mvsa.options.OptionsHandler()
        handler.parse_and_merge_options(config_filepaths=str(self.config_file), ignore_cl_args=True)
        opts = handler.options
        prediction_scale = float(opts.prediction_scale)
        state, trained_opts = read_checkpoint(self.checkpoint)
        # Like upstream's load_from_checkpoint: build the network the checkpoint was trained as (the
        # config's values fill in anything an older checkpoint lacks), then apply inference settings.
        for key, value in (trained_opts or {}).items():
            if key not in ("datasets", "val_datasets"):
                setattr(opts, key, value)
        opts.load_weights_from_checkpoint = str(self.checkpoint)
        opts.fast_cost_volume = self.fast_cost_volume
        opts.da_weights_path = None  # Depth-Anything init is for training; the checkpoint has all weights
        self.matching_scale = float(opts.matching_scale)
        if opts.feature_volume_type == "mlp_feature_volume":
            self.fixed_num_sources = int(opts.model_num_views) - 1
        build_dinov2 = dinov2_builder(dinov2_repo)
        with offline_model_construction(build_dinov2):
            try:
                model = mvsa.DepthModel(opts)
            except TypeError as e:
                if "attn_drop" in str(e):
                    raise MVSAnywhereUnavailable(f"DINOv2 code too new for MVSAnywhere ({e}). {INSTALL_HINT}") from e
                raise
        load_weights(model, state, source=str(self.checkpoint))
        if hasattr(model.depth_decoder, "set_prediction_scale"):
            model.depth_decoder.set_prediction_scale(prediction_scale)  # s0 at the input size for the hero config
        return model

    def predict(self, ref: View, sources: list[View], bounds: SceneBounds | None) -> DepthPrediction:
        """Depth of `ref` from `sources` (best first) at `ref`'s resolution.

        `bounds` (near, far) are used only with `use_depth_range=True`; by default MVSA finds its own range.
        """
        if not sources:
            raise ValueError(f"{ref.name}: MVSAnywhere needs at least one source view")
        chosen = list(sources[: self.max_sources])
        if self.fixed_num_sources is not None:
            chosen = cycle_sources(chosen, self.fixed_num_sources)
        cur, src = build_mvsa_batch(ref, chosen, self.image_size, self.matching_scale)
        cur = {k: v.to(self.device) for k, v in cur.items()}
        src = {k: v.to(self.device) for k, v in src.items()}
        estimate_range = True
        if self.use_depth_range and bounds is not None:
            near, far = bounds.near, bounds.far
            cur["min_depth"] = torch.tensor([near], dtype=torch.float32, device=self.device)
            cur["max_depth"] = torch.tensor([far], dtype=torch.float32, device=self.device)
            estimate_range = False
        amp = contextlib.nullcontext() if self.amp_dtype is None else torch.autocast(self.device.type, self.amp_dtype)
        with torch.inference_mode(), amp:
            outputs = self.model(
                phase="test",
                cur_data=cur,
                src_data=src,
                unbatched_matching_encoder_forward=not self.fast_cost_volume,
                return_mask=True,
                num_refinement_steps=self.num_refinement_steps,
                estimate_depth_range=estimate_range,
            )
        return prediction_from_outputs(outputs, ref.image.shape[:2], self.sky_threshold)
