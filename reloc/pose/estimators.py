"""The registered relocalization methods (`ESTIMATORS`), each a `reloc.pose.estimator.PoseEstimator`
over a library function: 6DGS in either mode (`reloc.pose.sixdgs`), the PnP baseline against the
candidate's retrieved keyframes (`reloc.pose.pnp`), PnP against views rendered at revisit poses
(`reloc.pose.novel_pnp`, keyframe-textured: `reloc.pose.textured`), one method's pose where it finds
one and another's elsewhere (`Fallback`), and render-and-compare refinement of another method's
pose (`Refined`, `reloc.pose.refine`). A new method is a module with its estimator and
one line in `ESTIMATORS`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Literal, Protocol

import torch

from .backbone import make_backbone
from .estimator import Candidate, PoseEstimator, PoseResult, QueryImage, TrainedSubmap, prepared
from .features import CachingMatcher, Matcher, make_matcher
from .novel_pnp import NovelPnPConfig, NovelReferences, build_references, estimate_pose_novel
from .pnp import KeyframeVotes, PnPConfig, estimate_pose_pnp
from .refine import RefineConfig, refine_pose
from .scene import GaussianScene
from .sixdgs import Mode, SixDGS, SixDGSConfig, estimate_pose
from .sixdgs_train import TrainConfig, load_sixdgs, sixdgs_path, train_sixdgs, views_from_submap
from .textured import TextureConfig, textured


class EstimatorSettings(Protocol):
    """The evaluation settings the methods read, as `reloc.eval.localize.EvalConfig` documents them."""

    sixdgs: SixDGSConfig
    sixdgs_train: TrainConfig
    train_missing: bool
    pnp: PnPConfig
    pnp_references: int
    pnp_frames: Literal["retrieved", "voted"]
    novel_pnp: NovelPnPConfig
    texture: TextureConfig
    refine: RefineConfig
    device: str


class EstimatorContext:
    """What the methods of one evaluation share: its settings and one matcher, built on first use,
    that keeps the features of the keyframes it has seen (matched against many queries)."""

    def __init__(self, settings: EstimatorSettings):
        self.settings = settings
        self._matcher: Matcher | None = None

    def matcher(self) -> Matcher:
        if self._matcher is None:
            s = self.settings
            # The evaluation's device unless the matcher's own settings name one.
            kwargs = {"device": s.device, **s.pnp.matcher_kwargs}
            self._matcher = CachingMatcher(make_matcher(s.pnp.matcher, **kwargs))
        return self._matcher


def _ms(start: float, end: float) -> float:
    return 1e3 * (end - start)


class SixDGSEstimator:
    """6DGS (`reloc.pose.sixdgs.estimate_pose`) in `mode`, with the submap's module saved next to
    its run's checkpoints (`reloc-6dgs`), or trained there on first use when `train_missing`."""

    config_fields = frozenset({"sixdgs", "sixdgs_train", "train_missing", "device"})
    prior_method = None

    def __init__(self, ctx: EstimatorContext, mode: Mode):
        self.settings, self.mode = ctx.settings, mode

    def prepare(self, submap: TrainedSubmap) -> tuple[SixDGS, Callable]:
        """`(module, its backbone)`, shared by both modes."""
        return prepared(submap, ("6dgs", self.settings.sixdgs.backbone), lambda: self._load(submap))

    def _load(self, submap: TrainedSubmap) -> tuple[SixDGS, Callable]:
        s = self.settings
        path = sixdgs_path(submap.run, s.sixdgs.backbone)
        if path.is_file():
            model = load_sixdgs(path, s.device)
        elif s.train_missing:
            scene = GaussianScene.from_model(submap.pipeline.model)
            backbone = make_backbone(s.sixdgs.backbone, s.sixdgs.short_side, device=s.device)
            model = train_sixdgs(
                scene,
                views_from_submap(submap.entry.path),
                backbone,
                path,
                s.sixdgs,
                s.sixdgs_train,
                s.device,
                source={"run_config": str(submap.run), "checkpoint_step": submap.step},
            )
        else:
            raise FileNotFoundError(
                f"{path}: no 6DGS module for {submap.run}; run `reloc-6dgs --run {submap.run}` or pass --train-missing"
            )
        return model, make_backbone(model.cfg.backbone, model.cfg.short_side, device=s.device)

    def estimate(self, query: QueryImage, candidate: Candidate, prior: PoseResult | None = None) -> PoseResult:
        model, backbone = self.prepare(candidate.submap)
        t0 = time.perf_counter()
        patches = backbone(query.image[None])
        t1 = time.perf_counter()
        result = estimate_pose(model, patches, torch.tensor(query.K, device=self.settings.device), self.mode)
        return replace(result, timings={"backbone": _ms(t0, t1), "solve": _ms(t1, time.perf_counter())})


