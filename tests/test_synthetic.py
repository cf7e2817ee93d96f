"""Tests of ds_pmnet_jax.data.synthetic: closed-form ray casting, an independent triangle ray
caster (Moeller-Trumbore on trimesh's box mesh), cross-view consistency of the ground truth,
photometric consistency with an OpenCV warp, and a file round trip through data.io."""

import dataclasses

import cv2
import numpy as np
import pytest
import trimesh

from ds_pmnet_jax import geometry as g
from ds_pmnet_jax.data import io
from ds_pmnet_jax.data import synthetic as syn

# ---------------------------------------------------------------------------------------------
# Helpers (independent of the module under test)
# ---------------------------------------------------------------------------------------------


def _look_at(center, target):
    """World->camera [4, 4], world y down."""
    center = np.asarray(center, np.float64)
    z = np.asarray(target, np.float64) - center
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    E = np.eye(4)
    E[:3, :3] = np.stack([x, y, z])
    E[:3, 3] = -E[:3, :3] @ center
    return E


def _pixel_rays(K, height, width):
    """Camera-frame rays K^-1 [x, y, 1] as [H, W, 3] (z = 1)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], axis=-1)


def _local_std(grey, k=5):
    mean = cv2.blur(grey, (k, k))
    return np.sqrt(np.maximum(cv2.blur(grey * grey, (k, k)) - mean * mean, 0.0))


def _grey(image):
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float64)


@pytest.fixture(scope="module")
def scenes():
    """Two default scenes (128x160, 7 views)."""
    return [syn.make_scene(seed) for seed in (0, 1)]


# ---------------------------------------------------------------------------------------------
# Config and determinism
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field,value", [("height", 100), ("width", 162), ("height", 0), ("width", -8)])
def test_config_rejects_sizes_not_multiple_of_8(field, value):
    with pytest.raises(ValueError, match=f"SceneConfig.{field} must be a positive multiple of 8"):
        syn.SceneConfig(**{field: value})


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="num_views"):
        syn.SceneConfig(num_views=0)
    with pytest.raises(ValueError, match="layout"):
        syn.SceneConfig(layout="ring")
    with pytest.raises(ValueError, match="sphere_radius_range"):
        syn.SceneConfig(sphere_radius_range=(0.5, 0.1))


def test_same_seed_is_bit_identical_and_seeds_differ():
    cfg = syn.SceneConfig(height=64, width=80, num_views=3, seed=5)
    a, b = syn.make_scene(cfg), syn.make_scene(cfg)
    assert a.images.dtype == np.uint8 and a.depths.dtype == np.float32
    assert a.images.shape == (3, 64, 80, 3) and a.depths.shape == (3, 64, 80)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.depths, b.depths)
    np.testing.assert_array_equal(a.E, b.E)
    assert a.pairs == b.pairs and a.depth_range == b.depth_range
    c = syn.make_scene(dataclasses.replace(cfg, seed=6))
    assert np.mean(a.images != c.images) > 0.5
    assert np.mean(np.abs(a.depths - c.depths) > 1e-3) > 0.5
    # An int is the seed of the default config.
    np.testing.assert_array_equal(syn.make_scene(3).depths, syn.make_scene(syn.SceneConfig(seed=3)).depths)


def test_noise_option_changes_images_only_and_is_deterministic():
    cfg = syn.SceneConfig(height=64, width=80, num_views=2, seed=2)
    clean = syn.make_scene(cfg)
    noisy = syn.make_scene(dataclasses.replace(cfg, noise_std=0.02))
    np.testing.assert_array_equal(noisy.depths, clean.depths)
    diff = noisy.images.astype(np.float64) - clean.images
    # Gaussian with std 0.02 * 255 = 5.1 grey levels (a little less from clipping at 0/255).
    assert 4.0 < diff.std() < 5.5
    np.testing.assert_array_equal(syn.make_scene(dataclasses.replace(cfg, noise_std=0.02)).images, noisy.images)


# ---------------------------------------------------------------------------------------------
# Ray casting against closed forms and an independent triangle caster
# ---------------------------------------------------------------------------------------------


def test_fronto_parallel_plane_gives_constant_depth():
    cfg = syn.SceneConfig(height=48, width=64, num_views=1)
    E = _look_at((0.7, -0.4, -3.0), (0.2, 0.1, 1.0))
    R = E[:3, :3]
    C = -R.T @ E[:3, 3]
    Z = 3.25  # exactly representable in float32
    plane = syn.Plane(C + Z * R[2], R.T.copy(), None, syn.flat_texture((0.5, 0.5, 0.5)))
    K = syn.intrinsics(cfg)
    _, depth, index = syn.render_view([plane], K, E, 48, 64)
    assert np.all(index == 0)
    np.testing.assert_allclose(depth, Z, rtol=1e-13)
    scene = syn.make_scene(cfg, primitives=[plane], extrinsics=E[None])
    assert np.all(scene.depths == np.float32(Z))
    # The depth range brackets the single depth with the configured margin.
    np.testing.assert_allclose(scene.depth_range, (Z * (1 - cfg.depth_margin), Z * (1 + cfg.depth_margin)), rtol=1e-7)


def test_slanted_plane_matches_analytic_depth():
    cfg = syn.SceneConfig(height=48, width=64, num_views=1)
    E = _look_at((-0.5, -0.3, -4.0), (0.0, 0.2, 0.0))
    K = syn.intrinsics(cfg)
    # Plane through (0, 0.2, 0.5) with a normal 55 degrees away from the viewing direction.
    n = np.array([np.sin(np.deg2rad(55)), 0.3, -np.cos(np.deg2rad(55))])
    n /= np.linalg.norm(n)
    point = np.array([0.0, 0.2, 0.5])
    u = np.cross(n, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    plane = syn.Plane(point, np.stack([u, np.cross(n, u), n], axis=-1), None, syn.flat_texture((0.5, 0.5, 0.5)))
    _, depth, index = syn.render_view([plane], K, E, 48, 64)
    # Camera frame: n_c . X = h; a pixel ray X = z K^-1 [x, y, 1] gives z = h / (n_c . K^-1 [x, y, 1]).
    n_c = E[:3, :3] @ n
    h = n_c @ (E[:3, :3] @ point + E[:3, 3])
    expected = h / (_pixel_rays(K, 48, 64) @ n_c)
    # The plane's horizon crosses the image: beyond it the rays miss (depth 0).
    front = expected > 0
    assert 0.5 < front.mean() < 0.995
    np.testing.assert_array_equal(index == 0, front)
    np.testing.assert_allclose(depth[front], expected[front], rtol=1e-12)
    assert np.all(depth[~front] == 0)
    # Really slanted: depth varies by a factor > 3 over the visible part.
    assert expected[front].max() / expected[front].min() > 3.0


def test_sphere_head_on_matches_analytic_depth():
    height, width = 48, 64
    f = 70.0
    K = np.array([[f, 0.0, 32.0], [0.0, f, 24.0], [0.0, 0.0, 1.0]])  # integer principal point
    E = np.eye(4)
    center, radius = np.array([0.0, 0.0, 5.0]), 1.2
    sphere = syn.Sphere(center, radius, np.eye(3), syn.flat_texture((0.5, 0.5, 0.5)))
    _, depth, index = syn.render_view([sphere], K, E, height, width)
    assert depth[24, 32] == pytest.approx(5.0 - 1.2, rel=1e-14)
    rays = _pixel_rays(K, height, width)
    # Silhouette: the ray's angle to the centre direction is below asin(r / |c|).
    cos = rays[..., 2] / np.linalg.norm(rays, axis=-1)
    inside = cos > np.cos(np.arcsin(radius / 5.0))
    np.testing.assert_array_equal(depth > 0, inside)
    np.testing.assert_array_equal(index >= 0, inside)
    assert 300 < inside.sum() < 1500
    # Other pixels: the smallest root of |t d - c|^2 = r^2 (np.roots), with t = depth since d_z = 1.
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(inside)
    for k in rng.choice(len(rows), size=12, replace=False):
        d = rays[rows[k], cols[k]]
        roots = np.roots([d @ d, -2 * d @ center, center @ center - radius**2])
        assert np.all(np.isreal(roots))
        assert depth[rows[k], cols[k]] == pytest.approx(np.min(roots.real), rel=1e-9)


def _moller_trumbore(vertices, faces, origin, dirs):
    """Nearest hit parameter t (inf on a miss) of rays origin + t dirs against triangles."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(dirs[:, None, :], e2[None])  # [M, F, 3]
    det = np.einsum("fi,mfi->mf", e1, p)
    inv = 1.0 / np.where(np.abs(det) > 1e-14, det, np.nan)
    s = origin - v0  # [F, 3]
    u = np.einsum("fi,mfi->mf", s, p) * inv
    q = np.cross(s, e1)  # [F, 3]
    v = np.einsum("mi,fi->mf", dirs, q) * inv
    t = np.einsum("fi,fi->f", e2, q)[None] * inv
    eps = 1e-9
    hit = (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t > 0)
    return np.where(hit, t, np.inf).min(axis=1)


