"""`reloc-index --map DIR --descriptor NAME`: describe every keyframe of every submap and save a
FAISS index with its id map, by default to DIR/retrieval/NAME/ (index.faiss, ids.json, meta.json)."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from splatmap.submap import SubmapFormatError
from reloc.cli import config_file
from reloc.retrieval.descriptors import DEFAULT_DESCRIPTOR, DescriptorName, make_descriptor
from reloc.retrieval.index import IndexConfig
from reloc.retrieval.mapindex import default_index_dir, index_map
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError


@dataclass
class IndexCommand:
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


def main() -> None:
    cmd = config_file.cli(IndexCommand, __doc__)
    console = Console()
    out = cmd.out or default_index_dir(cmd.map, cmd.descriptor)
    try:
        descriptor = make_descriptor(cmd.descriptor, cmd.weights, cmd.device)
        index = index_map(cmd.map, descriptor, cmd.index, cmd.batch_size)
    except (SubmapFormatError, MissingWeightsError, WeightsFormatError, ValueError) as err:
        console.print(f"[red]reloc-index: {err}")
        sys.exit(1)
    index.save(out)
    m = index.meta
    console.print(f"{m['frames']} keyframes of {m['submaps']} submaps, {m['descriptor']} ({m['dim']}-d, "
                  f"{m['image_size'][1]}x{m['image_size'][0]} px), {cmd.index.kind} index, "
                  f"{m['build_seconds']:.1f} s → {out}")  # fmt: skip


if __name__ == "__main__":
    main()
