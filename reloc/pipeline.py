"""The pipeline's stages as library functions, one per stage, each with its dataclass config and
files between them (docs/architecture.md): `synth`, `validate`, `mvs`, `recon`, `index`,
`retrieve`, `evaluate`, `sixdgs`, and `TrainStage`, one `ns-train` run's arguments. The `reloc-*`
commands are thin wrappers over them (same options: the configs here), and `reloc-demo` chains them
in one process; training, `reloc.train.map.train_map` (`reloc-train`), runs each (submap, method)
in a process of its own.

Every stage starts from the random state of a fresh process (`fresh_random_state`), so a stage
gives the same outputs whether it runs alone or after others in one process.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import torch
import tyro

from reloc.eval.ideal_map import IdealSubmaps
from reloc.eval.localize import EvalConfig, TrainedSubmaps
from reloc.mvs.consistency import ConsistencyConfig
from reloc.mvs.fill import FillConfig
from reloc.mvs.planesweep import PlaneSweepConfig
from reloc.mvs.views import ViewSelectionConfig
from reloc.pose.sixdgs import SixDGSConfig
from reloc.pose.sixdgs_train import TrainConfig
from reloc.presets import Schedule
from reloc.retrieval.adapt import AdaptConfig
from reloc.retrieval.descriptors import DEFAULT_DESCRIPTOR, DescriptorName
from reloc.retrieval.index import IndexConfig
from reloc.retrieval.verify import VerifyConfig
from reloc.retrieval.views import RevisitViewConfig
from reloc.world.config import WorldConfig
from splatmap.mapdata import load_map, load_queries
from splatmap.submap import TRANSFORMS, SubmapFormatError

TORCH_SEED = 0
"""torch's global seed at each stage's start. A fresh process seeds torch at random, so no stage's
output may depend on it; a fixed seed makes any that did reproducible."""


def fresh_random_state() -> None:
    """Reset the global random generators a stage may draw from to a fresh process's state: torch's
    (to `TORCH_SEED`) and OpenCV's (RANSAC; seed 0 is its start state). NumPy's global generator is
    seeded from the OS in a fresh process, so no stage uses it."""
    torch.manual_seed(TORCH_SEED)
    if "cv2" in sys.modules:  # not imported yet: still in its start state
        sys.modules["cv2"].setRNGSeed(0)


class StageError(RuntimeError):
    pass


def _write_json(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=1) + "\n")


# --- world -----------------------------------------------------------------------------------------


@dataclass
class SynthStage:
    """`reloc-synth`: a synthetic benchmark world."""

    out: Path
    """Folder to write the world to (created; must not hold files yet)."""
    world: Annotated[WorldConfig, tyro.conf.arg(name="")]
    preset: tyro.conf.Suppress[str] = "custom"


def synth(cfg: SynthStage) -> dict:
    """Write the world under `cfg.out`; returns its manifest (`cfg.out/manifest.json`)."""
    from reloc.world.generate import generate_world

    fresh_random_state()
    return generate_world(cfg.world, cfg.out, preset=cfg.preset)


@dataclass
class ValidateStage:
    """`reloc-validate`: check a map folder."""

    map: tyro.conf.Positional[Path]
    """The map folder (holding map.json)."""


def validate(cfg: ValidateStage) -> dict:
    """Load every submap through the `metric-submap` dataparser and the queries; raises
    SubmapFormatError with the first problem. Returns `{"submaps": [per-submap summary], "queries":
    {"count", "by_revisit", "hard_negatives"} or None}`."""
    from regsplatfacto.data.dataparser import MetricSubmapDataParserConfig

    fresh_random_state()
    submaps = load_map(cfg.map)
    rows = []
    for s in submaps:
        parser = MetricSubmapDataParserConfig(data=s.path).setup()
        train, val = parser.get_dataparser_outputs("train"), parser.get_dataparser_outputs("val")
        cams = train.cameras
        rows.append(
            {
                "submap": s.name,
                "train": len(cams),
                "eval": len(val.cameras),
                "width": int(cams.width[0]),
                "height": int(cams.height[0]),
                "lidar_points": len(train.metadata["points3D_xyz"]),
                "coloured": bool(len(train.metadata["points3D_rgb"])),
                "extent_m": (train.scene_box.aabb[1] - train.scene_box.aabb[0]).tolist(),
                "priors": [k for k in ("depth", "normal", "gt_depth") if train.metadata[f"{k}_filenames"] is not None],
            }
        )
    queries = None
    if (cfg.map / "queries.json").is_file():
        qs = load_queries(cfg.map, submaps=submaps)
        kinds = sorted({q.revisit for q in qs})
        queries = {
            "count": len(qs),
            "by_revisit": {k: sum(q.revisit == k for q in qs) for k in kinds},
            "hard_negatives": sum(not q.relevant_submaps for q in qs),
        }
    return {"submaps": rows, "queries": queries}


# --- MVS priors ------------------------------------------------------------------------------------


@dataclass
class MVSStage:
    """`reloc-mvs`: MVS depth, normal and validity priors for the keyframes of a map's submaps."""

    map: Path
    """A map folder (with map.json) or a single submap folder (with transforms.json)."""
    backend: Literal["planesweep", "mvsanywhere"] = "planesweep"
    """planesweep: ours, no weights, CPU or CUDA. mvsanywhere: the user's MVSAnywhere install and checkpoint."""
    submaps: list[str] | None = None
    """Only these submaps (names in map.json); default all."""
    overwrite: bool = False
    """Recompute raw depths already cached for this backend."""
    consistency: bool = True
    """Apply the multi-view geometric-consistency filter."""
    fill: bool = True
    """Fill holes of the filtered depth by local plane fits (reloc/mvs/fill.py)."""
    views: ViewSelectionConfig = field(default_factory=ViewSelectionConfig)
    filter: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    planes: FillConfig = field(default_factory=FillConfig)
    """Settings of the hole filling."""
    planesweep: PlaneSweepConfig = field(default_factory=PlaneSweepConfig)
    mvsa_checkpoint: Path | None = None
    """MVSAnywhere checkpoint (mvsanywhere_hero.ckpt); default $RELOC_MVSA_CHECKPOINT."""
    mvsa_config: Path | None = None
    """MVSAnywhere model config yaml; default $RELOC_MVSA_CONFIG, then the installed package's hero config."""
    out: Path | None = None
    """Also write the summaries of all submaps to this JSON file."""