def test_rotated_box_matches_triangle_ray_caster():
    height, width = 48, 64
    cfg = syn.SceneConfig(height=height, width=width)
    K = syn.intrinsics(cfg)
    E = _look_at((1.0, -1.5, -3.5), (0.0, 0.0, 0.0))
    axis = np.array([0.3, 1.0, 0.2])
    axis /= np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(0.7) * Kx + (1 - np.cos(0.7)) * Kx @ Kx
    center, half = np.array([0.1, -0.2, 0.3]), np.array([0.6, 0.4, 0.8])
    box = syn.Box(center, rot, half, syn.flat_texture((0.5, 0.5, 0.5)))
    _, depth, _ = syn.render_view([box], K, E, height, width)

    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, center
    mesh = trimesh.creation.box(extents=2 * half, transform=T)
    R, C = E[:3, :3], -E[:3, :3].T @ E[:3, 3]
    dirs = _pixel_rays(K, height, width).reshape(-1, 3) @ R  # world directions with camera z = 1
    ref = _moller_trumbore(np.asarray(mesh.vertices), np.asarray(mesh.faces), C, dirs).reshape(height, width)
    hit = np.isfinite(ref)
    assert 0.2 < hit.mean() < 0.8
    np.testing.assert_array_equal(depth > 0, hit)
    np.testing.assert_allclose(depth[hit], ref[hit], rtol=1e-10)


