"""Dataset layouts (ds_pmnet_jax.data.layouts) and the batch pipeline (ds_pmnet_jax.data.pipeline).

Every tree is built in tmp_path with our own writers; expected values are computed by hand
(projections, crops, index formulas) or read back independently.
"""

import pathlib
import threading
import time

import numpy as np
import pytest

from ds_pmnet_jax.data import io, layouts, pipeline, resizing

# --------------------------------------------------------------------------------------------
# synthetic cameras and trees
# --------------------------------------------------------------------------------------------


def look_at(center, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """World->camera E for a camera at ``center`` looking at ``target`` (x right, y down, z fwd)."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ center
    return E


def ring_cameras(n: int, radius: float = 10.0):
    return [look_at((radius * np.sin(2 * np.pi * i / n), -1.0, -radius * np.cos(2 * np.pi * i / n))) for i in range(n)]


def project(K, E, X):
    x = E[:3, :3] @ X + E[:3, 3]
    uv = K @ x
    return uv[:2] / uv[2]


def plane_depth(K, H, W, n_cam, d):
    """Depth z of the plane n . X_cam = d at every pixel (x, y) of an H x W image with K."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(K).T  # z = 1 rays
    return d / (rays @ n_cam)


def ring_pairs(n: int, k: int | None = None):
    """Each view's sources: the others by ring distance, score decreasing with distance."""
    pairs = []
    for i in range(n):
        others = sorted((j for j in range(n) if j != i), key=lambda j: (min(abs(i - j), n - abs(i - j)), j))
        others = others[: (n - 1 if k is None else k)]
        pairs.append((i, [(j, 100.0 - min(abs(i - j), n - abs(i - j))) for j in others]))
    return pairs


def make_test_scene(root: pathlib.Path, *, n=5, H=52, W=70, depth=True, masks=False, ext=".png",
                    pairs=None, seed=0, depth_range=(5.0, 15.0)):
    """A TestFolderDataset scene; returns (Ks, Es, images, depths)."""
    rng = np.random.default_rng(seed)
    for sub in ("images", "cams", "depth_gt", "masks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    Es = ring_cameras(n)
    Ks, images, depths = [], [], []
    for i in range(n):
        K = np.array([[60.0 + i, 0.0, W / 2 - 0.3], [0.0, 61.0 + i, H / 2 + 0.7], [0.0, 0.0, 1.0]])
        img = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
        io.write_image(root / "images" / f"{i:08d}{ext}", img)
        io.write_cam(root / "cams" / f"{i:08d}_cam.txt", Es[i], K, *depth_range)
        if depth:
            dm = plane_depth(K, H, W, np.array([0.1, -0.05, 1.0]), 10.0).astype(np.float32)
            dm[0, :5] = 0.0  # invalid
            dm[1, :3] = 100.0  # beyond the range: not in the mask
            io.write_pfm(root / "depth_gt" / f"{i:08d}.pfm", dm)
            depths.append(dm)
        if masks:
            m = np.zeros((H, W), np.uint8)
            m[H // 4 : 3 * H // 4, W // 4 : 3 * W // 4] = 255
            io.write_image(root / "masks" / f"{i:08d}.png", m)
        Ks.append(K)
        images.append(img)
    io.write_pair(root / "pair.txt", ring_pairs(n) if pairs is None else pairs)
    return Ks, Es, images, depths


# --------------------------------------------------------------------------------------------
# pure helpers
# --------------------------------------------------------------------------------------------


def test_read_list_file(tmp_path):
    p = tmp_path / "list.txt"
    p.write_text("# training scans\nscan1\n\n  scan4  # comment\r\nscan9\n")
    assert layouts.read_list_file(p) == ["scan1", "scan4", "scan9"]
    p.write_text("scan1\nscan2 scan3\n")
    with pytest.raises(ValueError, match=r"list\.txt, line 2: expected one name"):
        layouts.read_list_file(p)
    p.write_text("scan1\n# x\nscan1\n")
    with pytest.raises(ValueError, match=r"line 3: 'scan1' already listed on line 1"):
        layouts.read_list_file(p)
    p.write_text("# nothing\n\n")
    with pytest.raises(ValueError, match="names no scene"):
        layouts.read_list_file(p)


def test_select_views_order_and_short_lists():
    src = [(7, 9.0), (3, 8.0), (5, 1.0), (1, 0.5)]
    assert layouts.select_views(2, src, 1) == [2]
    assert layouts.select_views(2, src, 3) == [2, 7, 3]
    assert layouts.select_views(2, src, 5) == [2, 7, 3, 5, 1]
    # Too few sources: cycle best first, or raise.
    assert layouts.select_views(2, src[:2], 6) == [2, 7, 3, 7, 3, 7]
    with pytest.raises(ValueError, match="view 2 lists 2 source views, 4 needed"):
        layouts.select_views(2, src[:2], 5, short_sources="raise")
    with pytest.raises(ValueError, match="no source views"):
        layouts.select_views(2, [], 2)


def test_select_views_random_subsets():
    src = [(i, 100.0 - i) for i in range(10, 30)]  # 20 sources, ids 10..29 best first
    a = [layouts.select_views(0, src, 4, seed=1, index=i, top_k=8) for i in range(50)]
    b = [layouts.select_views(0, src, 4, seed=1, index=i, top_k=8) for i in range(50)]
    c = [layouts.select_views(0, src, 4, seed=2, index=i, top_k=8) for i in range(50)]
    assert a == b  # same (seed, index), same views
    assert sum(x != y for x, y in zip(a, c)) > 40  # C(8,3) = 56 subsets: seeds 1 and 2 mostly differ
    assert len({tuple(x) for x in a}) > 25  # the index changes the draw too
    for views in a:
        assert views[0] == 0 and len(set(views[1:])) == 3
        assert all(10 <= v < 18 for v in views[1:])  # within the top 8
        assert views[1:] == sorted(views[1:])  # kept in pair (best-first) order
    # Every one of the 8 candidates is drawn, the 9th never.
    assert {v for x in a for v in x[1:]} == set(range(10, 18))
    # Equal to numpy's draw for the documented seeding.
    pick = np.sort(np.random.default_rng([1, 7]).choice(8, size=3, replace=False))
    assert a[7] == [0] + [10 + int(p) for p in pick]
    # A pool smaller than needed falls back to the (repeating) top list.
    assert layouts.select_views(0, src[:2], 4, seed=3, index=0) == [0, 10, 11, 10]


def test_resize_nearest_indices():
    a = np.arange(8 * 12).reshape(8, 12)
    np.testing.assert_array_equal(resizing.resize_nearest(a, 4, 6), a[::2, ::2])
    np.testing.assert_array_equal(resizing.resize_nearest(a, 4, 6, half_pixel=True), a[1::2, 1::2])
    # Upsampling x4 (MVSNet convention): output x takes input round(x / 4), ties up.
    b = np.arange(3 * 2).reshape(3, 2)
    up = resizing.resize_nearest(b, 12, 8)
    rows = [int(np.floor(y / 4 + 0.5)) for y in range(12)]
    cols = [min(int(np.floor(x / 4 + 0.5)), 1) for x in range(8)]
    np.testing.assert_array_equal(up, b[np.clip(rows, 0, 2)][:, cols])
    assert resizing.resize_nearest(np.zeros((5, 7, 3)), 2, 3).shape == (2, 3, 3)


def _blob(H, W, u, v, sigma=2.5):
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))


def _centroid(img):
    y, x = np.mgrid[0 : img.shape[0], 0 : img.shape[1]].astype(np.float64)
    return np.array([(img * x).sum() / img.sum(), (img * y).sum() / img.sum()])


@pytest.mark.parametrize("H2, W2", [(60, 80), (240, 320)])  # down x2 (INTER_AREA), up x2 (INTER_LINEAR)
def test_resize_views_k_against_opencv(H2, W2):
    H, W = 120, 160
    K = np.array([[100.0, 0.0, 80.3], [0.0, 100.0, 59.6], [0.0, 0.0, 1.0]])
    E = look_at((0.0, 0.0, -5.0))
    X = np.array([0.3, -0.25, 0.4])
    u, v = project(K, E, X)
    img = np.repeat(_blob(H, W, u, v)[:, :, None], 3, axis=2).astype(np.float32)
    s = W2 / W
    for half_pixel in (False, True):
        out, K2, _ = resizing.resize_views(img[None], K[None], None, H2, W2, half_pixel=half_pixel)
        assert out.shape == (1, H2, W2, 3)
        u2, v2 = project(K2[0], E, X)
        if half_pixel:  # exact for OpenCV's resampling: the blob centroid
            np.testing.assert_allclose(_centroid(out[0, :, :, 0]), [u2, v2], atol=0.02)
        else:  # MVSNet: the point keeps its normalised place u / W
            np.testing.assert_allclose([u2 / W2, v2 / H2], [u / W, v / H], rtol=0, atol=1e-12)
            np.testing.assert_allclose(_centroid(out[0, :, :, 0]) - [u2, v2], [0.5 * (s - 1)] * 2, atol=0.02)


def test_scale_intrinsics_is_the_geometry_scaling_plus_the_half_pixel_shift():
    """``resizing.scale_intrinsics`` is ``geometry.scale_intrinsics`` in K's float dtype (bit for
    bit), plus ``0.5 (s - 1)`` on the principal point with ``half_pixel``, which is COLMAP's
    corner-origin scaling (``colmap.resize_intrinsics``) to rounding; the input is left as it is."""
    from ds_pmnet_jax import geometry
    from ds_pmnet_jax.data import colmap

    K = np.array([[500.3, 0.7, 319.9], [0.0, 498.1, 241.3], [0.0, 0.0, 1.0]])
    for dtype in (np.float32, np.float64):
        k = K.astype(dtype)
        plain = resizing.scale_intrinsics(k, 536 / 640, 360 / 480)
        assert plain.dtype == dtype
        np.testing.assert_array_equal(plain, geometry.scale_intrinsics(k, 536 / 640, 360 / 480, xnp=np))
        shifted = resizing.scale_intrinsics(k, 536 / 640, 360 / 480, half_pixel=True)
        np.testing.assert_array_equal(shifted[:, :2], plain[:, :2])
        np.testing.assert_allclose(shifted[:2, 2] - plain[:2, 2], [0.5 * (536 / 640 - 1), 0.5 * (360 / 480 - 1)],
                                   rtol=0, atol=1e-4)  # float32 cx ~ 268 has ulps of 3e-5
        np.testing.assert_array_equal(k, K.astype(dtype))
    np.testing.assert_allclose(resizing.scale_intrinsics(K, 536 / 640, 360 / 480, half_pixel=True),
                               colmap.resize_intrinsics(K, (640, 480), (536, 360)), rtol=0, atol=1e-12)
    assert resizing.scale_intrinsics([[2, 0, 1], [0, 2, 1], [0, 0, 1]], 0.5, 0.5).dtype == np.float32


def test_crop_helpers():
    rng = np.random.default_rng(0)
    images = rng.random((2, 53, 70, 3)).astype(np.float32)
    K = np.tile(np.array([[50.0, 0.0, 35.0], [0.0, 50.0, 26.0], [0.0, 0.0, 1.0]]), (2, 1, 1))
    depth = rng.random((53, 70))
    im2, K2, d2 = resizing.crop_to_multiple(images, K, depth, 8)
    top, left = (53 - 48) // 2, (70 - 64) // 2  # 2, 3
    np.testing.assert_array_equal(im2, images[:, top : top + 48, left : left + 64])
    np.testing.assert_array_equal(d2, depth[top : top + 48, left : left + 64])
    np.testing.assert_array_equal(K2[:, 0, 2], K[:, 0, 2] - left)
    np.testing.assert_array_equal(K2[:, 1, 2], K[:, 1, 2] - top)
    assert np.all(K[:, 0, 2] == 35.0)  # input untouched
    E = look_at((1.0, 0.5, -6.0))
    X = np.array([0.2, 0.1, 0.3])
    np.testing.assert_allclose(project(K2[0], E, X), project(K[0], E, X) - [left, top], atol=1e-12)
    with pytest.raises(ValueError, match="cannot be cropped to a multiple of 8"):
        resizing.crop_to_multiple(images[:, :7], K, None)
    with pytest.raises(ValueError, match="outside"):
        resizing.crop_views(images, K, None, 10, 0, 48, 64)


# --------------------------------------------------------------------------------------------
# TestFolderDataset
# --------------------------------------------------------------------------------------------


def test_test_folder_sample(tmp_path):
    Ks, Es, images, depths = make_test_scene(tmp_path / "s1", H=48, W=64, masks=True)
    ds = layouts.TestFolderDataset(tmp_path / "s1", num_views=3)
    assert len(ds) == 5 and ds.items() == [("s1", i) for i in range(5)]
    s = ds[2]
    assert s["scene"] == "s1" and s["ref_id"] == 2
    np.testing.assert_array_equal(s["view_ids"], [2, 1, 3])  # ring distance 1, ties by id
    assert s["images"].shape == (3, 48, 64, 3) and s["images"].dtype == np.float32
    for v, vid in enumerate([2, 1, 3]):
        np.testing.assert_array_equal(s["images"][v], images[vid].astype(np.float32) / 255.0)
        np.testing.assert_array_equal(s["K"][v], Ks[vid].astype(np.float32))
        np.testing.assert_array_equal(s["E"][v], Es[vid].astype(np.float32))
    np.testing.assert_array_equal(s["depth_range"], np.float32([5.0, 15.0]))
    np.testing.assert_array_equal(s["depth_gt"], depths[2])
    expect_mask = (depths[2] >= 5.0) & (depths[2] <= 15.0)
    np.testing.assert_array_equal(s["mask"], expect_mask)
    assert not s["mask"][0, :5].any() and not s["mask"][1, :3].any() and s["mask"].sum() == 48 * 64 - 8
    assert s["object_mask"].sum() == 24 * 32 and s["object_mask"][12:36, 16:48].all()
    assert s["K"].dtype == s["E"].dtype == np.float32 and s["view_ids"].dtype == np.int32


def test_test_folder_crop_and_resize(tmp_path):
    Ks, Es, images, depths = make_test_scene(tmp_path / "sc", H=53, W=70, ext=".jpg")
    X = np.array([0.4, -0.3, 0.2])
    # Native size, centre-cropped to 48 x 64 (offset 2 rows, 3 columns).
    s = layouts.TestFolderDataset(tmp_path / "sc", num_views=2)[0]
    assert s["images"].shape == (2, 48, 64, 3)
    jpg = io.read_image(tmp_path / "sc" / "images" / "00000000.jpg")
    np.testing.assert_array_equal(s["images"][0], jpg[2:50, 3:67].astype(np.float32) / 255)
    np.testing.assert_array_equal(s["depth_gt"], depths[0][2:50, 3:67])
    np.testing.assert_allclose(project(s["K"][0].astype(float), Es[0], X), project(Ks[0], Es[0], X) - [3, 2], atol=1e-4)
    # Resized to 32 x 40: u / W is kept, depth sampled at the nearest pixel round(x / s).
    s = layouts.TestFolderDataset(tmp_path / "sc", num_views=2, height=32, width=40)[1]
    assert s["images"].shape == (2, 32, 40, 3) and s["depth_gt"].shape == (32, 40)
    for v, vid in enumerate(s["view_ids"]):
        u2 = project(s["K"][v].astype(float), Es[vid], X)
        np.testing.assert_allclose(u2 / [40, 32], project(Ks[vid], Es[vid], X) / [70, 53], atol=1e-6)
    rows = np.clip(np.floor(np.arange(32) * 53 / 32 + 0.5), 0, 52).astype(int)
    cols = np.clip(np.floor(np.arange(40) * 70 / 40 + 0.5), 0, 69).astype(int)
    np.testing.assert_array_equal(s["depth_gt"], depths[1][rows][:, cols])
    with pytest.raises(ValueError, match="not a positive multiple of 8"):
        layouts.TestFolderDataset(tmp_path / "sc", num_views=2, height=30, width=40)
    with pytest.raises(ValueError, match="both height and width"):
        layouts.TestFolderDataset(tmp_path / "sc", num_views=2, height=32)


def test_test_folder_scenes_and_errors(tmp_path):
    for name, n in (("a", 4), ("b", 3), ("c", 3)):
        make_test_scene(tmp_path / "root" / name, n=n, H=16, W=16, depth=(name != "b"))
    (tmp_path / "root" / "not_a_scene").mkdir()
    ds = layouts.TestFolderDataset(tmp_path / "root", num_views=2)
    assert [n for n, _ in ds.items()] == ["a"] * 4 + ["b"] * 3 + ["c"] * 3
    listfile = tmp_path / "scenes.txt"
    listfile.write_text("# eval\nc\n\na\n")
    ds = layouts.TestFolderDataset(tmp_path / "root", num_views=2, scenes=listfile)
    assert ds.items() == [("c", i) for i in range(3)] + [("a", i) for i in range(4)]
    ds = layouts.TestFolderDataset([tmp_path / "root" / "b"], num_views=3)
    s = ds[0]
    assert not s["mask"].any() and not s["depth_gt"].any()  # no GT: zeros, all False
    with pytest.raises(ValueError, match="scene 'zz'"):
        layouts.TestFolderDataset(tmp_path / "root", num_views=2, scenes=["a", "zz"])
    with pytest.raises(ValueError, match=r"b/depth_gt/00000000\.pfm: GT depth missing"):
        layouts.TestFolderDataset(tmp_path / "root", num_views=2, require_gt=True)
    with pytest.raises(ValueError, match="no scene folder"):
        layouts.TestFolderDataset(tmp_path / "root" / "not_a_scene", num_views=2)
    # A 4-view scene asked for 6 views: repeats (default) or raises.
    s = layouts.TestFolderDataset(tmp_path / "root" / "a", num_views=6)[0]
    np.testing.assert_array_equal(s["view_ids"], [0, 1, 3, 2, 1, 3])
    ds = layouts.TestFolderDataset(tmp_path / "root" / "a", num_views=6, short_sources="raise")
    with pytest.raises(ValueError, match="view 0 lists 3 source views, 5 needed"):
        ds[0]
    # Other sub-folder names (PatchmatchNet's cams_1).
    (tmp_path / "root" / "c" / "cams").rename(tmp_path / "root" / "c" / "cams_1")
    with pytest.raises(ValueError, match=r"c/cams/00000000_cam\.txt: camera file missing"):
        layouts.TestFolderDataset(tmp_path / "root" / "c", num_views=2)[0]
    s = layouts.TestFolderDataset(tmp_path / "root" / "c", num_views=2, cams_dir="cams_1")[0]
    np.testing.assert_array_equal(s["view_ids"], [0, 1])
    (tmp_path / "root" / "c" / "cams_1").rename(tmp_path / "root" / "c" / "cams")
    # Broken files surface as ValueError naming the file.
    (tmp_path / "root" / "c" / "cams" / "00000001_cam.txt").write_text("extrinsic\n1 0 0\n")
    ds = layouts.TestFolderDataset(tmp_path / "root" / "c", num_views=2)
    with pytest.raises(ValueError, match=r"00000001_cam\.txt, line 2"):
        ds[0]
    (tmp_path / "root" / "c" / "images" / "00000002.png").unlink()
    with pytest.raises(layouts.ViewError, match=r"00000002\.jpg: image missing"):
        ds[2]
    with pytest.raises(IndexError):
        ds[3]


def test_test_folder_views_without_sources_are_skipped(tmp_path):
    pairs = [(0, [(1, 3.0)]), (1, [(0, 3.0)]), (2, [])]
    make_test_scene(tmp_path / "s", n=3, H=16, W=16, pairs=pairs)
    ds = layouts.TestFolderDataset(tmp_path / "s", num_views=2)
    assert ds.items() == [("s", 0), ("s", 1)] and ds.skipped == [("s", 2)]
    assert len(layouts.TestFolderDataset(tmp_path / "s", num_views=1)) == 3


def test_test_folder_random_subset(tmp_path):
    make_test_scene(tmp_path / "s", n=8, H=16, W=16)
    kw = dict(num_views=3, random_subset_top_k=5)
    a = layouts.TestFolderDataset(tmp_path / "s", random_subset_seed=0, **kw)
    b = layouts.TestFolderDataset(tmp_path / "s", random_subset_seed=0, **kw)
    c = layouts.TestFolderDataset(tmp_path / "s", random_subset_seed=1, **kw)
    va, vb, vc = ([d.view_ids(i) for i in range(8)] for d in (a, b, c))
    assert va == vb and va != vc
    np.testing.assert_array_equal(a[3]["view_ids"], va[3])
    pairs = ring_pairs(8)
    for i, views in enumerate(va):
        assert set(views[1:]) <= {s for s, _ in pairs[i][1][:5]}


# --------------------------------------------------------------------------------------------
# DTU training layout
# --------------------------------------------------------------------------------------------

K160 = np.array([[361.54125, 0.0, 82.900625], [0.0, 360.3975, 66.383875], [0.0, 0.0, 1.0]])
PLANE_N, PLANE_D = np.array([0.05, -0.1, 1.0]), 650.0  # camera-frame plane n . X = d (mm)


def make_dtu_train(root: pathlib.Path, scans=("scan1", "scan4"), n=3, raw_scans=("scan1",)):
    (root / "Cameras" / "train").mkdir(parents=True)
    io.write_pair(root / "Cameras" / "pair.txt", ring_pairs(n))
    Es = ring_cameras(n, radius=650.0)
    for v in range(n):  # MVSNet's line: DEPTH_MIN DEPTH_INTERVAL
        io.write_cam(root / "Cameras" / "train" / f"{v:08d}_cam.txt", Es[v], K160, 425.0, 902.5,
                     depth_interval=2.5)
    # K for 1600 x 1200 under the same convention: K640 = 4 K160; K1600 = 2 (K640 + crop offset).
    K640 = K160.copy()
    K640[:2] *= 4
    K1600 = K640.copy()
    K1600[0, 2] += 80
    K1600[1, 2] += 44
    K1600[:2] *= 2
    for scan in scans:
        (root / "Rectified" / f"{scan}_train").mkdir(parents=True)
        for v in range(n):
            for light in range(7):
                img = np.full((512, 640, 3), 30 * light + v, np.uint8)
                img[0, 0] = (v, light, 7)
                io.write_image(root / "Rectified" / f"{scan}_train" / f"rect_{v + 1:03d}_{light}_r5000.png", img)
        if scan in raw_scans:
            d = root / "Depths_raw" / scan
            d.mkdir(parents=True)
            for v in range(n):
                io.write_pfm(d / f"depth_map_{v:04d}.pfm", plane_depth(K1600, 1200, 1600, PLANE_N, PLANE_D))
                m = np.zeros((1200, 1600), np.uint8)
                m[300:900, 400:1200] = 200
                io.write_image(d / f"depth_visual_{v:04d}.png", m)
        else:
            d = root / "Depths" / f"{scan}_train"
            d.mkdir(parents=True)
            for v in range(n):
                io.write_pfm(d / f"depth_map_{v:04d}.pfm", np.arange(128 * 160, dtype=np.float32).reshape(128, 160))
    return K640, Es


def test_dtu_train_layout(tmp_path):
    K640, Es = make_dtu_train(tmp_path)
    ds = layouts.DTUTrainDataset(tmp_path, scan_list=["scan1", "scan4"], num_views=3, depth_line="min_interval")
    assert len(ds) == 6 and ds.items() == [("scan1", 0), ("scan1", 1), ("scan1", 2),
                                             ("scan4", 0), ("scan4", 1), ("scan4", 2)]
    s = ds[1]
    np.testing.assert_array_equal(s["view_ids"], [1, 0, 2])
    assert s["images"].shape == (3, 512, 640, 3)
    # Default light 3; image of view v holds 30 * light + v.
    for v, vid in enumerate([1, 0, 2]):
        assert s["images"][v, 5, 5, 0] == np.float32((90 + vid) / 255)
        assert tuple(np.round(s["images"][v, 0, 0] * 255)) == (vid, 3, 7)
    np.testing.assert_allclose(s["K"][0], K640, rtol=1e-7)  # K[:2] * 4 of the file's 160 x 128 K
    np.testing.assert_array_equal(s["depth_range"], np.float32([425.0, 902.5]))  # 425 + 2.5 * 191
    # Depths_raw: back-projecting with the returned K lands on the plane used to render 1600 x 1200.
    y, x = np.mgrid[0:512, 0:640]
    rays = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(s["K"][0].astype(float)).T
    pts = rays * s["depth_gt"][..., None]
    np.testing.assert_allclose(pts @ PLANE_N, PLANE_D, rtol=1e-5)
    assert s["mask"].all()  # the plane lies within 425..902.5 everywhere
    # depth_visual > 10 at 1600 x 1200 rows 300:900, cols 400:1200 -> halved, minus (44, 80).
    expect = np.zeros((512, 640), bool)
    expect[150 - 44 : 450 - 44, 200 - 80 : 600 - 80] = True
    np.testing.assert_array_equal(s["object_mask"], expect)
    # Low-res Depths (160 x 128) upsampled x4 by nearest: pixel x takes round(x / 4).
    s4 = ds[3]
    low = np.arange(128 * 160, dtype=np.float32).reshape(128, 160)
    rows = np.clip(np.floor(np.arange(512) / 4 + 0.5), 0, 127).astype(int)
    cols = np.clip(np.floor(np.arange(640) / 4 + 0.5), 0, 159).astype(int)
    np.testing.assert_array_equal(s4["depth_gt"], low[rows][:, cols])
    assert s4["object_mask"].all()


def test_dtu_train_depth_line_convention(tmp_path):
    # MVSNet's "425 2.5" cams: "auto" will not guess an interval (issue #14); the error names the
    # cam file, its line and both readings, and depth_line="min_interval" reads 425..902.5.
    make_dtu_train(tmp_path, scans=("scan1",))
    cam = tmp_path / "Cameras" / "train" / "00000001_cam.txt"
    with pytest.raises(ValueError) as info:
        layouts.DTUTrainDataset(tmp_path, scan_list=["scan1"], num_views=2)[1]
    msg = str(info.value)
    assert msg.startswith(f"{cam}, line 12: ambiguous depth line '425.0 2.5'"), msg
    assert "the range is 425.0 to 902.5" in msg and "DEPTH_MAX 2.5 <= DEPTH_MIN 425.0" in msg, msg
    s = layouts.DTUTrainDataset(tmp_path, scan_list=["scan1"], num_views=2, depth_line="min_interval")[1]
    np.testing.assert_array_equal(s["depth_range"], np.float32([425.0, 902.5]))
    with pytest.raises(ValueError, match=r"depth_line must be one of \('auto', 'min_max', 'min_interval'\)"):
        layouts.DTUTrainDataset(tmp_path, scan_list=["scan1"], num_views=2, depth_line="min-interval")


def test_train_build_datasets_passes_data_depth_line(tmp_path):
    # configs/dtu.py reads MVSNet's "425 2.5" cams as MIN INTERVAL (auto would refuse them), and
    # build_datasets hands data.depth_line to both the training and the validation set.
    from ds_pmnet_jax import config as config_lib
    from ds_pmnet_jax import train
    from ds_pmnet_jax.experiment import DataConfig

    make_dtu_train(tmp_path, scans=("scan1",))
    (tmp_path / "train.txt").write_text("scan1\n")
    overrides = [f"data.root={tmp_path}", f"data.train_list={tmp_path / 'train.txt'}",
                 f"data.val_list={tmp_path / 'train.txt'}"]
    cfg = config_lib.load_config(pathlib.Path(__file__).resolve().parents[1] / "configs" / "dtu.py", overrides)
    assert cfg.data.depth_line == "min_interval"
    train_ds, val_ds = train.build_datasets(cfg, tmp_path / "work")
    assert train_ds.depth_line == val_ds.depth_line == "min_interval"
    np.testing.assert_array_equal(val_ds[0]["depth_range"], np.float32([425.0, 902.5]))  # 425 + 2.5 * 191
    auto = config_lib.apply_override(cfg, "data.depth_line=auto")
    with pytest.raises(ValueError, match=r"00000000_cam\.txt, line 12: ambiguous depth line"):
        train.build_datasets(auto, tmp_path / "work")[1][0]
    with pytest.raises(ValueError, match="DataConfig.depth_line must be one of"):
        DataConfig(depth_line="interval")


def test_test_folder_and_blendedmvs_take_the_depth_line_convention(tmp_path):
    # A test-layout scene whose cams say DEPTH_MIN DEPTH_INTERVAL (5 + 0.5 * 19 = 14.5 with 20 planes).
    Ks, Es, _, _ = make_test_scene(tmp_path / "s", n=3, H=24, W=32, depth=False)
    for i in range(3):
        io.write_cam(tmp_path / "s" / "cams" / f"{i:08d}_cam.txt", Es[i], Ks[i], 5.0, 14.5, depth_interval=0.5)
    with pytest.raises(ValueError, match=r"00000000_cam\.txt, line 12: ambiguous depth line '5\.0 0\.5'"):
        layouts.TestFolderDataset(tmp_path / "s", num_views=2)[0]
    ds = layouts.TestFolderDataset(tmp_path / "s", num_views=2, num_depth=20, depth_line="min_interval")
    np.testing.assert_array_equal(ds[0]["depth_range"], np.float32([5.0, 14.5]))
    with pytest.raises(ValueError, match="depth_line must be one of"):
        layouts.TestFolderDataset(tmp_path / "s", num_views=2, depth_line="interval")
    with pytest.raises(ValueError, match="depth_line must be one of"):
        layouts.BlendedMVSDataset(tmp_path, scene_list=["s"], num_views=2, depth_line="max_min")


def test_dtu_train_lights_lists_and_errors(tmp_path):
    make_dtu_train(tmp_path)
    ds = layouts.DTUTrainDataset(tmp_path, scan_list=["scan1"], num_views=2, light_idx="all",
                                 depth_line="min_interval")
    assert len(ds) == 21 and ds.items()[:8] == [("scan1", 0)] * 7 + [("scan1", 1)]
    lights = [int(round(ds[i]["images"][0, 0, 0, 1] * 255)) for i in range(7)]
    assert lights == list(range(7))
    # num_depth moves the implied max of the MIN INTERVAL cams.
    ds = layouts.DTUTrainDataset(tmp_path, scan_list=["scan1"], num_views=2, num_depth=128, height=256, width=320,
                                 depth_line="min_interval")
    s = ds[0]
    np.testing.assert_array_equal(s["depth_range"], np.float32([425.0, 425.0 + 2.5 * 127]))
    assert s["images"].shape == (2, 256, 320, 3)
    K640 = K160 * np.array([[4.0], [4.0], [1.0]])
    np.testing.assert_allclose(s["K"][0], K640 * np.array([[0.5], [0.5], [1.0]]), rtol=1e-6)
    lst = tmp_path / "train.txt"
    lst.write_text("scan4\n# scan9\n")
    assert layouts.DTUTrainDataset(tmp_path, scan_list=lst, num_views=2).items()[0] == ("scan4", 0)
    with pytest.raises(ValueError, match="scan 'scan9'"):
        layouts.DTUTrainDataset(tmp_path, scan_list=["scan1", "scan9"], num_views=2)
    with pytest.raises(ValueError, match="light_idx"):
        layouts.DTUTrainDataset(tmp_path, scan_list=["scan1"], num_views=2, light_idx=7)
    with pytest.raises(ValueError, match="no GT depth folder"):
        layouts.DTUTrainDataset(tmp_path, scan_list=["scan4"], num_views=2, depth_source="raw")


# --------------------------------------------------------------------------------------------
# BlendedMVS layout
# --------------------------------------------------------------------------------------------


def test_blendedmvs_layout(tmp_path):
    scene = tmp_path / "5a3ca9cb270f0e3f14d0eddb"
    (scene / "blended_images").mkdir(parents=True)
    (scene / "cams").mkdir()
    (scene / "rendered_depth_maps").mkdir()
    Es = ring_cameras(4)
    K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])
    for v in range(4):
        io.write_image(scene / "blended_images" / f"{v:08d}.jpg", np.full((48, 64, 3), 100, np.uint8))
        io.write_image(scene / "blended_images" / f"{v:08d}_masked.jpg", np.full((48, 64, 3), 20, np.uint8))
        interval = (12.0 - 4.0) / 127 / 1.06  # colmap2mvsnet with interval_scale 1.06
        (scene / "cams" / f"{v:08d}_cam.txt").write_text(
            "extrinsic\n" + "\n".join(" ".join(f"{x:.10f}" for x in r) for r in Es[v])
            + "\n\nintrinsic\n" + "\n".join(" ".join(str(x) for x in r) for r in K)
            + f"\n\n4.0 {interval} 128 {12.0 + v}\n")
        io.write_pfm(scene / "rendered_depth_maps" / f"{v:08d}.pfm", np.full((48, 64), 5.0 + v, np.float32))
    io.write_pair(scene / "cams" / "pair.txt", ring_pairs(4))
    ds = layouts.BlendedMVSDataset(tmp_path, scene_list=[scene.name], num_views=3)
    s = ds[1]
    assert s["scene"] == scene.name and s["images"].shape == (3, 48, 64, 3)
    np.testing.assert_array_equal(s["view_ids"], [1, 0, 2])
    np.testing.assert_array_equal(s["depth_range"], np.float32([4.0, 13.0]))  # DEPTH_MAX of view 1 wins
    assert np.all(s["depth_gt"] == 6.0) and s["mask"].all()
    assert abs(float(s["images"].mean()) - 100 / 255) < 2 / 255
    masked = layouts.BlendedMVSDataset(tmp_path, scene_list=[scene.name], num_views=3, use_masked=True)[1]
    assert abs(float(masked["images"].mean()) - 20 / 255) < 2 / 255
    with pytest.raises(ValueError, match="scene 'nope'"):
        layouts.BlendedMVSDataset(tmp_path, scene_list=["nope"], num_views=3)


