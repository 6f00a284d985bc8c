"""`reloc-index --map DIR --descriptor NAME`: describe every keyframe of every submap and save a
FAISS index with its id map, by default to DIR/retrieval/NAME/ (index.faiss, ids.json, meta.json).
`--views` adds views rendered from the keyframes at poses a revisit could have (DIR/retrieval/views);
`--adapt` first trains effnet_salad's head on the map (and those views)."""

from __future__ import annotations

import sys
from pathlib import Path

from rich.console import Console

from reloc.cli import config_file
from reloc.pipeline import IndexStage, index
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError
from splatmap.submap import SubmapFormatError


def show(out: Path, meta: dict, console: Console) -> None:
    views = f" + {meta['views']} rendered views" if meta.get("views") else ""
    console.print(
        f"{meta.get('keyframes', meta['frames'])} keyframes{views} of {meta['submaps']} submaps, "
        f"{meta['descriptor']} ({meta['dim']}-d, "
        f"{meta['image_size'][1]}x{meta['image_size'][0]} px), {meta['index']['kind']} index, "
        f"{meta['build_seconds']:.1f} s → {out}"
    )
    if "adaptation" in meta:
        a = meta["adaptation"]
        console.print(
            f"head adapted on {a['keyframes']} keyframes + {a.get('views', 0)} views "
            f"({a['positive_pairs']} covisible pairs, "
            f"{a['negative_pairs']} negative pairs): loss {a['losses'][0]:.3f} → {a['losses'][-1]:.3f}, "
            f"mining {a['seconds']['mining']:.1f} s, features {a['seconds']['features']:.1f} s, "
            f"training {a['seconds']['training']:.1f} s"
        )


def main() -> None:
    cfg = config_file.cli(IndexStage, __doc__)
    console = Console()
    try:
        out, meta = index(cfg)
    except (SubmapFormatError, MissingWeightsError, WeightsFormatError, ValueError) as err:
        console.print(f"[red]reloc-index: {err}")
        sys.exit(1)
    show(out, meta, console)


if __name__ == "__main__":
    main()
