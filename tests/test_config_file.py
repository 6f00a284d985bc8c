"""`--config FILE.yaml` (reloc/cli/config_file.py) and the project's configs/: a file reads as the
options it names, the command line overrides it, bad files fail naming the file and the key, and
every file in configs/ parses into its command, with the stage options reloc-demo derives from it
accepted by ns-train's and reloc-eval's own parsers."""

from __future__ import annotations

from pathlib import Path

import pytest
import tyro

from reloc.cli.config_file import ConfigFileError, cli, config_args
from reloc.cli.demo import DemoCommand, eval_options, train_command
from reloc.cli.eval import EvalCommand
from reloc.eval.localize import EvalConfig
from reloc.pose.sixdgs import SixDGSConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
EVAL_REQUIRED = ["--map", "m", "--retrieval", "r.json", "--runs", "runs", "--out", "o"]


def test_a_file_reads_as_its_options_and_flags_override_it(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("variants: [regsplatfacto]\nrecon: null\npanels: 0\n"
                    "eval:\n  methods: [pnp, pnp-refined]\n  train_missing: true\n  top-k: 5\n"
                    "  refine: {rounds: 7}\n  sixdgs: {rays: {cells: 12}}\n")  # fmt: skip
    cmd = cli(EvalCommand, "", ["--config", str(path), *EVAL_REQUIRED, "--eval.top-k", "2"])
    assert cmd.variants == ["regsplatfacto"] and cmd.recon is None and cmd.panels == 0
    e = cmd.eval
    assert e.methods == ("pnp", "pnp-refined") and e.train_missing and e.top_k == 2  # the flag wins over the file
    assert e.refine.rounds == 7 and e.sixdgs.rays.cells == 12 and e.sixdgs.width == SixDGSConfig().width
    path.write_text("eval:\n  train_missing: false\n")
    assert config_args(path, EvalCommand) == ["--eval.no-train-missing"]
    later = tmp_path / "later.yaml"
    later.write_text("panels: 9\n")
    assert cli(EvalCommand, "", [*EVAL_REQUIRED, f"--config={path}", "--config", str(later)]).panels == 9


@pytest.mark.parametrize(
    "text, message",
    [("eval:\n  top_kk: 2\n", r"`eval.top-kk` is not an option here; the options at eval are \[.*'top-k'"),
     ("topk: 2\n", r"`topk` is not an option here; the options at the top level are \[.*'eval'"),
     ("panels: {a: 1}\n", r"`panels` takes a value, not a mapping"),
     ("- panels\n", r"holds a list, not a mapping"),
     ("panels: [1\n", r"not valid YAML")],
)  # fmt: skip
def test_bad_files_name_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigFileError, match=f"{path}: {message}"):
        config_args(path, EvalCommand)
    with pytest.raises(ConfigFileError, match="no such config file"):
        config_args(tmp_path / "missing.yaml", EvalCommand)


def test_a_bad_file_on_the_command_line_exits_with_its_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli(EvalCommand, "", ["--config", str(tmp_path / "missing.yaml")])
    assert exit_.value.code == 2 and "missing.yaml: no such config file" in capsys.readouterr().err


def _ns_train_config(args: list[str]):
    """ns-train's own parse of `args` (the plugin registered through its entry points)."""
    from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion

    return tyro.cli(AnnotatedBaseConfigUnion, args=args)


@pytest.mark.parametrize("name", sorted(p.name for p in (CONFIGS / "demo").glob("*.yaml")))
def test_demo_configs_give_commands_their_stages_accept(name, tmp_path):
    cmd = cli(DemoCommand, "", ["--config", str(CONFIGS / "demo" / name)])
    assert cmd != DemoCommand(), f"{name} changes nothing"
    for method in cmd.methods:
        trainer = _ns_train_config(train_command(cmd, method, tmp_path / "submap", tmp_path / "runs", "cpu"))
        assert trainer.method_name == method and trainer.max_num_iterations == cmd.steps
        model = trainer.pipeline.model
        assert trainer.pipeline.datamanager.dataparser.data == tmp_path / "submap"
        if cmd.schedule == "scaled":
            assert (model.chamfer_start, model.chamfer_end) == (cmd.steps // 10, 2 * cmd.steps // 5)
        else:  # the paper's ramp, 2k → 8k
            assert (model.chamfer_start, model.chamfer_end) == (2000, 8000)
    sixdgs = tyro.cli(EvalCommand, args=[*EVAL_REQUIRED, *eval_options(cmd, "cpu")]).eval
    assert sixdgs.top_k == cmd.top_k and sixdgs.train_missing and sixdgs.sixdgs_train.steps == cmd.sixdgs_steps
    assert (sixdgs.sixdgs == SixDGSConfig()) == (cmd.sixdgs_size == "paper")


@pytest.mark.parametrize("name", sorted(p.name for p in (CONFIGS / "eval").glob("*.yaml")))
def test_eval_configs_parse(name):
    cmd = cli(EvalCommand, "", ["--config", str(CONFIGS / "eval" / name), *EVAL_REQUIRED])
    assert cmd.eval != EvalConfig(), f"{name} changes nothing"