# --------------------------------------------------------------------------------------------
# pipeline
# --------------------------------------------------------------------------------------------


class ToyDataset:
    def __init__(self, n, fail_at=None, delay=0.0):
        self.n, self.fail_at, self.delay = n, fail_at, delay

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if i == self.fail_at:
            raise ValueError(f"broken sample {i}")
        if self.delay:
            time.sleep(self.delay)
        return {"x": np.full((2, 3), i, np.float32), "id": np.int32(i), "name": f"s{i}"}


def _ids(batches):
    return [b["name"] for b in batches]


def test_batches_shapes_and_epochs():
    with pipeline.batch_iterator(ToyDataset(10), batch_size=3, seed=5, num_epochs=2) as it:
        batches = list(it)
    assert len(batches) == 6  # 3 per epoch, drop_last
    b = batches[0]
    assert b["x"].shape == (3, 2, 3) and b["id"].shape == (3,) and isinstance(b["name"], list)
    np.testing.assert_array_equal(b["x"][:, 0, 0], b["id"])
    for e in range(2):
        seen = [int(i) for bb in batches[3 * e : 3 * e + 3] for i in bb["id"]]
        perm = np.random.default_rng([5, e]).permutation(10)
        assert seen == [int(i) for i in perm[:9]]  # the documented epoch permutation
    assert _ids(batches[:3]) != _ids(batches[3:])  # epochs reshuffle
    with pipeline.batch_iterator(ToyDataset(10), batch_size=3, seed=5, shuffle=False, drop_last=False,
                                 num_epochs=1) as it:
        plain = list(it)
    assert [list(b["id"]) for b in plain] == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9]]


