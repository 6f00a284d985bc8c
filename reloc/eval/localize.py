"""The relocalization evaluation loop behind `reloc-eval`: per query, its retrieved candidate
submaps (a `reloc-retrieve` file), a pose per candidate from each method (a registered
`reloc.pose.estimators` estimator: 6DGS in both modes, PnP against the candidate's retrieved
keyframes with depth rendered from its Gaussians, either refined by render-and-compare), errors
in the world frame. Records go to `results.jsonl` as they are produced, one line per (variant,
method, query); a rerun skips what is there.

Runs are nerfstudio run folders `.../<submap>/<variant>/<timestamp>/config.yml`: those a
`reloc-train` index (RUNS/index.json) records as done, or elsewhere the latest timestamp of each
(submap, variant).
"""

from __future__ import annotations

import json
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from PIL import Image
from rich.progress import Progress

from reloc.eval.ideal_map import IdealSubmaps
from reloc.eval.pose_recall import pose_errors
from reloc.pose.estimator import Candidate, PoseEstimator, PoseResult, QueryImage
from reloc.pose.estimators import ESTIMATORS, EstimatorContext, make_estimator
from reloc.pose.novel_pnp import NovelPnPConfig
from reloc.pose.pnp import PnPConfig, Reference
from reloc.pose.refine import RefineConfig
from reloc.pose.sixdgs import SixDGSConfig
from reloc.pose.sixdgs_train import TrainConfig
from reloc.pose.textured import TextureConfig
from reloc.train.runs import INDEX, finished_runs
from splatmap.camera import c2w_cv_from_gl, c2w_gl_from_cv
from splatmap.mapdata import Query, SubmapEntry, adjacent_submaps, load_map, load_queries
from splatmap.submap import load_submap

METHODS = tuple(ESTIMATORS)
"""The registered methods (`reloc.pose.estimators.ESTIMATORS`)."""
DEFAULT_METHODS = ("6dgs-improved", "6dgs-paper", "pnp", "pnp-else-textured")
"""The paper's comparison (6DGS in both modes, the PnP baseline), then the best pipeline measured:
keyframe PnP, else PnP against keyframe-textured views at revisit poses (it reuses `pnp`'s records,
so it costs only where PnP finds no pose; docs/results.md, "Revisits on GPU-trained maps"). The
refined methods are opt-in: on the CPU demo's maps (160x120, ~20 dB) few renders match their query
(docs/results.md, "Render-and-compare refinement")."""


@dataclass(frozen=True)
class EvalConfig:
    methods: tuple[str, ...] = DEFAULT_METHODS
    """Registered methods (`reloc.pose.estimators.ESTIMATORS`)."""
    retrieval: Literal["retrieved", "oracle"] = "retrieved"
    """retrieved: the candidates of the retrieval file. oracle: retrieval taken out: each query's
    relevant submaps (ground truth, most overlapping first), their keyframes ranked by
    `oracle_candidates`; the pose methods' recall when retrieval makes no mistake."""
    map: Literal["trained", "ideal"] = "trained"
    """trained: the Gaussians of the runs found. ideal (generated worlds): the world's own renderer
    draws what the methods match against (`reloc.eval.ideal_map`), one variant `ideal`: the pose
    method's ceiling on that world. 6DGS needs Gaussians and is refused there."""
    refine: RefineConfig = field(default_factory=RefineConfig)
    """Rounds and acceptance of the `-refined` methods (their matcher and RANSAC: `pnp`'s)."""
    top_k: int = 3
    """Candidate submaps per query (from the retrieval file's ranking)."""
    pnp_references: int = 3
    """PnP: keyframes of the candidate submap matched against the query."""
    pnp_frames: Literal["retrieved", "voted"] = "retrieved"
    """PnP: which keyframes. retrieved: those retrieval ranked best (the paper's baseline). voted:
    those the query's local features vote for among all of the submap's keyframes
    (`reloc.pose.pnp.KeyframeVotes`); opt-in: it places more of the demo's repeats and fewer on a
    world of another seed (docs/results.md, "Keyframe PnP with textured views where it fails")."""
    pnp: PnPConfig = field(default_factory=PnPConfig)
    novel_pnp: NovelPnPConfig = field(default_factory=NovelPnPConfig)
    """novel-pnp: where its reference views are rendered and how many a query is matched with."""
    texture: TextureConfig = field(default_factory=TextureConfig)
    """The `-textured` methods: how the keyframes colour the map's renders (`reloc.pose.textured`)."""
    sixdgs: SixDGSConfig = field(default_factory=SixDGSConfig)
    """6DGS settings used when a module is missing and --train-missing is given; an existing module keeps its own."""
    sixdgs_train: TrainConfig = field(default_factory=TrainConfig)
    train_missing: bool = False
    """Train missing 6DGS modules (next to the run's checkpoints) instead of failing."""
    min_accumulation: float = 0.5
    """PnP: rendered depth counts where the rendered opacity exceeds this."""
    device: str = "cpu"


