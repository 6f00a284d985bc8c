"""`reloc-6dgs --run RUN/config.yml`: train the 6DGS pose module of one trained submap on its
keyframes and save it next to the run's checkpoints (RUN/sixdgs/BACKBONE.pt, with a .json
summary). Resumes an interrupted run; a finished one is only loaded."""

from __future__ import annotations

import sys

from rich.console import Console

from reloc.cli import config_file
from reloc.pipeline import SixDGSStage, sixdgs
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError
from splatmap.submap import SubmapFormatError


def main() -> None:
    cfg = config_file.cli(SixDGSStage, __doc__)
    console = Console()
    try:
        r = sixdgs(cfg)
    except (SubmapFormatError, MissingWeightsError, WeightsFormatError, ValueError, FileNotFoundError) as err:
        console.print(f"[red]reloc-6dgs: {err}")
        sys.exit(1)
    console.print(
        f"6DGS module of {r['submap']}: {r['rays']:,} rays from {r['casting_gaussians']:,} Gaussians "
        f"(of {r['gaussians']:,}), {r['keyframes']} keyframes → {r['out']}"
    )


if __name__ == "__main__":
    main()