def test_processes_load_their_rows_of_each_global_batch_and_pad_fills_the_last_one():
    # 7 samples, global batch 4 over 2 processes: one batch per epoch (3 samples dropped), rows
    # 0-1 on process 0 and 2-3 on process 1, whatever the worker count.
    parts = []
    for p, workers in ((0, 1), (1, 3)):
        with pipeline.batch_iterator(ToyDataset(7), batch_size=4, seed=3, num_epochs=5, num_workers=workers,
                                     process_index=p, process_count=2,
                                     transform=lambda s: dict(s, x=s["x"] * 2)) as it:
            parts.append(list(it))
    assert [len(b) for b in parts] == [5, 5]
    for k in range(5):
        order = np.random.default_rng([3, k]).permutation(7)  # epoch k's order (epoch_permutation)
        np.testing.assert_array_equal(parts[0][k]["id"], order[:2])
        np.testing.assert_array_equal(parts[1][k]["id"], order[2:4])
        np.testing.assert_array_equal(parts[1][k]["x"][:, 0, 0], 2 * order[2:4])  # transformed in the workers
        assert parts[0][k]["weight"].dtype == np.float32 and list(parts[0][k]["weight"]) == [1, 1]
    # pad: ceil(7 / 4) batches, the last filled by repeating its final sample with weight 0
    with pipeline.batch_iterator(ToyDataset(7), batch_size=4, seed=0, shuffle=False, drop_last=False, pad=True,
                                 num_epochs=1) as it:
        padded = list(it)
    assert [list(b["id"]) for b in padded] == [[0, 1, 2, 3], [4, 5, 6, 6]]
    assert [list(b["weight"]) for b in padded] == [[1, 1, 1, 1], [1, 1, 1, 0]]
    with pytest.raises(ValueError, match="global batch size 3 must be a multiple of the process count 2"):
        pipeline.batch_iterator(ToyDataset(7), batch_size=3, seed=0, process_index=0, process_count=2)
    with pytest.raises(ValueError, match="pad fills the incomplete last batch: it needs drop_last=False"):
        pipeline.batch_iterator(ToyDataset(7), batch_size=3, seed=0, pad=True)


