"""Place recognition: the SALAD model and its checkpoint layout, Sinkhorn, offline weight lookup,
the packaged descriptors, the FAISS index and the `reloc-index` / `reloc-retrieve` commands."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import urllib.request
from typing import get_args

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image
from skimage.data import coffee

from reloc.retrieval.descriptors import DEFAULT_DESCRIPTOR, DESCRIPTORS, DescriptorName, make_descriptor, to_tensor
from reloc.retrieval.effnet_gem import LITE_MEAN, LITE_STD
from reloc.retrieval.index import FrameId, FrameIndex, IndexConfig, IndexFormatError, collapse_to_submaps
from reloc.retrieval.mapindex import map_keyframes
from reloc.retrieval.recall import separation_auc, summarise
from reloc.retrieval.salad import Salad, SaladConfig, SaladHead, ViTConfig, assignment, log_sinkhorn
from reloc.retrieval.salad_descriptor import SALAD_ENV, load_salad
from reloc.retrieval.weights import MissingWeightsError, WeightsFormatError, find_weights, load_into, read_state_dict


def numpy_sinkhorn(scores: np.ndarray, a: np.ndarray, b: np.ndarray, iters: int) -> np.ndarray:
    """Textbook multiplicative Sinkhorn (float64), P = diag(u) K diag(v), starting from v = 1."""
    K = np.exp(scores)
    v = np.ones_like(b)
    for _ in range(iters):
        u = a / (K @ v)
        v = b / (K.T @ u)
    return u[:, None] * K * v[None, :]


def test_sinkhorn_marginals_and_numpy_parity():
    m, n = 6, 40
    scores = torch.randn(2, m, n, dtype=torch.float64) * 3
    k = torch.cat([scores, torch.full((2, 1, n), 1.0, dtype=torch.float64)], dim=1)
    a = np.r_[np.full(m, 1 / (n + m)), (n - m) / (n + m)]
    b = np.full(n, 1 / (n + m))
    for iters in (3, 300):
        P = log_sinkhorn(k, torch.tensor(np.log(a)), torch.tensor(np.log(b)), iters).exp()
        np.testing.assert_allclose(P[0].numpy(), numpy_sinkhorn(k[0].numpy(), a, b, iters), rtol=1e-9)
        np.testing.assert_allclose(P.sum(1).numpy(), np.broadcast_to(b, (2, n)), rtol=1e-9)  # columns: exact
    np.testing.assert_allclose(P.sum(2).numpy(), np.broadcast_to(a, (2, m + 1)), rtol=1e-6)  # rows: converged
    # SALAD's scaling by n+m: every feature spreads mass 1 over clusters + dustbin; each cluster takes 1.
    Pc = assignment(scores, torch.tensor(1.0, dtype=torch.float64), 300)
    assert Pc.shape == (2, m, n) and (Pc >= 0).all() and (Pc.sum(1) <= 1 + 1e-9).all()
    np.testing.assert_allclose(Pc.sum(2).numpy(), 1.0, rtol=1e-6)


def test_salad_head_shapes_and_normalisation():
    cfg = SaladConfig(num_clusters=8, cluster_dim=16, token_dim=12, hidden=24)
    head = SaladHead(32, cfg).eval()
    features, token = torch.randn(3, 32, 5, 6), torch.randn(3, 32)
    out = head(features, token)
    assert out.shape == (3, 8 * 16 + 12) == (3, cfg.descriptor_dim())
    np.testing.assert_allclose(out.norm(dim=1).detach().numpy(), 1.0, rtol=1e-6)
    # Layout: token block first, then l x m clusters; every block has norm 1/sqrt(m + 1) before the
    # final L2 norm (each was unit), and the token block is the normalised token MLP output.
    scale = 1 / np.sqrt(8 + 1)
    g, v = out[:, :12], out[:, 12:].reshape(3, 16, 8)
    np.testing.assert_allclose(
        g.detach().numpy(), scale * F.normalize(head.token_features(token)).detach().numpy(), rtol=1e-5, atol=1e-7
    )
    np.testing.assert_allclose(v.norm(dim=1).detach().numpy(), scale, rtol=1e-5)


def public_salad_state_dict() -> dict[str, torch.Tensor]:
    """Random tensors under the key names and shapes of the public dino_salad.ckpt (research notes
    §1.5), written out from the spec rather than from our model."""
    sd = {
        "cls_token": (1, 1, 768),
        "pos_embed": (1, 1370, 768),
        "mask_token": (1, 768),
        "patch_embed.proj.weight": (768, 3, 14, 14),
        "patch_embed.proj.bias": (768,),
    }
    for i in range(12):
        for name, shape in [
            ("norm1.weight", (768,)),
            ("norm1.bias", (768,)),
            ("attn.qkv.weight", (2304, 768)),
            ("attn.qkv.bias", (2304,)),
            ("attn.proj.weight", (768, 768)),
            ("attn.proj.bias", (768,)),
            ("ls1.gamma", (768,)),
            ("norm2.weight", (768,)),
            ("norm2.bias", (768,)),
            ("mlp.fc1.weight", (3072, 768)),
            ("mlp.fc1.bias", (3072,)),
            ("mlp.fc2.weight", (768, 3072)),
            ("mlp.fc2.bias", (768,)),
            ("ls2.gamma", (768,)),
        ]:
            sd[f"blocks.{i}.{name}"] = shape
    sd.update({"norm.weight": (768,), "norm.bias": (768,)})
    state = {f"backbone.model.{k}": torch.randn(s) * 0.02 for k, s in sd.items()}
    for k, s in {
        "token_features.0.weight": (512, 768),
        "token_features.0.bias": (512,),
        "token_features.2.weight": (256, 512),
        "token_features.2.bias": (256,),
        "cluster_features.0.weight": (512, 768, 1, 1),
        "cluster_features.0.bias": (512,),
        "cluster_features.3.weight": (128, 512, 1, 1),
        "cluster_features.3.bias": (128,),
        "score.0.weight": (512, 768, 1, 1),
        "score.0.bias": (512,),
        "score.3.weight": (64, 512, 1, 1),
        "score.3.bias": (64,),
        "dust_bin": (),
    }.items():
        state[f"aggregator.{k}"] = torch.randn(s) * 0.05
    return state


def test_salad_loads_public_layout_offline(tmp_path, monkeypatch):
    def no_network(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", no_network)
    state = public_salad_state_dict()
    assert len(state) == 188 and sum(v.numel() for v in state.values()) > 87e6
    path = tmp_path / "dino_salad.ckpt"
    torch.save(state, path)
    monkeypatch.setenv(SALAD_ENV, str(tmp_path))  # a folder holding the file
    descriptor = make_descriptor("salad")
    model = descriptor.model
    assert model.aggregator.dust_bin.item() == state["aggregator.dust_bin"].item()
    assert torch.equal(
        model.backbone["model"].blocks[11].mlp.fc2.weight, state["backbone.model.blocks.11.mlp.fc2.weight"]
    )
    image = (np.random.default_rng(0).random((1, 322, 322, 3)) * 255).astype(np.uint8)
    out = descriptor.describe_batch(image)
    assert out.shape == (1, 8448) and descriptor.image_size == (322, 322)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-5)
    assert descriptor.settings()["weights_sha256"] and descriptor.settings()["dim"] == 8448


def test_lightning_checkpoint_and_key_mismatch(tmp_path):
    vit, head = ViTConfig(embed_dim=32, depth=2, num_heads=2, pos_grid=4), SaladConfig(8, 4, 6, 16)
    model = Salad(vit, head)
    wrapped = {"state_dict": {f"model.{k}": v for k, v in model.state_dict().items()}, "epoch": 3}
    twin = Salad(vit, head)
    path = tmp_path / "run.ckpt"
    torch.save(wrapped, path)
    load_into(twin, read_state_dict(path), path)
    x = torch.randn(1, 3, 70, 56)  # 5 x 4 patches: the 4 x 4 position grid is interpolated
    assert torch.allclose(model.eval()(x), twin.eval()(x))
    state = dict(model.state_dict())
    state.pop("aggregator.dust_bin")
    state["aggregator.extra"] = torch.zeros(1)
    with pytest.raises(WeightsFormatError, match=r"missing \[aggregator.dust_bin\].*unexpected \[aggregator.extra\]"):
        load_into(twin, state, path)
    with pytest.raises(WeightsFormatError, match="does not match"):
        load_salad(path)  # a tiny model's weights are not ViT-B/14's


def test_missing_weights_message(tmp_path, monkeypatch):
    monkeypatch.delenv(SALAD_ENV, raising=False)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    with pytest.raises(MissingWeightsError) as err:
        make_descriptor("salad")
    message = str(err.value)
    for expected in (
        "dino_salad.ckpt",
        "never downloaded",
        "explicit path (--weights): not given",
        f"${SALAD_ENV}: not set",
        str(tmp_path / "torch" / "hub" / "checkpoints" / "dino_salad.ckpt"),
        "--descriptor effnet_gem",
    ):
        assert expected in message
    monkeypatch.setenv(SALAD_ENV, str(tmp_path / "nowhere.ckpt"))
    with pytest.raises(MissingWeightsError, match="nowhere.ckpt \\(missing\\)"):
        make_descriptor("salad")
    with pytest.raises(MissingWeightsError, match="given, .*given.ckpt, does not exist"):
        make_descriptor("salad", weights=tmp_path / "given.ckpt")
    (tmp_path / "torch" / "hub" / "checkpoints").mkdir(parents=True)
    (tmp_path / "torch" / "hub" / "checkpoints" / "w.pt").write_bytes(b"")
    assert find_weights("w.pt", "x", None, "UNSET_VAR_FOR_TEST", "") == tmp_path / "torch/hub/checkpoints/w.pt"


def test_registry_and_shipped_effnet_weights():
    assert set(get_args(DescriptorName)) == set(DESCRIPTORS)
    with pytest.raises(ValueError, match="unknown descriptor 'nope'"):
        make_descriptor("nope")
    effnet = make_descriptor("effnet_gem")
    image = np.array(Image.fromarray(coffee()).resize((224, 224), Image.BILINEAR))[None]
    with torch.no_grad():
        logits = effnet.model(to_tensor(image, LITE_MEAN, LITE_STD, "cpu"))
    assert logits.argmax().item() == 967  # ImageNet "espresso": the package's weights are the real ones


def test_faiss_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.standard_normal((300, 64)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    ids = [
        FrameId(f"submap_{i % 7:03d}", f"kf_{i:04d}", f"submap_{i % 7:03d}/images/kf_{i:04d}.png") for i in range(300)
    ]
    q = x[:10] + 0.05 * rng.standard_normal((10, 64)).astype(np.float32)
    for config in (
        IndexConfig(),
        IndexConfig("ivf", nlist=4, nprobe=4),
        IndexConfig("ivfpq", nlist=4, pq_m=8, nprobe=2),
    ):
        index = FrameIndex.build(x, ids, config, {"descriptor": "test", "dim": 64, "submaps": 7})
        index.save(tmp_path / config.kind)
        loaded = FrameIndex.load(tmp_path / config.kind)
        assert loaded.ids == ids and loaded.meta == json.loads(json.dumps(index.meta))
        for a, b in zip(index.search(q, 5), loaded.search(q, 5), strict=True):
            np.testing.assert_array_equal(a, b)
        hits = (loaded.search(q, 1)[1][:, 0] == np.arange(10)).mean()
        assert hits >= (0.8 if config.kind == "ivfpq" else 1.0)  # PQ codes are lossy
    np.testing.assert_allclose(
        FrameIndex.load(tmp_path / "flat").search(q, 3)[0], np.sort(q @ x.T, axis=1)[:, ::-1][:, :3], rtol=1e-5
    )
    with pytest.raises(IndexFormatError, match="missing index.faiss, ids.json, meta.json.*reloc-index"):
        FrameIndex.load(tmp_path / "none")


def test_collapse_to_submaps_and_widening():
    ids = [FrameId(s, f"kf_{i}", "") for i, s in enumerate(["a", "a", "b", "a", "c", "b"])]
    found = collapse_to_submaps(np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4]), np.array([1, 0, 2, 3, 4, 5]), ids, 2)
    assert [(c.rank, c.submap, c.score, c.best_frame, c.frame_rank) for c in found] == [
        (1, "a", 0.9, "kf_1", 1),
        (2, "b", 0.7, "kf_2", 3),
    ]
    # Ten near-duplicate frames of one submap fill the top frames; candidates still rank all three
    # submaps by their best frame, as a brute-force max over each submap's frames does.
    rng = np.random.default_rng(1)
    x = rng.standard_normal((16, 8)).astype(np.float32)
    x[:10] = x[0] + 0.01 * rng.standard_normal((10, 8))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    names = ["s0"] * 10 + ["s1"] * 3 + ["s2"] * 3
    index = FrameIndex.build(x, [FrameId(s, str(i), "") for i, s in enumerate(names)], IndexConfig(), {"dim": 8})
    candidates, frames = index.candidates(x[0], top_frames=2, top_submaps=3)
    best = {s: max(float(x[0] @ x[i]) for i in range(16) if names[i] == s) for s in set(names)}
    assert [c.submap for c in candidates] == sorted(best, key=best.get, reverse=True)
    np.testing.assert_allclose([c.score for c in candidates], sorted(best.values(), reverse=True), rtol=1e-5)
    assert len(frames) == 2 and frames[0]["submap"] == "s0"


def test_gist_descriptor():
    gist = make_descriptor("gist")
    rng = np.random.default_rng(0)
    base = (rng.random((1, 96, 128, 3)) * 200).astype(np.uint8)
    brighter = np.clip(base.astype(np.float64) * 1.2, 0, 255).astype(np.uint8)
    other = (rng.random((1, 96, 128, 3)) * 200).astype(np.uint8)
    d = gist.describe_batch(np.concatenate([base, brighter, other]))
    assert d.shape == (3, 512) and np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    assert d[0] @ d[1] > 0.999  # log intensity + local contrast normalisation: a gain barely matters


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, check=False)


def test_index_and_retrieve_commands(tiny_world, tmp_path):
    world = tmp_path / "world"
    shutil.copytree(tiny_world, world)
    built = run("reloc.cli.index", "--map", str(world), "--descriptor", "gist")  # the quick one
    assert built.returncode == 0, built.stderr
    folder = world / "retrieval" / "gist"
    assert {p.name for p in folder.iterdir()} == {"index.faiss", "ids.json", "meta.json"}
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["frames"] == 24 and meta["submaps"] == 3 and meta["dim"] == 512
    out = tmp_path / "retrieval.json"
    done = run(
        "reloc.cli.retrieve",
        "--map",
        str(world),
        "--queries",
        str(world / "queries.json"),
        "--out",
        str(out),
        "--descriptor",
        "gist",
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    queries = json.loads((world / "queries.json").read_text())["queries"]
    assert 0 <= result["recall@1"] <= result["recall@5"] <= 1 and len(result["queries"]) == len(queries)
    assert result["hard_negatives"]["count"] == sum(not q["relevant_submaps"] for q in queries)
    for r in result["queries"]:
        scores = [c["score"] for c in r["candidates"]]
        assert len(scores) == 3 and scores == sorted(scores, reverse=True)
    # Errors name the problem: a missing index, a missing queries file.
    missing = run(
        "reloc.cli.retrieve", "--map", str(world), "--queries", str(world / "queries.json"), "--out", str(out)
    )
    assert missing.returncode == 1 and "retrieval/effnet_gem: not a retrieval index" in missing.stdout.replace("\n", "")
    missing = run(
        "reloc.cli.retrieve",
        "--map",
        str(world),
        "--queries",
        str(world / "nope.json"),
        "--out",
        str(out),
        "--descriptor",
        "gist",
    )
    assert missing.returncode == 1 and "nope.json does not exist" in missing.stdout.replace("\n", "")


def test_default_descriptor_beats_chance_on_tiny(tiny_world):
    """Every other keyframe is indexed, the rest are queries; truth is the query frame's own submap.
    (The world's revisit queries look back along the path or cross it, where no global descriptor
    here does much better than chance: docs/results.md#retrieval.)"""
    ids, paths = map_keyframes(tiny_world)
    descriptor = make_descriptor(DEFAULT_DESCRIPTOR)
    d = descriptor.describe(paths)
    index = FrameIndex.build(d[0::2], ids[0::2], IndexConfig(), {"dim": descriptor.dim})
    hits = [index.candidates(d[i], 20, 3)[0][0].submap == ids[i].submap for i in range(1, len(ids), 2)]
    chance = 1 / len({i.submap for i in ids})
    assert len(hits) == 12 and np.mean(hits) >= 0.75 > 2 * chance  # measured: 11 of 12


def test_recall_summary_on_hand_made_results():
    def result(relevant, ranks_submaps, score, revisit="repeat"):
        cands = [{"rank": i + 1, "submap": s, "score": score - 0.01 * i} for i, s in enumerate(ranks_submaps)]
        first = next((c["rank"] for c in cands if c["submap"] in relevant), None)
        return {
            "relevant_submaps": relevant,
            "candidates": cands,
            "first_relevant_rank": first,
            "revisit": revisit,
            "ms": 1.0,
        }

    results = [
        result(["a"], ["a", "b"], 0.9),
        result(["a"], ["b", "c", "d", "e", "a"], 0.7, "reverse"),
        result(["b"], ["c", "d", "e", "f", "g"], 0.5, "reverse"),
        result([], ["a"], 0.8),  # hard negatives: one between the positives' scores, one below all
        result([], ["b"], 0.4),
    ]
    s = summarise(results, submaps=10)
    assert s["recall@1"] == pytest.approx(1 / 3) and s["recall@5"] == pytest.approx(2 / 3)
    assert s["chance_recall@1"] == pytest.approx(0.1) and s["chance_recall@5"] == pytest.approx(
        0.5
    )  # 1 - C(9,5)/C(10,5)
    assert s["by_revisit"]["reverse"] == {"positives": 2, "recall@1": 0.0, "recall@5": 0.5}
    # Positives 0.9, 0.7, 0.5 against negatives 0.8, 0.4: 4 of the 6 pairs ordered right.
    assert s["hard_negative_auc"] == pytest.approx(4 / 6)
    assert separation_auc([0.5], [0.5]) == 0.5 and separation_auc([1.0], []) is None
