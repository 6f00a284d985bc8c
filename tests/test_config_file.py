"""`--config FILE.yaml` (reloc/cli/config_file.py) and the project's configs/: a file reads as the
options it names, the command line overrides it, bad files fail naming the file and the key, and
every file in configs/ parses into its command, with the stage options reloc-demo derives from it
accepted by ns-train's own parser; the named profiles give the demo's settings."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import tyro

from reloc.cli.config_file import ConfigFileError, cli, config_args
from reloc.cli.demo import DemoCommand, eval_config, train_stage
from reloc.eval.localize import EvalConfig
from reloc.pipeline import EvalStage
from reloc.pose.sixdgs import SixDGSConfig
from reloc.presets import DECAYING_OPTIMIZERS, PAPER_SCHEDULE, PROFILES, STEP_FIELDS, Schedule
from reloc.train.map import plan
from reloc.train.worker import Placement, attempt_spec

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
EVAL_REQUIRED = ["--map", "m", "--retrieval", "r.json", "--runs", "runs", "--out", "o"]


def test_a_file_reads_as_its_options_and_flags_override_it(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(
        "variants: [regsplatfacto]\nrecon: null\npanels: 0\n"
        "eval:\n  methods: [pnp, pnp-refined]\n  train_missing: true\n  top-k: 5\n"
        "  refine: {rounds: 7}\n  sixdgs: {rays: {cells: 12}}\n"
    )
    cmd = cli(EvalStage, "", ["--config", str(path), *EVAL_REQUIRED, "--eval.top-k", "2"])
    assert cmd.variants == ["regsplatfacto"] and cmd.recon is None and cmd.panels == 0
    e = cmd.eval
    assert e.methods == ("pnp", "pnp-refined") and e.train_missing and e.top_k == 2  # the flag wins over the file
    assert e.refine.rounds == 7 and e.sixdgs.rays.cells == 12 and e.sixdgs.width == SixDGSConfig().width
    path.write_text("eval:\n  train_missing: false\n")
    assert config_args(path, EvalStage) == ["--eval.no-train-missing"]
    later = tmp_path / "later.yaml"
    later.write_text("panels: 9\n")
    assert cli(EvalStage, "", [*EVAL_REQUIRED, f"--config={path}", "--config", str(later)]).panels == 9


@pytest.mark.parametrize(
    "text, message",
    [
        ("eval:\n  top_kk: 2\n", r"`eval.top-kk` is not an option here; the options at eval are \[.*'top-k'"),
        ("topk: 2\n", r"`topk` is not an option here; the options at the top level are \[.*'eval'"),
        ("panels: {a: 1}\n", r"`panels` takes a value, not a mapping"),
        ("- panels\n", r"holds a list, not a mapping"),
        ("panels: [1\n", r"not valid YAML"),
    ],
)
def test_bad_files_name_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigFileError, match=f"{path}: {message}"):
        config_args(path, EvalStage)
    with pytest.raises(ConfigFileError, match="no such config file"):
        config_args(tmp_path / "missing.yaml", EvalStage)


def test_a_bad_file_on_the_command_line_exits_with_its_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli(EvalStage, "", ["--config", str(tmp_path / "missing.yaml")])
    assert exit_.value.code == 2 and "missing.yaml: no such config file" in capsys.readouterr().err


def _ns_train_config(args: list[str]):
    """ns-train's own parse of `args` (the plugin registered through its entry points)."""
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion

    return tyro.cli(AnnotatedBaseConfigUnion, args=args)