def test_batches_determinism_and_seeds():
    def take(seed, n=8, workers=1):
        with pipeline.batch_iterator(ToyDataset(17), batch_size=4, seed=seed, num_workers=workers) as it:
            return [list(next(it)["name"]) for _ in range(n)]

    assert take(1) == take(1) == take(1, workers=3)
    assert take(1) != take(2)


@pytest.mark.parametrize("start", [0, 1, 3, 4, 7, 11])
def test_resume_matches_uninterrupted(start):
    full = [list(b["name"]) for b in pipeline.batch_iterator(ToyDataset(13), batch_size=3, seed=9, num_epochs=3)]
    assert len(full) == 12  # 4 per epoch
    with pipeline.batch_iterator(ToyDataset(13), batch_size=3, seed=9, num_epochs=3, start_step=start) as it:
        assert it.step == start
        resumed = [list(b["name"]) for b in it]
        assert it.step == 12
    assert resumed == full[start:]


def test_num_steps_loads_only_the_batches_asked_for():
    """Validation pictures take one batch: with ``num_steps=1`` no other sample is ever loaded."""
    full = [list(b["name"]) for b in pipeline.batch_iterator(ToyDataset(13), batch_size=3, seed=9, num_epochs=3)]

    class Counting(ToyDataset):
        loaded: list = []

        def __getitem__(self, i):
            self.loaded.append(int(i))
            return super().__getitem__(i)

    for start, steps in ((0, 1), (3, 2), (10, 5)):  # the last stops at the end of epoch 2 (step 12)
        ds = Counting(13)
        ds.loaded = []
        with pipeline.batch_iterator(ds, batch_size=3, seed=9, num_epochs=3, start_step=start, num_steps=steps,
                                     prefetch=4) as it:
            got = [list(b["name"]) for b in it]
        want = full[start:start + steps]
        assert got == want and sorted(ds.loaded) == sorted(int(n[1:]) for b in want for n in b)
    with pytest.raises(ValueError, match="num_steps must be >= 1"):
        pipeline.batch_iterator(ToyDataset(13), batch_size=3, seed=9, num_steps=0)