def mvs_submaps(cfg: MVSStage) -> list[Path]:
    """The submap folders `cfg` computes priors for."""
    if (cfg.map / TRANSFORMS).is_file():
        return [cfg.map]
    entries = load_map(cfg.map)
    if cfg.submaps:
        unknown = set(cfg.submaps) - {e.name for e in entries}
        if unknown:
            raise SubmapFormatError(f"{cfg.map / 'map.json'}: no submap named {sorted(unknown)}")
        entries = [e for e in entries if e.name in cfg.submaps]
    return [e.path for e in entries]


def mvs(cfg: MVSStage, on_frame: Callable[[Path, str], None] = lambda submap, name: None) -> dict:
    """Write the priors of every submap of `cfg`; returns the report (also written to `cfg.out` when
    set): backend, map, per-submap summaries and, on synthetic worlds, the accuracy of all submaps.
    `on_frame(submap folder, keyframe)` is called after each keyframe's raw depth (progress bars)."""
    from reloc.eval.depth import DepthErrors
    from reloc.mvs.pipeline import MVSPipelineConfig, run_submap

    fresh_random_state()
    dirs = mvs_submaps(cfg)
    if cfg.backend == "planesweep":
        from reloc.mvs.planesweep import PlaneSweepBackend

        backend = PlaneSweepBackend(cfg.planesweep)
    else:
        from reloc.mvs.mvsanywhere import MVSAnywhereBackend

        backend = MVSAnywhereBackend(checkpoint=cfg.mvsa_checkpoint, config_file=cfg.mvsa_config)
    config = MVSPipelineConfig(
        cfg.views, cfg.filter if cfg.consistency else None, cfg.planes if cfg.fill else None, cfg.overwrite
    )
    summaries = [run_submap(d, backend, config, on_frame=lambda name, d=d: on_frame(d, name)) for d in dirs]
    report = {"backend": backend.name, "map": str(cfg.map), "submaps": summaries}
    total = {"filtered": DepthErrors(), "unfiltered": DepthErrors()}
    for s in summaries:
        if "accuracy_sums" in s:
            total = {key: errors + DepthErrors(**s["accuracy_sums"][key]) for key, errors in total.items()}
    if total["filtered"].gt_pixels:
        report["accuracy"] = total["filtered"].summary()
        report["accuracy_unfiltered"] = total["unfiltered"].summary()
    if cfg.out:
        _write_json(cfg.out, report)
    return report


