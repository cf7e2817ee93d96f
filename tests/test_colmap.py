"""COLMAP sparse models (ds_pmnet_jax.data.colmap_model) and their import (ds_pmnet_jax.data.colmap).

The scenes are synthetic with known cameras: points are projected with COLMAP's own convention
(pixel corner at the origin, so the upper-left pixel centre is (0.5, 0.5)) and kept where they
fall inside the image and in front, which gives the tracks and the keypoints. References are
independent of the module: rotations <-> quaternions via scipy, depths and triangulation angles
recomputed here, binary files packed by hand with ``struct`` from the published layout.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import pathlib
import struct
import subprocess
import sys

import numpy as np
import pytest
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from ds_pmnet_jax.data import colmap, colmap_model, io

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

CAM_PINHOLE = colmap_model.ColmapCamera(1, "PINHOLE", 64, 48, np.array([60.5, 58.25, 31.7, 24.3]))
CAM_SIMPLE = colmap_model.ColmapCamera(2, "SIMPLE_PINHOLE", 80, 60, np.array([70.0, 40.2, 29.9]))
# COLMAP ids deliberately out of name order; one name in a sub-folder.
IMAGE_IDS = [17, 4, 9, 30, 2, 11, 25, 8]
NAMES = ["sub/m.png", "b.png", "k.png", "a.png", "z.png", "c.png", "q.png", "f.png"]
CLOUD_B = np.array([0.0, 0.0, 100.0])


@dataclasses.dataclass
class Scene:
    model: colmap_model.ColmapModel
    rot: dict  # image id -> R [3, 3] (world->camera)
    trans: dict  # image id -> t [3]
    xyz: np.ndarray  # [P, 3]
    visible: dict  # image id -> bool [P], ground-truth visibility (in front and inside)
    colmap_xy: dict  # image id -> [P, 2] COLMAP-convention projection of every point


def look_at(center, target, rng):
    """World->camera R, t of a camera at ``center`` whose +z axis points at ``target``."""
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def unit_with_z(rng, sign):
    while True:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if sign * d[2] > 0.3:
            return d


def colmap_project(R, t, cam, X):
    """Pixel coordinates in COLMAP's convention (corner origin), written out here on purpose."""
    p = X @ R.T + t
    if cam.model == "PINHOLE":
        fx, fy, cx, cy = cam.params
    else:
        fx, cx, cy = cam.params
        fy = fx
    return np.stack([fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy], -1), p[:, 2]


