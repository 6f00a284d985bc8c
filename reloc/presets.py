"""Named configurations of the pipeline, defined once: `cpu` (the README demo's CPU-sized schedule
and 6DGS module) and `paper` (the paper's 20,000-step schedule and 6DGS module, for a GPU).

A `Schedule` is ns-train's training schedule of a regsplatfacto method; it scales to another step
count (`Schedule.scaled`) and renders to ns-train's options in one place (`ns_train_args`). The
6DGS sizes are the pose module's own configs (`SixDGSConfig`, `TrainConfig`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from reloc.pose.rays import RayConfig
from reloc.pose.sixdgs import SixDGSConfig
from reloc.pose.sixdgs_train import TrainConfig

STEP_FIELDS = (
    "warmup_length",
    "refine_every",
    "resolution_schedule",
    "sh_degree_interval",
    "stop_screen_size_at",
    "stop_split_at",
    "chamfer_start",
    "chamfer_end",
    "lr_decay_steps",
)
"""The schedule's fields counted in training steps: they scale with `steps`."""

INTERVAL_FIELDS = ("refine_every", "resolution_schedule", "sh_degree_interval", "lr_decay_steps")
"""The step counts that splatfacto and nerfstudio divide by: scaled, at least 1."""

DECAYING_OPTIMIZERS = ("means", "camera_opt", "bilateral_grid")
"""The optimisers of every regsplatfacto method whose learning rate decays (regsplatfacto/
method_configs.py); `Schedule.lr_decay_steps` sets the length of all their decays."""


@dataclass(frozen=True)
class Schedule:
    """A regsplatfacto method's training schedule; a field left None keeps the method's own value
    (regsplatfacto/method_configs.py), which does not scale (`PAPER_SCHEDULE` names them all)."""

    steps: int
    """Training steps (ns-train's --max-num-iterations)."""
    num_downscales: int | None = None
    """Image downscale stages at the start (0: full resolution from the first step)."""
    warmup_length: int | None = None
    """Steps before the first densification."""
    refine_every: int | None = None
    """Steps between densifications."""
    resolution_schedule: int | None = None
    """Steps between image upscales (with `num_downscales` > 0)."""
    sh_degree_interval: int | None = None
    """Steps between spherical-harmonics degree increases."""
    stop_screen_size_at: int | None = None
    """Step after which Gaussians are no longer culled or split by their screen size."""
    stop_split_at: int | None = None
    """Step after which no Gaussian is split or duplicated (pruning goes on)."""
    chamfer_start: int | None = None
    """Step at which the LiDAR Chamfer loss starts ramping up."""
    chamfer_end: int | None = None
    """Step at which the Chamfer ramp reaches its full weight."""
    num_random: int | None = None
    """Gaussians of a random initialisation (the variants without LiDAR seeds)."""
    lr_decay_steps: int | None = None
    """Steps over which the learning rates decay to their final values (splatfacto's span its whole
    run); None keeps each method's own span (its step count: 20,000, the photometric 30,000)."""

    def scaled(self, steps: int) -> Schedule:
        """This schedule compressed (or stretched) to `steps` steps: every step count in proportion,
        rounded down; the intervals (`INTERVAL_FIELDS`) at least one step."""
        changes = {}
        for name in STEP_FIELDS:
            value = getattr(self, name)
            if value is not None:
                changes[name] = value * steps // self.steps
                if name in INTERVAL_FIELDS:
                    changes[name] = max(1, changes[name])
        return dataclasses.replace(self, steps=steps, **changes)

    def downscaled(self, factor: int) -> Schedule:
        """This schedule training on images downscaled by `factor` (a power of two) for the whole
        run: splatfacto's `num_downscales`, with no upscale before the last step (1: unchanged)."""
        if factor == 1:
            return self
        if factor < 1 or factor & (factor - 1):
            raise ValueError(f"a training downscale must be a power of two, got {factor}")
        return dataclasses.replace(self, num_downscales=factor.bit_length() - 1, resolution_schedule=self.steps + 1)

    def ns_train_args(self) -> list[str]:
        """ns-train's trainer, model and optimiser options for this schedule (no evaluation during
        training)."""
        args = [
            "--vis",
            "tensorboard",
            "--max-num-iterations",
            str(self.steps),
            "--steps-per-eval-image",
            "0",
            "--steps-per-eval-all-images",
            "0",
            "--steps-per-eval-batch",
            "0",
        ]
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name not in ("steps", "lr_decay_steps") and value is not None:
                args += [f"--pipeline.model.{f.name.replace('_', '-')}", str(value)]
        if self.lr_decay_steps is not None:
            for name in DECAYING_OPTIMIZERS:
                args += [f"--optimizers.{name.replace('_', '-')}.scheduler.max-steps", str(self.lr_decay_steps)]
        return args