# --- training --------------------------------------------------------------------------------------


@dataclass
class TrainStage:
    """`ns-train METHOD ... metric-submap --data DATA`: one method on one submap folder."""

    method: str
    """An ns-train method (regsplatfacto/method_configs.py)."""
    data: Path
    """The submap folder (transforms.json)."""
    output_dir: Path
    """Runs are written to OUTPUT_DIR/<submap>/<method>/<timestamp>/."""
    schedule: Schedule
    device: Literal["cpu", "cuda"] = "cpu"
    timestamp: str | None = None
    """The run folder's name (default: ns-train's, the time it starts)."""
    steps_per_save: int | None = None
    """Steps between checkpoints (default: the method's, 2,000)."""
    seed: int | None = None
    """ns-train's --machine.seed (default: its own, 42)."""
    load_dir: Path | None = None
    """Resume from the latest checkpoint in this folder (a run's nerfstudio_models/)."""


def ns_train_argv(cfg: TrainStage) -> list[str]:
    """ns-train's arguments (after the program name) for `cfg`."""
    options = {
        "--timestamp": cfg.timestamp,
        "--steps-per-save": cfg.steps_per_save,
        "--machine.seed": cfg.seed,
        "--load-dir": cfg.load_dir,
    }
    return [
        cfg.method,
        "--output-dir",
        str(cfg.output_dir),
        "--machine.device-type",
        cfg.device,
        *cfg.schedule.ns_train_args(),
        *(arg for flag, value in options.items() if value is not None for arg in (flag, str(value))),
        "metric-submap",
        "--data",
        str(cfg.data),
    ]


def latest_run(output_dir: Path, submap: str, method: str) -> Path | None:
    """config.yml of the latest run of `method` on `submap` under `output_dir` with a checkpoint, or None."""
    done = sorted((output_dir / submap / method).glob("*/nerfstudio_models/*.ckpt"))
    return done[-1].parents[1] / "config.yml" if done else None


def check_methods(methods: list[str]) -> None:
    """Fail when a method is not an ns-train method (before any stage, so that a typo does not
    surface only after the world and MVS stages)."""
    from nerfstudio.configs.method_configs import all_methods  # ns-train's registry, plugins included

    unknown = [m for m in methods if m not in all_methods]
    if unknown:
        raise StageError(f"--methods {unknown}: not ns-train methods; these are: {', '.join(sorted(all_methods))}")


# --- reconstruction quality ------------------------------------------------------------------------


@dataclass
class ReconStage:
    """`reloc-recon`: reconstruction metrics of trained submaps (paper Table I)."""

    checkpoints: list[Path]
    """Run configs (`outputs/<submap>/<method>/<timestamp>/config.yml`)."""
    out: Path
    """JSON file to write."""


def recon(cfg: ReconStage, progress: Callable[[Iterable[Path]], Iterable[Path]] = iter) -> dict:
    """`{config path: {"method", "step", Chamfer, PSNR, SSIM, LPIPS, ...}}`, also written to `cfg.out`.
    `progress` wraps the runs' iteration (a progress bar)."""
    from reloc.checkpoints import load_pipeline
    from reloc.eval.recon import reconstruction_metrics

    fresh_random_state()
    results = {}
    for path in progress(cfg.checkpoints):
        config, pipeline, step = load_pipeline(path)
        results[str(path)] = {"method": config.method_name, "step": step, **reconstruction_metrics(pipeline)}
    _write_json(cfg.out, results)
    return results


# --- retrieval -------------------------------------------------------------------------------------


