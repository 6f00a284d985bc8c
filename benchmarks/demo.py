"""The README demo as a benchmark (not a test: ~7 min on an idle 2-core machine): `reloc-demo`'s run
(`make demo`, or any reloc-demo options after `--`), its stage timings, and, with `--baseline
DIR` (another demo's output folder, same options), whether it reproduced that run exactly: Table I
(recon.json), the retrieval, every evaluation record and the summary, timings aside.

    python -m benchmarks.demo --out /tmp/demo [--baseline outputs/demo] [--json timing.json] [-- --steps 40]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rich.console import Console

from reloc.cli import demo

TIMING_KEYS = {
    "ms",
    "ms_per_query",
    "ms_per_candidate",
    "seconds",
    "seconds_per_frame",
    "build_seconds",
    "timings_s",
    "time_s",
}
"""Keys of the demo's outputs that hold timings (differ run to run)."""


def untimed(value):
    """`value` (parsed JSON) without its timing keys."""
    if isinstance(value, dict):
        return {k: untimed(v) for k, v in value.items() if k not in TIMING_KEYS}
    return [untimed(v) for v in value] if isinstance(value, list) else value


def _read(path: Path, folder: Path, out: Path) -> str:
    """The text of `path`, with the paths under `folder` (the demo's world and runs) moved to `out`."""
    return path.read_text().replace(str(folder), str(out))


def _records(text: str) -> dict:
    """results.jsonl's records by (variant, method, query)."""
    rows = [json.loads(line) for line in text.splitlines()]
    return {(r["variant"], r["method"], r["query"]): untimed(r) for r in rows}


def _by_run(recon: dict) -> dict:
    """reloc-recon's results keyed by (submap, method) instead of the run's config path (whose
    folder is the run's start time)."""
    return {Path(path).parts[-4:-2]: metrics for path, metrics in recon.items()}


def compare(out: Path, baseline: Path) -> dict[str, bool]:
    """Output file → whether it equals the baseline's, timings aside (paths relative to the demo folder)."""
    same = {}
    for name in ("recon.json", "retrieval.json", "eval/summary.json"):
        ours, theirs = json.loads((out / name).read_text()), json.loads(_read(baseline / name, baseline, out))
        if name == "recon.json":
            ours, theirs = _by_run(ours), _by_run(theirs)
        same[name] = untimed(ours) == untimed(theirs)
    results = "eval/results.jsonl"
    same[results] = _records((out / results).read_text()) == _records(_read(baseline / results, baseline, out))
    return same


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="the demo's output folder")
    parser.add_argument("--baseline", type=Path, help="another demo's output folder to compare with")
    parser.add_argument("--json", type=Path, help="write the timings (and the comparison) here")
    parser.add_argument("demo_args", nargs="*", help="reloc-demo options (after --)")
    args = parser.parse_args()
    console = Console()
    cmd = demo.config_file.cli(demo.DemoCommand, demo.__doc__, ["--out", str(args.out), *args.demo_args])
    record = demo.run_demo(cmd, console)
    console.print(demo.results_table(json.loads((cmd.out / "eval" / "summary.json").read_text())))
    result = {"stage_seconds": record["stage_seconds"], "seconds": record["seconds"]}
    if args.baseline is not None:
        result["same_as_baseline"] = compare(cmd.out, args.baseline)
        for name, same in result["same_as_baseline"].items():
            console.print(f"{name}: {'same as' if same else '[red]differs from'} {args.baseline / name}")
    console.print(json.dumps(result, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    sys.exit(0 if all(result.get("same_as_baseline", {}).values()) else 1)


if __name__ == "__main__":
    main()
