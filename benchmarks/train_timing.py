"""Training cost and Table I metrics of nerfstudio's `splatfacto` and the regsplatfacto variants on
one submap: wall time, ms per iteration, peak GPU memory, Gaussian count, Chamfer / PSNR / SSIM.

    python -m benchmarks.train_timing --data SUBMAP --methods splatfacto regsplatfacto-lidar regsplatfacto \
        --steps 20000 --out /tmp/runs --json timing.json

`splatfacto` runs as nerfstudio ships it (nerfstudio-data parser: poses re-oriented, centred and
scaled into [-1, 1], LiDAR seeds without colours), with two harness patches that change no
numbers: LPIPS is built without its AlexNet download, and the seed-point PLY is read with plyfile
instead of open3d (absent on the GPU machine). The regsplatfacto variants run as `ns-train` would
run them. Evaluation and checkpoints are off during the timed loop (one save at the end).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table


def _patch_nerfstudio_for_offline_splatfacto() -> None:
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio
    from nerfstudio.models.splatfacto import SplatfactoModel

    from regsplatfacto.upstream import SplatfactoBase, offline_lpips
    from splatmap.ply import read_points_ply

    def load_points(self, ply_file_path, transform_matrix, scale_factor):
        xyz, _ = read_points_ply(ply_file_path)
        pts = torch.from_numpy(xyz)
        pts = torch.cat([pts, torch.ones_like(pts[:, :1])], -1) @ transform_matrix.T * scale_factor
        return {"points3D_xyz": pts, "points3D_rgb": torch.zeros(0, 3, dtype=torch.uint8)}

    populate = SplatfactoModel.populate_modules

    def populate_offline(self):
        with offline_lpips():
            populate(self)

    Nerfstudio._load_3D_points = load_points
    SplatfactoModel.populate_modules = populate_offline
    SplatfactoModel.k_nearest_sklearn = SplatfactoBase.k_nearest_sklearn  # exact kNN without scikit-learn


def _override(config, assignments: list[str]) -> None:
    """Apply `dotted.path=value` overrides (values parsed as Python literals, else kept as strings)."""
    import ast

    for item in assignments:
        path, _, raw = item.partition("=")
        *parents, name = path.split(".")
        target = config
        for p in parents:
            target = getattr(target, p)
        if not hasattr(target, name):
            raise SystemExit(f"--set {item}: {type(target).__name__} has no field {name!r}")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        setattr(target, name, value)


def build_config(method: str, data: Path, steps: int, out: Path, overrides: list[str], common: list[str] = ()):
    """The method's TrainerConfig for this benchmark, with `common` then `overrides` applied (dotted paths)."""
    if method == "splatfacto":
        from nerfstudio.configs.method_configs import method_configs
        from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

        config = copy.deepcopy(method_configs["splatfacto"])
        config.pipeline.datamanager.dataparser = NerfstudioDataParserConfig(
            data=data, load_3D_points=True, eval_mode="interval", eval_interval=8
        )
    else:
        from regsplatfacto.method_configs import VARIANTS

        config = copy.deepcopy(VARIANTS[method].config)
        config.pipeline.datamanager.dataparser.data = data
    config.pipeline.datamanager.data = data
    config.max_num_iterations = steps
    config.steps_per_eval_image = config.steps_per_eval_batch = config.steps_per_eval_all_images = 0
    config.steps_per_save = steps
    config.vis = "tensorboard"
    config.output_dir = out
    config.machine.device_type = "cuda" if torch.cuda.is_available() else "cpu"
    _override(config, list(common))
    _override(config, overrides)
    return config