def make_scene(seed=0, image_ids=IMAGE_IDS, names=NAMES, cams=(CAM_PINHOLE, CAM_SIMPLE), n_b_views=2):
    """Cloud A (ball r=1 at the origin) seen by the first views, cloud B (r=0.5 at z=100) by the
    last ``n_b_views``; each cloud is behind the other group's cameras, so they share no point."""
    rng = np.random.default_rng(seed)
    n_views = len(image_ids)
    n_a_views = n_views - n_b_views
    cloud_a = rng.normal(size=(300, 3))
    cloud_a *= (rng.uniform(size=(300, 1)) ** (1 / 3)) / np.linalg.norm(cloud_a, axis=1, keepdims=True)
    cloud_b = rng.normal(size=(60, 3))
    cloud_b *= 0.5 * (rng.uniform(size=(60, 1)) ** (1 / 3)) / np.linalg.norm(cloud_b, axis=1, keepdims=True)
    xyz = np.concatenate([cloud_a, cloud_b + CLOUD_B]) if n_b_views else cloud_a
    point_ids = np.sort(rng.choice(10**6, size=len(xyz), replace=False)) + 1

    cameras = {c.camera_id: c for c in cams}
    rot, trans, visible, cxy, cam_of = {}, {}, {}, {}, {}
    for k, iid in enumerate(image_ids):
        if k < n_a_views:
            center = rng.uniform(4.0, 6.0) * unit_with_z(rng, +1)
            R, t = look_at(center, rng.normal(scale=0.1, size=3), rng)
        else:
            center = CLOUD_B + 3.0 * unit_with_z(rng, -1)
            R, t = look_at(center, CLOUD_B, rng)
        cam = cams[k % len(cams)]
        xy, z = colmap_project(R, t, cam, xyz)
        vis = (z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] <= cam.width) & (xy[:, 1] >= 0) & (xy[:, 1] <= cam.height)
        rot[iid], trans[iid], visible[iid], cxy[iid], cam_of[iid] = R, t, vis, xy, cam.camera_id

    images, tracks = {}, [[] for _ in xyz]
    for iid, name in zip(image_ids, names):
        seen = rng.permutation(np.nonzero(visible[iid])[0])
        kp_xy = [cxy[iid][p] for p in seen] + [rng.uniform(0, 40, size=2) for _ in range(3)]
        kp_id = [int(point_ids[p]) for p in seen] + [-1, -1, -1]
        for idx, p in enumerate(seen):
            tracks[p].append((iid, idx))
        q_xyzw = Rotation.from_matrix(rot[iid]).as_quat()  # scipy: scalar last, Hamilton
        qvec = np.array([q_xyzw[3], *q_xyzw[:3]])
        images[iid] = colmap_model.ColmapImage(
            iid, qvec, trans[iid], cam_of[iid], name, np.array(kp_xy).reshape(-1, 2), np.array(kp_id, np.int64)
        )
    points = colmap_model.Points3D.from_tracks(
        point_ids, xyz, rng.integers(0, 256, size=(len(xyz), 3)), rng.uniform(0, 2, size=len(xyz)), tracks
    )
    model = colmap_model.ColmapModel(cameras=cameras, images=images, points=points)
    return Scene(model, rot, trans, xyz, visible, cxy)


def ramp_image(cam):
    """R = 4 x (corner-origin x of the pixel centre), G = 4 x (corner-origin y): linear in the
    pixel centres, so a resize's geometry can be read back from the values."""
    rows, cols = np.mgrid[0 : cam.height, 0 : cam.width]
    img = np.zeros((cam.height, cam.width, 3), np.uint8)
    img[..., 0] = 4 * cols + 2
    img[..., 1] = 4 * rows + 2
    img[..., 2] = 128
    return img


def write_images(scene, images_dir):
    for im in scene.model.images.values():
        path = images_dir / im.name
        path.parent.mkdir(parents=True, exist_ok=True)
        io.write_image(path, ramp_image(scene.model.cameras[im.camera_id]))


def gt_depth(scene, iid):
    return (scene.xyz @ scene.rot[iid].T + scene.trans[iid])[:, 2]


def sorted_ids(scene):
    return [im.image_id for im in sorted(scene.model.images.values(), key=lambda im: im.name)]


def brute_force_scores(scene):
    """colmap2mvsnet score by a loop over points, triangulation angle via atan2(|u x v|, u . v)."""
    centers = {iid: -scene.rot[iid].T @ scene.trans[iid] for iid in scene.rot}
    scores = {}
    for p in range(len(scene.model.points)):
        ids = sorted(set(int(i) for i in scene.model.points.track(p)[0]))
        X = scene.xyz[p]
        for a, b in itertools.combinations(ids, 2):
            u, v = centers[a] - X, centers[b] - X
            theta = math.degrees(math.atan2(np.linalg.norm(np.cross(u, v)), float(np.dot(u, v))))
            sigma = 1.0 if theta <= 5.0 else 10.0
            g = math.exp(-((theta - 5.0) ** 2) / (2 * sigma**2))
            scores[a, b] = scores.get((a, b), 0.0) + g
            scores[b, a] = scores.get((b, a), 0.0) + g
    return scores


@pytest.fixture(scope="module")
def scene():
    return make_scene()


@pytest.fixture(scope="module")
def converted(scene, tmp_path_factory):
    """The scene written as text and as binary, each imported (PNG output, max 3 sources)."""
    root = tmp_path_factory.mktemp("colmap")
    write_images(scene, root / "images")
    out = {}
    for fmt in ("txt", "bin"):
        colmap_model.write_model(scene.model, root / f"sparse_{fmt}", fmt=fmt)
        views = colmap.import_colmap(
            root / f"sparse_{fmt}", root / "images", root / f"out_{fmt}", max_sources=3, image_ext="png", progress=False
        )
        out[fmt] = (root / f"out_{fmt}", views)
    return root, out


