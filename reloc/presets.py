"""Named configurations of the pipeline, defined once: `cpu` (the README demo's CPU-sized schedule
and 6DGS module) and `paper` (the paper's 20,000-step schedule and 6DGS module, for a GPU).

A `Schedule` is ns-train's training schedule of a regsplatfacto method; it scales to another step
count (`Schedule.scaled`) and renders to ns-train's options in one place (`ns_train_args`). The
6DGS sizes are the pose module's own configs (`SixDGSConfig`, `TrainConfig`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, get_args

from reloc.pose.rays import RayConfig
from reloc.pose.sixdgs import SixDGSConfig
from reloc.pose.sixdgs_train import TrainConfig

STEP_FIELDS = ("warmup_length", "refine_every", "sh_degree_interval", "chamfer_start", "chamfer_end")
"""The schedule's fields counted in training steps: they scale with `steps`."""


@dataclass(frozen=True)
class Schedule:
    """A regsplatfacto method's training schedule; a field left None keeps the method's own value
    (regsplatfacto/method_configs.py: the paper's, for 20,000 steps), which does not scale."""

    steps: int
    """Training steps (ns-train's --max-num-iterations)."""
    num_downscales: int | None = None
    """Image downscale stages at the start (0: full resolution from the first step)."""
    warmup_length: int | None = None
    """Steps before the first densification."""
    refine_every: int | None = None
    """Steps between densifications."""
    sh_degree_interval: int | None = None
    """Steps between spherical-harmonics degree increases."""
    chamfer_start: int | None = None
    """Step at which the LiDAR Chamfer loss starts ramping up."""
    chamfer_end: int | None = None
    """Step at which the Chamfer ramp reaches its full weight."""
    num_random: int | None = None
    """Gaussians of a random initialisation (the variants without LiDAR seeds)."""

    def scaled(self, steps: int) -> Schedule:
        """This schedule compressed (or stretched) to `steps` steps: every step count in proportion,
        rounded down; densification at least every step."""
        changes = {}
        for name in STEP_FIELDS:
            value = getattr(self, name)
            if value is not None:
                changes[name] = value * steps // self.steps
        if self.refine_every is not None:
            changes["refine_every"] = max(1, changes["refine_every"])  # ns-train's refinement divides by it
        return dataclasses.replace(self, steps=steps, **changes)

    def ns_train_args(self) -> list[str]:
        """ns-train's trainer and model options for this schedule (no evaluation during training)."""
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
            if f.name != "steps" and value is not None:
                args += [f"--pipeline.model.{f.name.replace('_', '-')}", str(value)]
        return args


@dataclass(frozen=True)
class Profile:
    """A named configuration: the training schedule and the 6DGS module trained on the way."""

    schedule: Schedule
    sixdgs: SixDGSConfig = field(default_factory=SixDGSConfig)
    """The 6DGS module's architecture and sizes."""
    sixdgs_train: TrainConfig = field(default_factory=TrainConfig)
    """Its training (its `steps`: the profile's default)."""

    def at(self, steps: int | None = None, sixdgs_steps: int | None = None) -> Profile:
        """This profile with `steps` training steps (the schedule scaled) and `sixdgs_steps` 6DGS steps;
        None keeps the profile's own count."""
        schedule = self.schedule if steps is None else self.schedule.scaled(steps)
        train = (
            self.sixdgs_train if sixdgs_steps is None else dataclasses.replace(self.sixdgs_train, steps=sixdgs_steps)
        )
        return dataclasses.replace(self, schedule=schedule, sixdgs_train=train)


ProfileName = Literal["cpu", "paper"]

PROFILES: dict[str, Profile] = {
    # The paper's schedule compressed to 300 steps at full resolution (its 2k→8k Chamfer ramp over
    # 20k steps, scaled), and a smaller 6DGS module: 20 Ellicell cells instead of 50 keep the demo's
    # evaluation at ~2.7 min instead of ~5.7 min (docs/results.md compares the two).
    "cpu": Profile(
        Schedule(
            steps=300,
            num_downscales=0,
            warmup_length=60,
            refine_every=30,
            sh_degree_interval=60,
            chamfer_start=30,
            chamfer_end=120,
            num_random=20000,
        ),
        SixDGSConfig(width=128, short_side=192, rays=RayConfig(cells=20, max_gaussians=800)),
        TrainConfig(steps=200, batch=4),
    ),
    # The methods' own 20,000-step schedule and the module's defaults (both the paper's, GPU-sized).
    "paper": Profile(Schedule(steps=20000)),
}
assert set(PROFILES) == set(get_args(ProfileName)), "ProfileName lists the names of PROFILES"
