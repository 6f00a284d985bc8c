"""`--config FILE.yaml` for the reloc commands: a YAML mapping of a command's options, read as if
typed before the command line (`configs/` holds the project's). Flags given on the command line
override the file's; several `--config` files apply in order.

Keys are the command's option names (`top_k` or `top-k`); a nested mapping sets a nested
config (`eval: {sixdgs: {width: 128}}` is `--eval.sixdgs.width 128`). Unknown keys fail with the
file and the options that exist there; tyro then checks the values' types as it does the command
line's. `reloc-synth` has presets instead (reloc/world/config.py).
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

import tyro
import yaml

T = TypeVar("T")


class ConfigFileError(ValueError):
    pass


def _options(cls: type) -> dict[str, Any]:
    """Option name (dashed) → type, for the fields of dataclass `cls`."""
    hints = typing.get_type_hints(cls)
    return {f.name.replace("_", "-"): hints[f.name] for f in dataclasses.fields(cls)}


def config_args(path: Path, cls: type) -> list[str]:
    """The command-line arguments that the YAML file `path` stands for, checked against dataclass `cls`."""
    path = Path(path)
    if not path.is_file():
        raise ConfigFileError(f"{path}: no such config file")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigFileError(f"{path}: not valid YAML ({err})") from None
    if data is None:
        return []
    if not isinstance(data, dict):
        raise ConfigFileError(f"{path}: holds a {type(data).__name__}, not a mapping of options")
    return _flatten(data, cls, prefix="", path=path)


def _flatten(data: dict, cls: type, prefix: str, path: Path) -> list[str]:
    options, args = _options(cls), []
    for key, value in data.items():
        name = str(key).replace("_", "-")
        if name not in options:
            raise ConfigFileError(
                f"{path}: `{prefix}{name}` is not an option here; the options at "
                f"{prefix.rstrip('.') or 'the top level'} are {sorted(options)}"
            )
        flag = f"--{prefix}{name}"
        if isinstance(value, dict):
            if not (isinstance(options[name], type) and dataclasses.is_dataclass(options[name])):
                raise ConfigFileError(f"{path}: `{prefix}{name}` takes a value, not a mapping")
            args += _flatten(value, options[name], f"{prefix}{name}.", path)
        elif isinstance(value, bool):
            args.append(flag if value else f"--{prefix}no-{name}")  # tyro's flag pair
        elif isinstance(value, list):
            args += [flag, *("None" if v is None else str(v) for v in value)]
        else:
            args += [flag, "None" if value is None else str(value)]
    return args


def split_config_flags(argv: Sequence[str]) -> tuple[list[Path], list[str]]:
    """(`--config` files in order, the remaining arguments)."""
    files, rest, it = [], [], iter(argv)
    for arg in it:
        if arg == "--config":
            value = next(it, None)
            if value is None:
                raise ConfigFileError("--config needs a file")
            files.append(Path(value))
        elif arg.startswith("--config="):
            files.append(Path(arg.split("=", 1)[1]))
        else:
            rest.append(arg)
    return files, rest


NOTE = "\n\n--config FILE.yaml: options from a YAML file (configs/ holds examples); later flags override it."


def _file_args(args: Sequence[str], cls: type) -> list[str]:
    """`args` with each `--config FILE` replaced by the options it stands for (placed first)."""
    try:
        files, rest = split_config_flags(args)
        return [*(a for f in files for a in config_args(f, cls)), *rest]
    except ConfigFileError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


def cli(cls: type[T], description: str, args: Sequence[str] | None = None) -> T:
    """`tyro.cli(cls)` with `--config FILE.yaml` (see the module's docstring). `args`: default sys.argv[1:]."""
    return tyro.cli(cls, description=description + NOTE, args=_file_args(sys.argv[1:] if args is None else args, cls))


def subcommand_cli(commands: dict[str, type[T]], description: str, args: Sequence[str] | None = None) -> T:
    """`cli` for a command with subcommands (`PROG NAME [options]`, NAME a key of `commands`):
    `--config FILE.yaml` holds the options of the subcommand named."""
    args = list(sys.argv[1:] if args is None else args)
    if args and args[0] in commands:
        args = [args[0], *_file_args(args[1:], commands[args[0]])]
    return tyro.extras.subcommand_cli_from_dict(commands, description=description + NOTE, args=args)