class PnPEstimator:
    """The PnP baseline (`reloc.pose.pnp.estimate_pose_pnp`) against `pnp_references` keyframes of
    the candidate, their depth rendered from its Gaussians: those retrieval ranked best
    (`pnp_frames="retrieved"`; its best-retrieved one when it ranked none of the candidate's
    frames) or those the query's local features vote for (`"voted"`, `reloc.pose.pnp.KeyframeVotes`).
    Confidence: the inlier share of the correspondences. Diagnostics: the solve's, and `frames`."""

    config_fields = frozenset({"pnp", "pnp_references", "pnp_frames"})
    prior_method = None

    def __init__(self, ctx: EstimatorContext):
        self.ctx = ctx

    def prepare(self, submap: TrainedSubmap) -> KeyframeVotes | None:
        """The submap's keyframes as a voting index, with `pnp_frames="voted"` (None otherwise)."""
        s = self.ctx.settings
        if s.pnp_frames != "voted":
            return None
        build = lambda: KeyframeVotes(submap.entry.path, self.ctx.matcher())
        return prepared(submap, ("keyframe-votes", s.pnp.matcher), build)

    def estimate(self, query: QueryImage, candidate: Candidate, prior: PoseResult | None = None) -> PoseResult:
        s = self.ctx.settings
        votes = self.prepare(candidate.submap)
        t0 = time.perf_counter()
        frames = candidate.top_frames[: s.pnp_references] or (candidate.best_frame,)
        if votes is not None:
            frames = votes.best(self.ctx.matcher().extract(query.image), s.pnp_references, s.device) or frames
        references = [candidate.submap.reference(f) for f in frames]
        t1 = time.perf_counter()
        result = estimate_pose_pnp(query.image, query.K, references, s.pnp, self.ctx.matcher())
        return replace(
            result,
            timings={"references": _ms(t0, t1), "pnp": _ms(t1, time.perf_counter())},
            diagnostics={**result.diagnostics, "frames": list(frames)},
        )


class NovelPnPEstimator:
    """PnP against views rendered from the candidate's map at poses a revisit could have
    (`reloc.pose.novel_pnp`), built once per submap and saved beside its run; `textured`: the
    views' colours come from the submap's keyframes (`reloc.pose.textured`), their depth from the
    map. Confidence: the inlier share of the correspondences."""

    prior_method = None

    def __init__(self, ctx: EstimatorContext, textured: bool = False):
        self.ctx, self.textured = ctx, textured
        self.config_fields = frozenset({"novel_pnp", "pnp"} | ({"texture"} if textured else set()))

    def prepare(self, submap: TrainedSubmap) -> NovelReferences:
        s = self.ctx.settings
        texture = s.texture if self.textured else None
        # The views' features are kept with them, not in the shared matcher's cache of keyframes.
        build = lambda: build_references(
            submap, self.ctx.matcher().matcher, s.pnp.matcher, s.novel_pnp, texture, s.device
        )
        return prepared(submap, ("novel-pnp", s.novel_pnp, s.pnp.matcher, texture), build)

    def estimate(self, query: QueryImage, candidate: Candidate, prior: PoseResult | None = None) -> PoseResult:
        t0 = time.perf_counter()
        refs = self.prepare(candidate.submap)
        t1 = time.perf_counter()
        s = self.ctx.settings
        result = estimate_pose_novel(query.image, query.K, refs, self.ctx.matcher(), s.novel_pnp, s.pnp, s.device)
        return replace(result, timings={"references": _ms(t0, t1), "pnp": _ms(t1, time.perf_counter())})


