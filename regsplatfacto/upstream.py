"""Every use of gsplat's and nerfstudio's private internals, in one place, for exactly one version of each.

regsplatfacto extends splatfacto (nerfstudio) and gsplat's `DefaultStrategy` where they offer no
public hook: it overrides private methods, mirrors private code, and calls private functions. Those
change between versions without notice, so they are all here, each with a docstring naming the
upstream code it mirrors or replaces and why, and this module refuses to import against any other
version than `SUPPORTED` (pyproject.toml pins the same). Porting to a new version means re-reading
the upstream code named here and updating `SUPPORTED`; the rest of regsplatfacto reaches upstream
privates only through this module.

- gsplat: `SyncFreeDefaultStrategy` (`DefaultStrategy._update_state`, `_grow_gs`) and
  `rasterize_to_pixels` (`gsplat.cuda._wrapper`).
- nerfstudio: `SplatfactoBase` (splatfacto's `populate_modules` seeding, `get_outputs`,
  `k_nearest_sklearn`, `_get_downscale_factor`, `_get_background_color`, `_apply_bilateral_grid`,
  and the strategy statistics a checkpoint leaves out), `offline_lpips`, `PriorCachingDatamanager`
  (`FullImageDatamanager._load_images` and its camera sampler's state) and `ResumingTrainer`
  (`Trainer._load_checkpoint`, `train`'s step count on a resumed run, and `save_checkpoint` kept
  whole through a Ctrl-C).

Not here: `MetricSubmap._generate_dataparser_outputs` (regsplatfacto/data/dataparser.py) implements the
abstract method that nerfstudio's `DataParser` asks every dataparser to implement, its documented
extension point despite the underscore.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import random
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

SUPPORTED = {"gsplat": "1.4.0", "nerfstudio": "1.1.5"}
"""The versions whose internals this module mirrors (pyproject.toml pins the same)."""


def check_versions() -> None:
    """Raise ImportError unless the installed gsplat and nerfstudio are the `SUPPORTED` versions
    (a local build label such as gsplat's `1.4.0+pt24cu124` counts as its version)."""
    installed = {}
    for name in SUPPORTED:
        try:
            installed[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            installed[name] = "not installed"
    if any(installed[name].split("+")[0] != version for name, version in SUPPORTED.items()):
        want = ", ".join(f"{n} {v}" for n, v in SUPPORTED.items())
        have = ", ".join(f"{n} {v}" for n, v in installed.items())
        pins = " ".join(f"{n}=={v}" for n, v in SUPPORTED.items())
        message = f"regsplatfacto/upstream.py overrides private internals of {want} only; installed: {have}."
        raise ImportError(f"{message} Fix: pip install {pins}")


check_versions()  # before importing them: another version may fail to import, or import and misbehave

import numpy as np
import torch
from gsplat.strategy import DefaultStrategy
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager
from nerfstudio.engine.optimizers import Optimizers
from nerfstudio.engine.trainer import Trainer
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel
from nerfstudio.utils.rich_utils import CONSOLE
from scipy.spatial import cKDTree
from torch import Tensor

from regsplatfacto.lpips import OfflineLPIPS
from regsplatfacto.raster.projection import EPS2D
from regsplatfacto.sync_free import footprint_radius
from splatmap.camera import w2c_cv_from_c2w_gl

# --- gsplat -------------------------------------------------------------------------------------------


def rasterize_to_pixels(means2d: Tensor, features: Tensor, meta: dict) -> tuple[Tensor, Tensor]:
    """`features [C, N, D]` (or `[nnz, D]` packed) composited over the projection and tile lists that
    a `gsplat.rasterization` call left in `meta`: `(render [C, H, W, D], alpha [C, H, W, 1])`.

    gsplat 1.4.0's public API only renders from 3D Gaussians (projecting them again); compositing
    other features over an earlier projection needs its private `gsplat.cuda._wrapper.
    rasterize_to_pixels`, called here as its `rasterization` calls it. Imported on call, so that
    CPU-only paths never load gsplat's CUDA side."""
    from gsplat.cuda._wrapper import rasterize_to_pixels as gsplat_rasterize_to_pixels

    return gsplat_rasterize_to_pixels(
        means2d,
        meta["conics"],
        features,
        meta["opacities"],
        meta["width"],
        meta["height"],
        meta["tile_size"],
        meta["isect_offsets"],
        meta["flatten_ids"],
        packed=meta["camera_ids"] is not None,
    )


@dataclass
class SyncFreeDefaultStrategy(DefaultStrategy):
    """`DefaultStrategy` whose running statistics (screen-space gradient norm, view count and the
    largest normalised 2D radius of every Gaussian) are masked sums rather than index_add over the
    visible set, for unpacked rasterization (`packed=False`, as regsplatfacto renders).

    The radius is the Gaussian's own 3-sigma radius (`footprint_radius`), without the `eps2d` blur
    that gsplat's `radii` include. That blur puts a floor of 2 px under every radius, and gsplat
    splits (before `refine_scale2d_stop_iter`) every Gaussian whose radius exceeds `grow_scale2d`
    (5 %) of the image's long side: at splatfacto's quarter resolution of a 96-px-wide image
    (24 px), that is every Gaussian in view, at every refinement, and the count doubles each time
    however small the Gaussians get (107 k at step 1,000, 1.3 M at step 1,400 on `tiny`).

    If `info` holds `depth_pass_key` (the `means2d_depth` of `raster.render_expected_depth`), the
    statistic takes that pass's retained gradient out of `means2d.grad`, so it measures the colour
    pass alone; `absgrad` needs no correction (the depth pass does not write `means2d.absgrad`)."""

    depth_pass_key: str = "means2d_depth"
    eps2d: float = EPS2D
    """The blur the rasterizer adds to every 2D covariance (gsplat's and `raster.rasterization`'s
    default, which regsplatfacto renders with); the footprint radius leaves it out."""
    max_gaussians: int = 0
    """A budget: at each refinement only the candidates with the largest mean gradient grow
    (duplicate or split) that keep the count within it; 0: no budget (gsplat's behaviour)."""

    @classmethod
    def from_strategy(cls, strategy: DefaultStrategy, **changes) -> SyncFreeDefaultStrategy:
        return cls(**{f.name: getattr(strategy, f.name) for f in fields(DefaultStrategy)}, **changes)

    @torch.no_grad()
    def _grow_gs(self, params, optimizers, state: dict[str, Any], step: int):
        """gsplat 1.4.0's `DefaultStrategy._grow_gs` (duplicate and split the candidates), first
        holding the count to `max_gaussians` (`_hold_to_budget`): gsplat has no budget."""
        if self.max_gaussians > 0:
            self._hold_to_budget(params, state, step)
        return super()._grow_gs(params, optimizers, state, step)

    def _hold_to_budget(self, params, state: dict[str, Any], step: int) -> None:
        """Clear the running statistics of the growth candidates that would take the count past
        `max_gaussians`, lowest mean gradient first, so that gsplat's `_grow_gs` (which reads them
        and has them reset after the refinement) passes them over. The candidates are chosen as
        gsplat 1.4.0's `_grow_gs` chooses them: a duplicate adds one Gaussian, a split one (two
        replace one); a Gaussian can be both."""
        grads = state["grad2d"] / state["count"].clamp_min(1)
        high = grads > self.grow_grad2d
        small = torch.exp(params["scales"]).max(dim=-1).values <= self.grow_scale3d * state["scene_scale"]
        split = high & ~small
        if step < self.refine_scale2d_stop_iter:
            split = split | (state["radii"] > self.grow_scale2d)
        cost = (high & small).long() + split.long()  # Gaussians each candidate adds
        order = torch.argsort(torch.where(cost > 0, grads, -1.0), descending=True)
        room = max(self.max_gaussians - len(grads), 0)
        over = order[torch.cumsum(cost[order], 0) > room]
        state["grad2d"][over] = 0.0
        if step < self.refine_scale2d_stop_iter:
            state["radii"][over] = 0.0

    def _update_state(self, params, state: dict[str, Any], info: dict[str, Any], packed: bool = False):
        """Replaces gsplat 1.4.0's `DefaultStrategy._update_state` (called by `step_post_backward`):
        the same gradient and count sums, masked instead of gathered with `torch.where` (whose
        data-dependent shape makes the host wait for the GPU), the colour pass's gradient alone when
        depth had a pass of its own, and the footprint radius instead of gsplat's blurred `radii`."""
        if packed:
            raise NotImplementedError("SyncFreeDefaultStrategy takes the statistics of packed=False rasterization")
        depth_pass = info.get(self.depth_pass_key)
        grad = info[self.key_for_gradient].absgrad if self.absgrad else info[self.key_for_gradient].grad  # [C, N, 2]
        if not self.absgrad and depth_pass is not None and depth_pass.grad is not None:
            grad = grad - depth_pass.grad  # the colour pass's share (gradients of the two passes add up)
        radii = info["radii"]  # [C, N]
        if radii.dim() != 2:
            raise ValueError(f"expected radii [C, N] (gsplat 1.4), got {tuple(radii.shape)}")
        n = len(params["means"])
        for key in ("grad2d", "count") + (("radii",) if self.refine_scale2d_stop_iter > 0 else ()):
            if state[key] is None:
                state[key] = torch.zeros(n, device=grad.device)
        seen = radii > 0  # [C, N]
        # gsplat's normalisation to [-1, 1] screen space, per axis
        norm = torch.hypot(
            grad[..., 0] * (info["width"] / 2.0 * info["n_cameras"]),
            grad[..., 1] * (info["height"] / 2.0 * info["n_cameras"]),
        )
        state["grad2d"] += (norm * seen).sum(0)
        state["count"] += seen.sum(0)
        if self.refine_scale2d_stop_iter > 0:  # unseen Gaussians count as radius 0: no effect on the max
            own = torch.where(seen, footprint_radius(info["conics"].detach(), self.eps2d), 0.0)
            largest = own.amax(0).to(state["radii"].dtype) / float(max(info["width"], info["height"]))
            torch.maximum(state["radii"], largest, out=state["radii"])


# --- nerfstudio ---------------------------------------------------------------------------------------


@contextlib.contextmanager
def offline_lpips():
    """splatfacto 1.1.5's `populate_modules` builds torchmetrics' LPIPS (imported inside it from
    `torchmetrics.image.lpip`), which downloads AlexNet at once; build the offline one in its place."""
    from torchmetrics.image import lpip

    original = lpip.LearnedPerceptualImagePatchSimilarity
    lpip.LearnedPerceptualImagePatchSimilarity = OfflineLPIPS
    try:
        yield
    finally:
        lpip.LearnedPerceptualImagePatchSimilarity = original


class SplatfactoBase(SplatfactoModel):
    """splatfacto (nerfstudio 1.1.5) on any device, rendering through `render` (a subclass's), with
    the pieces of splatfacto's internals that regsplatfacto replaces or calls."""

    def populate_splatfacto(self, xyz: Tensor, rgb: Tensor | None) -> None:
        """splatfacto 1.1.5's `populate_modules` with Gaussians seeded at `xyz [N, 3]`, coloured
        `rgb [N, 3]` (uint8; None or empty: splatfacto's random colours), on any device.

        Its colour branch builds the SH with `.cuda()`, and `random_init` would replace the seeds:
        the seeds go in without colours and with `random_init` off, and the colours are set after
        as that branch sets them (SH DC, or logits without SH). Its LPIPS is the offline one."""
        self.seed_points = (xyz, torch.zeros(0, 3, dtype=torch.uint8))
        random_init, self.config.random_init = self.config.random_init, False
        with offline_lpips():
            super().populate_modules()
        self.config.random_init = random_init
        if rgb is not None and len(rgb):
            rgb = rgb.float() / 255.0
            dc = RGB2SH(rgb) if self.config.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
            self.gauss_params["features_dc"].data.copy_(dc)

    def get_extra_state(self) -> dict:
        """What resuming needs beyond the parameters, saved in every nerfstudio checkpoint (torch's
        extra-state hook): the strategy's running statistics, which splatfacto 1.1.5 keeps out of its
        state dict (a resumed run would densify from a half-interval's statistics), and the random
        generators' states at the save (`random_states`; `ResumingTrainer` restores them)."""
        return {"strategy_state": dict(self.strategy_state), "rng": random_states()}

    def set_extra_state(self, state: dict) -> None:
        """Takes the statistics back onto the model's device; the generators' states wait in
        `saved_random_states` for `ResumingTrainer` (loading a checkpoint for evaluation must not
        reseed the process)."""
        stats = state["strategy_state"]
        self.strategy_state.update({k: v.to(self.device) if isinstance(v, Tensor) else v for k, v in stats.items()})
        self.saved_random_states = state["rng"]

    def k_nearest_sklearn(self, x: torch.Tensor, k: int):
        """splatfacto's initial-scale neighbours (`populate_modules` calls this with k = 3), by
        scipy's KD-tree (exact, like scikit-learn's, faster here, and scikit-learn is not a
        nerfstudio dependency): distances and indices `[N, k]`, the point itself left out."""
        pts = x.detach().cpu().numpy()
        dist, idx = cKDTree(pts).query(pts, k=k + 1)
        return dist[:, 1:].astype(np.float32), idx[:, 1:].astype(np.float32)

    def downscale_factor(self) -> int:
        """splatfacto's private `_get_downscale_factor`: the power of two that this training step's
        resolution schedule divides the images by (1 in eval)."""
        return self._get_downscale_factor()

    def render(
        self,
        crop: Tensor | slice,
        colors: Tensor,
        sh_degree: int | None,
        viewmat: Tensor,
        K: Tensor,
        width: int,
        height: int,
        with_depth: bool,
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """The Gaussians `crop` selects, with `colors` (SH coefficients of `sh_degree`, or RGB when
        None), rendered for one camera (`viewmat [1, 4, 4]` world-to-camera OpenCV, `K [1, 3, 3]`):
        `(rgb [1, H, W, 3], alpha [1, H, W, 1], depth [1, H, W, 1] or None)` before the background.
        Where splatfacto calls gsplat and then the strategy's `step_pre_backward` in training."""
        raise NotImplementedError

    def get_outputs(self, camera: Cameras) -> dict[str, torch.Tensor | list]:
        """splatfacto 1.1.5's `get_outputs`, with `render` instead of gsplat's CUDA rasterizer, no
        `.cuda()` calls, and the image size from the host when the datamanager gives it (camera
        metadata `image_size_hw`), not read back from the GPU. Its background and bilateral grid
        are splatfacto's own (its private `_get_background_color` and `_apply_bilateral_grid`)."""
        if not isinstance(camera, Cameras):
            return {}
        if self.training:
            assert camera.shape[0] == 1, "Only one camera at a time"
            c2w_gl = self.camera_optimizer.apply_to_camera(camera)
        else:
            c2w_gl = camera.camera_to_worlds
        if self.crop_box is not None and not self.training:
            crop = self.crop_box.within(self.means).squeeze()
            if crop.sum() == 0:
                width, height = int(camera.width.item()), int(camera.height.item())
                return self.get_empty_outputs(width, height, self.background_color)
        else:
            crop = slice(None)
        colors = torch.cat((self.features_dc[crop][:, None, :], self.features_rest[crop]), dim=1)
        if self.config.sh_degree > 0:
            sh_degree = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        else:
            colors, sh_degree = torch.sigmoid(colors).squeeze(1), None

        scale = self.downscale_factor()
        camera.rescale_output_resolution(1 / scale)
        viewmat = w2c_cv_from_c2w_gl(c2w_gl)
        K = camera.get_intrinsics_matrices().to(self.device)
        size_hw = (camera.metadata or {}).get("image_size_hw")  # host ints from the datamanager: no sync
        if size_hw is not None:  # as rescale_output_resolution rounds (down), for a power-of-two scale
            H, W = size_hw[0] // scale, size_hw[1] // scale
        else:
            W, H = int(camera.width.item()), int(camera.height.item())
        self.last_size = (H, W)
        camera.rescale_output_resolution(scale)
        with_depth = self.config.output_depth_during_training or not self.training
        rgb, alpha, depth = self.render(crop, colors, sh_degree, viewmat, K, W, H, with_depth)
        background = self._get_background_color()
        rgb = torch.clamp(rgb + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training and camera.metadata and "cam_idx" in camera.metadata:
            rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], H, W)
        if depth is not None:
            depth = torch.where(alpha > 0, depth, depth.detach().max()).squeeze(0)
        if background.shape[0] == 3 and not self.training:
            background = background.expand(H, W, 3)
        return {"rgb": rgb.squeeze(0), "depth": depth, "accumulation": alpha.squeeze(0), "background": background}


class PriorCachingDatamanager(FullImageDatamanager):
    """`FullImageDatamanager` that moves a batch's `device_keys` to the model's device with its
    image, and whose checkpoints carry its camera sampler's state."""

    device_keys: tuple[str, ...] = ()

    def get_extra_state(self) -> dict:
        """nerfstudio 1.1.5's `FullImageDatamanager` draws training views without replacement from
        `train_unseen_cameras`, reshuffled by its private `random_generator` when exhausted; neither
        is in its state dict, so a resumed run would see other views in another order."""
        sampler = getattr(self, "random_generator", None)
        return {
            "train_unseen_cameras": list(self.train_unseen_cameras),
            "eval_unseen_cameras": list(self.eval_unseen_cameras),
            "random_generator": None if sampler is None else sampler.getstate(),
        }

    def set_extra_state(self, state: dict) -> None:
        self.train_unseen_cameras = list(state["train_unseen_cameras"])
        self.eval_unseen_cameras = list(state["eval_unseen_cameras"])
        if state["random_generator"] is not None:
            self.random_generator = random.Random()
            self.random_generator.setstate(state["random_generator"])

    def _load_images(self, split, cache_images_device):
        """nerfstudio 1.1.5's `FullImageDatamanager._load_images` (the cache `cached_train` and
        `cached_eval` are made of), then `device_keys` moved to the model's device where the images
        are cached there ("gpu" means that device): nerfstudio moves only the images, and copying
        the rest at every step costs a transfer per step."""
        data = super()._load_images(split, cache_images_device)
        if cache_images_device == "gpu":
            for d in data:
                for key in self.device_keys:
                    if key in d:
                        d[key] = d[key].to(self.device)
        return data


def random_states() -> dict:
    """The global generators a training step draws from (torch's CPU and CUDA, Python's, NumPy's),
    as types a `weights_only` torch.load accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None,
        "python": random.getstate(),
        "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached),
    }


def set_random_states(states: dict) -> None:
    """Restore what `random_states` returned."""
    torch.set_rng_state(states["torch"])
    if states["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])
    random.setstate(states["python"])
    kind, keys, pos, has_gauss, cached = states["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


def rebind_optimizers(params: torch.nn.ParameterDict, optimizers: Optimizers) -> None:
    """Point each optimiser of `optimizers` named after a parameter of `params` at that parameter,
    with the state it holds for its old one.

    nerfstudio 1.1.5's Trainer builds the optimisers before it loads a checkpoint, and splatfacto's
    `load_state_dict` replaces every Gaussian parameter with a new tensor of the checkpoint's size:
    the optimisers then step the initial Gaussians, and the first densification after resuming
    fails on their size (gsplat's `_update_param_with_optimizer` indexes the optimiser's tensor).
    """
    for name, param in params.items():
        optimizer = optimizers.optimizers.get(name)
        if optimizer is None:
            continue
        for group in optimizer.param_groups:
            (old,) = group["params"]
            if old is param:
                continue
            state = optimizer.state.pop(old, {})
            for key, value in state.items():
                if isinstance(value, Tensor) and value.dim() and value.shape != param.shape:
                    raise RuntimeError(
                        f"optimizer state {name}.{key} is {tuple(value.shape)}, the parameter {tuple(param.shape)}"
                    )
            group["params"] = [param]
            if state:
                optimizer.state[param] = state


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """SIGINT (a Ctrl-C, `reloc-train`'s stop, a job's time limit) held back while the block runs,
    then handled as before it: a process stopped in the block stops after it. Python runs signal
    handlers in the main thread between bytecodes whichever thread the signal reaches, so swapping
    the handler (not the thread's signal mask) is what defers it. Outside the main thread, where
    handlers cannot be set, the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received and previous is not signal.SIG_IGN:
            signal.raise_signal(signal.SIGINT)  # to the restored handler (KeyboardInterrupt by default)


PROGRESS_FILE = "progress.json"
"""Written by `ResumingTrainer` into the run folder while it trains (docs/data_format.md)."""


class ResumingTrainer(Trainer):
    """nerfstudio 1.1.5's Trainer, with resuming that reproduces an uninterrupted run and a progress
    file for schedulers (`reloc-train`).

    - `--load-dir`: after nerfstudio's `_load_checkpoint`, the optimisers are rebound to the loaded
      Gaussians (`rebind_optimizers`) and the random generators restored to their states at the
      save (`SplatfactoBase.get_extra_state`), so that the run continues as if never stopped.
    - `max_num_iterations` is the run's total: resumed after step k, it trains the steps left
      (nerfstudio's loop trains `max_num_iterations` more, past the schedule's end).
    - A Ctrl-C while a checkpoint is written stops the run once the file is whole (`save_checkpoint`).
    - `PROGRESS_FILE` in the run folder, at most once a second and at the end: `{"step": steps done,
      "steps", "ms_per_iter" (since the last write), "ms_per_iter_mean" (over this process's steps),
      "gaussians", "peak_memory_mb" (CUDA; null on a CPU), "pid", "time"}`.
    """

    progress_every_s: float = 1.0

    def _load_checkpoint(self) -> None:
        super()._load_checkpoint()
        if self.config.load_dir is None and self.config.load_checkpoint is None:
            return
        model = self.pipeline.model
        rebind_optimizers(model.gauss_params, self.optimizers)
        saved = getattr(model, "saved_random_states", None)
        if saved is None:
            CONSOLE.print("[yellow]the checkpoint holds no random states (an older one): the resumed run will differ")
        else:
            set_random_states(saved)

    def train(self) -> None:
        total = self.config.max_num_iterations
        if self._start_step >= total:
            CONSOLE.print(f"already trained: the checkpoint is at step {self._start_step - 1} of {total}")
            return
        self._total_steps = total
        self.config.max_num_iterations = total - self._start_step
        self._progress = self._started = (time.perf_counter(), self._start_step, 0.0)
        try:
            super().train()
        finally:
            self.config.max_num_iterations = total
        self._write_progress(self.step, force=True)

    def save_checkpoint(self, step: int) -> None:
        """nerfstudio's save, with a Ctrl-C held back until the file is whole (`sigint_deferred`):
        torch.save interrupted between its records still closes the archive, which then lacks
        tensors and stops every resume."""
        with sigint_deferred():
            super().save_checkpoint(step)

    def train_iteration(self, step: int):
        out = super().train_iteration(step)
        self._write_progress(step)
        return out

    def _write_progress(self, step: int, force: bool = False) -> None:
        now = time.perf_counter()
        since, since_step, last_ms = self._progress
        if not force and now - since < self.progress_every_s:
            return
        done = step + 1
        ms = 1000 * (now - since) / (done - since_step) if done > since_step else last_ms
        self._progress = (now, done, ms)
        record = {
            "step": done,
            "steps": self._total_steps,
            "ms_per_iter": round(ms, 2),
            "ms_per_iter_mean": round(1000 * (now - self._started[0]) / max(done - self._started[1], 1), 2),
            "gaussians": int(self.pipeline.model.num_points),
            "peak_memory_mb": round(torch.cuda.max_memory_allocated() / 2**20, 1)
            if torch.cuda.is_initialized()
            else None,
            "pid": os.getpid(),
            "time": time.time(),
        }
        path = Path(self.base_dir) / PROGRESS_FILE
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record))
        os.replace(tmp, path)