def test_worker_exception_reaches_consumer():
    ds = ToyDataset(12, fail_at=7)
    with pipeline.batch_iterator(ds, batch_size=2, seed=0, shuffle=False, num_workers=2) as it:
        got = [next(it)["name"] for _ in range(3)]  # samples 0..5
        assert got == [["s0", "s1"], ["s2", "s3"], ["s4", "s5"]]
        with pytest.raises(ValueError, match="broken sample 7"):
            next(it)
        with pytest.raises(StopIteration):
            next(it)


def test_close_stops_the_thread():
    before = threading.active_count()
    it = pipeline.batch_iterator(ToyDataset(1000, delay=0.001), batch_size=2, seed=0, prefetch=2)
    next(it)
    time.sleep(0.05)  # the producer fills the queue and blocks
    it.close()
    assert threading.active_count() == before
    with pytest.raises(StopIteration):
        next(it)
    # Dropping an iterator without close() also ends its thread.
    it = pipeline.batch_iterator(ToyDataset(1000), batch_size=2, seed=0)
    next(it)
    del it
    for _ in range(100):
        if threading.active_count() == before:
            break
        time.sleep(0.01)
    assert threading.active_count() == before


def test_pipeline_errors_and_real_samples(tmp_path):
    with pytest.raises(ValueError, match="no batch of 8"):
        pipeline.batch_iterator(ToyDataset(5), batch_size=8, seed=0)
    with pytest.raises(ValueError, match="shapes differ"):
        pipeline.collate([{"a": np.zeros(2)}, {"a": np.zeros(3)}])
    make_test_scene(tmp_path / "s", n=4, H=16, W=24)
    ds = layouts.TestFolderDataset(tmp_path / "s", num_views=3)
    with pipeline.batch_iterator(ds, batch_size=2, seed=0, num_epochs=1) as it:
        batches = list(it)
    assert len(batches) == 2
    b = batches[0]
    assert b["images"].shape == (2, 3, 16, 24, 3) and b["K"].shape == (2, 3, 3, 3) and b["E"].shape == (2, 3, 4, 4)
    assert b["depth_range"].shape == (2, 2) and b["depth_gt"].shape == (2, 16, 24) and b["mask"].dtype == bool
    assert b["scene"] == ["s", "s"] and len(b["ref_id"]) == 2
    assert sorted(r for bb in batches for r in bb["ref_id"]) == [0, 1, 2, 3]
    for j, ref in enumerate(b["ref_id"]):
        np.testing.assert_array_equal(b["images"][j], ds[ref]["images"])


