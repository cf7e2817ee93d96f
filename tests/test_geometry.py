"""Tests of ds_pmnet_jax.geometry against closed forms, a naive numpy loop, and real data."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path

from ds_pmnet_jax import geometry as g


def _look_at(center, target, up=(0.0, -1.0, 0.0)):
    """World->camera extrinsic of a camera at ``center`` looking at ``target`` (y down)."""
    center = np.asarray(center, np.float64)
    z = np.asarray(target, np.float64) - center
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ center
    return E


def _two_cameras():
    K = np.array([[80.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]])
    E_ref = _look_at((0.0, 0.0, 0.0), (0.0, 0.0, 10.0))
    E_src = _look_at((1.2, -0.3, 0.2), (0.0, 0.0, 10.0))
    return K, E_ref, E_src


# ---------------------------------------------------------------------------------------------
# Closed forms and round trips
# ---------------------------------------------------------------------------------------------


def test_project_backproject_round_trip_numpy_and_jax():
    K, E, _ = _two_cameras()
    E = _look_at((0.3, 0.1, -0.5), (0.2, 0.0, 8.0))
    rng = np.random.default_rng(0)
    pix = rng.uniform(0, 60, size=(5, 7, 2))
    depth = rng.uniform(2.0, 9.0, size=(5, 7))
    X = g.backproject(pix, depth, K, E)
    pix2, z = g.project(X, K, E)
    np.testing.assert_allclose(pix2, pix, atol=1e-9)
    np.testing.assert_allclose(z, depth, rtol=1e-12)
    Xj = g.backproject(jnp.asarray(pix, jnp.float32), jnp.asarray(depth, jnp.float32),
                       jnp.asarray(K, jnp.float32), jnp.asarray(E, jnp.float32))
    assert isinstance(Xj, jax.Array)
    np.testing.assert_allclose(np.asarray(Xj), X, rtol=1e-5, atol=1e-4)
    # Against the direct formula X = R^T (d K^-1 [x, y, 1] - t).
    homogeneous = np.concatenate([pix, np.ones_like(pix[..., :1])], -1)
    x_cam = depth[..., None] * np.einsum("ij,...j->...i", np.linalg.inv(K), homogeneous)
    X_ref = np.einsum("ji,...j->...i", E[:3, :3], x_cam - E[:3, 3])
    np.testing.assert_allclose(X, X_ref, atol=1e-9)


def test_intrinsics_per_level_and_scaling():
    K = np.array([[1000.0, 0.5, 400.0], [0.0, 990.0, 300.0], [0.0, 0.0, 1.0]])
    for level, f in [(1, 1 / 8), (2, 1 / 4), (3, 1 / 2), (4, 1.0)]:
        expected = K.copy()
        expected[:2] *= f
        np.testing.assert_array_equal(g.intrinsics_at_level(K, level), expected)
    np.testing.assert_allclose(g.scale_intrinsics(K, 0.5, 0.25)[:2], K[:2] * np.array([[0.5], [0.25]]))
    with pytest.raises(ValueError, match="level"):
        g.intrinsics_at_level(K, 5)


def test_invert_extrinsic_and_relative_pose():
    _, E_ref, E_src = _two_cameras()
    np.testing.assert_allclose(g.invert_extrinsic(E_src), np.linalg.inv(E_src), atol=1e-12)
    R, t = g.relative_pose(E_ref, E_src)
    rel = E_src @ np.linalg.inv(E_ref)
    np.testing.assert_allclose(R, rel[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, rel[:3, 3], atol=1e-12)


def test_depth_t_round_trip_and_endpoints():
    d_min, d_max = 425.0, 935.0
    d = np.linspace(d_min, d_max, 11)
    t = g.depth_to_t(d, d_min, d_max)
    assert t[0] == pytest.approx(1.0) and t[-1] == pytest.approx(0.0)
    assert np.all(np.diff(t) < 0)  # nearer is larger t
    np.testing.assert_allclose(g.t_to_depth(t, d_min, d_max), d, rtol=1e-12)
    # Linear in inverse depth.
    np.testing.assert_allclose(t, (1 / d - 1 / d_max) / (1 / d_min - 1 / d_max), rtol=1e-12)
    tj = g.depth_to_t(jnp.asarray(d, jnp.float32), d_min, d_max)
    np.testing.assert_allclose(np.asarray(tj), t, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Bilinear sampling and warping
# ---------------------------------------------------------------------------------------------


def _naive_bilinear_zeros(img, x, y):
    H, W, C = img.shape
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(C)
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= xx < W and 0 <= yy < H:
                out += wx * wy * img[yy, xx]
    return out


def test_warp_equals_naive_per_pixel_loop():
    rng = np.random.default_rng(1)
    B, D, H, W, C = 2, 3, 6, 8, 3
    K = np.array([[7.0, 0.0, 3.5], [0.0, 7.0, 2.5], [0.0, 0.0, 1.0]])
    E_ref = np.stack([_look_at((0, 0, 0), (0, 0, 5)), _look_at((0.1, 0, 0), (0, 0.2, 6))])
    E_src = np.stack([_look_at((0.6, 0.2, 0), (0, 0, 5)), _look_at((-0.5, 0.1, 0.3), (0, 0.2, 6))])
    Ks = np.stack([K, K * np.array([[0.9], [1.1], [1.0]])])
    feats = rng.normal(size=(B, H, W, C)).astype(np.float32)
    depth = rng.uniform(3.0, 8.0, size=(B, D, H, W)).astype(np.float32)
    warped, valid = g.warp_features(
        jnp.asarray(feats), jnp.asarray(depth), jnp.asarray(Ks, jnp.float32), jnp.asarray(E_ref, jnp.float32),
        jnp.asarray(Ks, jnp.float32), jnp.asarray(E_src, jnp.float32))
    warped = np.asarray(warped)
    expected = np.zeros_like(warped)
    expected_valid = np.zeros(valid.shape, bool)
    for b in range(B):
        # An independent formulation: the 4x4 projection matrices, P_src @ inv(P_ref).
        P_ref = np.eye(4)
        P_ref[:3, :4] = Ks[b] @ E_ref[b][:3]
        P_src = np.eye(4)
        P_src[:3, :4] = Ks[b] @ E_src[b][:3]
        T = P_src @ np.linalg.inv(P_ref)
        for k in range(D):
            for y in range(H):
                for x in range(W):
                    d = depth[b, k, y, x]
                    p = T @ np.array([x * d, y * d, d, 1.0])
                    u, v = p[0] / p[2], p[1] / p[2]
                    expected[b, k, y, x] = _naive_bilinear_zeros(feats[b], u, v)
                    expected_valid[b, k, y, x] = p[2] > 1e-3 and 0 <= u <= W - 1 and 0 <= v <= H - 1
    np.testing.assert_allclose(warped, expected, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(valid), expected_valid)
    assert expected_valid.mean() > 0.2  # the case exercises both inside and outside samples
    assert (~expected_valid).mean() > 0.05
    # The four taps gathered as one stack (training's form): the same values and mask.
    stacked, valid_stacked = g.warp_features(
        jnp.asarray(feats), jnp.asarray(depth), jnp.asarray(Ks, jnp.float32), jnp.asarray(E_ref, jnp.float32),
        jnp.asarray(Ks, jnp.float32), jnp.asarray(E_src, jnp.float32), stacked_taps=True)
    np.testing.assert_allclose(np.asarray(stacked), expected, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(valid_stacked), expected_valid)
    # numpy path gives the same
    warped_np, valid_np = g.warp_features(feats, depth, Ks, E_ref, Ks, E_src)
    np.testing.assert_allclose(warped_np, expected, atol=1e-5)
    np.testing.assert_array_equal(valid_np, expected_valid)
    # One plane per channel (the groups-first correlation's warp): the same values and mask.
    for block in (1, 3):  # C = 3: one channel, or all three, per gathered block
        planes, valid_planes = g.warp_feature_planes(
            jnp.asarray(feats), jnp.asarray(depth), jnp.asarray(Ks, jnp.float32), jnp.asarray(E_ref, jnp.float32),
            jnp.asarray(Ks, jnp.float32), jnp.asarray(E_src, jnp.float32), block=block)
        assert len(planes) == C and planes[0].shape == (B, D, H, W)
        np.testing.assert_allclose(np.stack(planes, axis=-1), expected, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(valid_planes), expected_valid)


def test_bilinear_sample_planes_reads_zeros_outside_by_blocks():
    """The zero-bordered block gather at the edges: points on the border, just outside it (one
    tap in), far outside, the warp's -1e4 sentinel and NaN (zeros, as the per-tap tests give),
    against the naive loop; and the image gradient against its closed form (each tap's weight
    times the cotangent, summed into the tap's pixel)."""
    rng = np.random.default_rng(5)
    B, H, W, C = 2, 5, 7, 4
    img = rng.normal(size=(B, H, W, C)).astype(np.float32)
    pts = rng.uniform(-2.5, 8.5, size=(B, 3, 9, 2)).astype(np.float32)
    pts[0, 0] = [[0, 0], [W - 1, H - 1], [-0.5, 2.25], [W - 0.5, 1.5], [3.5, -0.75], [2.25, H - 0.2],
                 [-1e4, -1e4], [np.nan, 1.0], [1e4, 2.0]]
    expected = np.zeros(pts.shape[:-1] + (C,))
    grad = np.zeros(img.shape)
    cot = rng.normal(size=expected.shape)
    for idx in np.ndindex(pts.shape[:-1]):
        x, y = pts[idx]
        if np.isnan(x) or np.isnan(y):
            continue
        expected[idx] = _naive_bilinear_zeros(img[idx[0]], x, y)
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
            for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
                if 0 <= xx < W and 0 <= yy < H:
                    grad[idx[0], yy, xx] += wx * wy * cot[idx]
    assert np.abs(expected[0, 0, 2:6]).min() > 0  # one tap in: not all zeros
    for block in (1, 2, 4):
        fn = jax.jit(lambda i, p, block=block: g.bilinear_sample_planes(i, p, block=block))
        planes, inside = fn(jnp.asarray(img), jnp.asarray(pts))
        np.testing.assert_allclose(np.stack(planes, axis=-1), expected, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(inside), (pts[..., 0] >= 0) & (pts[..., 0] <= W - 1)
                                      & (pts[..., 1] >= 0) & (pts[..., 1] <= H - 1))
        got = jax.grad(lambda i, block=block: sum(jnp.sum(q * cot[..., c]) for c, q in enumerate(
            g.bilinear_sample_planes(i, jnp.asarray(pts), block=block)[0])))(jnp.asarray(img))
        np.testing.assert_allclose(np.asarray(got), grad, atol=1e-5)
    with pytest.raises(ValueError, match="block=3 must divide the channel count 4"):
        g.bilinear_sample_planes(jnp.asarray(img), jnp.asarray(pts), block=3)


def _render_plane(K, E, H, W, n, c):
    """Ray-cast the plane n.X = c; returns (image [H,W,3], depth [H,W]) with a smooth texture."""
    pix = g.pixel_grid(H, W, dtype=np.float64)
    rays_cam = np.einsum("ij,hwj->hwi", np.linalg.inv(K), np.concatenate([pix, np.ones((H, W, 1))], -1))
    E_inv = np.linalg.inv(E)
    center = E_inv[:3, 3]
    rays = np.einsum("ij,hwj->hwi", E_inv[:3, :3], rays_cam)  # world directions, z_cam = 1 scale
    s = (c - n @ center) / (rays @ n)  # ray parameter == camera depth, since rays_cam has z = 1
    X = center + s[..., None] * rays
    # Texture on the plane: smooth sinusoids of world x, y (well resolved at this sampling).
    tex = np.stack([
        0.5 + 0.25 * np.sin(2.1 * X[..., 0]) * np.cos(1.7 * X[..., 1]),
        0.5 + 0.25 * np.sin(1.3 * X[..., 0] + 2.3 * X[..., 1]),
        0.5 + 0.25 * np.cos(2.9 * X[..., 1] - 0.7 * X[..., 0]),
    ], -1)
    return tex.astype(np.float32), s


def test_warp_synthetic_plane_reproduces_reference():
    H, W = 96, 128
    K = np.array([[110.0, 0.0, 63.5], [0.0, 110.0, 47.5], [0.0, 0.0, 1.0]])
    E_ref = _look_at((0.0, 0.0, 0.0), (0.0, 0.0, 10.0))
    E_src = _look_at((1.5, 0.4, 0.0), (0.0, 0.0, 10.0))
    n = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])  # slanted plane
    c = 9.0
    ref_img, ref_depth = _render_plane(K, E_ref, H, W, n, c)
    src_img, _ = _render_plane(K, E_src, H, W, n, c)

    def err(depth):
        warped, valid = g.warp_features(
            jnp.asarray(src_img[None]), jnp.asarray(depth[None, None], jnp.float32),
            jnp.asarray(K[None], jnp.float32), jnp.asarray(E_ref[None], jnp.float32),
            jnp.asarray(K[None], jnp.float32), jnp.asarray(E_src[None], jnp.float32))
        return np.asarray(warped[0, 0]), np.asarray(valid[0, 0])

    warped_true, valid_true = err(ref_depth)
    warped_off, valid_off = err(ref_depth * 1.1)
    both = valid_true & valid_off
    assert both.mean() > 0.5
    e_true = np.abs(warped_true - ref_img)[both].mean()
    e_off = np.abs(warped_off - ref_img)[both].mean()
    print(f"synthetic plane: L1 at true depth {e_true:.5f}, at 1.1x depth {e_off:.5f}, ratio {e_off / e_true:.1f}")
    assert e_true < 2e-3  # bilinear interpolation error of a smooth texture only
    assert e_off >= 5 * e_true


