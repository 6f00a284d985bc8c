"""Keyframe-textured renders (reloc.pose.textured) against closed forms: a plane whose colour is
linear in its coordinates, seen by fronto-parallel keyframes, textures a novel view exactly; a
surface a keyframe sees behind a nearer one takes none of its colour; the finer of two keyframes
colours the view; and on a generated world's exact terrain a held-out keyframe is textured by its
neighbours close to its own image."""

import numpy as np
import pytest
import torch

from reloc.eval.ideal_map import IDEAL, IdealSubmaps
from reloc.pose.textured import TextureConfig, TexturedSubmap, keyframe_mesh, texture
from splatmap.camera import invert_rigid, rigid, yaw_pitch_roll_matrix
from splatmap.mapdata import adjacent_submaps
from splatmap.submap import load_submap

W, H, F = 64, 48, 40.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def plane_colour(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """`[..., 3]` colour of the plane at its coordinates `(x, y)`: linear, inside (0, 1) on the views."""
    return np.stack([0.5 + 0.03 * x, 0.5 - 0.02 * y, 0.4 + 0.01 * (x + y)], axis=-1)


def view_of_plane(centre: np.ndarray, plane_z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(image [H, W, 3], depth [H, W], c2w_cv)` of a camera at `centre` looking along +z at the
    plane z = `plane_z`, its colours sampled at the pixel centres' rays."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    z = plane_z - centre[2]
    x = centre[0] + (u - K[0, 2]) / F * z
    y = centre[1] + (v - K[1, 2]) / F * z
    return plane_colour(x, y), np.full((H, W), z), rigid(np.eye(3), centre)


def keyframe_tensors(views: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
    images = torch.tensor(np.stack([v[0] for v in views]), dtype=torch.float32).permute(0, 3, 1, 2)
    depths = torch.tensor(np.stack([v[1] for v in views]), dtype=torch.float32)[:, None]
    w2c = torch.tensor(np.stack([invert_rigid(v[2]) for v in views]))
    return images, depths, w2c, torch.tensor(np.stack([K] * len(views)))


def test_a_linear_plane_textures_a_novel_view_exactly():
    keyframe = view_of_plane(np.zeros(3), 10.0)
    image, depth, c2w = view_of_plane(np.array([0.6, -0.4, 2.0]), 10.0)
    colour, seen = texture(torch.tensor(depth, dtype=torch.float32), K, c2w, *keyframe_tensors([keyframe]))
    # Bilinear interpolation of a linear image is exact where all four samples are inside.
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    ku = (0.6 + (u - K[0, 2]) / F * 8.0) * F / 10.0 + K[0, 2]
    kv = (-0.4 + (v - K[1, 2]) / F * 8.0) * F / 10.0 + K[1, 2]
    interior = (ku > 0.5) & (ku < W - 0.5) & (kv > 0.5) & (kv < H - 0.5)
    assert interior.mean() > 0.6 and seen.numpy()[interior].all()
    np.testing.assert_allclose(colour.numpy()[interior], image[interior], atol=2e-5)
    inside = (ku >= 0) & (ku < W) & (kv >= 0) & (kv < H)
    np.testing.assert_array_equal(seen.numpy(), inside)
    # A view from farther back sees the keyframe's border: within half a pixel of it the nearest
    # pixel stands in for the missing neighbour (a dark seam otherwise), off by at most half a
    # keyframe pixel's change of colour (0.03 per metre, 10 / F metres a pixel).
    image, depth, c2w = view_of_plane(np.array([0.6, -0.4, -3.0]), 10.0)
    colour, seen = texture(torch.tensor(depth, dtype=torch.float32), K, c2w, *keyframe_tensors([keyframe]))
    ku = (0.6 + (u - K[0, 2]) / F * 13.0) * F / 10.0 + K[0, 2]
    kv = (-0.4 + (v - K[1, 2]) / F * 13.0) * F / 10.0 + K[1, 2]
    border = seen.numpy() & ~((ku > 0.5) & (ku < W - 0.5) & (kv > 0.5) & (kv < H - 0.5))
    assert border.sum() > 20
    np.testing.assert_allclose(colour.numpy()[border], image[border], atol=0.5 * 0.03 * 10.0 / F + 1e-5)


def test_a_surface_hidden_from_a_keyframe_takes_none_of_its_colour():
    keyframe = list(view_of_plane(np.zeros(3), 10.0))
    # A red occluder 5 m in front of the keyframe over its left half.
    keyframe[0] = keyframe[0].copy()
    keyframe[0][:, : W // 2] = (1.0, 0.0, 0.0)
    keyframe[1] = keyframe[1].copy()
    keyframe[1][:, : W // 2] = 5.0
    _, depth, c2w = view_of_plane(np.zeros(3), 10.0)  # the plane behind the occluder, from the same place
    colour, seen = texture(torch.tensor(depth, dtype=torch.float32), K, c2w, *keyframe_tensors([keyframe]))
    assert not seen.numpy()[:, : W // 2].any() and seen.numpy()[:, W // 2 :].all()
    assert (colour.numpy()[seen.numpy()][:, 1] > 0.3).all()  # no red where the plane is coloured


def test_the_finer_keyframe_colours_the_view():
    near = view_of_plane(np.array([0.0, 0.0, 4.0]), 10.0)
    far = list(view_of_plane(np.array([0.0, 0.0, -10.0]), 10.0))
    far[0] = np.full_like(far[0], 0.9)  # a far keyframe that disagrees
    _, depth, c2w = view_of_plane(np.array([0.0, 0.0, 5.0]), 10.0)
    colour, seen = texture(torch.tensor(depth, dtype=torch.float32), K, c2w, *keyframe_tensors([far, near]))
    expected, _, _ = view_of_plane(np.array([0.0, 0.0, 5.0]), 10.0)
    # The near keyframe's footprint is 6/20 of the far one's: its weight is e^8 times larger.
    np.testing.assert_allclose(colour.numpy()[seen.numpy()], expected[seen.numpy()], atol=2e-3)
    blended, _ = texture(
        torch.tensor(depth, dtype=torch.float32), K, c2w, *keyframe_tensors([far, near]), TextureConfig(sharpness=0.0)
    )
    np.testing.assert_allclose(blended.numpy()[seen.numpy()], (expected[seen.numpy()] + 0.9) / 2, atol=2e-3)


def test_neighbours_texture_a_held_out_keyframe_of_the_exact_terrain(tiny_world):
    """The world's terrain renderer gives exact depth; the other keyframes' images then texture a
    keyframe's view close to its own image (resampled: blurred by under a pixel)."""
    ideal = IdealSubmaps(tiny_world).get("submap_000", IDEAL)
    names = [k.name for k in load_submap(ideal.entry.path, check_images=False).keyframes]
    held = names[len(names) // 2]
    textured = TexturedSubmap(ideal)
    ref = ideal.reference(held)
    images, depths, w2c, Ks = textured.keyframes()
    others = [i for i, n in enumerate(names) if n != held]
    colour, seen = texture(
        torch.tensor(ref.depth, dtype=torch.float32),
        ref.K,
        ref.c2w_cv,
        images[others],
        depths[others],
        w2c[others],
        Ks[others],
    )
    seen = seen.numpy()
    truth = ref.image.astype(np.float64) / 255
    psnr = -10 * np.log10(((colour.numpy()[seen] - truth[seen]) ** 2).mean())
    ground = ref.depth > 0
    assert seen.sum() > 0.5 * ground.sum()
    assert psnr > 24.0, psnr
    rgb, depth = textured.render(ref.c2w_cv, ref.K, ref.image.shape[1], ref.image.shape[0])
    np.testing.assert_array_equal(depth, ref.depth)  # the map's depth is kept
    with_itself = -10 * np.log10((((rgb[seen] / 255.0) - truth[seen]) ** 2).mean())
    assert with_itself > psnr + 1.0  # itself among the keyframes, it weighs most


def test_a_keyframe_mesh_gives_a_plane_exactly_and_no_sheet_across_a_depth_edge():
    keyframe = list(view_of_plane(np.zeros(3), 10.0))
    keyframe[1] = keyframe[1].copy()
    keyframe[1][16:32, 24:40] = 5.0  # a square 5 m ahead, in front of the plane
    _, depths, w2c, Ks = keyframe_tensors([keyframe])
    vertices, triangles = keyframe_mesh(depths[:, 0], w2c, Ks)
    z = vertices[triangles][..., 2]
    # The 64 cells across the square's edge are dropped, but for one triangle each of two corner
    # cells whose diagonal leaves the square's corner pixel out.
    assert len(triangles) == 2 * 47 * 63 - 2 * 64 + 2
    assert ((np.ptp(z, axis=1) == 0) & np.isin(z[:, 0], (5.0, 10.0))).all()
    # Seen from 1 m to the right, the plane (where no triangle stands in front of it) is at 10 m.
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
    c2w = rigid(np.eye(3), np.array([1.0, 0.0, 0.0]))
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dirs = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1).reshape(-1, 3)
    rays = np.concatenate([np.broadcast_to(c2w[:3, 3], dirs.shape), dirs], -1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(H, W)
    hit = np.isfinite(t)
    assert set(np.round(np.unique(t[hit]), 4)) == {5.0, 10.0}  # no sheet joins the two
    # The square moved 8 px left, the plane 4: right of the square, the plane it hid is a hole.
    assert np.allclose(t[17:31, 17:31], 5.0) and np.allclose(t[17:31, 37:40], 10.0) and not hit[17:31, 33:35].any()


def test_keyframe_geometry_gives_the_ground_of_a_held_out_view(tiny_world):
    """`geometry="keyframes"` on the exact terrain: the other keyframes' depth meshes give most of
    a keyframe's ground at its pose, close to the truth."""
    ideal = IdealSubmaps(tiny_world).get("submap_000", IDEAL)
    names = [k.name for k in load_submap(ideal.entry.path, check_images=False).keyframes]
    held = names[len(names) // 2]
    ref = ideal.reference(held)
    textured = TexturedSubmap(ideal, TextureConfig(geometry="keyframes"))
    textured.keyframes()
    others = [i for i, n in enumerate(names) if n != held]
    textured._keyframes = tuple(t[others] for t in textured._keyframes)
    depth = textured.keyframes_depth(ref.c2w_cv, ref.K, ref.image.shape[1], ref.image.shape[0])
    truth = ref.depth
    both = (depth > 0) & (truth > 0)
    assert both.sum() > 0.6 * (truth > 0).sum()
    assert np.median(np.abs(depth[both] - truth[both]) / truth[both]) < 0.01


def test_dropping_the_unseen_leaves_only_what_the_keyframes_observed(tiny_world):
    ideal = IdealSubmaps(tiny_world).get("submap_000", IDEAL)
    kf = load_submap(ideal.entry.path, check_images=False).keyframes[-1]
    ref = ideal.reference(kf.name)
    c2w = rigid(yaw_180() @ ref.c2w_cv[:3, :3], ref.c2w_cv[:3, 3])  # the last keyframe turned round
    h, w = ref.image.shape[:2]
    kept_rgb, kept_depth = TexturedSubmap(ideal).render(c2w, ref.K, w, h)
    rgb, depth = TexturedSubmap(ideal, TextureConfig(unseen="drop")).render(c2w, ref.K, w, h)
    seen = depth > 0
    assert 0 < seen.sum() < 0.9 * (kept_depth > 0).sum()
    np.testing.assert_array_equal(depth[seen], kept_depth[seen])
    np.testing.assert_array_equal(rgb[seen], kept_rgb[seen])
    assert (rgb[~seen] == 0).all()


def yaw_180() -> np.ndarray:
    """A half turn about the submap frame's vertical (+z)."""
    return np.diag([-1.0, -1.0, 1.0])


def test_a_map_rendered_at_half_size_textures_a_view_as_the_full_size_render_does(tiny_world):
    """On the world's exact terrain: with the map rendered at half the view's size (48x36) and
    upsampled (`map_downscale=2`), the ground's depth is within 1 % of the full-size render's on
    80 % of the pixels both see (the median error a third of the nearest pixel's), the keyframes
    colour the same pixels but for the upsampled edges, and the colours match the full-size
    texturing to over 30 dB."""
    ideal = IdealSubmaps(tiny_world).get("submap_000", IDEAL)
    kf = load_submap(ideal.entry.path, check_images=False).keyframes[3]
    ref = ideal.reference(kf.name)
    w, h = ref.image.shape[1], ref.image.shape[0]
    c2w = ref.c2w_cv @ rigid(yaw_pitch_roll_matrix(0.4, 0.0, 0.0), np.array([0.5, 0.0, -1.0]))  # a novel view
    full_rgb, full_depth = TexturedSubmap(ideal).render(c2w, ref.K, w, h)
    half_rgb, half_depth = TexturedSubmap(ideal, TextureConfig(map_downscale=2)).render(c2w, ref.K, w, h)
    both = (full_depth > 0) & (half_depth > 0)
    assert both.sum() > 0.5 * h * w
    error = np.abs(half_depth[both] / full_depth[both] - 1)
    _, small = ideal.render(c2w, np.diag([0.5, 0.5, 1.0]) @ ref.K, w // 2, h // 2)
    blocky = np.abs(np.repeat(np.repeat(small, 2, 0), 2, 1)[both] / full_depth[both] - 1)
    assert (error < 0.01).mean() > 0.8 and np.median(error) < np.median(blocky) / 3, (error, blocky)
    assert ((full_depth > 0) != (half_depth > 0)).mean() < 0.02
    diff = (half_rgb[both].astype(np.float64) - full_rgb[both]) / 255
    assert -10 * np.log10((diff**2).mean()) > 30.0
    with pytest.raises(ValueError, match="does not divide"):
        TexturedSubmap(ideal, TextureConfig(map_downscale=5)).render(c2w, ref.K, w, h)


def test_neighbours_keyframes_are_posed_through_the_map_and_colour_what_they_saw(tiny_world):
    """A neighbouring submap's keyframes join in this submap's frame (their camera centres in the
    world, through each submap's `T_world_submap`, are the world's own), and at one of them, its
    own pose, the render is coloured as its own image where this submap's keyframes see nothing."""
    submaps = IdealSubmaps(tiny_world)
    a, b = submaps.get("submap_000", IDEAL), submaps.get("submap_001", IDEAL)
    alone = TexturedSubmap(a, TextureConfig(unseen="drop"))
    joined = TexturedSubmap(a, TextureConfig(unseen="drop"), neighbours=[b])
    kfs_a, kfs_b = (load_submap(s.entry.path, check_images=False).keyframes for s in (a, b))
    _, _, w2c, _ = joined.keyframes()
    assert len(w2c) == len(kfs_a) + len(kfs_b) and len(alone.keyframes()[2]) == len(kfs_a)
    for j, kf in enumerate(kfs_b):
        centre_world = a.entry.T_world_submap @ torch.linalg.inv(w2c[len(kfs_a) + j]).numpy()[:, 3]
        truth = b.entry.T_world_submap @ b.reference(kf.name).c2w_cv[:, 3]
        np.testing.assert_allclose(centre_world, truth, atol=1e-9)
    ref = b.reference(kfs_b[-1].name)  # the neighbour's last keyframe, farthest from submap_000
    c2w = invert_rigid(a.entry.T_world_submap) @ b.entry.T_world_submap @ ref.c2w_cv
    h, w = ref.image.shape[:2]
    _, depth_alone = alone.render(c2w, ref.K, w, h)
    rgb, depth = joined.render(c2w, ref.K, w, h)
    seen = depth > 0
    assert seen.sum() > (depth_alone > 0).sum() + 0.2 * h * w
    gained = seen & ~(depth_alone > 0)
    error = np.abs(rgb[gained].astype(np.float64) - np.asarray(ref.image)[gained]).mean() / 255
    assert error < 0.02, error


def test_adjacent_submaps_are_the_nearest_in_the_maps_order():
    names = ["s0", "s1", "s2", "s3", "s4"]
    assert adjacent_submaps(names, "s2", 1) == ["s1", "s3"]
    assert adjacent_submaps(names, "s2", 2) == ["s1", "s3", "s0", "s4"]
    assert adjacent_submaps(names, "s0", 2) == ["s1", "s2"]
    assert adjacent_submaps(names, "s4", 0) == []