@dataclass(frozen=True)
class Profile:
    """A named configuration: the training schedule and the 6DGS module trained on the way."""

    schedule: Schedule
    sixdgs: SixDGSConfig = field(default_factory=SixDGSConfig)
    """The 6DGS module's architecture and sizes."""
    sixdgs_train: TrainConfig = field(default_factory=TrainConfig)
    """Its training (its `steps`: the profile's default)."""
    max_train_side: int | None = None
    """Keyframes with a longer side above this many pixels are trained on (and their MVS priors
    swept) downscaled to at most it (`train_downscale`); the pose methods still match the
    full-resolution images. None: full resolution."""

    def train_downscale(self, long_side: int) -> int:
        """The factor keyframes of `long_side` pixels (their longer side) are trained at: the
        smallest power of two that brings them to at most `max_train_side` (1: as they are)."""
        if self.max_train_side is None or long_side <= self.max_train_side:
            return 1
        return 2 ** math.ceil(math.log2(long_side / self.max_train_side))

    def at(self, steps: int | None = None, sixdgs_steps: int | None = None) -> Profile:
        """This profile with `steps` training steps (the schedule scaled) and `sixdgs_steps` 6DGS steps;
        None keeps the profile's own count."""
        schedule = self.schedule if steps is None else self.schedule.scaled(steps)
        train = (
            self.sixdgs_train if sixdgs_steps is None else dataclasses.replace(self.sixdgs_train, steps=sixdgs_steps)
        )
        return dataclasses.replace(self, schedule=schedule, sixdgs_train=train)


ProfileName = Literal["cpu", "paper"]

PAPER_SCHEDULE = Schedule(
    steps=20000,
    warmup_length=500,
    refine_every=100,
    resolution_schedule=3000,
    sh_degree_interval=1000,
    stop_screen_size_at=4000,
    stop_split_at=15000,
    chamfer_start=2000,
    chamfer_end=8000,
    lr_decay_steps=20000,
)
"""The methods' own 20,000-step schedule (splatfacto's densification, the paper's 2k→8k Chamfer
ramp, learning rates decaying over the run), every step count explicit so that `scaled` compresses
all of it."""

PROFILES: dict[str, Profile] = {
    # The paper's schedule compressed to 300 steps at full resolution, with densification and SH
    # growth every 30/60 steps rather than every 1.5/15, splitting and screen-size culling until
    # the end rather than to 75 % / 20 % of the run, the learning rates decaying over each method's
    # own step count (decayed over the 300 steps, the full method's held-out PSNR drops from 20.76
    # to 19.89 dB: docs/results.md), and a smaller 6DGS module: 20 Ellicell cells instead of 50
    # keep the demo's evaluation at ~2.7 min instead of ~5.7 min (docs/results.md compares the two).
    # Keyframes are trained on at 160 px at most: the demo's 320x240 world trains at the cost of a
    # 160x120 one, and its pose methods match the keyframes' full resolution.
    "cpu": Profile(
        dataclasses.replace(
            PAPER_SCHEDULE.scaled(300),
            num_downscales=0,
            warmup_length=60,
            refine_every=30,
            sh_degree_interval=60,
            stop_screen_size_at=300,
            stop_split_at=300,
            num_random=20000,
            lr_decay_steps=None,
        ),
        SixDGSConfig(width=128, short_side=192, rays=RayConfig(cells=20, max_gaussians=800)),
        TrainConfig(steps=200, batch=4),
        max_train_side=160,
    ),
    # The methods' own schedule and the module's defaults (both the paper's, GPU-sized).
    "paper": Profile(PAPER_SCHEDULE),
}
assert set(PROFILES) == set(get_args(ProfileName)), "ProfileName lists the names of PROFILES"