class _WindowProfiler:
    """torch.profiler over `steps` consecutive training steps from `start`: where a step's time goes.

    Prints, per step: the wall time (inflated by the profiler's own overhead), the summed device
    time of the kernels (a step whose kernels sum to much less than its wall time leaves the GPU
    idle: it is host-bound), the kernel launches, and the ops that cost the most host and device
    time. The table is also written to `table_path` when given."""

    def __init__(self, start: int, steps: int, table_path: Path | None = None):
        self.start, self.steps, self.table_path, self.prof, self.t0 = start, steps, table_path, None, 0.0

    def covers(self, step: int) -> bool:
        return self.start <= step < self.start + self.steps

    def __call__(self, step: int, fn):
        from torch.profiler import ProfilerActivity, profile

        if step == self.start:
            activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
            self.prof = profile(activities=activities)
            self.prof.__enter__()
            self.t0 = time.perf_counter()
        result = fn()
        if step == self.start + self.steps - 1 and self.prof is not None:
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            wall = (time.perf_counter() - self.t0) / self.steps
            self.prof.__exit__(None, None, None)
            self._report(wall)
        return result

    def _report(self, wall_s: float) -> None:
        events = self.prof.key_averages()
        cuda = torch.cuda.is_available()

        from torch.autograd import DeviceType

        # As torch's own table totals it: device-side events only, user annotations (ranges) left out.
        kernels = (
            sum(
                e.self_device_time_total
                for e in events
                if e.device_type == DeviceType.CUDA and not e.is_user_annotation
            )
            / self.steps
        )
        launches = sum(e.count for e in events if "LaunchKernel" in e.key) / self.steps
        ops = sum(e.count for e in events if e.key.startswith("aten::")) / self.steps
        lines = [
            f"--- profile of steps {self.start}..{self.start + self.steps - 1} ---",
            f"per step: wall {1e3 * wall_s:.2f} ms (under the profiler), "
            f"kernels {kernels / 1e3:.2f} ms of GPU kernel time, "
            f"{launches:.0f} kernel launches, {ops:.0f} aten ops",
        ]
        # cpu_time_total ranks the enclosing ranges (regsplatfacto's losses, Optimizer.step, backward)
        sort = ["cpu_time_total", "self_cpu_time_total"] + (["self_cuda_time_total"] if cuda else [])
        for key in sort:
            lines.append(events.table(sort_by=key, row_limit=30, max_name_column_width=70))
        text = "\n".join(lines)
        print(text)
        if self.table_path is not None:
            self.table_path.write_text(text)


BLOCK = 100  # steps per timed block