class Refined:
    """Method `base`'s pose refined by render-and-compare (`reloc.pose.refine.refine_pose`, with
    PnP's matcher and RANSAC settings), against keyframe-textured renders when the base's are
    (`reloc.pose.textured`, the settings' `texture`). A pose its render verified gets confidence
    1 + inlier share (above every unverified one); otherwise the base's pose and confidence stay. A
    failed base is the result."""

    def __init__(self, ctx: EstimatorContext, base: str):
        self.ctx, self.prior_method = ctx, base
        self.base = make_estimator(base, ctx)
        self.config_fields = self.base.config_fields | {"refine", "pnp"}
        self.textured = "texture" in self.base.config_fields  # it renders what its base matched against

    def prepare(self, submap: TrainedSubmap):
        return self.base.prepare(submap)

    def estimate(self, query: QueryImage, candidate: Candidate, prior: PoseResult | None = None) -> PoseResult:
        """`prior`: the base's result for this (query, candidate), refined instead of estimating again."""
        coarse = prior if prior is not None else self.base.estimate(query, candidate)
        if not coarse.ok:
            return coarse
        t0 = time.perf_counter()
        s = self.ctx.settings
        submap = candidate.submap
        render = textured(submap, s.texture, s.device).render if self.textured else submap.render
        fine = refine_pose(query.image, query.K, coarse.c2w_cv, render, self.ctx.matcher(), s.refine, s.pnp)
        return replace(
            fine,
            confidence=fine.confidence if fine.verified else coarse.confidence,
            timings={**coarse.timings, "refine": _ms(t0, time.perf_counter())},
            diagnostics={**fine.diagnostics, "base": coarse.diagnostics},
        )


class Fallback:
    """Method `first`'s pose where it finds one, else method `then`'s: one method that keeps a
    cheap, precise method's answers and turns to a costlier one only where the first has none (for
    `pnp-else-textured`: keyframe PnP, which places same-heading repeats but finds too few matches
    for crossings and reverse passes, then PnP against keyframe-textured views at revisit poses).
    No confidence threshold decides between them: the first's own acceptance (RANSAC inliers) does.
    Diagnostics: the chosen result's, with `chosen` (its method) and, when `then` ran, `first_failure`."""

    def __init__(self, ctx: EstimatorContext, first: str, then: str):
        self.ctx, self.prior_method = ctx, first
        self.first, self.then = make_estimator(first, ctx), make_estimator(then, ctx)
        self.names = (first, then)
        self.config_fields = self.first.config_fields | self.then.config_fields

    def prepare(self, submap: TrainedSubmap) -> tuple:
        return self.first.prepare(submap), self.then.prepare(submap)

    def estimate(self, query: QueryImage, candidate: Candidate, prior: PoseResult | None = None) -> PoseResult:
        """`prior`: `first`'s result for this (query, candidate), used instead of estimating again."""
        first = prior if prior is not None else self.first.estimate(query, candidate)
        if first.ok:
            return replace(first, diagnostics={**first.diagnostics, "chosen": self.names[0]})
        then = self.then.estimate(query, candidate)
        timings = {**{f"{self.names[0]}.{k}": v for k, v in first.timings.items()}, **then.timings}
        diagnostics = {**then.diagnostics, "chosen": self.names[1], "first_failure": first.failure}
        return replace(then, timings=timings, diagnostics=diagnostics)


ESTIMATORS: dict[str, Callable[[EstimatorContext], PoseEstimator]] = {
    "6dgs-improved": lambda ctx: SixDGSEstimator(ctx, "improved"),
    "6dgs-paper": lambda ctx: SixDGSEstimator(ctx, "paper"),
    "pnp": PnPEstimator,
    "novel-pnp": NovelPnPEstimator,
    "novel-pnp-textured": lambda ctx: NovelPnPEstimator(ctx, textured=True),
    "6dgs-improved-refined": lambda ctx: Refined(ctx, "6dgs-improved"),
    "pnp-refined": lambda ctx: Refined(ctx, "pnp"),
    "novel-pnp-refined": lambda ctx: Refined(ctx, "novel-pnp"),
    "novel-pnp-textured-refined": lambda ctx: Refined(ctx, "novel-pnp-textured"),
    "pnp-else-textured": lambda ctx: Fallback(ctx, "pnp", "novel-pnp-textured"),
    "pnp-else-textured-refined": lambda ctx: Refined(ctx, "pnp-else-textured"),
}
"""Method name -> factory of its estimator. `6dgs-<mode>`: 6DGS; `pnp`: the paper's baseline;
`novel-pnp`: PnP against views rendered at revisit poses (`-textured`: coloured by the keyframes);
`pnp-else-textured`: `pnp`'s pose where it finds one, else `novel-pnp-textured`'s;
`<method>-refined`: render-and-compare from that method's pose. The first three are the paper's
comparison."""


def make_estimator(name: str, ctx: EstimatorContext) -> PoseEstimator:
    """The estimator registered as `name` (`ESTIMATORS`), built for `ctx`."""
    try:
        factory = ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown pose estimation method {name!r}; registered: {list(ESTIMATORS)}") from None
    return factory(ctx)