def test_test_folder_views_of_different_sizes(tmp_path):
    Ks, Es, _, _ = make_test_scene(tmp_path / "s", n=3, H=24, W=32, depth=False)
    # View 1 stored at twice the size, with its K doubled (MVSNet convention).
    K1 = Ks[1].copy()
    K1[:2] *= 2
    io.write_image(tmp_path / "s" / "images" / "00000001.png", np.zeros((48, 64, 3), np.uint8))
    io.write_cam(tmp_path / "s" / "cams" / "00000001_cam.txt", Es[1], K1, 5.0, 15.0)
    with pytest.raises(ValueError, match="views of different sizes need height and width"):
        layouts.TestFolderDataset(tmp_path / "s", num_views=2)[0]
    s = layouts.TestFolderDataset(tmp_path / "s", num_views=2, height=16, width=24)[0]
    np.testing.assert_array_equal(s["view_ids"], [0, 1])
    X = np.array([0.3, 0.2, -0.1])
    for v, (K, scale) in enumerate([(Ks[0], (24 / 32, 16 / 24)), (K1, (24 / 64, 16 / 48))]):
        np.testing.assert_allclose(project(s["K"][v].astype(float), Es[v], X),
                                   project(K, Es[v], X) * np.array(scale), atol=1e-4)