def _summary(block_ms: list[float]) -> dict:
    """ms/iter from the per-block means: median after the first 10 % of the run, and per 500 steps
    (the cost changes with the schedule: resolution, Chamfer ramp, densification); the total time
    of the timed iterations (profiled blocks excluded)."""
    clean = [b for b in block_ms if b == b]
    steady = [b for b in block_ms[len(block_ms) // 10 :] if b == b]
    per = 500 // BLOCK
    windows = [[b for b in block_ms[i : i + per] if b == b] for i in range(0, len(block_ms), per)]
    return {
        "ms_per_iter_median": statistics.median(steady) if steady else None,
        "ms_per_iter_per_500": [statistics.mean(w) if w else None for w in windows],
        "time_in_iterations_s": sum(clean) * BLOCK / 1e3,
        "timing": f"{BLOCK}-step blocks, one CUDA sync per block",
    }


def run(
    method: str,
    data: Path,
    steps: int,
    out: Path,
    overrides: list[str],
    common: list[str],
    profiler: _WindowProfiler | None = None,
    partial: Path | None = None,
    cprofile: Path | None = None,
    metrics: bool = True,
) -> dict:
    from nerfstudio.engine.trainer import Trainer

    from reloc.eval.recon import reconstruction_metrics

    settings = {
        "set": [] if method == "splatfacto" else list(overrides),
        "set_all": list(common),
    }  # --set: variants only
    config = build_config(method, data, steps, out, settings["set"], settings["set_all"])
    config.set_timestamp()
    config.save_config()
    torch.manual_seed(config.machine.seed)
    np.random.seed(config.machine.seed)
    trainer: Trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    cuda = torch.cuda.is_available()
    # Timed in blocks of BLOCK steps with one sync at each block's end, as ns-train runs (a sync
    # per step would stop the host from queueing ahead). A block spans everything between two
    # iterations, the trainer's callbacks (densification) and logging included. Blocks holding a
    # profiled step are left out of the medians.
    block_ms: list[float] = []
    mark = {"t": None, "n": 0, "profiled": False}
    iteration = trainer.train_iteration

    def _sync():
        if cuda:
            torch.cuda.synchronize()

    def timed(step):
        if mark["t"] is None:
            _sync()
            mark["t"] = time.perf_counter()
        if profiler is not None and profiler.covers(step):
            mark["profiled"] = True
            result = profiler(step, lambda: iteration(step))
        else:
            result = iteration(step)
        mark["n"] += 1
        if mark["n"] % BLOCK == 0:
            _sync()
            now = time.perf_counter()
            block_ms.append(float("nan") if mark["profiled"] else 1e3 * (now - mark["t"]) / BLOCK)
            mark["t"], mark["profiled"] = now, False
            if partial is not None and mark["n"] % 1000 == 0:  # survives a run cut short by a time limit
                partial.write_text(
                    json.dumps(
                        {
                            "method": method,
                            "steps_done": mark["n"],
                            **settings,
                            **_summary(block_ms),
                            "gaussians": int(trainer.pipeline.model.means.shape[0]),
                        }
                    )
                )
        return result

    trainer.train_iteration = timed
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    if cprofile is None:
        trainer.train()
    else:  # host-side (Python) cost per function: where a host-bound step spends its time
        import cProfile
        import pstats

        with cProfile.Profile() as prof:
            trainer.train()
        stats_path = cprofile.with_name(f"{cprofile.stem}_{method}{cprofile.suffix}")
        prof.dump_stats(stats_path)
        pstats.Stats(prof).sort_stats("cumulative").print_stats(40)
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    wall = time.perf_counter() - t0
    result = {
        "method": method,
        "steps": steps,
        **settings,
        "wall_s": wall,
        **_summary(block_ms),
        "peak_gpu_mem_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None,
        "config": str(config.get_base_dir() / "config.yml"),
    }
    result["gaussians"] = int(trainer.pipeline.model.means.shape[0])
    graphs = getattr(trainer.pipeline.model, "loss_graphs", None)
    if graphs is not None:  # regsplatfacto: how many CUDA graphs the geometric losses ran through
        result.update(cuda_graphs=len(graphs), cuda_graph_failures=graphs.failed)
    if metrics:
        trainer.pipeline.eval()
        result.update(reconstruction_metrics(trainer.pipeline))
    return result


def _device() -> str:
    return torch.cuda.get_device_name() if torch.cuda.is_available() else "CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--methods", nargs="+", default=["splatfacto", "regsplatfacto-lidar", "regsplatfacto"])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--out", type=Path, default=Path("/tmp/train_timing"))
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="PATH=VALUE",
        help="config overrides for the regsplatfacto variants, e.g. pipeline.model.chamfer_start=200",
    )
    parser.add_argument(
        "--set-all",
        nargs="*",
        default=[],
        metavar="PATH=VALUE",
        help="config overrides for every method, splatfacto included, e.g. pipeline.model.num_downscales=0",
    )
    parser.add_argument("--partial", type=Path, default=None, help="timings so far, rewritten every 1000 steps")
    parser.add_argument(
        "--profile",
        nargs=2,
        type=int,
        default=None,
        metavar=("START", "STEPS"),
        help="torch.profiler over STEPS steps from START: device vs wall time per step, top ops "
        "(those blocks are left out of the timings)",
    )
    parser.add_argument("--profile-dir", type=Path, default=None, help="write each method's profile table here")
    parser.add_argument(
        "--cprofile",
        type=Path,
        default=None,
        metavar="FILE",
        help="run under cProfile, print the top functions and dump FILE_<method> stats",
    )
    parser.add_argument(
        "--no-metrics", action="store_true", help="skip the Table I metrics after training (timing only)"
    )
    args = parser.parse_args()
    _patch_nerfstudio_for_offline_splatfacto()
    import regsplatfacto.method_configs  # noqa: F401  (registers the plugin before nerfstudio's registry is read)

    rows = []
    for m in args.methods:  # the JSON is rewritten after each method, so a later cut keeps the earlier ones
        partial = args.partial and args.partial.with_name(f"{args.partial.stem}_{m}{args.partial.suffix}")
        profiler = None
        if args.profile:
            table = args.profile_dir / f"profile_{m}.txt" if args.profile_dir else None
            profiler = _WindowProfiler(*args.profile, table_path=table)
        rows.append(
            run(
                m,
                args.data,
                args.steps,
                args.out,
                args.set,
                args.set_all,
                profiler,
                partial,
                args.cprofile,
                not args.no_metrics,
            )
        )
        if args.json:
            args.json.write_text(json.dumps({"device": _device(), "torch": torch.__version__, "runs": rows}, indent=1))
    device = _device()
    table = Table(title=f"training on {args.data.name}, {args.steps} steps, {device}")
    for col in ("method", "wall s", "ms/iter (median)", "peak GiB", "Gaussians", "Chamfer m", "PSNR", "SSIM"):
        table.add_column(col, justify="right")
    for r in rows:
        mem = f"{r['peak_gpu_mem_gib']:.2f}" if r["peak_gpu_mem_gib"] is not None else "-"
        quality = [f"{r['chamfer']:.3f}", f"{r['psnr']:.2f}", f"{r['ssim']:.3f}"] if "chamfer" in r else ["-"] * 3
        ms = "-" if r["ms_per_iter_median"] is None else f"{r['ms_per_iter_median']:.2f}"
        table.add_row(r["method"], f"{r['wall_s']:.1f}", ms, mem, f"{r['gaussians']:,}", *quality)
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