def test_nearest_hit_wins_and_box_seen_from_inside_exits():
    """A sphere in front of a wall occludes it; a camera inside a box sees its far faces."""
    K = np.array([[60.0, 0.0, 15.5], [0.0, 60.0, 11.5], [0.0, 0.0, 1.0]])
    wall = syn.Plane(np.array([0.0, 0.0, 9.0]), np.eye(3), None, syn.flat_texture((0.2, 0.2, 0.2)))
    sphere = syn.Sphere(np.array([0.0, 0.0, 4.0]), 1.0, np.eye(3), syn.flat_texture((0.8, 0.8, 0.8)))
    _, depth, index = syn.render_view([wall, sphere], K, np.eye(4), 24, 32)
    np.testing.assert_array_equal(index == 1, (depth < 9.0 - 1e-9))
    assert np.all(depth[index == 1] <= 4.0) and np.all(depth[index == 1] >= 3.0)
    np.testing.assert_allclose(depth[index == 0], 9.0, rtol=1e-13)
    inside_box = syn.Box(np.zeros(3), np.eye(3), np.array([5.0, 5.0, 2.0]), syn.flat_texture((0.5, 0.5, 0.5)))
    _, depth, _ = syn.render_view([inside_box], K, np.eye(4), 24, 32)
    # All rays of this narrow view leave through the z = +2 face: depth 2 exactly.
    np.testing.assert_allclose(depth, 2.0, rtol=1e-13)


