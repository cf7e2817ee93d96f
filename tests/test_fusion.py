"""Tests of ds_pmnet_jax.fusion: fusion of exact and corrupted synthetic depth against the true
surface, the consistency check against a naive per-pixel loop, PLY round trips (with an
independent header/body parse), voxel IoU by hand, missing views and object masks."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ds_pmnet_jax import fusion as F
from ds_pmnet_jax import geometry as g
from ds_pmnet_jax.data import synthetic as syn


@pytest.fixture(scope="module")
def scene():
    # A 7-camera grid rather than the arc: every part of the surface that a camera sees is also
    # seen by the min_consistent + 1 views the filter asks for, so the whole surface can be reconstructed.
    return syn.make_scene(syn.SceneConfig(height=128, width=160, num_views=7, layout="grid"))


def _inputs(scene, depths=None):
    n = len(scene.depths)
    depths = {v: scene.depths[v] for v in range(n)} if depths is None else depths
    confidences = {v: np.ones_like(scene.depths[v]) for v in range(n)}
    images = {v: scene.images[v] for v in range(n)}
    cams = {v: (scene.K[v], scene.E[v]) for v in range(n)}
    return depths, confidences, images, cams


def _visibility(scene, points, rel_tol=0.01):
    """Number of views whose GT depth sees each point (nearest pixel, relative depth tolerance)."""
    _, height, width = scene.depths.shape
    count = np.zeros(len(points), int)
    for v in range(len(scene.depths)):
        pix, z = g.project(points, scene.K[v], scene.E[v])
        col, row = np.rint(pix[:, 0]), np.rint(pix[:, 1])
        inside = (z > 0) & (col >= 0) & (col <= width - 1) & (row >= 0) & (row <= height - 1)
        d = np.zeros(len(points))
        d[inside] = scene.depths[v][row[inside].astype(int), col[inside].astype(int)]
        count += inside & (np.abs(d - z) < rel_tol * z)
    return count


# ---------------------------------------------------------------------------------------------
# Fusion on synthetic scenes
# ---------------------------------------------------------------------------------------------


def test_fusion_of_exact_depth_is_accurate_and_complete(scene):
    config = F.PRESETS["dtu"]
    cloud = F.fuse(*_inputs(scene), scene.pairs, config, progress=False)
    surface = syn.surface_samples(scene)
    depth_span = scene.depth_range[1] - scene.depth_range[0]
    acc, _ = cKDTree(surface).query(cloud.points)
    comp, _ = cKDTree(cloud.points).query(surface)
    # The filter needs the reference plus min_consistent agreeing sources: surface seen by fewer
    # views cannot be reconstructed (printed for the record; the assertion is over all of it).
    seen = _visibility(scene, surface) >= config.min_consistent + 1
    print(f"\nexact depth: {len(cloud)} points; accuracy {acc.mean():.5f}, completeness {comp.mean():.5f} "
          f"over every surface sample ({comp[seen].mean():.5f} over the {seen.mean():.1%} seen by "
          f">= {config.min_consistent + 1} views); 1% of the depth range = {0.01 * depth_span:.5f}")
    assert acc.mean() < 0.01 * depth_span
    assert comp.mean() < 0.01 * depth_span
    # Bookkeeping: every view fused, counts and ids agree, confidence 1 passes everything.
    assert sorted(cloud.per_view) == list(range(7)) and cloud.skipped == []
    assert sum(s["kept"] for s in cloud.per_view.values()) == len(cloud) == len(cloud.colors)
    for v, stats in cloud.per_view.items():
        assert stats["photo"] == 1.0 and stats["final"] == stats["geo"]
        assert np.sum(cloud.view_ids == v) == stats["kept"]
        assert stats["sources"] == [s for s, _ in scene.pairs[v][1]][:10]
    assert cloud.points.dtype == np.float32 and cloud.colors.dtype == np.uint8 and cloud.view_ids.dtype == np.int32


def test_fusion_colours_follow_the_official_truncation(scene):
    depths, confidences, images, cams = _inputs(scene)
    final, _, _ = F.filter_view(0, depths, confidences, cams, scene.pairs[0][1])
    cloud = F.fuse(depths, confidences, images, cams, scene.pairs[:1], progress=False)
    # At the depth's size uint8(float32(v) / 255 * 255) == v for every v: the colours are the pixels.
    np.testing.assert_array_equal(cloud.colors, scene.images[0][final])
    # An image at twice the depth's size is resized bilinearly (exact 2x: the mean of each 2x2
    # block) and then truncated, not rounded.
    rng = np.random.default_rng(4)
    big = rng.integers(0, 256, (256, 320, 3)).astype(np.uint8)
    cloud_big = F.fuse(depths, confidences, {0: big}, cams, scene.pairs[:1], progress=False)
    block_mean = big.astype(np.float64).reshape(128, 2, 160, 2, 3).mean(axis=(1, 3))[final]
    got = cloud_big.colors.astype(int)
    whole = block_mean == np.floor(block_mean)
    np.testing.assert_array_equal(got[~whole], np.floor(block_mean[~whole]))
    # Integer means may land a float32 ulp below and truncate to one less.
    assert np.all((got[whole] == block_mean[whole]) | (got[whole] == block_mean[whole] - 1))
    assert np.any(got != np.rint(block_mean))  # truncation differs from rounding


def test_fusion_rejects_corrupted_depth(scene):
    rng = np.random.default_rng(0)
    d_min, d_max = scene.depth_range
    corrupted = {}
    for v, depth in enumerate(scene.depths):
        hit = rng.random(depth.shape) < 0.2
        wrong = rng.uniform(d_min, d_max, depth.shape).astype(np.float32)
        near = np.abs(wrong - depth) <= 0.1 * depth  # keep only depths > 10 % off the truth
        while np.any(hit & near):
            redo = hit & near
            wrong[redo] = rng.uniform(d_min, d_max, redo.sum())
            near = np.abs(wrong - depth) <= 0.1 * depth
        corrupted[v] = np.where(hit, wrong, depth)
    surface = syn.surface_samples(scene)
    tree = cKDTree(surface)
    # A kept point's depth is within the 1 % consistency bound of a correct depth, and the
    # surface samples are one pixel footprint apart, so anything farther than this is off the surface.
    focal = scene.K[0][0, 0]
    tol = F.PRESETS["dtu"].depth_threshold * d_max + d_max / focal
    cloud = F.fuse(*_inputs(scene, corrupted), scene.pairs, F.PRESETS["dtu"], progress=False)
    off = np.mean(tree.query(cloud.points)[0] > tol)
    unfiltered = dataclasses.replace(F.PRESETS["dtu"], min_consistent=0, photo_threshold=-1.0)
    raw = F.fuse(*_inputs(scene, corrupted), scene.pairs, unfiltered, progress=False)
    off_raw = np.mean(tree.query(raw.points)[0] > tol)
    print(f"\ncorrupted depth (20 % of pixels): {len(cloud)} fused points, {off:.4%} off the surface "
          f"(> {tol:.4f}); without the filter {off_raw:.2%} of {len(raw)}")
    assert off < 0.01
    assert off_raw > 0.15  # the corruption is real: the filter is what removes it
    assert len(cloud) > 0.2 * len(raw)


def test_filter_view_combines_the_per_source_checks(scene):
    """Fused depth = (d_ref + consistent reprojected depths) / (1 + count); geo = count >= 3."""
    depths, confidences, _, cams = _inputs(scene)
    confidences[2] = np.where(np.arange(160)[None, :] < 40, 0.5, 0.9).astype(np.float32) * np.ones((128, 1))
    final, fused, stats = F.filter_view(2, depths, confidences, cams, scene.pairs[2][1])
    total = depths[2].astype(np.float64).copy()
    count = np.zeros((128, 160), int)
    for src in stats["sources"]:
        mask, reproj = F.consistency_mask(depths[2], *cams[2], depths[src], *cams[src])
        total += np.where(mask, reproj, 0.0)
        count += mask
    np.testing.assert_allclose(fused, total / (1 + count), rtol=1e-6)
    np.testing.assert_array_equal(final, (count >= 3) & (np.arange(160)[None, :] >= 40))
    assert stats["photo"] == 0.75 and stats["geo"] == np.mean(count >= 3)
    # On exact depth the fused depth is the true depth.
    rel = np.abs(fused[final] - depths[2][final]) / depths[2][final]
    assert np.median(rel) < 1e-5 and rel.max() < 0.01


# ---------------------------------------------------------------------------------------------
# The consistency check against a naive loop
# ---------------------------------------------------------------------------------------------


def _look_at(center, target):
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, np.cross(z, x), z])
    E[:3, 3] = -E[:3, :3] @ center
    return E


def _plane_depth(K, E, n, c, height, width):
    """Camera-z depth of the plane n . X = c (world) at every pixel."""
    R, t = E[:3, :3], E[:3, 3]
    center = -R.T @ t
    depth = np.zeros((height, width))
    for y in range(height):
        for x in range(width):
            ray = R.T @ (np.linalg.inv(K) @ np.array([x, y, 1.0]))  # camera z of ray = 1
            depth[y, x] = (c - n @ center) / (n @ ray)
    return depth


def _naive_bilinear(image, u, v):
    h, w = image.shape
    x0, y0 = int(np.floor(u)), int(np.floor(v))
    fx, fy = u - x0, v - y0
    total = 0.0
    for yy, wy in ((y0, 1 - fy), (y0 + 1, fy)):
        for xx, wx in ((x0, 1 - fx), (x0 + 1, fx)):
            if 0 <= xx < w and 0 <= yy < h:
                total += wx * wy * float(image[yy, xx])
    return total


def _naive_consistency(depth_ref, K_ref, E_ref, depth_src, K_src, E_src):
    """Per-pixel official check: (dist, relative depth error, reprojected depth, sampled source depth)."""
    h, w = depth_ref.shape
    out = np.zeros((4, h, w))
    for y in range(h):
        for x in range(w):
            d = float(depth_ref[y, x])
            X = np.append(np.linalg.inv(K_ref) @ np.array([x, y, 1.0]) * d, 1.0)
            p = K_src @ (E_src @ np.linalg.inv(E_ref) @ X)[:3]
            u, v = p[0] / p[2], p[1] / p[2]
            s = _naive_bilinear(depth_src, np.float32(u), np.float32(v)) if np.isfinite([u, v]).all() else 0.0
            Xs = np.append(np.linalg.inv(K_src) @ np.array([u, v, 1.0]) * s, 1.0)
            Xr = (E_ref @ np.linalg.inv(E_src) @ Xs)[:3]
            q = K_ref @ Xr
            with np.errstate(divide="ignore", invalid="ignore"):
                dist = np.hypot(q[0] / q[2] - x, q[1] / q[2] - y)
                rel = abs(Xr[2] - d) / d
            out[:, y, x] = dist, rel, Xr[2], s
    return out


def test_consistency_mask_matches_naive_loop():
    rng = np.random.default_rng(5)
    height, width = 24, 32
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    E_ref = _look_at([0.1, -0.05, 0.0], [0.0, 0.0, 4.0])
    E_src = _look_at([1.0, 0.1, 0.2], [0.2, 0.0, 4.0])
    normal, offset = np.array([0.3, -0.2, 1.0]), 4.0
    depth_ref = _plane_depth(K, E_ref, normal, offset, height, width)
    depth_src = _plane_depth(K, E_src, normal, offset, height, width)
    depth_ref *= 1 + np.where(rng.random(depth_ref.shape) < 0.3, rng.uniform(-0.05, 0.05, depth_ref.shape), 0)
    depth_src *= 1 + np.where(rng.random(depth_src.shape) < 0.5, rng.uniform(-0.2, 0.2, depth_src.shape), 0)
    depth_ref[:3, :4] = 0  # invalid reference pixels
    depth_src[10:14, 5:9] = 0  # a hole in the source
    depth_ref, depth_src = depth_ref.astype(np.float32), depth_src.astype(np.float32)
    dist, rel, reproj, sampled = _naive_consistency(depth_ref, K, E_ref, depth_src, K, E_src)
    assert 0 < np.mean(sampled == 0) < 0.5  # some reference pixels land outside the source
    clean = _naive_consistency(depth_ref, K, E_ref, np.full_like(depth_src, 5.0), K, E_src)[3]
    assert np.any((clean > 0) & (clean < 5.0 - 1e-3))  # ... and some straddle its border
    removed = {}
    # (1e9, 1e9) keeps every pixel with a finite error, so the reprojected depths of pixels whose
    # bilinear taps fall partly outside the source (read as 0) are compared too.
    for pix_thr, depth_thr in ((1.0, 0.01), (1.0, 1e9), (1e9, 0.01), (0.05, 0.01), (1e9, 1e9)):
        config = F.FusionConfig(pixel_threshold=pix_thr, depth_threshold=depth_thr)
        mask, depth_back = F.consistency_mask(depth_ref, K, E_ref, depth_src, K, E_src, config)
        expected = (dist < pix_thr) & (rel < depth_thr)
        # Pixels within rounding of a threshold (float32 vs float64) are not compared.
        borderline = (np.abs(dist - pix_thr) < 1e-4) | (np.abs(rel - depth_thr) < 1e-6)
        assert borderline.sum() <= 2
        np.testing.assert_array_equal(mask[~borderline], expected[~borderline])
        np.testing.assert_allclose(depth_back[mask], reproj[mask], rtol=1e-5)
        assert np.all(depth_back[~mask] == 0)
        removed[(pix_thr, depth_thr)] = 1 - mask.mean()
    print("\nfraction removed per (pixel, depth) threshold:", removed)
    assert removed[(1e9, 1e9)] == np.mean(depth_ref == 0)  # only the invalid pixels
    # Each test bites on its own, and each removes pixels the other keeps (with a 0.05 px
    # threshold for the pixel test: in this geometry 1 px of error costs ~10 % of depth).
    assert removed[(1.0, 1e9)] > 0.1 and removed[(1e9, 0.01)] > 0.3
    assert removed[(1.0, 0.01)] >= max(removed[(1.0, 1e9)], removed[(1e9, 0.01)])
    assert np.any((dist >= 0.05) & (rel < 0.01)) and np.any((dist < 1.0) & (rel >= 0.01))
    assert 0.05 < 1 - removed[(1.0, 0.01)]


# ---------------------------------------------------------------------------------------------
# Missing views, source counts, object masks
# ---------------------------------------------------------------------------------------------


def test_missing_view_is_skipped_and_reported(scene):
    depths, confidences, images, cams = _inputs(scene)
    del depths[3]
    cloud = F.fuse(depths, confidences, images, cams, scene.pairs, progress=False)
    assert cloud.skipped == [3]
    assert cloud.per_view[3]["status"] == "skipped" and "depth" in cloud.per_view[3]["reason"]
    assert not np.any(cloud.view_ids == 3)
    full_depths = _inputs(scene)[0]
    for v, sources in scene.pairs:
        if v == 3:
            continue
        stats = cloud.per_view[v]
        assert stats["missing_sources"] == [3] and 3 not in stats["sources"]
        # The same as checking only the sources that exist.
        others = [s for s, _ in sources if s != 3]
        final, _, _ = F.filter_view(v, full_depths, confidences, cams, others)
        assert stats["kept"] == final.sum() > 0


def test_num_sources_and_object_mask(scene):
    depths, confidences, images, cams = _inputs(scene)
    few = F.FusionConfig(num_sources=2, min_consistent=1)
    _, _, stats = F.filter_view(0, depths, confidences, cams, scene.pairs[0][1], few)
    assert stats["sources"] == [s for s, _ in scene.pairs[0][1][:2]]
    masks = {v: np.zeros(scene.depths[v].shape, np.uint8) for v in range(7)}
    for m in masks.values():
        m[:, :80] = 255
    config = dataclasses.replace(F.PRESETS["dtu"], use_object_mask=True)
    with pytest.raises(ValueError, match="no masks"):
        F.fuse(depths, confidences, images, cams, scene.pairs, config, progress=False)
    masked = F.fuse(depths, confidences, images, cams, scene.pairs, config, masks=masks, progress=False)
    plain = F.fuse(depths, confidences, images, cams, scene.pairs, progress=False)
    del masks[6]  # a view without a mask is skipped, not fused unmasked
    partial = F.fuse(depths, confidences, images, cams, scene.pairs, config, masks=masks, progress=False)
    assert partial.skipped == [6] and partial.per_view[6]["reason"] == "no object mask"
    np.testing.assert_array_equal(partial.points, masked.points[masked.view_ids != 6])
    for v in range(7):
        pix, _ = g.project(masked.points[masked.view_ids == v].astype(np.float64), scene.K[v], scene.E[v])
        assert pix[:, 0].max() < 79.5  # only the left half of each view
        final, _, _ = F.filter_view(v, depths, confidences, cams, scene.pairs[v][1])
        assert masked.per_view[v]["kept"] == final[:, :80].sum() < plain.per_view[v]["kept"]


# ---------------------------------------------------------------------------------------------
# PLY and voxels
# ---------------------------------------------------------------------------------------------


def test_ply_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    points = (rng.normal(size=(1000, 3)) * 300).astype(np.float32)
    colors = rng.integers(0, 256, (1000, 3)).astype(np.uint8)
    path = tmp_path / "cloud.ply"
    F.write_ply(path, points, colors)
    back_points, back_colors = F.read_ply(path)
    np.testing.assert_array_equal(back_points, points)
    np.testing.assert_array_equal(back_colors, colors)
    # Independent parse: the header is exactly xyz float + rgb uchar, the body packed records.
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode().split("\n")
    assert header[1] == "format binary_little_endian 1.0" and "element vertex 1000" in header
    props = [line for line in header if line.startswith("property")]
    assert props == ["property float x", "property float y", "property float z",
                     "property uchar red", "property uchar green", "property uchar blue"]
    body = np.frombuffer(raw[end:], dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    np.testing.assert_array_equal(body["p"], points)
    np.testing.assert_array_equal(body["c"], colors)
    F.write_ply(tmp_path / "empty.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    empty_points, _ = F.read_ply(tmp_path / "empty.ply")
    assert empty_points.shape == (0, 3)
    with pytest.raises(FileNotFoundError):
        F.read_ply(tmp_path / "absent.ply")
    (tmp_path / "bad.ply").write_bytes(b"not a ply file")
    with pytest.raises(ValueError, match="bad.ply"):
        F.read_ply(tmp_path / "bad.ply")


def test_voxel_keys_and_iou_by_hand():
    a = np.array([[0.1, 0.2, 0.3], [0.9, 0.9, 0.9], [1.5, 0.5, 0.5], [0.5, 1.2, 0.1]])  # cells 000, 000, 100, 010
    b = np.array([[1.1, 0.1, 0.1], [0.2, 1.9, 0.9], [5.5, 5.5, 5.5], [-0.5, 0.5, 0.5]])  # 100, 010, 555, -100
    np.testing.assert_array_equal(F.voxel_keys(b, 1.0), [[1, 0, 0], [0, 1, 0], [5, 5, 5], [-1, 0, 0]])
    assert F.voxel_keys(b, 1.0).dtype == np.int64
    assert F.voxel_iou(a, b, 1.0) == pytest.approx(2 / 5)  # {100, 010} of {000, 100, 010, 555, -100}
    assert F.voxel_iou(a, a[::-1], 1.0) == 1.0
    assert F.voxel_iou(a, a + 10.0, 1.0) == 0.0
    assert F.voxel_iou(a, b, 10.0) == pytest.approx(1 / 2)  # {000} of {000, -100}
    with pytest.raises(ValueError):
        F.voxel_keys(a, 0.0)


def test_presets():
    assert F.PRESETS["dtu"] == F.FusionConfig(1.0, 0.01, 3, 0.8, 10, False)
    assert set(F.PRESETS) >= {"dtu", "tanks", "eth3d", "custom"}
    assert F.TANKS_SCENE_PRESETS["Horse"].photo_threshold == 0.6
    with pytest.raises(ValueError):
        F.FusionConfig(min_consistent=-1)