# ---------------------------------------------------------------------------------------------
# Real data: dvmvs_hololens with ground-truth depth
# ---------------------------------------------------------------------------------------------


def _grey(img):
    return img.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)


def test_warp_real_data_dvmvs_hololens():
    from ds_pmnet_jax.data import io

    root = shared_path("data", "dvmvs_hololens")
    pairs = dict(io.read_pair(root / "pair.txt"))
    refs = sorted(pairs)[::7][:12]
    assert len(refs) >= 10
    rows = []
    for ref in refs:
        src = pairs[ref][0][0]
        cam_r = io.read_cam(root / "cams" / f"{ref:08d}_cam.txt")
        cam_s = io.read_cam(root / "cams" / f"{src:08d}_cam.txt")
        img_r = _grey(io.read_image(root / "images" / f"{ref:08d}.jpg"))
        img_s = _grey(io.read_image(root / "images" / f"{src:08d}.jpg"))
        gt = io.read_pfm(root / "depth_gt" / f"{ref:08d}.pfm")
        has_gt = gt > 0
        safe = np.where(has_gt, gt, 1.0)
        args = (cam_r.intrinsic[None], cam_r.extrinsic[None], cam_s.intrinsic[None], cam_s.extrinsic[None])
        w_gt, v_gt = g.warp_features(img_s[None, ..., None], safe[None, None], *args)
        w_off, v_off = g.warp_features(img_s[None, ..., None], (safe * 1.1)[None, None], *args)
        valid = has_gt & v_gt[0, 0] & v_off[0, 0]
        assert valid.mean() > 0.2

        def norm_l1(a):  # brightness-normalised L1: subtract each image's mean over valid pixels
            return np.abs((a - a[valid].mean()) - (img_r - img_r[valid].mean()))[valid].mean()

        rows.append((ref, src, norm_l1(w_gt[0, 0, ..., 0]), norm_l1(w_off[0, 0, ..., 0]), norm_l1(img_s)))
    e_gt, e_off, e_none = (np.mean([r[k] for r in rows]) for k in (2, 3, 4))
    print("\nref src  L1@gt  L1@1.1gt  L1 no-warp (grey 0-255, mean-subtracted)")
    for r in rows:
        print(f"{r[0]:3d} {r[1]:3d}  {r[2]:6.2f}  {r[3]:7.2f}  {r[4]:7.2f}")
    print(f"mean    {e_gt:6.2f}  {e_off:7.2f}  {e_none:7.2f}   "
          f"ratios: gt/1.1gt {e_gt / e_off:.3f}, gt/no-warp {e_gt / e_none:.3f}")
    assert e_gt <= 0.85 * e_off
    assert e_gt <= 0.5 * e_none
    assert e_none >= 3 * e_gt  # the data issue's camera-consistency bar