# ---------------------------------------------------------------------------------------------
# The generated scenes: ground truth consistency
# ---------------------------------------------------------------------------------------------


def test_scene_shapes_cameras_and_depth_range(scenes):
    for scene in scenes:
        cfg = scene.config
        n = cfg.num_views
        assert scene.images.shape == (n, 128, 160, 3) and scene.depths.shape == (n, 128, 160)
        assert scene.K.shape == (n, 3, 3) and scene.E.shape == (n, 4, 4)
        np.testing.assert_array_equal(scene.K, np.broadcast_to(scene.K[0], scene.K.shape))
        R = scene.E[:, :3, :3]
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
        centers = g.invert_extrinsic(scene.E)[:, :3, 3]
        # Cameras about camera_distance from the centre; view 0 is the middle of the arc.
        np.testing.assert_allclose(np.linalg.norm(centers, axis=1), cfg.camera_distance, atol=0.1)
        assert np.argmin(np.abs(centers[:, 0])) == 0
        # Neighbouring arc views (0 and 1) are ~5 degrees (0.35 units) apart.
        assert 0.25 < np.linalg.norm(centers[1] - centers[0]) < 0.45
        valid = scene.depths > 0
        assert valid.mean() > 0.99  # the wall and floor catch nearly every ray
        dmin, dmax = scene.depth_range
        assert dmin < scene.depths[valid].min() and dmax > scene.depths[valid].max()
        np.testing.assert_allclose(dmin, float(scene.depths[valid].min()) * (1 - cfg.depth_margin), rtol=1e-12)
        np.testing.assert_allclose(dmax, float(scene.depths[valid].max()) * (1 + cfg.depth_margin), rtol=1e-12)


def test_rerender_reproduces_stored_view(scenes):
    scene = scenes[0]
    cfg = scene.config
    color, depth, _ = syn.render_view(scene.primitives, scene.K[3], scene.E[3], cfg.height, cfg.width,
                                      light_dir=scene.light_dir, ambient=cfg.ambient, supersample=cfg.supersample)
    np.testing.assert_array_equal(np.rint(color * 255).astype(np.uint8), scene.images[3])
    np.testing.assert_array_equal(depth.astype(np.float32), scene.depths[3])


def _reproject(scene, a, b):
    """View a's GT points projected into view b: (pixels [H, W, 2], z [H, W], valid [H, W])."""
    _, height, width = scene.depths.shape
    grid = g.pixel_grid(height, width, dtype=np.float64)
    X = g.backproject(grid, scene.depths[a].astype(np.float64), scene.K[a], scene.E[a])
    pix, z = g.project(X, scene.K[b], scene.E[b])
    inside = (pix[..., 0] >= 0) & (pix[..., 0] <= width - 1) & (pix[..., 1] >= 0) & (pix[..., 1] <= height - 1)
    return pix, z, inside & (scene.depths[a] > 0) & (z > 0)


def test_cross_view_depth_consistency(scenes):
    """Reprojected depth of view 0 agrees with view b's GT where b sees the same surface.

    B's depth is read at the projected sub-pixel position by bilinear interpolation of inverse
    depth, which is exact inside planar regions (1/z is affine in pixel coordinates on a plane);
    the nearest pixel instead carries the slant of the floor (~1 % per pixel), so it is checked
    with a looser bound. Disagreement is only allowed where B sees something nearer (occlusion).
    """
    for scene in scenes:
        _, height, width = scene.depths.shape
        for b in range(1, scene.config.num_views):
            pix, z, ok = _reproject(scene, 0, b)
            assert ok.mean() > 0.75
            inv = np.where(scene.depths[b] > 0, 1.0 / np.maximum(scene.depths[b], 1e-9), 0.0).astype(np.float32)
            sampled = cv2.remap(inv, pix[..., 0].astype(np.float32), pix[..., 1].astype(np.float32), cv2.INTER_LINEAR)
            rel = np.abs(1.0 / sampled[ok] - z[ok]) / z[ok]
            assert np.median(rel) < 1e-6
            frac = np.mean(rel < 0.005)
            assert frac > (0.9 if b <= 2 else 0.83), (b, frac)
            # Nearest pixel: looser.
            col, row = np.rint(pix[..., 0][ok]).astype(int), np.rint(pix[..., 1][ok]).astype(int)
            near = scene.depths[b][row, col]
            assert np.median(np.abs(near - z[ok]) / z[ok]) < 2e-3
            # No point seen by view 0 lies in front of every surface around its position in b
            # (that would mean b failed to see a surface that is there).
            x0 = np.clip(np.floor(pix[..., 0][ok]).astype(int), 0, width - 2)
            y0 = np.clip(np.floor(pix[..., 1][ok]).astype(int), 0, height - 2)
            taps = np.stack([scene.depths[b][y0 + dy, x0 + dx] for dy in (0, 1) for dx in (0, 1)])
            assert np.mean(z[ok] < (1 - 0.005) * taps.min(axis=0)) < 1e-3