# ---------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_cameras_round_trip_with_half_pixel_shift(scene, converted, fmt):
    out_dir, _ = converted[1][fmt]
    for new_id, iid in enumerate(sorted_ids(scene)):
        cam = io.read_cam(out_dir / "cams" / f"{new_id:08d}_cam.txt")
        c = scene.model.cameras[scene.model.images[iid].camera_id]
        if c.model == "PINHOLE":
            fx, fy, cx, cy = c.params
        else:
            fx, cx, cy = c.params
            fy = fx
        K_expected = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])
        np.testing.assert_allclose(cam.intrinsic, K_expected, rtol=0, atol=1e-6)
        np.testing.assert_allclose(cam.extrinsic[:3, :3], scene.rot[iid], rtol=0, atol=1e-6)
        np.testing.assert_allclose(cam.extrinsic[:3, 3], scene.trans[iid], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(cam.extrinsic[3], [0, 0, 0, 1])
        # Our K (integer pixel centres) reproduces COLMAP's keypoints shifted by -0.5.
        vis = scene.visible[iid]
        p = scene.xyz[vis] @ cam.extrinsic[:3, :3].T + cam.extrinsic[:3, 3]
        ours = (p @ cam.intrinsic.T)[:, :2] / p[:, 2:3]
        np.testing.assert_allclose(ours + 0.5, scene.colmap_xy[iid][vis], rtol=0, atol=1e-9)


def test_quaternions_match_scipy():
    rng = np.random.default_rng(3)
    for R in Rotation.random(50, random_state=4).as_matrix():
        q = colmap_model.rotmat_to_qvec(R)
        ref = Rotation.from_matrix(R).as_quat()
        ref = np.array([ref[3], *ref[:3]])
        ref = -ref if ref[0] < 0 else ref
        np.testing.assert_allclose(q, ref, atol=1e-12)
        np.testing.assert_allclose(colmap_model.qvec_to_rotmat(q * rng.uniform(0.5, 2)), R, atol=1e-12)
    # 180-degree turns (w = 0) take the non-trace branches.
    for axis in np.eye(3):
        R = Rotation.from_rotvec(np.pi * axis).as_matrix()
        np.testing.assert_allclose(colmap_model.qvec_to_rotmat(colmap_model.rotmat_to_qvec(R)), R, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Depth ranges
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("percentiles", [(0.0, 100.0), (1.0, 99.0), (10.0, 90.0)])
def test_depth_range_is_track_percentiles_without_margin(scene, percentiles):
    views = colmap.build_views(scene.model, percentiles=percentiles, margin=0.0)
    for new_id, iid in enumerate(sorted_ids(scene)):
        z = gt_depth(scene, iid)[scene.visible[iid]]
        lo, hi = np.percentile(z, percentiles)
        assert views.depth_from_track[new_id]
        np.testing.assert_allclose(views.depth_ranges[new_id], [lo, hi], rtol=1e-12)
        d_min, d_max = views.depth_ranges[new_id]
        inside = np.mean((z >= d_min * (1 - 1e-12)) & (z <= d_max * (1 + 1e-12)))
        assert inside >= (percentiles[1] - percentiles[0]) / 100 - 1.0 / len(z)


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_depth_range_with_margin_brackets_every_seen_point(scene, converted, fmt):
    out_dir, _ = converted[1][fmt]
    for new_id, iid in enumerate(sorted_ids(scene)):
        cam = io.read_cam(out_dir / "cams" / f"{new_id:08d}_cam.txt")
        z = gt_depth(scene, iid)[scene.visible[iid]]
        lo, hi = np.percentile(z, [1.0, 99.0])
        np.testing.assert_allclose([cam.depth_min, cam.depth_max], [lo / 1.2, hi * 1.2], rtol=1e-12)
        assert cam.depth_min < z.min() and z.max() < cam.depth_max


def test_depth_fallback_to_frustum_and_error_without_points(scene):
    # Image 9 loses its track entries (as if its features were never matched).
    dropped = 9
    pts = scene.model.points
    tracks = []
    for p in range(len(pts)):
        ids, idx = pts.track(p)
        tracks.append([(int(a), int(b)) for a, b in zip(ids, idx) if a != dropped])
    points = colmap_model.Points3D.from_tracks(pts.ids, pts.xyz, pts.rgb, pts.error, tracks)
    model = dataclasses.replace(scene.model, points=points)
    views = colmap.build_views(model, percentiles=(5.0, 95.0), margin=0.1)
    v = sorted_ids(scene).index(dropped)
    assert not views.depth_from_track[v] and views.depth_from_track.sum() == len(IMAGE_IDS) - 1
    cam = scene.model.cameras[scene.model.images[dropped].camera_id]
    xy, z = colmap_project(scene.rot[dropped], scene.trans[dropped], cam, scene.xyz)
    frustum = (z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] <= cam.width) & (xy[:, 1] >= 0) & (xy[:, 1] <= cam.height)
    lo, hi = np.percentile(z[frustum], [5.0, 95.0])
    np.testing.assert_allclose(views.depth_ranges[v], [lo / 1.1, hi * 1.1], rtol=1e-12)
    # No track and nothing in front: a camera at z = -50 looking down -z.
    R = np.diag([1.0, -1.0, -1.0])
    t = -R @ np.array([0.0, 0.0, -50.0])
    away = colmap_model.ColmapImage(
        77, colmap_model.rotmat_to_qvec(R), t, 1, "away.png", np.zeros((0, 2)), np.zeros(0, np.int64)
    )
    model = dataclasses.replace(scene.model, images={**scene.model.images, 77: away})
    with pytest.raises(ValueError, match=r"away\.png.*no sparse point in front"):
        colmap.build_views(model)


# ---------------------------------------------------------------------------------------------
# View selection
# ---------------------------------------------------------------------------------------------


def test_angle_weight_closed_form():
    np.testing.assert_allclose(
        colmap.triangulation_angle_weight([5.0, 4.0, 3.0, 15.0, 25.0, 0.0]),
        [1.0, math.exp(-0.5), math.exp(-2.0), math.exp(-0.5), math.exp(-2.0), math.exp(-12.5)],
        rtol=1e-14,
    )


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_pair_scores_equal_brute_force_best_first(scene, converted, fmt):
    out_dir, _ = converted[1][fmt]
    pairs = io.read_pair(out_dir / "pair.txt")
    ids = sorted_ids(scene)
    new = {iid: k for k, iid in enumerate(ids)}
    ref_scores = brute_force_scores(scene)
    assert [r for r, _ in pairs] == list(range(len(ids)))
    n_b = 2
    for ref, sources in pairs:
        expected = sorted(
            ((new[b], s) for (a, b), s in ref_scores.items() if a == ids[ref] and s > 0), key=lambda e: (-e[1], e[0])
        )[:3]
        assert [s for s, _ in sources] == [s for s, _ in expected]
        np.testing.assert_allclose([sc for _, sc in sources], [sc for _, sc in expected], rtol=1e-9)
        got = [sc for _, sc in sources]
        assert all(a >= b for a, b in zip(got, got[1:]))
        # Cloud-B views share points only with each other.
        in_b = IMAGE_IDS.index(ids[ref]) >= len(IMAGE_IDS) - n_b
        assert len(sources) == (1 if in_b else 3)
    # The full matrix too (pairs without a common point score exactly 0).
    _, views = converted[1][fmt]
    full = np.zeros((len(ids), len(ids)))
    for (a, b), s in ref_scores.items():
        full[new[a], new[b]] = s
    np.testing.assert_allclose(views.scores, full, rtol=1e-9, atol=0)


# ---------------------------------------------------------------------------------------------
# Layout, text vs binary
# ---------------------------------------------------------------------------------------------


def test_text_and_binary_imports_are_identical(scene, converted):
    (txt_dir, _), (bin_dir, _) = converted[1]["txt"], converted[1]["bin"]
    files = sorted(p.relative_to(txt_dir) for p in txt_dir.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(bin_dir) for p in bin_dir.rglob("*") if p.is_file())
    n = len(IMAGE_IDS)
    assert sum(f.parts[0] == "cams" for f in files) == n and sum(f.parts[0] == "images" for f in files) == n
    for f in files:
        assert (txt_dir / f).read_bytes() == (bin_dir / f).read_bytes(), f
    names = (txt_dir / "image_names.txt").read_text().splitlines()
    assert names == [f"{k} {name}" for k, name in enumerate(sorted(NAMES))]
    # PNG output is lossless: the images come back exactly, in sorted-name order.
    for k, name in enumerate(sorted(NAMES)):
        original = io.read_image(converted[0] / "images" / name)
        np.testing.assert_array_equal(io.read_image(txt_dir / "images" / f"{k:08d}.png"), original)


def test_model_writers_round_trip(scene, tmp_path):
    colmap_model.write_model(scene.model, tmp_path / "bin", fmt="bin")
    colmap_model.write_model(scene.model, tmp_path / "txt", fmt="txt")
    # The text model as a Windows editor saves it: a UTF-8 byte-order mark and CRLF line ends.
    (tmp_path / "windows").mkdir()
    for f in (tmp_path / "txt").iterdir():
        (tmp_path / "windows" / f.name).write_bytes(b"\xef\xbb\xbf" + f.read_bytes().replace(b"\n", b"\r\n"))
    for folder in ("txt", "bin", "windows"):
        back = colmap_model.read_model(tmp_path / folder)
        assert back.cameras.keys() == scene.model.cameras.keys() and back.images.keys() == scene.model.images.keys()
        for cid, cam in scene.model.cameras.items():
            b = back.cameras[cid]
            assert (b.model, b.width, b.height) == (cam.model, cam.width, cam.height)
            np.testing.assert_array_equal(back.cameras[cid].params, cam.params)
        for iid, im in scene.model.images.items():
            b = back.images[iid]
            assert (b.name, b.camera_id) == (im.name, im.camera_id)
            for field in ("qvec", "tvec", "xys", "point3d_ids"):
                np.testing.assert_array_equal(getattr(b, field), getattr(im, field))
        for field in dataclasses.fields(colmap_model.Points3D):
            np.testing.assert_array_equal(getattr(back.points, field.name), getattr(scene.model.points, field.name))


def test_format_module_imports_no_jax():
    """colmap_model (the format) imports no JAX, in a fresh interpreter: reading a model needs numpy only."""
    code = "import sys, ds_pmnet_jax.data.colmap_model; print('jax' in sys.modules)"
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "False", run.stderr


def test_binary_layout_matches_hand_packed_files(tmp_path):
    """Files packed here from the published layout (not with the module's writers)."""
    (tmp_path / "cameras.bin").write_bytes(
        struct.pack("<Q", 2)
        + struct.pack("<iiQQ", 7, 1, 640, 480)
        + struct.pack("<4d", 500.0, 510.0, 320.5, 240.25)
        + struct.pack("<iiQQ", 3, 0, 100, 50)
        + struct.pack("<3d", 90.0, 50.0, 25.0)
    )
    q = np.array([0.5, 0.5, -0.5, 0.5])
    (tmp_path / "images.bin").write_bytes(
        struct.pack("<Q", 1)
        + struct.pack("<i4d3di", 12, *q, 1.0, -2.0, 3.0, 7)
        + b"dir/img one.jpg\x00"
        + struct.pack("<Q", 2)
        + struct.pack("<ddq", 10.5, 20.25, 99)
        + struct.pack("<ddQ", 1.0, 2.0, 2**64 - 1)
    )
    (tmp_path / "points3D.bin").write_bytes(
        struct.pack("<Q", 1)
        + struct.pack("<Q3d3BdQ", 99, 0.1, 0.2, 5.0, 10, 20, 30, 0.75, 1)
        + struct.pack("<ii", 12, 0)
    )
    m = colmap_model.read_model(tmp_path)
    assert m.cameras[7].model == "PINHOLE" and (m.cameras[7].width, m.cameras[7].height) == (640, 480)
    np.testing.assert_array_equal(m.cameras[7].params, [500.0, 510.0, 320.5, 240.25])
    assert m.cameras[3].model == "SIMPLE_PINHOLE"
    np.testing.assert_array_equal(colmap.camera_intrinsics(m.cameras[3]), [[90, 0, 49.5], [0, 90, 24.5], [0, 0, 1]])
    im = m.images[12]
    assert im.name == "dir/img one.jpg" and im.camera_id == 7
    np.testing.assert_array_equal(im.qvec, q)
    np.testing.assert_array_equal(im.tvec, [1.0, -2.0, 3.0])
    np.testing.assert_array_equal(im.xys, [[10.5, 20.25], [1.0, 2.0]])
    np.testing.assert_array_equal(im.point3d_ids, [99, -1])
    np.testing.assert_allclose(
        colmap.image_extrinsic(im)[:3, :3], Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix(), atol=1e-15
    )
    np.testing.assert_array_equal(m.points.ids, [99])
    np.testing.assert_array_equal(m.points.xyz, [[0.1, 0.2, 5.0]])
    np.testing.assert_array_equal(m.points.rgb, [[10, 20, 30]])
    np.testing.assert_array_equal(m.points.error, [0.75])
    np.testing.assert_array_equal(m.points.track_image_ids, [12])
    np.testing.assert_array_equal(m.points.track_point2d_idx, [0])
    # Our writer reproduces the hand-packed bytes (ids sorted, as COLMAP writes them).
    colmap_model.write_model(m, tmp_path / "again", fmt="bin")
    for name in ("images.bin", "points3D.bin"):
        assert (tmp_path / "again" / name).read_bytes() == (tmp_path / name).read_bytes()
    cams = (tmp_path / "cameras.bin").read_bytes()
    again = (tmp_path / "again" / "cameras.bin").read_bytes()
    rec7, rec3 = cams[8 : 8 + 24 + 32], cams[8 + 24 + 32 :]
    assert again == cams[:8] + rec3 + rec7


def test_resize_intrinsics_follow_the_pixels(tmp_path):
    """K after --max-size (x0.5) and --scale (x2), checked against the resized ramp images."""
    scene = make_scene(
        seed=5, image_ids=[3, 1, 2], names=["v1.png", "v0.png", "v2.png"], cams=(CAM_PINHOLE,), n_b_views=0
    )
    colmap_model.write_model(scene.model, tmp_path / "sparse", fmt="bin")
    write_images(scene, tmp_path / "images")
    for label, kwargs, size in [("down", {"max_size": 32}, (32, 24)), ("up", {"scale": (128, 96)}, (128, 96))]:
        out = tmp_path / label
        views = colmap.import_colmap(
            tmp_path / "sparse", tmp_path / "images", out, image_ext="png", progress=False, **kwargs
        )
        s = size[0] / CAM_PINHOLE.width
        for new_id, iid in enumerate(sorted_ids(scene)):
            img = io.read_image(out / "images" / f"{new_id:08d}.png")
            assert img.shape == (size[1], size[0], 3)
            cam = io.read_cam(out / "cams" / f"{new_id:08d}_cam.txt")
            np.testing.assert_array_equal(cam.intrinsic, views.intrinsics[new_id])
            p = scene.xyz @ cam.extrinsic[:3, :3].T + cam.extrinsic[:3, 3]
            uv = (p @ cam.intrinsic.T)[:, :2] / p[:, 2:3]
            interior = (uv[:, 0] >= 1) & (uv[:, 0] <= size[0] - 2) & (uv[:, 1] >= 1) & (uv[:, 1] <= size[1] - 2)
            assert interior.sum() > 100
            # The ramp encodes 4 x the original corner-origin coordinate; bilinear is exact on it.
            for ch in (0, 1):
                values = map_coordinates(img[..., ch].astype(np.float64), [uv[interior, 1], uv[interior, 0]], order=1)
                np.testing.assert_allclose(values / 4.0, scene.colmap_xy[iid][interior, ch], rtol=0, atol=1e-6)
            fx = CAM_PINHOLE.params[0] * s
            assert cam.intrinsic[0, 0] == pytest.approx(fx, rel=1e-14)


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


def distorted_model(scene):
    cams = dict(scene.model.cameras)
    cams[3] = colmap_model.ColmapCamera(3, "OPENCV", 64, 48, np.array([60.0, 60.0, 32.0, 24.0, 0.01, -0.002, 0.0, 0.0]))
    iid = IMAGE_IDS[1]
    images = dict(scene.model.images)
    images[iid] = dataclasses.replace(images[iid], camera_id=3)
    return dataclasses.replace(scene.model, cameras=cams, images=images)


@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_distorted_camera_model_is_refused(scene, tmp_path, fmt):
    colmap_model.write_model(distorted_model(scene), tmp_path, fmt=fmt)
    path = tmp_path / f"cameras.{fmt}"
    with pytest.raises(ValueError) as info:
        colmap_model.read_model(tmp_path)
    msg = str(info.value)
    assert str(path) in msg and "camera 3" in msg and "OPENCV" in msg
    assert "colmap image_undistorter --image_path" in msg and f"--input_path {tmp_path}" in msg
    assert "--output_type COLMAP" in msg
    if fmt == "txt":
        lines = path.read_text().splitlines()
        line = 1 + next(k for k, ln in enumerate(lines) if ln.startswith("3 OPENCV"))
        assert f"{path}, line {line}:" in msg


def _corrupt(path, predicate, new_line):
    lines = path.read_text().splitlines()
    k = next(k for k, ln in enumerate(lines) if predicate(k, ln))
    lines[k] = new_line(lines[k])
    path.write_text("\n".join(lines) + "\n")
    return k + 1


def _first_data(k, ln):
    return ln and not ln.startswith("#")


def _set(ln, i, value):
    tok = ln.split()
    tok[i] = value
    return " ".join(tok)


MALFORMED = [
    ("cameras.txt", _first_data, lambda ln: " ".join(ln.split()[:-1]), "needs 4 parameters"),
    ("cameras.txt", _first_data, lambda ln: _set(ln, 2, "6x4"), "not an integer"),
    ("cameras.txt", _first_data, lambda ln: _set(ln, 1, "PINHOL"), "unknown camera model"),
    ("images.txt", _first_data, lambda ln: " ".join(ln.split()[:9]), "expected 10 fields"),
    ("images.txt", _first_data, lambda ln: _set(ln, 2, "zero"), "not a decimal number"),
    ("images.txt", _first_data, lambda ln: _set(ln, 8, "99"), "does not define"),
    ("points3D.txt", _first_data, lambda ln: ln + " 17", "pairs"),
    ("points3D.txt", _first_data, lambda ln: _set(ln, 4, "300"), "must be <= 255"),
    ("points3D.txt", _first_data, lambda ln: " ".join(ln.split()[:8] + ["12345", "0"]), "does not define"),
]


@pytest.mark.parametrize("fname,predicate,edit,expect", MALFORMED)
def test_malformed_text_names_file_and_line(scene, tmp_path, fname, predicate, edit, expect):
    colmap_model.write_model(scene.model, tmp_path, fmt="txt")
    line = _corrupt(tmp_path / fname, predicate, edit)
    with pytest.raises(ValueError, match=expect) as info:
        colmap_model.read_model(tmp_path)
    assert f"{tmp_path / fname}, line {line}:" in str(info.value)


def test_malformed_keypoint_line_names_its_line(scene, tmp_path):
    colmap_model.write_model(scene.model, tmp_path, fmt="txt")
    # The line after the first image header holds its keypoints.
    path = tmp_path / "images.txt"
    header = next(k for k, ln in enumerate(path.read_text().splitlines()) if _first_data(k, ln))
    line = _corrupt(path, lambda k, ln: k == header + 1, lambda ln: ln + " 1.5")
    with pytest.raises(ValueError, match="triples") as info:
        colmap_model.read_model(tmp_path)
    assert f"images.txt, line {line}:" in str(info.value)


@pytest.mark.parametrize("fname", ["cameras.bin", "images.bin", "points3D.bin"])
def test_truncated_or_padded_binary_names_file(scene, tmp_path, fname):
    colmap_model.write_model(scene.model, tmp_path, fmt="bin")
    path = tmp_path / fname
    data = path.read_bytes()
    for cut in (len(data) - 5, len(data) // 2, 4):
        path.write_bytes(data[:cut])
        with pytest.raises(ValueError, match="truncated") as info:
            colmap_model.read_model(tmp_path)
        assert str(path) in str(info.value)
    path.write_bytes(data + b"\x00\x01")
    with pytest.raises(ValueError, match="unexpected bytes") as info:
        colmap_model.read_model(tmp_path)
    assert str(path) in str(info.value)


def test_image_size_mismatch_and_missing_image(scene, tmp_path):
    colmap_model.write_model(scene.model, tmp_path / "sparse", fmt="bin")
    write_images(scene, tmp_path / "images")
    name = scene.model.images[IMAGE_IDS[0]].name
    io.write_image(tmp_path / "images" / name, np.zeros((10, 12, 3), np.uint8))
    with pytest.raises(ValueError, match=r"12x10 but its COLMAP camera says 64x48") as info:
        colmap.import_colmap(tmp_path / "sparse", tmp_path / "images", tmp_path / "out", progress=False)
    assert name in str(info.value)
    # The failed import (its images sorted by name, so some were written first) left nothing.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images", "sparse"]
    os.remove(tmp_path / "images" / name)
    with pytest.raises(FileNotFoundError, match="m.png"):
        colmap.import_colmap(tmp_path / "sparse", tmp_path / "images", tmp_path / "out", progress=False)


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def test_cli_writes_the_layout(scene, tmp_path):
    colmap_model.write_model(scene.model, tmp_path / "sparse", fmt="txt")
    write_images(scene, tmp_path / "images")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "ds_pmnet_jax.data.colmap", str(tmp_path / "sparse"), str(tmp_path / "images")]
    cmd.append(str(out))
    opts = dict(cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    run = subprocess.run(cmd + ["--max-sources", "2", "--margin", "0.1"], **opts)
    assert run.returncode == 0, run.stderr
    assert "wrote 8 views" in run.stdout and "100%" in run.stderr  # the tqdm bar
    n = len(IMAGE_IDS)
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"{k:08d}.jpg" for k in range(n)]
    assert sorted(p.name for p in (out / "cams").iterdir()) == [f"{k:08d}_cam.txt" for k in range(n)]
    pairs = io.read_pair(out / "pair.txt")
    assert len(pairs) == n and all(len(src) <= 2 for _, src in pairs)
    views = colmap.build_views(colmap_model.read_model(tmp_path / "sparse"), max_sources=2, margin=0.1)
    assert [[s for s, _ in src] for _, src in pairs] == [[s for s, _ in src] for _, src in views.pairs]
    for k, name in enumerate(sorted(NAMES)):
        cam = io.read_cam(out / "cams" / f"{k:08d}_cam.txt")
        np.testing.assert_allclose([cam.depth_min, cam.depth_max], views.depth_ranges[k], rtol=1e-15)
        jpg = io.read_image(out / "images" / f"{k:08d}.jpg").astype(np.float64)
        original = io.read_image(tmp_path / "images" / name).astype(np.float64)
        assert jpg.shape == original.shape and np.mean(np.abs(jpg - original)) < 2.0
    # Errors exit 1 with the message, and a non-empty OUT_DIR is refused.
    again = subprocess.run(cmd + ["--no-progress"], **opts)
    assert again.returncode == 1 and "not empty" in again.stderr
    colmap_model.write_model(distorted_model(scene), tmp_path / "sparse", fmt="txt")
    bad = subprocess.run(cmd + ["--overwrite"], **opts)
    assert bad.returncode == 1 and "image_undistorter" in bad.stderr and "cameras.txt" in bad.stderr