@dataclass
class IndexStage:
    """`reloc-index`: a FAISS index of every keyframe's global descriptor."""

    map: Path
    """The map folder (holding map.json)."""
    descriptor: DescriptorName = DEFAULT_DESCRIPTOR
    """Global descriptor: salad (needs dino_salad.ckpt), effnet_gem (package-shipped weights), gist (weights-free)."""
    weights: Path | None = None
    """Weights file (salad: dino_salad.ckpt, else looked up in $RELOC_SALAD_WEIGHTS, then the torch hub cache;
    effnet_gem: the pip package's file by default)."""
    out: Path | None = None
    """Index folder to write (default: MAP/retrieval/DESCRIPTOR)."""
    index: IndexConfig = field(default_factory=IndexConfig)
    batch_size: int = 16
    """Keyframes per descriptor batch."""
    device: str = "cpu"
    """Torch device for the learned descriptors."""
    adapt: bool = False
    """Index with effnet_salad, its head first trained on this map's keyframes (`reloc.retrieval.adapt`)
    and saved in the index folder (head.pt); --descriptor must be left at its default or be effnet_salad."""
    adaptation: AdaptConfig = field(default_factory=AdaptConfig)
    """How --adapt mines the map and trains the head."""
    views: bool = False
    """Also index views rendered from the map's keyframes and depth at poses a revisit could have
    (other headings, reverse included; `reloc.retrieval.views`), saved in MAP/retrieval/views and
    re-used; with --adapt the head trains on them too."""
    views_config: RevisitViewConfig = field(default_factory=RevisitViewConfig)
    """Where --views renders and how (`--views-config.depth gt` on generated worlds without MVS)."""


def index(cfg: IndexStage) -> tuple[Path, dict]:
    """Describe and index the map's keyframes (with --adapt, by a head adapted to them first);
    returns (the index folder written, its meta)."""
    from reloc.retrieval.adapt import HEAD_FILE, adapt_head, check_head_map, save_head
    from reloc.retrieval.descriptors import make_descriptor
    from reloc.retrieval.mapindex import default_index_dir, index_map
    from reloc.retrieval.views import map_revisit_views

    fresh_random_state()
    name, weights = cfg.descriptor, cfg.weights
    if cfg.adapt:
        if cfg.descriptor not in (DEFAULT_DESCRIPTOR, "effnet_salad") or cfg.weights is not None:
            raise ValueError(
                f"--adapt trains effnet_salad's head; it takes no --descriptor {cfg.descriptor} or --weights"
            )
        name = "effnet_salad"
    out = cfg.out or default_index_dir(cfg.map, name)
    views = map_revisit_views(cfg.map, cfg.views_config, cfg.device) if cfg.views else None
    adaptation = described = None
    if cfg.adapt:
        head, adaptation, described = adapt_head(cfg.map, cfg.adaptation, cfg.device, views)
        weights = out / HEAD_FILE
        save_head(head, adaptation, cfg.adaptation, weights)
    descriptor = make_descriptor(name, weights, cfg.device)
    if name == "effnet_salad" and not cfg.adapt:  # a head given with --weights: made for this map?
        check_head_map(descriptor.report, descriptor.weights, cfg.map)
    built = index_map(cfg.map, descriptor, cfg.index, cfg.batch_size, views, described)
    if views is not None:
        built.meta["views_config"] = asdict(cfg.views_config)
    if adaptation is not None:
        built.meta["adaptation"] = adaptation
    built.save(out)
    return out, built.meta


@dataclass
class RetrieveStage:
    """`reloc-retrieve`: the ranked candidate submaps of each query."""

    map: Path
    """The map folder (holding map.json); query image paths are relative to it."""
    queries: Path
    """queries.json (docs/data_format.md)."""
    out: Path
    """JSON file to write: the summary at the top level, per-query candidates under "queries"."""
    index: Path | None = None
    """Index folder (default: MAP/retrieval/<descriptor>)."""
    descriptor: DescriptorName = DEFAULT_DESCRIPTOR
    """Which index under MAP/retrieval/ to use when --index is not given."""
    weights: Path | None = None
    """Weights file for the index's descriptor (salad only)."""
    top_frames: int = 20
    """Frames retrieved per query (the search widens if they cover fewer than --top-submaps submaps)."""
    top_submaps: int = 5
    """Candidate submaps kept per query."""
    device: str = "cpu"
    """Torch device for the learned descriptors."""
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    """Geometric verification: `--verify.top-k K` re-ranks each query's first K candidates by
    epipolar inliers with their keyframes (`reloc.retrieval.verify`); the recall before it is kept
    under "unverified"."""


