"""reloc/retrieval/views.py: views of a map rendered from its keyframes at revisit poses. Their
depth is the world's (its own renderer at the same pose is the truth), their texture is the
world's ground rather than some other, they are saved and re-used until the keyframes change,
and in an index a retrieved view stands for the keyframe that sees its ground."""

import shutil

import numpy as np
import pytest

from reloc.retrieval.index import FrameId, FrameIndex, IndexConfig
from reloc.retrieval.mapindex import index_map, map_keyframes
from reloc.retrieval.mining import MiningConfig, View, seen_shares
from reloc.retrieval.views import RevisitViewConfig, map_revisit_views, render_submap_views, views_dir
from reloc.world.config import world_config
from reloc.world.terrain_view import terrain_renderer
from splatmap.camera import c2w_cv_from_gl
from splatmap.mapdata import load_map
from splatmap.submap import load_submap

CFG = RevisitViewConfig(depth="gt")  # generated worlds have exact depth; reloc-mvs is tested elsewhere


@pytest.fixture(scope="module")
def world(tiny_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("views") / "world"
    shutil.copytree(tiny_world, out)
    return out


@pytest.fixture(scope="module")
def first(world):
    entry = load_map(world)[0]
    return entry, render_submap_views(entry, CFG)


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.astype(float), b.astype(float))[0, 1])


def test_a_view_has_the_worlds_depth_and_ground_at_its_pose(world, first):
    entry, views = first
    assert len(views.c2w_cv) > 0 and views.sampled >= len(views.c2w_cv)
    render = terrain_renderer(world_config(world), views.c2w_cv[0][:2, 3])
    s = CFG.depth_stride
    h, w = views.images.shape[1:3]
    for i, c2w in enumerate(views.c2w_cv):
        rgb, depth = render(c2w, views.K, w, h)
        truth, got = depth[s // 2 :: s, s // 2 :: s], views.depth[i]
        both = (truth > 0) & (got > 0)
        assert both.mean() > 0.2
        # Measured: median 0.07 %, at most 0.13 % (the keyframe meshes interpolate the exact depth).
        assert np.median(np.abs(got[both] - truth[both]) / truth[both]) < 0.01
        seen = np.kron(got > 0, np.ones((s, s), bool))[:h, :w]
        turned = c2w.copy()
        turned[:3, :3] = c2w[:3, :3] @ np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # 90 degrees right
        other = render(turned, views.K, w, h)[0]
        # The texture is this pose's ground, not what the same pixels show looking elsewhere.
        here = _correlation(views.images[i][..., 0][seen], rgb[..., 0][seen])
        assert here > _correlation(views.images[i][..., 0][seen], other[..., 0][seen]), i


def test_views_look_back_along_the_path_and_name_a_keyframe_that_sees_their_ground(first):
    entry, views = first
    kfs = load_submap(entry.path, check_images=False).keyframes
    forward = np.mean([entry.T_world_submap[:3, :3] @ c2w_cv_from_gl(k.c2w_gl)[:3, 2] for k in kfs], axis=0)
    forward /= np.linalg.norm(forward)
    cosines = views.c2w_cv[:, :3, 2] @ forward
    assert cosines.max() > 0.8 and cosines.min() < -0.8  # the path's heading and the reverse
    by_name = {k.name: k for k in kfs}
    for view, keyframe in zip(views.mining_views(), views.keyframes, strict=True):
        kf = by_name[keyframe]
        kf_view = View(
            entry.name,
            kf.name,
            entry.T_world_submap @ c2w_cv_from_gl(kf.c2w_gl),
            kf.intrinsics.K(),
            np.load(kf.gt_depth_path).astype(np.float32),
        )
        assert seen_shares(view, [kf_view], MiningConfig())[0] > 0


def test_views_are_saved_reused_and_rendered_again_when_the_keyframes_change(world, monkeypatch):
    import reloc.retrieval.views as views_module

    first = map_revisit_views(world, CFG)
    folder = views_dir(world, CFG)
    assert [v.submap for v in first] == [e.name for e in load_map(world)]
    assert all(p.is_file() for v in first for p in v.image_paths())

    def refuse(*args, **kwargs):
        raise AssertionError("rendered again although saved")

    with monkeypatch.context() as m:
        m.setattr(views_module, "render_submap_views", refuse)
        again = map_revisit_views(world, CFG)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.c2w_cv, b.c2w_cv)
        np.testing.assert_allclose(a.depth, b.depth, rtol=1e-3)  # saved as float16
        assert a.keyframes == b.keyframes

    rendered = []
    real = views_module.render_submap_views
    monkeypatch.setattr(views_module, "render_submap_views", lambda e, *a: rendered.append(e.name) or real(e, *a))
    (folder / first[1].submap / "views.npz").unlink()  # a cut write leaves no npz
    entry = load_map(world)[2]
    depth = load_submap(entry.path, check_images=False).keyframes[0].gt_depth_path
    np.save(depth, np.load(depth))  # the keyframe's depth was rewritten
    map_revisit_views(world, CFG)
    assert rendered == [first[1].submap, entry.name]


def test_an_index_with_views_ranks_submaps_by_them_and_lists_keyframes_for_the_pose_stage(world):
    ids = [
        FrameId("submap_000", "kf_0000", "submap_000/images/kf_0000.png"),
        FrameId("submap_001", "kf_0001", "submap_001/images/kf_0001.png"),
        FrameId("submap_001", "view_0000", "retrieval/views/x/submap_001/view_0000.png", keyframe="kf_0001"),
        FrameId("submap_001", "view_0001", "retrieval/views/x/submap_001/view_0001.png", keyframe="kf_0002"),
    ]
    d = np.eye(4, dtype=np.float32)
    d[3] = [0, 0.8, 0.6, 0]
    index = FrameIndex.build(d, ids, IndexConfig(), {"dim": 4})
    # Inner products: view_0000 0.9, view_0001 0.86, kf_0001 0.4, kf_0000 0.1.
    query = np.array([0.1, 0.4, 0.9, 0.0], np.float32)
    query /= np.linalg.norm(query)
    found, frames = index.candidates(query, top_frames=4, top_submaps=2)
    assert [(c.submap, c.best_frame) for c in found] == [("submap_001", "kf_0001"), ("submap_000", "kf_0000")]
    # kf_0001 is listed once, for the view that ranked first (not again for itself); views name themselves.
    assert [(f["frame"], f.get("view")) for f in frames] == [
        ("kf_0001", "view_0000"),
        ("kf_0002", "view_0001"),
        ("kf_0000", None),
    ]

    class Constant:  # a descriptor that only counts what it is given
        name, dim, image_size = "constant", 2, (8, 8)

        def describe(self, paths, batch_size, progress):
            self.paths = list(paths)
            return np.tile(np.array([[1.0, 0.0]], np.float32), (len(self.paths), 1))

        def settings(self):
            return {"descriptor": self.name, "dim": self.dim, "image_size": list(self.image_size)}

    views = map_revisit_views(world, CFG)
    built = index_map(world, Constant(), views=views)
    keyframes = len(map_keyframes(world)[0])
    assert built.meta["keyframes"] == keyframes and built.meta["views"] == sum(len(v.c2w_cv) for v in views)
    assert all((world / i.image).is_file() for i in built.ids)
    assert [i.keyframe for i in built.ids[keyframes:]] == [k for v in views for k in v.keyframes]
