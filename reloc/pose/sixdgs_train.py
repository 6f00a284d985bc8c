"""Training a submap's 6DGS module on its keyframes, saving it, resuming it, loading it.

Supervision (paper Sec. 4.4), per keyframe with centre C:
- ray targets: `h_j` = distance from C to ray j's half-line, `delta_j = 1 - tanh(h_j / lambda)`,
  kept only for rays whose Gaussian the keyframe sees (its centre projects into the image; the
  published code only tests "in front"), normalised to the softmax budget `s = delta M / sum delta`.
  `lambda` is a fraction of the submap's extent (the published code: 1 scene unit, which in a
  metric map of tens of metres makes the targets needle-sharp).
- score loss: `kl` (default): KL(s/M || s_hat/M), the targets and scores as distributions over
  rays; `mse`: the paper's mean squared error on s_hat.
- correspondence loss (ours; what the `improved` rotation needs): for every ray whose Gaussian
  the keyframe sees, the cross-entropy of the patch where the Gaussian projects under the match
  attention's softmax over patches, weighted by 0.2 + delta.
With `TrainConfig.novel.count > 0` (off by default), views rendered from the Gaussians away from
the trajectory (`novel_views`) join the keyframes: in the ray set, the targets and the batches.
The frozen backbone runs once per view (features cached). AdamW; checkpoints every
`save_every` steps hold the model, the optimiser and the step, so an interrupted run resumes.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import torch
from PIL import Image
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from torch import Tensor

from reloc.pose.backbone import Backbone, PatchFeatures
from reloc.pose.novel_views import NovelViewConfig, render_novel_views
from reloc.pose.rays import RaySet, cast_rays
from reloc.pose.scene import GaussianScene
from reloc.pose.sixdgs import SixDGS, SixDGSConfig
from splatmap.camera import c2w_cv_from_gl, project, w2c_cv_from_c2w_cv
from splatmap.submap import load_submap

FORMAT = "reloc-6dgs-v1"


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1500
    """Optimiser steps (paper: 1.5k)."""
    batch: int = 8
    """Keyframes per step."""
    lr: float = 1e-3
    weight_decay: float = 1e-3
    target_width: float = 0.2
    """lambda of the ray targets, as a fraction of the submap's extent. It must exceed how closely
    the quantised Ellicell rays pass a camera (tens of degrees apart: metres at 10 m)."""
    loss: Literal["kl", "mse"] = "kl"
    correspondence_weight: float = 0.5
    save_every: int = 250
    seed: int = 0
    novel: NovelViewConfig = field(default_factory=NovelViewConfig)
    """Views rendered from the Gaussians away from the trajectory, added to the keyframes."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """The config saved in a checkpoint; settings added since it was written take their defaults."""
        novel = dict(d.get("novel", {}))
        if "up" in novel:  # a list when the dict went through JSON or YAML
            novel["up"] = tuple(novel["up"])
        return cls(**{**d, "novel": NovelViewConfig(**novel)})


class TrainingViews(NamedTuple):
    """A submap's keyframes, all of one size and intrinsics."""

    images: np.ndarray  # [C, H, W, 3] uint8 RGB
    K: Tensor  # [3, 3] pixels, centres at +0.5
    c2w_cv: Tensor  # [C, 4, 4] camera-to-submap, OpenCV axes
    names: list[str]


def views_from_submap(root: Path) -> TrainingViews:
    """The keyframes of the submap folder `root` (its transforms.json)."""
    submap = load_submap(Path(root))
    kfs = submap.keyframes
    first = kfs[0].intrinsics
    for kf in kfs[1:]:
        if kf.intrinsics != first:
            raise ValueError(
                f"{root}: keyframe {kf.name} has intrinsics {kf.intrinsics} unlike {kfs[0].name}'s "
                f"{first}; 6DGS needs one camera per submap"
            )
    images = np.stack([np.asarray(Image.open(kf.image_path).convert("RGB")) for kf in kfs])
    c2w = torch.from_numpy(np.stack([c2w_cv_from_gl(kf.c2w_gl) for kf in kfs])).float()
    return TrainingViews(images, torch.from_numpy(first.K()).float(), c2w, [kf.name for kf in kfs])


def frame_normalisation(c2w_cv: Tensor) -> tuple[Tensor, float, Tensor]:
    """`(centre [3], scale, up_cv [3])`: the keyframe centres' mean, 1.1 x their largest distance
    from it (at least 1 m), and the keyframes' mean camera y-axis."""
    centres = c2w_cv[:, :3, 3]
    centre = centres.mean(0)
    scale = max(1.0, 1.1 * float((centres - centre).norm(dim=-1).max()))
    return centre, scale, c2w_cv[:, :3, 1].mean(0)