def test_photometric_consistency_of_gt_warp(scenes):
    """Warping a source image into view 0 with the GT depth (OpenCV bilinear remap) cuts L1 by far."""
    for scene in scenes:
        ref = scene.images[0].astype(np.float32)
        for b in range(1, scene.config.num_views):
            pix, z, ok = _reproject(scene, 0, b)
            src = scene.images[b].astype(np.float32)
            warped = cv2.remap(src, pix[..., 0].astype(np.float32), pix[..., 1].astype(np.float32), cv2.INTER_LINEAR)
            l1_warp = np.abs(warped - ref)[ok].mean()
            l1_none = np.abs(src - ref)[ok].mean()
            assert l1_none > 15.0  # textures are strong enough that an unwarped view differs
            assert l1_warp <= (0.25 if b <= 2 else 0.3) * l1_none, (b, l1_warp, l1_none)


def test_geometry_warp_sampler_agrees_with_opencv(scenes):
    """The project's own warp (reproject_hypotheses + bilinear_sample) gives the same image."""
    scene = scenes[0]
    depth = scene.depths[0].astype(np.float64)[None, None]
    coords, in_front = g.reproject_hypotheses(depth, scene.K[:1], scene.E[:1], scene.K[1:2], scene.E[1:2])
    warped, inside = g.bilinear_sample(scene.images[1].astype(np.float64), coords[0, 0])
    pix, _, ok = _reproject(scene, 0, 1)
    ref = cv2.remap(scene.images[1].astype(np.float32), pix[..., 0].astype(np.float32),
                    pix[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    np.testing.assert_array_equal(inside & in_front[0, 0], ok)
    np.testing.assert_allclose(warped[ok], ref[ok], atol=0.02)  # OpenCV's 5-bit weights


def test_discontinuities_and_texture_classes_exist():
    """Depth edges and smooth parts; rich (high local variance) and weak (near uniform) surfaces."""
    edge_fracs, smooth_fracs, weak_std, rich_std, low_fracs, high_fracs = [], [], [], [], [], []
    for seed in range(4):
        scene = syn.make_scene(seed)
        cfg = scene.config
        d = scene.depths[0].astype(np.float64)
        jump = np.maximum(np.abs(np.diff(d, axis=1))[:-1] / d[:-1, 1:], np.abs(np.diff(d, axis=0))[:, :-1] / d[1:, :-1])
        edge_fracs.append(np.mean(jump > 0.05))
        smooth_fracs.append(np.mean(jump < 0.01))
        _, _, index = syn.render_view(scene.primitives, scene.K[0], scene.E[0], cfg.height, cfg.width)
        std = _local_std(_grey(scene.images[0]))
        low_fracs.append(np.mean(std < 1.5))
        high_fracs.append(np.mean(std > 15.0))
        kinds = [type(p).__name__ for p in scene.primitives]
        assert kinds.count("Plane") >= 3 and "Box" in kinds and "Sphere" in kinds
        assert {p.texture.kind for p in scene.primitives} == {"rich", "checker", "weak"}
        for k, prim in enumerate(scene.primitives):
            interior = cv2.erode((index == k).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            # Flat faces only: on a sphere the shading gradient alone gives local variance.
            if interior.sum() < 50 or isinstance(prim, syn.Sphere):
                continue
            (weak_std if prim.texture.kind == "weak" else rich_std).append(np.median(std[interior]))
    # Edges: 2-4 % of pixels have a > 5 % depth jump to a neighbour; most of the map is smooth.
    assert all(0.01 < f < 0.1 for f in edge_fracs), edge_fracs
    assert all(f > 0.6 for f in smooth_fracs), smooth_fracs
    # Weak flat surfaces: median 5x5 grey std < 1 level (< 3 on boxes, whose windows can
    # straddle a crease between two differently lit faces); rich/checker: > 5 levels.
    assert len(weak_std) >= 3 and np.median(weak_std) < 1.0 and max(weak_std) < 3.0, weak_std
    assert len(rich_std) >= 12 and min(rich_std) > 5.0, rich_std
    # Whole images: a visible share of both.
    assert np.mean(low_fracs) > 0.005 and np.mean(high_fracs) > 0.3, (low_fracs, high_fracs)


# ---------------------------------------------------------------------------------------------
# View selection
# ---------------------------------------------------------------------------------------------


def _mvsnet_g(theta_deg):
    sigma = np.where(theta_deg <= 5.0, 1.0, 10.0)
    return np.exp(-((theta_deg - 5.0) ** 2) / (2 * sigma**2))


def test_pair_scores_closed_form_on_a_small_patch():
    """A small patch at the scene centre: each point's angle is ~ the angle between the cameras
    seen from the centre (5, 5, 10, 10, ... degrees on the arc), so score / points ~ G(angle)."""
    cfg = syn.SceneConfig(num_views=5, elevation_jitter_deg=0.0)
    E = syn.camera_poses(cfg)  # no jitter
    patch = syn.Plane(np.zeros(3), np.eye(3), (0.15, 0.15), syn.flat_texture((0.5, 0.5, 0.5)))
    K = syn.intrinsics(cfg)
    h, w = cfg.height, cfg.width
    depths = np.stack([syn.render_view([patch], K, E[v], h, w)[1] for v in range(5)]).astype(np.float32)
    Ks = np.broadcast_to(K, (5, 3, 3))
    scores = syn.pair_scores(depths, Ks, E, stride=1)
    centers = np.stack([-e[:3, :3].T @ e[:3, 3] for e in E])
    ys, xs = np.nonzero(depths[0] > 0)
    z = depths[0][ys, xs].astype(np.float64)
    X_cam = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    X = (X_cam - E[0, :3, 3]) @ E[0, :3, :3]
    count = len(X)
    assert count > 100
    for j in range(1, 5):
        # Nothing occludes the patch: a point is seen by j unless its nearest pixel there is
        # off the patch (a rim of ~1 pixel).
        Xj = X @ E[j, :3, :3].T + E[j, :3, 3]
        col = np.rint(K[0, 0] * Xj[:, 0] / Xj[:, 2] + K[0, 2]).astype(int)
        row = np.rint(K[1, 1] * Xj[:, 1] / Xj[:, 2] + K[1, 2]).astype(int)
        dj = depths[j][row, col]
        seen = np.abs(dj - Xj[:, 2]) <= 0.01 * Xj[:, 2]
        assert seen.mean() > 0.85
        a, b = centers[0] - X[seen], centers[j] - X[seen]
        theta = np.degrees(np.arccos(np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)))
        np.testing.assert_allclose(scores[0, j], _mvsnet_g(theta).sum(), rtol=1e-9)
        count = seen.sum()
        cosine = centers[0] @ centers[j] / np.linalg.norm(centers[0]) / np.linalg.norm(centers[j])
        centre_angle = np.degrees(np.arccos(cosine))
        assert centre_angle == pytest.approx(5.0 * ((j + 1) // 2), abs=1e-9)
        assert scores[0, j] / count == pytest.approx(float(_mvsnet_g(centre_angle)), abs=0.03)
    # 5-degree views (1, 2) rank above the 10-degree ones (3, 4).
    pairs = io.pairs_from_scores(scores)
    assert {s for s, _ in pairs[0][1][:2]} == {1, 2}


def test_scene_pairs_are_ranked_and_complete(scenes):
    for scene in scenes:
        n = scene.config.num_views
        assert [ref for ref, _ in scene.pairs] == list(range(n))
        for ref, sources in scene.pairs:
            ids = [s for s, _ in sources]
            vals = [v for _, v in sources]
            assert sorted(ids) == [j for j in range(n) if j != ref]  # every other view overlaps
            assert all(v > 0 for v in vals) and vals == sorted(vals, reverse=True)


# ---------------------------------------------------------------------------------------------
# Files, surface samples, data set and CLI
# ---------------------------------------------------------------------------------------------


def test_write_scene_round_trip(scenes, tmp_path):
    scene = scenes[1]
    out = syn.write_scene(scene, tmp_path / "scene")
    n = scene.config.num_views
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"{v:08d}.png" for v in range(n)]
    assert io.read_pair(out / "pair.txt") == scene.pairs
    for v in range(n):
        cam = io.read_cam(out / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_array_equal(cam.extrinsic, scene.E[v])
        np.testing.assert_array_equal(cam.intrinsic, scene.K[v])
        assert (cam.depth_min, cam.depth_max) == scene.depth_range
        np.testing.assert_array_equal(io.read_pfm(out / "depth_gt" / f"{v:08d}.pfm"), scene.depths[v])
        np.testing.assert_array_equal(io.read_image(out / "images" / f"{v:08d}.png"), scene.images[v])
    last = (out / "cams" / "00000000_cam.txt").read_text().strip().splitlines()[-1].split()
    assert [float(x) for x in last] == list(scene.depth_range)


def _distance_to_surfaces(points, primitives):
    """Unsigned distance [P] from points to the nearest primitive surface (closed forms)."""
    best = np.full(len(points), np.inf)
    for prim in primitives:
        if isinstance(prim, syn.Sphere):
            dist = np.abs(np.linalg.norm(points - prim.center, axis=-1) - prim.radius)
        elif isinstance(prim, syn.Box):
            q = np.abs((points - prim.center) @ prim.rotation) - prim.half_size
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
            dist = np.abs(outside + np.minimum(q.max(axis=-1), 0.0))
        else:
            q = (points - prim.center) @ prim.rotation
            # In-plane offset beyond the patch rectangle (none for an infinite plane).
            h = np.full(2, np.inf) if prim.half_extent is None else np.asarray(prim.half_extent)
            q[:, :2] = q[:, :2] - np.clip(q[:, :2], -h, h)
            dist = np.linalg.norm(q, axis=-1)
        best = np.minimum(best, dist)
    return best


def test_surface_samples_lie_on_surfaces_and_thin(scenes):
    scene = scenes[0]
    points = syn.surface_samples(scene)
    assert points.shape == (int((scene.depths > 0).sum()), 3)
    # float32 depth rounding (~6e-8 relative at depth < 9) is the only error.
    assert _distance_to_surfaces(points, scene.primitives).max() < 2e-6
    thin = syn.surface_samples(scene, spacing=0.05, seed=1)
    voxels = np.floor(thin / 0.05).astype(np.int64)
    assert len(np.unique(voxels, axis=0)) == len(thin)  # one point per voxel
    assert len(np.unique(np.floor(points / 0.05).astype(np.int64), axis=0)) == len(thin)  # every voxel kept
    np.testing.assert_array_equal(syn.surface_samples(scene, spacing=0.05, seed=1), thin)
    sub, colors = syn.surface_samples(scene, count=1000, seed=2, with_colors=True)
    assert sub.shape == (1000, 3) and colors.shape == (1000, 3) and colors.dtype == np.uint8
    assert _distance_to_surfaces(sub, scene.primitives).max() < 2e-6


def test_make_dataset_and_cli(tmp_path):
    out = tmp_path / "synth"
    assert syn.main([str(out), "--num-scenes", "2", "--seed", "7", "--height", "32", "--width", "48",
                     "--num-views", "3"]) == 0
    assert (out / "scene_list.txt").read_text().split() == ["scene_0000", "scene_0001"]
    cfg = syn.SceneConfig(height=32, width=48, num_views=3, seed=syn.scene_seed(7, 1))
    expected = syn.make_scene(cfg)
    for v in range(3):
        np.testing.assert_array_equal(io.read_image(out / "scene_0001" / "images" / f"{v:08d}.png"), expected.images[v])
        np.testing.assert_array_equal(io.read_pfm(out / "scene_0001" / "depth_gt" / f"{v:08d}.pfm"), expected.depths[v])
    assert syn.scene_seed(7, 0) != syn.scene_seed(7, 1) != syn.scene_seed(8, 1)
    with pytest.raises(SystemExit):
        syn.main([str(out), "--height", "30"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synth"]  # no partial folder left behind


def test_make_dataset_never_writes_over_scenes_and_a_stopped_run_leaves_nothing(tmp_path, monkeypatch, capsys):
    out = tmp_path / "synth"
    syn.make_dataset(out, 1, 0, syn.SceneConfig(height=32, width=48, num_views=3))
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    # A second set into the same folder would leave scene_0001 of neither set: refused.
    with pytest.raises(SystemExit) as stop:
        syn.main([str(out), "--num-scenes", "2", "--height", "32", "--width", "48", "--num-views", "3"])
    assert stop.value.code == 2 and "exists and is not an empty folder" in capsys.readouterr().err
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before
    # A run stopped half-way (here: in its second scene) leaves no "synth2" folder at all ...
    real_write = syn.write_scene
    calls = []

    def stop_on_second(scene, path):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_write(scene, path)

    monkeypatch.setattr(syn, "write_scene", stop_on_second)
    with pytest.raises(KeyboardInterrupt):
        syn.make_dataset(tmp_path / "synth2", 3, 0, syn.SceneConfig(height=32, width=48, num_views=3))
    assert not (tmp_path / "synth2").exists()
    # ... and the next run writes the whole set from the start.
    monkeypatch.setattr(syn, "write_scene", real_write)
    dirs = syn.make_dataset(tmp_path / "synth2", 3, 0, syn.SceneConfig(height=32, width=48, num_views=3))
    assert [d.name for d in dirs] == ["scene_0000", "scene_0001", "scene_0002"] and all(d.is_dir() for d in dirs)
    assert (tmp_path / "synth2" / "scene_list.txt").read_text().split() == [d.name for d in dirs]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synth", "synth2"]


def test_reference_sample_is_the_sample_the_written_scene_reads_back(tmp_path):
    """The in-memory sample (benchmarks, tests, the quickstart) equals what the MVSNet test layout
    gives for the same view after write_scene (images through PNG, cams through text)."""
    from ds_pmnet_jax.data import layouts

    scene = syn.make_scene(syn.SceneConfig(height=32, width=40, num_views=4, seed=3, supersample=1))
    root = syn.write_scene(scene, tmp_path / "scene")
    ds = layouts.TestFolderDataset(root, num_views=3)
    index = [ref for _, ref in ds.items()].index(2)
    read = ds[index]
    mine = syn.reference_sample(scene, 2, 3)
    np.testing.assert_array_equal(mine["images"], np.asarray(read["images"]))  # PNG is lossless
    np.testing.assert_allclose(mine["K"], np.asarray(read["K"]), rtol=1e-6)
    np.testing.assert_allclose(mine["E"], np.asarray(read["E"]), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(mine["depth_range"], np.asarray(read["depth_range"]), rtol=1e-6)
    np.testing.assert_array_equal(mine["depth_gt"], np.asarray(read["depth_gt"]))
    with pytest.raises(ValueError, match="view 2 has 3 sources, 4 asked"):
        syn.reference_sample(scene, 2, 5)