def retrieve(cfg: RetrieveStage) -> dict:
    """Retrieve every query; returns what it writes to `cfg.out` (the recall summary, the settings,
    and the per-query candidates under "queries")."""
    from reloc.retrieval.adapt import HEAD_FILE
    from reloc.retrieval.descriptors import make_descriptor
    from reloc.retrieval.index import FrameIndex
    from reloc.retrieval.mapindex import default_index_dir
    from reloc.retrieval.recall import stats, summarise
    from reloc.retrieval.retrieve import retrieve_queries
    from reloc.retrieval.verify import verify_candidates

    fresh_random_state()
    if cfg.top_frames < 1 or cfg.top_submaps < 1:
        raise ValueError("--top-frames and --top-submaps must be at least 1")
    folder = cfg.index or default_index_dir(cfg.map, cfg.descriptor)
    frames = FrameIndex.load(folder)
    queries = load_queries(cfg.map, cfg.queries, submaps=load_map(cfg.map))
    weights = cfg.weights
    if weights is None and (folder / HEAD_FILE).is_file():  # an adapted descriptor's head lives with its index
        weights = folder / HEAD_FILE
    descriptor = make_descriptor(frames.meta["descriptor"], weights, cfg.device)
    results = retrieve_queries(frames, descriptor, queries, cfg.top_frames, cfg.top_submaps)
    verified = {}
    if cfg.verify.top_k > 0:
        verified = {"unverified": summarise(results, frames.meta["submaps"]), "verify": asdict(cfg.verify)}
        results = verify_candidates(results, cfg.map, cfg.verify)
        verified["verify_ms_per_query"] = stats([r["verify_ms"] for r in results])
    out = {
        **summarise(results, frames.meta["submaps"]),
        **verified,
        "descriptor": frames.meta["descriptor"],
        "index": str(folder),
        "map": str(cfg.map),
        "top_frames": cfg.top_frames,
        "top_submaps": cfg.top_submaps,
        "queries": results,
    }
    _write_json(cfg.out, out)
    return out


# --- pose --------------------------------------------------------------------------------------------