class Targets(NamedTuple):
    scores: Tensor  # [C, N] s: the softmax budget M spread over the rays aimed at the keyframe
    patch: Tensor  # [C, N] long: the patch where the ray's Gaussian projects (-1: not in view)
    weight: Tensor  # [C, N] delta of the in-view rays (correspondence-loss weights)


def ray_targets(rays: RaySet, views: TrainingViews, grid: tuple[int, int], width_m: float) -> Targets:
    """Targets of every ray in every keyframe (`grid`: the backbone's patch grid; `width_m`: lambda)."""
    h, w = grid
    H, W = views.images.shape[1:3]
    M = h * w
    s_all, patch_all, weight_all = [], [], []
    for c2w in views.c2w_cv:
        C = c2w[:3, 3]
        along = ((C - rays.origins) * rays.directions).sum(-1).clamp_min(0.0)
        dist = (rays.origins + along[:, None] * rays.directions - C).norm(dim=-1)
        inside, u, v, _ = project(rays.means, w2c_cv_from_c2w_cv(c2w), views.K, W, H)
        delta = (1.0 - torch.tanh(dist / width_m)) * inside
        total = delta.sum()
        s_all.append(delta * (M / total) if total > 0 else torch.zeros_like(delta))
        cell = (v * h // H) * w + (u * w // W)
        patch_all.append(torch.where(inside, cell, torch.full_like(cell, -1)))
        weight_all.append(delta)
    return Targets(torch.stack(s_all), torch.stack(patch_all), torch.stack(weight_all))


def score_loss(logits: Tensor, target: Tensor, kind: str) -> Tensor:
    """`logits [B, M, N]`, `target [B, N]` (sums to M, or 0 for a keyframe that sees none) -> scalar."""
    M = logits.shape[1]
    has = target.sum(-1) > 0
    if kind == "mse":
        per = (logits.softmax(-1).sum(1) - target).square().mean(-1)
    elif kind == "kl":
        log_q = torch.logsumexp(logits.log_softmax(-1), dim=1) - math.log(M)  # log(s_hat / M)
        p = target / M
        per = (p * (torch.log(p.clamp_min(1e-30)) - log_q)).sum(-1)
    else:
        raise ValueError(f"loss must be 'kl' or 'mse', got {kind!r}")
    return (per * has).sum() / has.sum().clamp_min(1)


def correspondence_loss(logits: Tensor, patch: Tensor, weight: Tensor, floor: float = 0.2) -> Tensor:
    """Cross-entropy over patches of the rays whose Gaussian is in view: `logits [B, M, N]`,
    `patch [B, N]` (-1: not in view), `weight [B, N]` (delta). Every in-view ray takes part, with
    weight `floor + delta`: the top-k at inference holds many rays with small targets."""
    logp = logits.log_softmax(dim=1)  # over patches
    picked = logp.gather(1, patch.clamp_min(0)[:, None, :])[:, 0]  # [B, N]
    w = (floor + weight) * (patch >= 0)
    return -(w * picked).sum() / w.sum().clamp_min(1e-12)


def sixdgs_path(run_config: Path, backbone: str) -> Path:
    """Where a run's 6DGS module lives: next to its nerfstudio checkpoints."""
    return Path(run_config).parent / "sixdgs" / f"{backbone}.pt"


def _extract(backbone: Backbone, images: np.ndarray, chunk: int = 8) -> PatchFeatures:
    parts = [backbone(images[s : s + chunk]) for s in range(0, len(images), chunk)]
    return PatchFeatures(torch.cat([p.features for p in parts]), parts[0].pixels, parts[0].grid)


def _save(path: Path, model: SixDGS, opt, step: int, tcfg: TrainConfig, history: list, source: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "format": FORMAT,
            "config": model.cfg.to_dict(),
            "train": tcfg.to_dict(),
            "step": step,
            "feature_dim": model.image_norm.normalized_shape[0],
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "history": history,
            "source": source,
        },
        tmp,
    )
    tmp.replace(path)  # never a half-written checkpoint


def _model_from_state(ckpt: dict, device) -> SixDGS:
    sd = ckpt["model"]
    rays = RaySet(*(sd[f"ray_{name}"] for name in RaySet._fields))
    model = SixDGS(
        SixDGSConfig.from_dict(ckpt["config"]), ckpt["feature_dim"], rays, sd["centre"], float(sd["scale"]), sd["up_cv"]
    )
    model.load_state_dict(sd)
    return model.to(device)


