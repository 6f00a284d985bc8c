"""A FAISS inner-product index over the keyframes of all submaps, saved with its id map, and the
collapse from retrieved frames to candidate submaps.

On disk (default `MAP/retrieval/<descriptor>/`): `index.faiss` (faiss.write_index), `ids.json`
(faiss id i → {submap, frame, image, keyframe}: keyframes, then any views rendered at revisit
poses, `reloc.retrieval.views`), `meta.json` (descriptor settings, index settings, counts).
FAISS is imported where an index is built, saved or read, so that the stages reading `IndexConfig`
(every `reloc.pipeline` user: training on a GPU node too) do not need it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    import faiss

INDEX_FILE, IDS_FILE, META_FILE = "index.faiss", "ids.json", "meta.json"


class IndexFormatError(ValueError):
    """An index folder that is missing, incomplete, or inconsistent."""


@dataclass(frozen=True)
class IndexConfig:
    kind: Literal["flat", "ivf", "ivfpq"] = "flat"
    """flat: exact (IndexFlatIP). ivf / ivfpq: inverted lists (PQ-compressed) for large maps."""
    nlist: int = 64
    """ivf, ivfpq: number of inverted lists (k-means cells); training needs >= nlist frames."""
    pq_m: int = 32
    """ivfpq: sub-quantisers (8 bits each); must divide the descriptor dimension."""
    nprobe: int = 8
    """ivf, ivfpq: lists visited per query."""


@dataclass(frozen=True)
class FrameId:
    submap: str
    frame: str  # the keyframe's name (image stem), or a rendered view's (`reloc.retrieval.views`)
    image: str  # image path relative to the map folder
    keyframe: str | None = None
    """A rendered view's: the keyframe that sees most of its ground, which pose methods match
    against when the view is retrieved; None for a keyframe."""

    @property
    def reference(self) -> str:
        """The keyframe this entry stands for (itself, or a view's `keyframe`)."""
        return self.keyframe or self.frame


@dataclass(frozen=True)
class Candidate:
    rank: int  # 1-based, by score
    submap: str
    score: float  # the best inner product among the submap's retrieved frames
    best_frame: str  # the keyframe of its best entry (`FrameId.reference`)
    frame_rank: int  # 1-based rank of that entry among all retrieved entries


def build_faiss_index(descriptors: np.ndarray, config: IndexConfig) -> faiss.Index:
    """An inner-product index over float32 [N, D] unit descriptors (inner product = cosine)."""
    import faiss

    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    n, d = x.shape
    if config.kind == "flat":
        index = faiss.IndexFlatIP(d)
    else:
        if n < config.nlist:
            raise ValueError(
                f"{config.kind} with nlist={config.nlist} needs at least that many frames, the map has {n}"
            )
        if config.kind == "ivfpq" and (d % config.pq_m or n < 256):
            raise ValueError(
                f"ivfpq needs pq_m ({config.pq_m}) to divide the dimension {d} and >= 256 frames "
                f"to train its 8-bit codebooks (the map has {n})"
            )
        quantizer = faiss.IndexFlatIP(d)  # the IVF wrapper keeps a reference to it
        if config.kind == "ivf":
            index = faiss.IndexIVFFlat(quantizer, d, config.nlist, faiss.METRIC_INNER_PRODUCT)
        else:  # built directly: index_factory would add polysemous training (~15 s, unused here)
            index = faiss.IndexIVFPQ(quantizer, d, config.nlist, config.pq_m, 8, faiss.METRIC_INNER_PRODUCT)
        index.train(x)
        index.nprobe = config.nprobe
    index.add(x)
    return index


class FrameIndex:
    """A FAISS index with its id map and metadata."""

    def __init__(self, index: faiss.Index, ids: list[FrameId], meta: dict):
        if index.ntotal != len(ids):
            raise IndexFormatError(f"the index holds {index.ntotal} vectors but the id map {len(ids)}")
        self.index, self.ids, self.meta = index, ids, meta

    @classmethod
    def build(cls, descriptors: np.ndarray, ids: list[FrameId], config: IndexConfig, meta: dict) -> FrameIndex:
        return cls(build_faiss_index(descriptors, config), ids, {**meta, "index": asdict(config), "frames": len(ids)})

    def save(self, folder: Path) -> None:
        import faiss

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        faiss.write_index(self.index, str(folder / INDEX_FILE))
        (folder / IDS_FILE).write_text(json.dumps([asdict(i) for i in self.ids], indent=0) + "\n")
        (folder / META_FILE).write_text(json.dumps(self.meta, indent=1) + "\n")

    @classmethod
    def load(cls, folder: Path) -> FrameIndex:
        folder = Path(folder)
        missing = [name for name in (INDEX_FILE, IDS_FILE, META_FILE) if not (folder / name).is_file()]
        if missing:
            raise IndexFormatError(
                f"{folder}: not a retrieval index (missing {', '.join(missing)}); "
                "build one with reloc-index --map MAP --descriptor NAME"
            )
        try:
            ids = [FrameId(**i) for i in json.loads((folder / IDS_FILE).read_text())]
            meta = json.loads((folder / META_FILE).read_text())
        except (json.JSONDecodeError, TypeError) as err:
            raise IndexFormatError(f"{folder}: unreadable {IDS_FILE} or {META_FILE} ({err})") from err
        import faiss

        index = faiss.read_index(str(folder / INDEX_FILE))
        if "nprobe" in meta.get("index", {}) and hasattr(index, "nprobe"):
            index.nprobe = meta["index"]["nprobe"]  # not stored by write_index
        if index.d != meta.get("dim"):
            raise IndexFormatError(f"{folder}: the index has dimension {index.d} but meta.json says {meta.get('dim')}")
        return cls(index, ids, meta)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """float32 [Q, D] unit query descriptors → (scores [Q, k'], faiss ids [Q, k']), k' = min(k, N),
        best first. IVF indexes may return id −1 (with score −inf) when the probed lists run out."""
        if queries.shape[1] != self.index.d:
            raise ValueError(f"query descriptors have dimension {queries.shape[1]}, the index {self.index.d}")
        return self.index.search(np.ascontiguousarray(queries, dtype=np.float32), min(k, self.index.ntotal))

    def candidates(self, query: np.ndarray, top_frames: int, top_submaps: int) -> tuple[list[Candidate], list[dict]]:
        """One query [D] → (up to `top_submaps` candidate submaps, the `top_frames` best frames).

        A submap scores the best similarity among its frames. When the `top_frames` frames cover
        fewer than `top_submaps` submaps the search widens (×4 until the whole index), so the
        candidates are exactly the top submaps by best-frame similarity.
        """
        k = top_frames
        while True:
            scores, idx = self.search(query[None], k)
            found = collapse_to_submaps(scores[0], idx[0], self.ids, top_submaps)
            if len(found) >= top_submaps or k >= self.index.ntotal:
                break
            k *= 4
        frames, listed = [], set()
        for r, (s, i) in enumerate(zip(scores[0][:top_frames], idx[0][:top_frames], strict=True)):
            if i < 0 or (self.ids[i].submap, self.ids[i].reference) in listed:
                continue  # a keyframe is listed once, for itself or the first view standing for it
            entry = {"rank": r + 1, "submap": self.ids[i].submap, "frame": self.ids[i].reference, "score": float(s)}
            if self.ids[i].keyframe is not None:
                entry["view"] = self.ids[i].frame
            frames.append(entry)
            listed.add((self.ids[i].submap, self.ids[i].reference))
        return found, frames


def collapse_to_submaps(scores: np.ndarray, idx: np.ndarray, ids: list[FrameId], top_submaps: int) -> list[Candidate]:
    """Frames ranked best first (scores [k], faiss ids [k]) → the first `top_submaps` distinct
    submaps in that order, each with its best frame's score and rank."""
    best: dict[str, Candidate] = {}
    for r, (s, i) in enumerate(zip(scores, idx, strict=True)):
        if i < 0 or ids[i].submap in best:
            continue
        best[ids[i].submap] = Candidate(len(best) + 1, ids[i].submap, float(s), ids[i].reference, r + 1)
        if len(best) == top_submaps:
            break
    return list(best.values())
