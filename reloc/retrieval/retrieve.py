"""Retrieving candidate submaps for query images from a saved `FrameIndex`."""

from __future__ import annotations

import time
from dataclasses import asdict

from rich.progress import track

from reloc.retrieval.descriptors import GlobalDescriptor, load_images
from reloc.retrieval.index import FrameIndex, IndexFormatError
from splatmap.mapdata import Query


def check_compatible(index: FrameIndex, descriptor: GlobalDescriptor) -> None:
    """Refuse to query an index with descriptors made differently from its own (another model,
    size or weights file content); the weights' path alone may differ."""
    for key, value in descriptor.settings().items():
        if key != "weights" and index.meta.get(key) != value:
            raise IndexFormatError(
                f"the index was built with {key}={index.meta.get(key)!r} but the descriptor "
                f"now has {key}={value!r}; rebuild it with reloc-index"
            )


def retrieve_queries(
    index: FrameIndex, descriptor: GlobalDescriptor, queries: list[Query], top_frames: int = 20, top_submaps: int = 5
) -> list[dict]:
    """Per query (one image at a time, as at run time): its candidate submaps best first, its top
    frames, the 1-based rank of the first relevant candidate (None if none), and the time taken
    (image read + descriptor + search, ms)."""
    check_compatible(index, descriptor)
    results = []
    for q in track(queries, description="retrieving"):
        start = time.perf_counter()
        d = descriptor.describe_batch(load_images([q.image_path], descriptor.image_size))[0]
        candidates, frames = index.candidates(d, top_frames, top_submaps)
        ms = 1e3 * (time.perf_counter() - start)
        relevant = set(q.relevant_submaps)
        results.append(
            {
                "query": q.name,
                "image": str(q.image_path),
                "revisit": q.revisit,
                "relevant_submaps": list(q.relevant_submaps),
                "first_relevant_rank": next((c.rank for c in candidates if c.submap in relevant), None),
                "candidates": [asdict(c) for c in candidates],
                "top_frames": frames,
                "ms": round(ms, 3),
            }
        )
    return results