def find_runs(folders: list[Path]) -> dict[tuple[str, str], Path]:
    """`{(submap, variant): config.yml}` under `folders`: of a `reloc-train` folder (with
    index.json), the runs its index records as done; of any other, the latest run of each."""
    runs: dict[tuple[str, str], Path] = {}
    for folder in folders:
        if (Path(folder) / INDEX).is_file():
            runs.update(finished_runs(Path(folder)))
            continue
        for cfg in sorted(Path(folder).rglob("config.yml")):
            key = (cfg.parents[2].name, cfg.parents[1].name)
            if key not in runs or cfg.parent.name > runs[key].parent.name:
                runs[key] = cfg
    if not runs:
        raise FileNotFoundError(f"no nerfstudio run (…/<submap>/<variant>/<timestamp>/config.yml) under {folders}")
    return runs


REFERENCES_KEPT = 16
"""Keyframe references (image + rendered depth) kept per trained submap."""


class TrainedSubmap:
    """One trained (submap, variant): the pipeline and its keyframe cameras, loaded once, and what
    the estimators prepared for it (a `reloc.pose.estimator.TrainedSubmap`)."""

    def __init__(
        self,
        run: Path,
        entry: SubmapEntry,
        cfg: EvalConfig,
        neighbours: Callable[[int], list[TrainedSubmap]] = lambda count: [],
    ):
        from reloc.checkpoints import load_pipeline

        self.run, self.entry, self.cfg, self.neighbours = run, entry, cfg, neighbours
        _, self.pipeline, self.step = load_pipeline(run)
        self.pipeline.to(cfg.device)
        self.prepared: dict = {}
        """The estimators' state for this submap (`reloc.pose.estimator.prepared`)."""
        self.cache_dir: Path | None = run.parent
        """Where estimators save what they build for this run (beside its checkpoints)."""
        self.render_settings = {"min_accumulation": cfg.min_accumulation}
        self._references: OrderedDict[str, Reference] = OrderedDict()

    @torch.no_grad()
    def _render(self, cam) -> tuple[np.ndarray, np.ndarray]:
        """`(rgb [H, W, 3] uint8, depth [H, W] float64)` of one nerfstudio camera; depth is z-depth in
        metres, 0 where the rendered opacity is below `min_accumulation`."""
        out = self.pipeline.model.get_outputs_for_camera(cam.to(self.pipeline.model.device))
        rgb = (out["rgb"].clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        depth = out["depth"][..., 0] * (out["accumulation"][..., 0] > self.cfg.min_accumulation)
        return rgb, depth.cpu().numpy().astype(np.float64)

    def render(self, c2w_cv: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """The Gaussians from camera-to-submap `c2w_cv [4, 4]` (OpenCV axes) with pixel intrinsics
        `K`: `(rgb [height, width, 3] uint8, depth [height, width])` as `_render` (a
        `reloc.pose.refine.Renderer`)."""
        from nerfstudio.cameras.cameras import Cameras

        c2w_gl = torch.tensor(c2w_gl_from_cv(np.asarray(c2w_cv, np.float64))[:3], dtype=torch.float32)
        cam = Cameras(
            camera_to_worlds=c2w_gl[None],
            fx=float(K[0, 0]),
            fy=float(K[1, 1]),
            cx=float(K[0, 2]),
            cy=float(K[1, 2]),
            width=int(width),
            height=int(height),
        )
        return self._render(cam)

    def reference(self, frame: str) -> Reference:
        """Keyframe `frame` with the depth rendered from the Gaussians at its pose, read-only. The
        last REFERENCES_KEPT are kept: queries along a pass retrieve the same keyframes, and
        rendering their depth was half of PnP's time per query on the CPU."""
        if frame in self._references:
            self._references.move_to_end(frame)
            return self._references[frame]
        ref = self._references[frame] = self._reference(frame)
        for array in ref:
            array.setflags(write=False)
        if len(self._references) > REFERENCES_KEPT:
            self._references.popitem(last=False)
        return ref

    def _reference(self, frame: str) -> Reference:
        dm = self.pipeline.datamanager
        for dataset in (dm.train_dataset, dm.eval_dataset):
            names = [Path(p).stem for p in dataset.image_filenames]
            if frame in names:
                i = names.index(frame)
                cam = dataset.cameras[i : i + 1]
                _, depth = self._render(cam)
                image = np.asarray(Image.open(dataset.image_filenames[i]).convert("RGB"))
                K = cam.get_intrinsics_matrices()[0].numpy().astype(np.float64)
                c2w_gl = np.eye(4)
                c2w_gl[:3] = cam.camera_to_worlds[0].numpy()
                return Reference(image, K, c2w_cv_from_gl(c2w_gl), depth)
        raise KeyError(f"{self.run}: keyframe {frame!r} is in neither split of the run's data")


class TrainedSubmaps:
    """The runs under some folders, each loaded (`TrainedSubmap`) the first time it is asked for."""

    def __init__(self, map_root: Path, run_folders: list[Path], cfg: EvalConfig):
        self.entries = {e.name: e for e in load_map(map_root)}
        self.runs = find_runs(run_folders)
        self.cfg = cfg
        self._loaded: dict[tuple[str, str], TrainedSubmap] = {}

    @property
    def variants(self) -> list[str]:
        return sorted({v for _, v in self.runs})

    def get(self, name: str, variant: str) -> TrainedSubmap | None:
        """Submap `name` as trained by `variant`, None when there is no such run."""
        if (name, variant) not in self.runs:
            return None
        if (name, variant) not in self._loaded:
            self._loaded[(name, variant)] = TrainedSubmap(
                self.runs[(name, variant)], self.entries[name], self.cfg, lambda n: self.neighbours(name, variant, n)
            )
        return self._loaded[(name, variant)]

    def neighbours(self, name: str, variant: str, count: int) -> list[TrainedSubmap]:
        """`variant`'s maps of the `count` submaps before and after `name` (`adjacent_submaps`), those trained."""
        maps = (self.get(n, variant) for n in adjacent_submaps(list(self.entries), name, count))
        return [m for m in maps if m is not None]


def oracle_candidates(q: Query, keyframe_centres: dict[str, dict[str, np.ndarray]]) -> dict:
    """Query `q`'s candidates in the retrieval file's layout (`reloc-retrieve`) as perfect retrieval
    would give them: its relevant submaps in their order (most overlapping first), and each one's
    keyframes, its covisible ones first (`q.covisible_keyframes`), each group nearest first (camera
    centres, world frame). `keyframe_centres`: submap -> keyframe -> world centre `[3]`."""
    centre = q.c2w_gl_world[:3, 3]
    candidates, frames = [], []
    for rank, submap in enumerate(q.relevant_submaps, 1):
        centres = keyframe_centres[submap]
        ranked = sorted(
            centres,
            key=lambda k: (f"{submap}/{k}" not in q.covisible_keyframes, float(np.linalg.norm(centres[k] - centre))),
        )
        candidates.append({"rank": rank, "submap": submap, "best_frame": ranked[0]})
        frames += [{"frame": k, "submap": submap} for k in ranked]
    return {"query": q.name, "candidates": candidates, "top_frames": frames}


def keyframe_centres(entry: SubmapEntry) -> dict[str, np.ndarray]:
    """Keyframe name -> camera centre `[3]` in the world frame, of submap `entry`."""
    keyframes = load_submap(entry.path, check_images=False).keyframes
    return {kf.name: (entry.T_world_submap @ kf.c2w_gl)[:3, 3] for kf in keyframes}


def _records(path: Path) -> Iterator[dict]:
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                yield json.loads(line)


def evaluate(
    map_root: Path,
    retrieval: Path | None,
    run_folders: list[Path],
    out: Path,
    cfg: EvalConfig = EvalConfig(),
    queries_file: Path | None = None,
    variants: list[str] | None = None,
    submaps: TrainedSubmaps | IdealSubmaps | None = None,
) -> list[dict]:
    """Run (or resume) the evaluation; returns every record of `out/results.jsonl`. `retrieval`:
    the retrieval file (None with `cfg.retrieval == "oracle"`). `submaps`: the loaded runs to use
    (and share with `render_panels`), by default loaded from `run_folders` (with `cfg.map ==
    "ideal"`: the world's renderer, `run_folders` unused)."""
    if (retrieval is None) != (cfg.retrieval == "oracle"):
        raise ValueError(
            "--retrieval FILE (reloc-retrieve's output) is needed, and only needed, with --eval.retrieval retrieved "
            f"(given: {retrieval}, --eval.retrieval {cfg.retrieval}); the oracle's candidates come from queries.json"
        )
    context = EstimatorContext(cfg)
    estimators = {m: make_estimator(m, context) for m in cfg.methods}
    gaussian_only = [m for m, e in estimators.items() if "sixdgs" in e.config_fields]
    if cfg.map == "ideal" and gaussian_only:
        raise ValueError(f"--eval.map ideal has no Gaussians for {gaussian_only} (6DGS); choose other --eval.methods")
    out.mkdir(parents=True, exist_ok=True)
    config = json.loads(json.dumps(asdict(cfg), default=str))
    for section in ("refine", "novel_pnp", "texture"):
        if not any(section in e.config_fields for e in estimators.values()):
            del config[section]  # unused, so it neither splits evaluations nor refuses ones from before it existed
    if cfg.retrieval == "retrieved":
        del config["retrieval"]  # the default: evaluations from before the oracle existed resume
    if cfg.map == "trained":
        del config["map"]  # likewise
    source = "oracle" if retrieval is None else str(Path(retrieval).resolve())
    settings = {"map": str(Path(map_root).resolve()), "retrieval": source, "config": config}
    settings_path = out / "eval_config.json"
    if settings_path.is_file() and json.loads(settings_path.read_text()) != settings:
        raise ValueError(f"{out}: holds an evaluation with other settings ({settings_path}); use another --out")
    settings_path.write_text(json.dumps(settings, indent=1))

    if submaps is None:
        submaps = IdealSubmaps(map_root) if cfg.map == "ideal" else TrainedSubmaps(map_root, run_folders, cfg)
    queries = {q.name: q for q in load_queries(map_root, queries_file, list(submaps.entries.values()))}
    if retrieval is None:
        relevant = {s for q in queries.values() for s in q.relevant_submaps}
        centres = {s: keyframe_centres(submaps.entries[s]) for s in sorted(relevant)}
        by_query = {name: oracle_candidates(q, centres) for name, q in queries.items()}
    else:
        by_query = {r["query"]: r for r in json.loads(Path(retrieval).read_text())["queries"]}
        missing = sorted(set(queries) - set(by_query))
        if missing:
            raise ValueError(f"{retrieval}: has no candidates for queries {missing[:5]}; rerun reloc-retrieve on them")
    variants = variants or submaps.variants
    results_path = out / "results.jsonl"
    # Candidates per (variant, method, query), done or made now: a method with a prior method (a
    # refined one) starts from that method's. Each method runs on every variant before the next
    # starts, so an evaluation cut short still compares the variants.
    done = {(r["variant"], r["method"], r["query"]): r["candidates"] for r in _records(results_path)}
    todo = [(v, m, q) for m in cfg.methods for v in variants for q in queries if (v, m, q) not in done]
    with open(results_path, "a") as sink, Progress() as bar:
        task = bar.add_task("relocalizing", total=len(todo))
        for variant, method, qname in todo:
            q, estimator = queries[qname], estimators[method]
            priors = done.get((variant, estimator.prior_method, qname)) if estimator.prior_method else None
            candidates = _localize(q, by_query[qname], variant, estimator, submaps, cfg, priors)
            done[(variant, method, qname)] = candidates
            record = {
                "variant": variant,
                "method": method,
                "query": qname,
                "revisit": q.revisit,
                "relevant_submaps": list(q.relevant_submaps),
                "candidates": candidates,
            }
            sink.write(json.dumps(record) + "\n")
            sink.flush()
            bar.advance(task)
    return list(_records(results_path))


def _prior(row: dict) -> PoseResult:
    """A recorded candidate as the result it recorded."""
    timings = {"total": row["ms"]}
    if row["ok"]:
        return PoseResult(np.asarray(row["c2w_cv"], np.float64), row["confidence"], timings=timings)
    return PoseResult(None, row["confidence"], failure=row["failure"], timings=timings)


def _localize(
    q: Query,
    retrieved: dict,
    variant: str,
    estimator: PoseEstimator,
    submaps: TrainedSubmaps,
    cfg: EvalConfig,
    priors: list[dict] | None = None,
) -> list[dict]:
    """One record's candidates. `priors`: the candidates of this query by `estimator.prior_method`
    when this evaluation has them; their results are the estimator's `prior` instead of being made
    again, and their time counts in the record's."""
    query = QueryImage(q.name, np.asarray(Image.open(q.image_path).convert("RGB")), q.intrinsics.K())
    gt = c2w_cv_from_gl(q.c2w_gl_world)
    known = {row["submap"]: row for row in priors or [] if row["ms"] is not None}
    rows = []
    for cand in retrieved["candidates"][: cfg.top_k]:
        row = {
            "rank": cand["rank"],
            "submap": cand["submap"],
            "relevant": cand["submap"] in q.relevant_submaps,
            "ok": False,
            "t_err_m": None,
            "r_err_deg": None,
            "confidence": 0.0,
            "ms": None,
            "failure": "",
            "c2w_cv": None,
        }
        sm = submaps.get(cand["submap"], variant)
        if sm is None:
            row["failure"] = f"no {variant} run of {cand['submap']}"
            rows.append(row)
            continue
        frames = tuple(f["frame"] for f in retrieved["top_frames"] if f["submap"] == cand["submap"])
        candidate = Candidate(sm, frames, cand["best_frame"])
        prior = _prior(known[cand["submap"]]) if cand["submap"] in known else None
        start = time.perf_counter()
        result = estimator.estimate(query, candidate, prior)
        # A method's time includes its prior's (a refined method's, its base's).
        row["ms"] = (prior.timings["total"] if prior else 0.0) + 1e3 * (time.perf_counter() - start)
        if "rounds" in result.diagnostics:
            row["refine"] = result.diagnostics["rounds"]
        if result.ok:
            t, r = pose_errors(result.c2w_cv, sm.entry.T_world_submap, gt)
            row.update(
                ok=True,
                t_err_m=t,
                r_err_deg=r,
                confidence=float(result.confidence),
                c2w_cv=np.asarray(result.c2w_cv).tolist(),
            )
        else:
            row["failure"] = result.failure
        rows.append(row)
    return rows