# ---------------------------------------------------------------------------------------------
# Transformations: jit, vmap, grad, and no retracing
# ---------------------------------------------------------------------------------------------


def test_jit_vmap_grad_and_no_retrace():
    K, E_ref, E_src = _two_cameras()
    B, D, H, W, C = 2, 4, 12, 16, 5
    rng = np.random.default_rng(3)
    feats = jnp.asarray(rng.normal(size=(B, H, W, C)), jnp.float32)
    depth = jnp.asarray(rng.uniform(8, 12, size=(B, D, H, W)), jnp.float32)
    Kb = jnp.asarray(np.stack([K, K]) * np.array([1 / 4, 1 / 4, 1.0])[:, None], jnp.float32)
    Er = jnp.asarray(np.stack([E_ref, E_ref]), jnp.float32)
    Es = jnp.asarray(np.stack([E_src, E_src]), jnp.float32)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def warp(f, d, kr, er, ks, es):
        return g.warp_features(f, d, kr, er, ks, es)

    out1, _ = warp(feats, depth, Kb, Er, Kb, Es)
    out2, _ = warp(feats + 1.0, depth * 1.01, Kb, Er, Kb, Es)  # same shapes: no retrace
    assert out1.shape == (B, D, H, W, C) and not np.allclose(out1, out2)

    # vmap over an extra axis equals the loop.
    stacked = jax.vmap(lambda f: g.warp_features(f, depth, Kb, Er, Kb, Es)[0])(jnp.stack([feats, 2 * feats]))
    np.testing.assert_allclose(np.asarray(stacked[1]), 2 * np.asarray(out1), rtol=1e-4, atol=1e-4)

    # Gradients w.r.t. features and depth are finite and non-zero; check d/dfeat numerically.
    def loss(f, d):
        w, v = g.warp_features(f, d, Kb, Er, Kb, Es)
        return jnp.sum(jnp.where(v[..., None], w, 0.0) ** 2)

    gf, gd = jax.grad(loss, argnums=(0, 1))(feats, depth)

    def loss_planes(f, d):
        planes, v = g.warp_feature_planes(f, d, Kb, Er, Kb, Es)
        return jnp.sum(jnp.where(v[..., None], jnp.stack(planes, axis=-1), 0.0) ** 2)

    def loss_stacked(f, d):
        w, v = g.warp_features(f, d, Kb, Er, Kb, Es, stacked_taps=True)
        return jnp.sum(jnp.where(v[..., None], w, 0.0) ** 2)

    # The per-channel-plane warp and the stacked taps have the same gradients (their gathers'
    # transposes are scatters: one per channel, one for the four taps).
    for other in (loss_planes, loss_stacked):
        for a, b in zip(jax.grad(other, argnums=(0, 1))(feats, depth), (gf, gd)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
    # And with border padding (the propagation's reads), values and both gradients.
    coords = jnp.asarray(rng.uniform(-2.0, W + 1.0, size=(B, D, H, W, 2)), jnp.float32)

    def sampled(f, c, stacked_taps):
        return jnp.sum(jnp.sin(g.bilinear_sample_batch(f, c, padding="border", stacked_taps=stacked_taps)[0]))

    np.testing.assert_allclose(float(sampled(feats, coords, True)), float(sampled(feats, coords, False)), rtol=1e-5)
    for a, b in zip(*(jax.grad(sampled, argnums=(0, 1))(feats, coords, s) for s in (True, False))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
    assert np.all(np.isfinite(gf)) and np.all(np.isfinite(gd))
    assert np.abs(gf).sum() > 0 and np.abs(gd).sum() > 0
    direction = jnp.asarray(rng.normal(size=depth.shape), jnp.float32)
    h = 1e-3
    fd = (loss(feats, depth + h * direction) - loss(feats, depth - h * direction)) / (2 * h)
    np.testing.assert_allclose(float(jnp.sum(gd * direction)), float(fd), rtol=2e-2)

    for fn, args in [
        (g.depth_to_t, (depth, 8.0, 12.0)),
        (g.t_to_depth, (depth / 20.0, 8.0, 12.0)),
        (lambda p, d: g.backproject(p, d, Kb[0], Er[0]), (jnp.ones((3, 2)), jnp.ones(3) * 4)),
        (lambda x: g.project(x, Kb[0], Es[0])[0], (jnp.ones((3, 3)) * 5,)),
        (lambda k: g.intrinsics_at_level(k, 2), (Kb[0],)),
        (lambda e: g.invert_extrinsic(e), (Er[0],)),
    ]:
        ref = fn(*args)
        jitted = jax.jit(fn)(*args)
        np.testing.assert_allclose(np.asarray(jitted), np.asarray(ref), rtol=1e-6)
        first = jax.tree_util.tree_leaves(args)[0]
        batched = jax.vmap(lambda a, *rest: fn(a, *rest), in_axes=(0,) + (None,) * (len(args) - 1))(
            jnp.stack([first, first]), *args[1:])
        np.testing.assert_allclose(np.asarray(batched[0]), np.asarray(ref), rtol=1e-6)
        grad = jax.grad(lambda a: jnp.sum(fn(a, *args[1:])))(first)
        assert np.all(np.isfinite(np.asarray(grad)))