@dataclass
class SixDGSStage:
    """`reloc-6dgs`: the 6DGS pose module of one trained submap."""

    run: Path
    """A trained regsplatfacto run's config.yml (metric-submap dataparser)."""
    model: SixDGSConfig = field(default_factory=SixDGSConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    weights: Path | None = None
    """Backbone weights (dinov2_vits14: dinov2_vits14_pretrain.pth, else $RELOC_DINOV2_WEIGHTS, then the torch
    hub cache; effnet_lite0: the pip package's file by default)."""
    out: Path | None = None
    """Where to save the module (default: next to the run's checkpoints, RUN/sixdgs/BACKBONE.pt)."""
    device: str = "cpu"


def sixdgs(cfg: SixDGSStage) -> dict:
    """Train (or resume, or load a finished) 6DGS module; returns `{"out", "submap", "rays",
    "casting_gaussians", "gaussians", "keyframes"}`."""
    from reloc.checkpoints import load_pipeline
    from reloc.pose.backbone import make_backbone
    from reloc.pose.scene import GaussianScene
    from reloc.pose.sixdgs_train import sixdgs_path, train_sixdgs, views_from_submap

    fresh_random_state()
    config, pipeline, step = load_pipeline(cfg.run)
    data = getattr(config.pipeline.datamanager.dataparser, "data", None)
    if type(config.pipeline.datamanager.dataparser).__name__ != "MetricSubmapDataParserConfig" or data is None:
        raise ValueError(f"{cfg.run}: not a metric-submap run; 6DGS needs the Gaussians in the submap's own frame")
    scene = GaussianScene.from_model(pipeline.model)
    views = views_from_submap(Path(data))
    backbone = make_backbone(cfg.model.backbone, cfg.model.short_side, cfg.weights, cfg.device)
    out = cfg.out or sixdgs_path(cfg.run, cfg.model.backbone)
    model = train_sixdgs(
        scene,
        views,
        backbone,
        out,
        cfg.model,
        cfg.train,
        cfg.device,
        source={"run_config": str(Path(cfg.run).resolve()), "checkpoint_step": step},
    )
    return {
        "out": out,
        "submap": Path(data).name,
        "rays": int(model.ray_origins.shape[0]),
        "casting_gaussians": int(model.ray_gaussian.unique().numel()),
        "gaussians": len(scene),
        "keyframes": len(views.names),
    }


# --- evaluation ------------------------------------------------------------------------------------


@dataclass
class EvalStage:
    """`reloc-eval`: relocalize the queries against their retrieved candidates with each method."""

    map: Path
    """The map folder (map.json; query image paths are relative to it)."""
    out: Path
    runs: list[Path] = field(default_factory=list)
    """Folders holding the trained runs (…/<submap>/<variant>/<timestamp>/config.yml); not read
    with --eval.map ideal."""
    retrieval: Path | None = None
    """Candidates per query: the file `reloc-retrieve` wrote (not read with --eval.retrieval oracle)."""
    queries: Path | None = None
    """queries.json (default: MAP/queries.json)."""
    variants: list[str] | None = None
    """Only these variants (default: every variant found)."""
    recon: Path | None = None
    """reloc-recon's JSON for these runs: adds Table I and PSNR vs Chamfer to the report."""
    panels: int = 4
    """Queries per (variant, method) in the qualitative panels (0: none)."""
    view_quality: bool = True
    """Render each variant's map at every query's true pose and compare it with the query
    (`reloc.eval.view_quality`: PSNR, SSIM, LPIPS, coverage, depth error per revisit type)."""
    eval: EvalConfig = field(default_factory=EvalConfig)


def evaluate(cfg: EvalStage) -> dict:
    """Run (or resume) the evaluation and write every output under `cfg.out`; returns the summary
    (`cfg.out/summary.json`)."""
    from reloc.eval.localize import evaluate as localize_queries
    from reloc.eval.panels import render_panels
    from reloc.eval.report import write_outputs
    from reloc.eval.view_quality import TEXTURED, TexturedMaps, summarise_view_quality, view_quality
    from reloc.pose.estimators import EstimatorContext, make_estimator

    fresh_random_state()
    recon_results = None
    if cfg.recon is not None:
        if not cfg.recon.is_file():
            raise FileNotFoundError(f"{cfg.recon}: no such reloc-recon file")
        recon_results = json.loads(cfg.recon.read_text())
    # Loaded once, for the poses and the panels.
    submaps = IdealSubmaps(cfg.map) if cfg.eval.map == "ideal" else TrainedSubmaps(cfg.map, cfg.runs, cfg.eval)
    records = localize_queries(cfg.map, cfg.retrieval, cfg.runs, cfg.out, cfg.eval, cfg.queries, cfg.variants, submaps)
    panels = render_panels(records, cfg.map, submaps, cfg.out, cfg.queries, cfg.panels) if cfg.panels > 0 else None
    quality = None
    if cfg.view_quality:
        queries = load_queries(cfg.map, cfg.queries, list(submaps.entries.values()))
        variants = sorted({r["variant"] for r in records})
        records_vq = view_quality(queries, submaps, variants, cfg.out)
        context = EstimatorContext(cfg.eval)
        if any("texture" in make_estimator(m, context).config_fields for m in cfg.eval.methods):
            # The renders the -textured methods match against, at the same poses.
            records_vq = view_quality(
                queries,
                TexturedMaps(submaps, cfg.eval.texture, cfg.eval.device),
                [v + TEXTURED for v in variants],
                cfg.out,
            )
        quality = summarise_view_quality(records_vq)
    return write_outputs(records, cfg.out, cfg.eval.top_k, recon_results, panels, quality)