def load_sixdgs(path: Path, device: str = "cpu") -> SixDGS:
    """A trained module (eval mode) from `path`; names the file and the problem when it is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no 6DGS module here; train one with `reloc-6dgs --run CONFIG`")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint")
    return _model_from_state(ckpt, device).eval()


def _with_novel_views(
    scene: GaussianScene, views: TrainingViews, extent: float, cfg: NovelViewConfig, device: str, progress: bool
) -> tuple[TrainingViews, dict]:
    """The keyframes and `cfg.count` views rendered away from them (named `novel_0000`, ...), and
    a record of how many were rendered of how many poses drawn."""
    record = {"wanted": cfg.count, "rendered": 0, "poses_drawn": 0}
    if cfg.count <= 0:
        return views, record
    H, W = views.images.shape[1:3]
    images, c2w, tries = render_novel_views(scene, views.c2w_cv, views.K, W, H, extent, cfg, device)
    record.update(rendered=len(images), poses_drawn=tries)
    if progress or len(images) < cfg.count:
        short = "; the rest failed the coverage tests" if len(images) < cfg.count else ""
        Console().print(
            f"6DGS: {len(images)} of {cfg.count} views rendered away from the keyframes ({tries} poses drawn{short})"
        )
    names = views.names + [f"novel_{i:04d}" for i in range(len(images))]
    views = TrainingViews(np.concatenate([views.images, images]), views.K, torch.cat([views.c2w_cv, c2w]), names)
    return views, record


def train_sixdgs(
    scene: GaussianScene,
    views: TrainingViews,
    backbone: Backbone,
    out: Path,
    cfg: SixDGSConfig = SixDGSConfig(),
    tcfg: TrainConfig = TrainConfig(),
    device: str = "cpu",
    source: dict | None = None,
    progress: bool = True,
) -> SixDGS:
    """Train (or resume, or just load when finished) the 6DGS module of one submap, saved at `out`.

    A checkpoint at `out` with other settings is an error, not silently overwritten.
    """
    out = Path(out)
    if backbone.name != cfg.backbone:
        raise ValueError(f"the config names backbone {cfg.backbone!r} but {backbone.name!r} was given")
    torch.manual_seed(tcfg.seed)
    ckpt = None
    if out.is_file():
        ckpt = torch.load(out, map_location="cpu", weights_only=False)
        same = ckpt.get("format") == FORMAT and ckpt["config"] == cfg.to_dict()
        if not same or TrainConfig.from_dict(ckpt["train"]) != tcfg:
            raise ValueError(f"{out}: a 6DGS checkpoint with other settings exists; delete it or choose another path")
    if ckpt is not None and ckpt["step"] >= tcfg.steps:
        return _model_from_state(ckpt, device).eval()
    centre, scale, up = frame_normalisation(views.c2w_cv)
    views, novel = _with_novel_views(scene, views, scale, tcfg.novel, device, progress)
    if ckpt is not None:
        model = _model_from_state(ckpt, device)
    else:
        rays = cast_rays(scene, views.c2w_cv, views.K, views.images.shape[2], views.images.shape[1], cfg.rays)
        model = SixDGS(cfg, backbone.dim, rays, centre, scale, up).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    step, history = 0, []
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        step, history = ckpt["step"], ckpt["history"]

    feats = _extract(backbone, views.images)
    rays_cpu = model.rays.to("cpu")
    targets = ray_targets(rays_cpu, views, feats.grid, tcfg.target_width * float(model.scale))
    targets = Targets(*(t.to(device) for t in targets))
    tokens = feats.features.to(device)
    source = {**(source or {}), "novel_views": novel}
    model.train()
    columns = [
        TextColumn("6DGS {task.fields[name]}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("loss {task.fields[loss]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("train", total=tcfg.steps, completed=step, name=out.parent.parent.name, loss="-")
        while step < tcfg.steps:
            # Each step's batch depends on (seed, step) only, so a resumed run repeats an uninterrupted one.
            gen = torch.Generator().manual_seed(tcfg.seed * 1_000_003 + step)
            pick = torch.randperm(len(views.names), generator=gen)[: tcfg.batch].to(device)
            logits, match = model.logits(PatchFeatures(tokens[pick], feats.pixels, feats.grid))
            l_score = score_loss(logits, targets.scores[pick], tcfg.loss)
            loss = l_score
            if tcfg.correspondence_weight > 0:
                loss = loss + tcfg.correspondence_weight * correspondence_loss(
                    match, targets.patch[pick], targets.weight[pick]
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            if step % 10 == 0 or step == tcfg.steps:
                history.append({"step": step, "loss": float(loss.detach()), "score_loss": float(l_score.detach())})
                bar.update(task, completed=step, loss=f"{float(loss.detach()):.4f}")
            if step % tcfg.save_every == 0 or step == tcfg.steps:
                _save(out, model, opt, step, tcfg, history, source)
    (out.with_suffix(".json")).write_text(
        json.dumps(
            {
                "config": cfg.to_dict(),
                "train": tcfg.to_dict(),
                "rays": int(model.ray_origins.shape[0]),
                "source": source,
                "history": history,
            },
            indent=1,
        )
    )
    return model.eval()