@pytest.mark.parametrize("name", sorted(p.name for p in (CONFIGS / "demo").glob("*.yaml")))
def test_demo_configs_give_commands_their_stages_accept(name, tmp_path, tiny_world):
    cmd = cli(DemoCommand, "", ["--config", str(CONFIGS / "demo" / name)])
    assert cmd != DemoCommand(), f"{name} changes nothing"
    steps = cmd.settings().schedule.steps
    jobs = plan(train_stage(cmd, tiny_world, ["submap_000"], tmp_path / "runs", "cpu"))
    assert [j.method for j in jobs] == cmd.methods
    for job in jobs:  # the arguments reloc-train's worker gives ns-train
        trainer = _ns_train_config(attempt_spec(job, Placement("cpu", 1))["ns_train"])
        assert trainer.method_name == job.method and trainer.max_num_iterations == steps
        assert (trainer.timestamp, trainer.steps_per_save) == (job.tag, job.steps_per_save)
        model = trainer.pipeline.model
        assert trainer.pipeline.datamanager.dataparser.data == (tiny_world / "submap_000").resolve()
        if cmd.profile == "cpu":
            assert (model.chamfer_start, model.chamfer_end) == (steps // 10, 2 * steps // 5)
        else:  # the paper's ramp, 2k → 8k
            assert (model.chamfer_start, model.chamfer_end) == (2000, 8000)
    e = eval_config(cmd, "cpu")
    assert e.top_k == cmd.top_k and e.train_missing and e.sixdgs_train.steps == cmd.settings().sixdgs_train.steps
    assert (e.sixdgs == SixDGSConfig()) == (cmd.profile == "paper")
    assert all(j.sixdgs == e.sixdgs and j.sixdgs_train == e.sixdgs_train for j in jobs)  # the modules eval loads


# The demo's ns-train and reloc-eval options before the profiles existed (its `train_args(steps,
# "scaled")` and `sixdgs_args(steps, "cpu")`), with the step counts the schedule gained since
# (upscaling, the ends of splitting and screen-size culling), which train exactly as before.
TRAINER = [
    "--vis",
    "tensorboard",
    "--max-num-iterations",
    "{steps}",
    "--steps-per-eval-image",
    "0",
    "--steps-per-eval-all-images",
    "0",
    "--steps-per-eval-batch",
    "0",
]
DECAYS = [
    "--optimizers.means.scheduler.max-steps",
    "{steps}",
    "--optimizers.camera-opt.scheduler.max-steps",
    "{steps}",
    "--optimizers.bilateral-grid.scheduler.max-steps",
    "{steps}",
]
SCALED = [
    *TRAINER,
    "--pipeline.model.num-downscales",
    "0",
    "--pipeline.model.warmup-length",
    "{fifth}",
    "--pipeline.model.refine-every",
    "{refine}",
    "--pipeline.model.resolution-schedule",
    "{upscale}",
    "--pipeline.model.sh-degree-interval",
    "{fifth}",
    "--pipeline.model.stop-screen-size-at",
    "{steps}",
    "--pipeline.model.stop-split-at",
    "{steps}",
    "--pipeline.model.chamfer-start",
    "{tenth}",
    "--pipeline.model.chamfer-end",
    "{two_fifths}",
    "--pipeline.model.num-random",
    "20000",
]
CPU_SIXDGS = [
    "--eval.sixdgs.width",
    "128",
    "--eval.sixdgs.rays.cells",
    "20",
    "--eval.sixdgs.rays.max-gaussians",
    "800",
    "--eval.sixdgs.short-side",
    "192",
    "--eval.sixdgs-train.batch",
    "4",
]


def _assert_ns_train_reads(schedule: Schedule) -> None:
    """ns-train reads every field of `schedule` into its model config, and its decay span (or the
    method's own) into every learning-rate decay of the method."""
    trainer = _ns_train_config(["regsplatfacto", *schedule.ns_train_args()])
    for f in dataclasses.fields(schedule):
        if f.name not in ("steps", "lr_decay_steps") and getattr(schedule, f.name) is not None:
            assert getattr(trainer.pipeline.model, f.name) == getattr(schedule, f.name), f.name
    assert trainer.max_num_iterations == schedule.steps
    default = _ns_train_config(["regsplatfacto"]).optimizers
    for name in DECAYING_OPTIMIZERS:
        expected = default[name]["scheduler"].max_steps if schedule.lr_decay_steps is None else schedule.lr_decay_steps
        assert trainer.optimizers[name]["scheduler"].max_steps == expected, name


@pytest.mark.parametrize("steps", [300, 200, 40, 7])
def test_the_cpu_profile_is_the_demos_schedule_at_any_step_count(steps):
    values = {
        "steps": steps,
        "fifth": steps // 5,
        "tenth": steps // 10,
        "refine": max(1, steps // 10),
        "upscale": max(1, 3 * steps // 20),  # splatfacto's 3,000 of 20,000
        "two_fifths": 2 * steps // 5,
    }
    schedule = PROFILES["cpu"].at(steps).schedule
    assert schedule.ns_train_args() == [a.format(**values) for a in SCALED]
    assert PROFILES["cpu"].schedule.steps == 300 and PROFILES["cpu"].at().schedule == PROFILES["cpu"].schedule
    _assert_ns_train_reads(schedule)


@pytest.mark.parametrize(("long_side", "factor"), [(320, 2), (321, 4), (688, 8), (160, 1), (96, 1)])
def test_the_cpu_profile_trains_at_160_px_at_most_from_the_first_step_to_the_last(long_side, factor):
    """Truth: splatfacto's own downscale rule (`SplatfactoModel._get_downscale_factor`) at every
    step of the run, with the settings ns-train reads from the schedule."""
    from types import SimpleNamespace

    from nerfstudio.models.splatfacto import SplatfactoModel

    cpu = PROFILES["cpu"]
    assert cpu.train_downscale(long_side) == factor
    schedule = cpu.schedule.downscaled(factor)
    model = _ns_train_config(["regsplatfacto", *schedule.ns_train_args()]).pipeline.model
    factors = {
        SplatfactoModel._get_downscale_factor(SimpleNamespace(training=True, step=step, config=model))
        for step in range(schedule.steps)
    }
    assert factors == {factor}
    assert long_side / factor <= 160 and (factor == 1 or 160 < 2 * long_side / factor)  # the smallest that fits
    assert (schedule == cpu.schedule) == (factor == 1)
    assert PROFILES["paper"].train_downscale(688) == 1
    with pytest.raises(ValueError, match="power of two"):
        cpu.schedule.downscaled(3)


def test_reloc_train_plans_each_submap_at_the_profiles_training_size(tiny_world, monkeypatch):
    """The tiny world's 96x72 keyframes fit the cpu profile's 160 px, so they train at full
    resolution; with a 40 px limit, downscaled by 4 (96 / 4 = 24 <= 40 < 48: two stages)."""
    from reloc.train.map import TrainMapStage

    stage = TrainMapStage(map=tiny_world, methods=["regsplatfacto"], out=Path("runs"), profile="cpu")
    assert {j.schedule for j in plan(stage)} == {PROFILES["cpu"].schedule}
    monkeypatch.setitem(PROFILES, "cpu", dataclasses.replace(PROFILES["cpu"], max_train_side=40))
    assert {j.schedule.num_downscales for j in plan(stage)} == {2}


def test_the_paper_profile_is_the_methods_own_schedule_and_6dgs():
    from nerfstudio.configs.method_configs import all_methods

    paper = PROFILES["paper"]
    # Every step count of the schedule is the method's own value, so the profile trains exactly as
    # ns-train's default does; and every method's decaying optimisers are those the schedule sets.
    trainer = _ns_train_config(["regsplatfacto", *paper.schedule.ns_train_args()])
    assert trainer == _ns_train_config(["regsplatfacto", *TRAINER[:2], *TRAINER[4:]])
    method = all_methods["regsplatfacto"]
    for f in STEP_FIELDS:
        own = (
            method.optimizers["means"]["scheduler"].max_steps
            if f == "lr_decay_steps"
            else getattr(method.pipeline.model, f)
        )
        assert getattr(paper.schedule, f) == own, f
    for method in ("regsplatfacto", "regsplatfacto-photo", "regsplatfacto-lidar", "regsplatfacto-chamfer-lidar"):
        optimizers = all_methods[method].optimizers
        assert {n for n, o in optimizers.items() if o["scheduler"] is not None} == set(DECAYING_OPTIMIZERS)
    assert paper.sixdgs == SixDGSConfig() and paper.at(sixdgs_steps=300).sixdgs_train.steps == 300
    assert paper.sixdgs_train.steps == 1500  # the paper's


@pytest.mark.parametrize("steps", [5000, 40000, 3])
def test_steps_scale_every_step_count_of_the_paper_schedule(steps):
    scaled = PROFILES["paper"].at(steps).schedule
    for f in STEP_FIELDS:
        expected = getattr(PAPER_SCHEDULE, f) * steps // 20000
        if f in ("refine_every", "resolution_schedule", "sh_degree_interval", "lr_decay_steps"):
            expected = max(1, expected)  # splatfacto divides by these
        assert getattr(scaled, f) == expected, f
    assert scaled.steps == steps == scaled.lr_decay_steps and scaled.stop_split_at < steps
    assert scaled.ns_train_args()[-len(DECAYS) :] == [a.format(steps=steps) for a in DECAYS]
    _assert_ns_train_reads(scaled)


def test_the_demos_6dgs_is_the_cpu_profiles():
    cmd = DemoCommand(sixdgs_steps=10, top_k=2)
    old = [
        "--eval.top-k",
        "2",
        "--eval.device",
        "cpu",
        "--eval.train-missing",
        "--eval.sixdgs-train.steps",
        "10",
        *CPU_SIXDGS,
    ]
    assert eval_config(cmd, "cpu") == tyro.cli(EvalStage, args=[*EVAL_REQUIRED, *old]).eval
    assert DemoCommand().settings().sixdgs_train.steps == 200  # the demo's default


@pytest.mark.parametrize("name", sorted(p.name for p in (CONFIGS / "eval").glob("*.yaml")))
def test_eval_configs_parse(name):
    cmd = cli(EvalStage, "", ["--config", str(CONFIGS / "eval" / name), *EVAL_REQUIRED])
    assert cmd.eval != EvalConfig(), f"{name} changes nothing"
