"""`python -m reloc.train.job SPEC.json`: one attempt at one `reloc-train` job, in one process:
`ns-train` (nerfstudio's own entry point, with the arguments `ns-train` would get), then the 6DGS
module (the function behind `reloc-6dgs`). One process instead of two saves nerfstudio's import
(~8 s on a CPU core) per run. `reloc.train.worker` writes the spec and reads the outcome from the
run's files; the exit code is 0 only when every step of the spec is done.

SPEC: `{"ns_train": [ns-train's arguments] or null, "data": the submap folder, "run": config.yml,
"sixdgs": {"model", "train", "device"} or null, "final_step": the checkpoint step that means
trained}`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

BAD_SUBMAP = 2
"""Exit code when the submap folder fails `splatmap.submap.load_submap`'s checks (printed)."""
NOT_TRAINED = 3
"""Exit code when ns-train returned without the final checkpoint (stopped between steps)."""


def main(spec_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    run = Path(spec["run"])
    if spec["ns_train"] is not None:
        from splatmap.submap import SubmapFormatError, load_submap

        try:  # seconds, where ns-train would fail on the same problem after importing nerfstudio
            load_submap(Path(spec["data"]))
        except SubmapFormatError as err:
            print(f"reloc-train: {err}", flush=True)
            return BAD_SUBMAP
        from nerfstudio.scripts.train import entrypoint

        from reloc.train.runs import checkpoint_step

        sys.argv = ["ns-train", *spec["ns_train"]]
        print("$", " ".join(sys.argv), flush=True)
        entrypoint()  # returns after Ctrl-C too (nerfstudio catches it): the checkpoint tells
        if checkpoint_step(run.parent) != spec["final_step"]:
            print(f"reloc-train: {run.parent} has no checkpoint at step {spec['final_step']}", flush=True)
            return NOT_TRAINED
    if spec["sixdgs"] is not None:
        from reloc.pipeline import SixDGSStage, sixdgs
        from reloc.pose.sixdgs import SixDGSConfig
        from reloc.pose.sixdgs_train import TrainConfig

        s = spec["sixdgs"]
        r = sixdgs(
            SixDGSStage(run, SixDGSConfig.from_dict(s["model"]), TrainConfig.from_dict(s["train"]), device=s["device"])
        )
        print(f"6DGS module: {r['rays']:,} rays from {r['casting_gaussians']:,} Gaussians → {r['out']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
