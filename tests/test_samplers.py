"""Tests of ds_pmnet_jax.samplers against scipy, closed forms, OpenCV and statistics."""

import math

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.ndimage
import scipy.stats

from ds_pmnet_jax import samplers as s

SQRT2 = math.sqrt(2.0)


# ---------------------------------------------------------------------------------------------
# Laplace mixture
# ---------------------------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")  # float32 density
@pytest.mark.parametrize("alpha,sigma,loc", [((0.7, 0.3), (1.0, 3.5), 0.0), ((0.2, 0.8), (1.0, 40.0), 2.5)])
def test_mixture_density_integrates_to_one(alpha, sigma, loc):
    a, sg = jnp.asarray(alpha), jnp.asarray(sigma)
    pdf = lambda z: float(jnp.exp(s.mixture_log_prob(jnp.float32(z), a, sg, loc)))
    # Split at the kink so quad sees smooth pieces.
    left, _ = scipy.integrate.quad(pdf, -np.inf, loc, limit=200)
    right, _ = scipy.integrate.quad(pdf, loc, np.inf, limit=200)
    assert left + right == pytest.approx(1.0, abs=1e-5)
    # The mixture CDF is the integral of the density.
    for z in (loc - 3.0, loc - 0.4, loc + 0.9, loc + 7.0):
        if z < loc:
            expected = scipy.integrate.quad(pdf, -np.inf, z, limit=200)[0]
        else:
            expected = left + scipy.integrate.quad(pdf, loc, z, limit=200)[0]
        assert float(s.mixture_cdf(jnp.float32(z), a, sg, loc)) == pytest.approx(expected, abs=1e-5)


def test_single_component_matches_scipy_laplace():
    sigma, loc = 2.3, -0.7
    ref = scipy.stats.laplace(loc=loc, scale=sigma / SQRT2)
    z = np.linspace(-12, 12, 97)
    np.testing.assert_allclose(np.asarray(s.laplace_log_prob(jnp.asarray(z), sigma, loc)), ref.logpdf(z),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(s.laplace_cdf(jnp.asarray(z), sigma, loc)), ref.cdf(z), atol=1e-6)
    p = np.linspace(0.001, 0.999, 57)
    np.testing.assert_allclose(np.asarray(s.laplace_quantile(jnp.asarray(p), sigma, loc)), ref.ppf(p),
                               rtol=1e-5, atol=1e-5)
    # A one-component mixture (alpha = (1, 0)) is the same distribution.
    mix = s.mixture_log_prob(jnp.asarray(z), jnp.asarray([1.0, 0.0]), jnp.asarray([sigma, 5.0]), loc)
    np.testing.assert_allclose(np.asarray(mix), ref.logpdf(z), rtol=1e-5, atol=1e-5)
    r = 1.7
    assert float(s.laplace_interval_prob(r, sigma)) == pytest.approx(ref.cdf(loc + r) - ref.cdf(loc - r), abs=1e-6)


def test_cdf_of_quantile_is_identity():
    p = jnp.linspace(1e-4, 1 - 1e-4, 1001)
    for sigma, loc in [(1.0, 0.0), (0.05, 3.0), (250.0, -10.0)]:
        np.testing.assert_allclose(np.asarray(s.laplace_cdf(s.laplace_quantile(p, sigma, loc), sigma, loc)),
                                   np.asarray(p), atol=2e-6)


def test_mixture_interval_prob_and_visibility_closed_form():
    alpha = jnp.asarray([[0.6, 0.4], [0.1, 0.9]])
    sigma = jnp.asarray([[1.0, 2.0], [1.0, 9.0]])
    R = 1.0
    p1 = 1 - np.exp(-SQRT2 * R / np.asarray(sigma))
    mass = (np.asarray(alpha) * p1).sum(-1)
    np.testing.assert_allclose(np.asarray(s.mixture_interval_prob(R, alpha, sigma)), mass, rtol=1e-6)
    squared_mass = (np.asarray(alpha) * p1**2).sum(-1)
    np.testing.assert_allclose(np.asarray(s.visibility(alpha, sigma, R)), squared_mass, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s.visibility(alpha, sigma, R, squared=False)), mass, rtol=1e-6)
    # The interval probability equals a CDF difference of the mixture.
    diff = s.mixture_cdf(jnp.full((2,), R), alpha, sigma) - s.mixture_cdf(jnp.full((2,), -R), alpha, sigma)
    np.testing.assert_allclose(np.asarray(s.mixture_interval_prob(R, alpha, sigma)), np.asarray(diff), atol=1e-6)


def test_nll_and_gradient_finite_at_extremes():
    z = jnp.asarray([0.0, 1e-6, -3.0, 1e3, -1e5, 1e6, -1e6])
    for sigma2 in (1.0 + 1e-6, 10.0, 1e4):
        alpha = jnp.asarray([0.5, 0.5])
        sigma = jnp.asarray([1.0, sigma2])
        nll = jax.vmap(lambda zz: s.mixture_nll(zz, alpha, sigma))(z)
        assert np.all(np.isfinite(nll))
        # Far in the tail the wide component dominates: NLL ~ log(sqrt2 s2 / a2) + sqrt2 |z| / s2.
        expected_tail = math.log(SQRT2 * sigma2 / 0.5) + SQRT2 * 1e6 / sigma2
        assert float(nll[-1]) == pytest.approx(expected_tail, rel=1e-5)
        grads = jax.vmap(jax.grad(lambda zz, a, sg: s.mixture_nll(zz, jax.nn.softmax(a), sg), argnums=(0, 1, 2)),
                         in_axes=(0, None, None))(z, jnp.asarray([0.3, -0.2]), sigma)
        for gr in grads:
            assert np.all(np.isfinite(np.asarray(gr)))
    # Extreme mixture weights as well.
    g_alpha = jax.grad(lambda a: s.mixture_nll(1e6, jax.nn.softmax(a), jnp.asarray([1.0, 1e4])))(
        jnp.asarray([30.0, -30.0]))
    assert np.all(np.isfinite(np.asarray(g_alpha)))


# ---------------------------------------------------------------------------------------------
# Perturbation
# ---------------------------------------------------------------------------------------------


def _bin_edges(eps, num):
    p_in = 1 - math.exp(-SQRT2 * eps)
    c = (1 - p_in) / 2 + np.arange(num + 1) / num * p_in
    return scipy.stats.laplace(scale=1 / SQRT2).ppf(c), p_in


@pytest.mark.parametrize("eps,num", [(2.0, 16), (2.0, 8), (1.0, 8), (3.0, 5)])
def test_laplace_perturbation_range_mass_and_spread(eps, num):
    rng = np.random.default_rng(0)
    mu = jnp.asarray(rng.uniform(0.2, 0.8, size=(2, 5, 6)), jnp.float32)  # away from the clamp
    sigma_t = jnp.asarray(rng.uniform(1e-3, 2e-2, size=(2, 5, 6)), jnp.float32)
    hyps = np.asarray(s.laplace_perturbation(mu, sigma_t, eps, num))
    assert hyps.shape == (2, num, 5, 6)
    mu_n, sg_n = np.asarray(mu)[:, None], np.asarray(sigma_t)[:, None]
    assert np.all(hyps >= mu_n - eps * sg_n - 1e-6) and np.all(hyps <= mu_n + eps * sg_n + 1e-6)
    assert np.all((hyps >= 0) & (hyps <= 1))
    assert np.all(np.diff(hyps, axis=1) > 0)
    # Equal mass per bin, checked with our cdf; each hypothesis is the mean of its bin's edges.
    edges, p_in = _bin_edges(eps, num)
    assert edges[0] == pytest.approx(-eps, rel=1e-6) and edges[-1] == pytest.approx(eps, rel=1e-6)
    masses = np.diff(np.asarray(s.laplace_cdf(jnp.asarray(edges, jnp.float32), 1.0)))
    np.testing.assert_allclose(masses, p_in / num, atol=2e-6)
    q = np.asarray(s.laplace_bin_offsets(eps, num))
    np.testing.assert_allclose(q, 0.5 * (edges[:-1] + edges[1:]), atol=2e-5)
    # Spread is proportional to sigma_t: (hyp - mu) / sigma_t is the same q everywhere.
    np.testing.assert_allclose((hyps - mu_n) / sg_n, np.broadcast_to(q[None, :, None, None], hyps.shape), atol=5e-4)
    doubled = np.asarray(s.laplace_perturbation(mu, 2 * sigma_t, eps, num))
    np.testing.assert_allclose(doubled - mu_n, 2 * (hyps - mu_n), atol=1e-6)


def test_perturbation_clamps_to_unit_interval():
    mu = jnp.asarray([[[0.0, 1.0, 0.5]]])
    sig = jnp.asarray([[[0.3, 0.3, 1.0]]])
    for hyps in (s.laplace_perturbation(mu, sig, 2.0, 8), s.uniform_perturbation(mu, 0.6, 8)):
        h = np.asarray(hyps)
        assert h.min() == 0.0 and h.max() == 1.0 and np.all((h >= 0) & (h <= 1))


def test_uniform_perturbation_is_bin_midpoints():
    mu = jnp.full((1, 2, 3), 0.5)
    half = 0.04
    hyps = np.asarray(s.uniform_perturbation(mu, half, 8))[0, :, 0, 0]
    edges = np.linspace(0.5 - half, 0.5 + half, 9)
    np.testing.assert_allclose(hyps, 0.5 * (edges[:-1] + edges[1:]), atol=1e-7)
    np.testing.assert_allclose(np.diff(hyps), 2 * half / 8, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# Stratified initialisation
# ---------------------------------------------------------------------------------------------


def test_stratified_init_one_per_interval_and_uniform():
    num = 48
    t = np.asarray(s.stratified_init(jax.random.key(0), (2, 30, 40), num))
    assert t.shape == (2, num, 30, 40)
    idx = np.floor(t * num).astype(int)
    np.testing.assert_array_equal(idx, np.broadcast_to(np.arange(num)[None, :, None, None], t.shape))
    assert np.all((t >= 0) & (t < 1))
    same = np.asarray(s.stratified_init(jax.random.key(0), (2, 30, 40), num))
    other = np.asarray(s.stratified_init(jax.random.key(1), (2, 30, 40), num))
    np.testing.assert_array_equal(t, same)
    assert np.mean(t == other) < 1e-3
    within = (t * num - np.arange(num)[None, :, None, None]).ravel()
    ks = scipy.stats.kstest(within, "uniform")
    print(f"KS statistic {ks.statistic:.5f}, p = {ks.pvalue:.3f} over {within.size} positions")
    assert ks.pvalue > 0.01
    # A deliberately skewed sample fails the same test, so the check has power.
    assert scipy.stats.kstest(within**1.05, "uniform").pvalue < 0.01


def test_stratified_from_uniform_matches_patchmatchnet_formula():
    rng = np.random.default_rng(5)
    u = rng.random((1, 48, 4, 5), dtype=np.float32)
    d_min, d_max = np.float32(425.0), np.float32(935.0)
    inv_min, inv_max = 1 / d_min, 1 / d_max
    ref = 1 / (inv_max + (u + np.arange(48, dtype=np.float32)[:, None, None]) / 48 * (inv_min - inv_max))
    from ds_pmnet_jax import geometry
    t = s.stratified_from_uniform(jnp.asarray(u))
    np.testing.assert_allclose(np.asarray(geometry.t_to_depth(t, d_min, d_max)), ref, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Propagation: ring offsets and the flow gather
# ---------------------------------------------------------------------------------------------


def test_ring_offsets_pattern():
    off = s.ring_offsets((2, 4))
    assert off.shape == (16, 2)
    assert len({tuple(o) for o in off}) == 16
    np.testing.assert_array_equal(np.abs(off[:8]).max(1), 2)
    np.testing.assert_array_equal(np.abs(off[8:]).max(1), 4)
    np.testing.assert_array_equal(off[:8].sum(0), 0)  # symmetric ring
    np.testing.assert_array_equal(off[0], (-2, -2))
    np.testing.assert_array_equal(off[3], (-2, 0))


def test_flow_gather_integer_offsets_shift_with_border_clamp():
    rng = np.random.default_rng(2)
    field = rng.normal(size=(2, 9, 11)).astype(np.float32)
    off = s.ring_offsets((1, 3))
    out = np.asarray(s.flow_gather(jnp.asarray(field), jnp.asarray(off)[None, :, None, None, :]))
    H, W = field.shape[1:]
    ys, xs = np.mgrid[0:H, 0:W]
    for m, (dx, dy) in enumerate(off.astype(int)):
        expected = field[:, np.clip(ys + dy, 0, H - 1), np.clip(xs + dx, 0, W - 1)]
        np.testing.assert_allclose(out[:, m], expected, atol=1e-6)


def test_flow_gather_fractional_offsets_match_scipy():
    rng = np.random.default_rng(4)
    B, M, H, W = 2, 5, 10, 13
    field = rng.normal(size=(B, H, W)).astype(np.float32)
    off = rng.uniform(-4, 4, size=(B, M, H, W, 2)).astype(np.float32)
    out = np.asarray(s.flow_gather(jnp.asarray(field), jnp.asarray(off)))
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    for b in range(B):
        for m in range(M):
            xq = np.clip(xs + off[b, m, ..., 0], 0, W - 1)
            yq = np.clip(ys + off[b, m, ..., 1], 0, H - 1)
            ref = scipy.ndimage.map_coordinates(field[b], [yq, xq], order=1, mode="nearest")
            np.testing.assert_allclose(out[b, m], ref, atol=1e-5)


def test_flow_channels_round_trip_neighbour_major():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(2, 4, 5, 6)).astype(np.float32)  # [B, H, W, 2M], M = 3
    flow = np.asarray(s.flow_from_channels(jnp.asarray(x)))
    assert flow.shape == (2, 3, 4, 5, 2)
    for m in range(3):
        np.testing.assert_array_equal(flow[:, m, ..., 0], x[..., 2 * m])  # channel 2i: x of neighbour i
        np.testing.assert_array_equal(flow[:, m, ..., 1], x[..., 2 * m + 1])
    np.testing.assert_array_equal(np.asarray(s.flow_to_channels(jnp.asarray(flow))), x)
    with pytest.raises(ValueError, match="even"):
        s.flow_from_channels(jnp.zeros((1, 2, 2, 3)))


def test_read_at_neighbour_positions_is_the_flow_gather():
    rng = np.random.default_rng(8)
    field = jnp.asarray(rng.normal(size=(2, 6, 7, 3)), jnp.float32)
    off = jnp.asarray(rng.uniform(-3, 3, (2, 4, 6, 7, 2)), jnp.float32)
    pos = s.neighbour_positions(off)
    ys, xs = np.mgrid[0:6, 0:7]
    np.testing.assert_array_equal(np.asarray(pos), np.stack([xs, ys], -1).astype(np.float32) + np.asarray(off))
    got = np.asarray(s.read_at(field, pos))  # [B, M, H, W, C]
    for c in range(3):
        np.testing.assert_array_equal(got[..., c], np.asarray(s.flow_gather(field[..., c], off)))
    zeros = np.asarray(s.read_at(field, pos + 100.0, padding="zeros"))
    np.testing.assert_array_equal(zeros, 0.0)


def test_expected_index():
    prob = jax.nn.softmax(jnp.asarray(np.random.default_rng(9).normal(size=(2, 5, 3, 4)), jnp.float32), axis=1)
    want = np.einsum("k,bkhw->bhw", np.arange(5.0), np.asarray(prob, np.float64))
    np.testing.assert_allclose(np.asarray(s.expected_index(prob)), want, rtol=1e-6)


@pytest.mark.parametrize("before,after", [(1, 2), (2, 2), (0, 0), (3, 1)])
def test_window_mass_sums_the_window_with_zeros_outside(before, after):
    rng = np.random.default_rng(before * 10 + after)
    prob = jax.nn.softmax(jnp.asarray(rng.normal(size=(2, 6, 3, 4)) * 2, jnp.float32), axis=1)
    centre = rng.integers(0, 6, size=(2, 3, 4))
    centre[0, 0, :2] = (0, 5)  # windows that run over both ends
    out = np.asarray(s.window_mass(prob, jnp.asarray(centre), before, after))
    p = np.asarray(prob, np.float64)
    for b, y, x in np.ndindex(centre.shape):
        c = centre[b, y, x]
        want = p[b, max(c - before, 0):c + after + 1, y, x].sum()
        np.testing.assert_allclose(out[b, y, x], want, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Upsampling
# ---------------------------------------------------------------------------------------------


def test_upsampling_matches_opencv():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(2, 7, 9)).astype(np.float32)
    near = np.asarray(s.upsample_nearest(jnp.asarray(x), 2))
    bil = np.asarray(s.upsample_bilinear(jnp.asarray(x), 2))
    for b in range(2):
        np.testing.assert_array_equal(near[b], cv2.resize(x[b], (18, 14), interpolation=cv2.INTER_NEAREST))
        np.testing.assert_allclose(bil[b], cv2.resize(x[b], (18, 14), interpolation=cv2.INTER_LINEAR), atol=1e-5)
    # Trailing channel axes are carried along.
    xc = rng.normal(size=(1, 4, 5, 3)).astype(np.float32)
    bc = np.asarray(s.upsample_bilinear(jnp.asarray(xc), 4))
    np.testing.assert_allclose(bc[0], cv2.resize(xc[0], (20, 16), interpolation=cv2.INTER_LINEAR), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(s.upsample_nearest(jnp.asarray(xc), 2))[0, ::2, ::2], xc[0])


# ---------------------------------------------------------------------------------------------
# Transformations: jit, vmap, grad, and no retrace
# ---------------------------------------------------------------------------------------------


def _public_cases():
    rng = np.random.default_rng(7)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    mu = f32(rng.uniform(0.2, 0.8, (2, 6, 7)))
    sig = f32(rng.uniform(0.01, 0.05, (2, 6, 7)))
    alpha = jax.nn.softmax(f32(rng.normal(size=(2, 6, 7, 2))))
    sigma = f32(1.0 + rng.uniform(0, 3, (2, 6, 7, 2)))
    z = f32(rng.normal(size=(2, 6, 7)) * 3)
    field = f32(rng.normal(size=(2, 6, 7)))
    offs = f32(rng.uniform(-2, 2, (2, 3, 6, 7, 2)))
    u = f32(rng.uniform(size=(2, 8, 6, 7)))
    return {
        "mixture_log_prob": (lambda z: s.mixture_log_prob(z, alpha, sigma), z),
        "mixture_nll": (lambda z: s.mixture_nll(z, alpha, sigma), z),
        "mixture_cdf": (lambda z: s.mixture_cdf(z, alpha, sigma), z),
        "laplace_quantile": (lambda p: s.laplace_quantile(p, 2.0, 0.1), jax.nn.sigmoid(z)),
        "mixture_interval_prob": (lambda sg: s.mixture_interval_prob(1.0, alpha, sg), sigma),
        "visibility": (lambda sg: s.visibility(alpha, sg, 1.0), sigma),
        "laplace_perturbation": (lambda m: s.laplace_perturbation(m, sig, 2.0, 8), mu),
        "uniform_perturbation": (lambda m: s.uniform_perturbation(m, 0.02, 8), mu),
        "stratified_from_uniform": (s.stratified_from_uniform, u),
        "flow_gather": (lambda o: s.flow_gather(field, o), offs),
        "flow_gather_field": (lambda f: s.flow_gather(f, offs), field),
        "read_at": (lambda o: s.read_at(field[..., None], s.neighbour_positions(o)), offs),
        "expected_index": (lambda x: s.expected_index(jax.nn.softmax(x, axis=1)), u),
        "window_mass": (lambda x: s.window_mass(jax.nn.softmax(x, axis=1), jnp.full((2, 6, 7), 3), 1, 2), u),
        "upsample_nearest": (s.upsample_nearest, field),
        "upsample_bilinear": (s.upsample_bilinear, field),
        "sort_hypotheses": (s.sort_hypotheses, u),
    }


@pytest.mark.parametrize("name", sorted(_public_cases()))
def test_public_functions_jit_vmap_grad(name):
    fn, x = _public_cases()[name]
    eager = fn(x)
    traced = chex.assert_max_traces(fn, n=1)
    jitted = jax.jit(traced)
    np.testing.assert_allclose(np.asarray(jitted(x)), np.asarray(eager), rtol=1e-5, atol=1e-6)
    jitted(x * 0.99)  # a second call with the same shape must not retrace
    batched = jax.vmap(fn)(jnp.stack([x, x]))
    np.testing.assert_allclose(np.asarray(batched[1]), np.asarray(eager), rtol=1e-5, atol=1e-6)
    grad = jax.grad(lambda a: jnp.sum(fn(a)))(x)
    assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.parametrize("num", range(1, 13))
def test_sorting_network_sorts_every_binary_input(num):
    # The 0-1 principle: a comparator network that sorts all 2^n binary inputs sorts everything.
    bits = (np.arange(2**num)[:, None] >> np.arange(num)[None]) & 1
    out = bits.copy()
    for i, j in s.sorting_network(num):
        assert 0 <= i < j < num
        out[:, i], out[:, j] = np.minimum(out[:, i], out[:, j]), np.maximum(out[:, i], out[:, j])
    np.testing.assert_array_equal(out, np.sort(bits, axis=1))
    # Layer by layer, each layer's pairs applied at once (as sort_hypotheses applies them): no
    # input may be in two pairs of one layer.
    out = bits.copy()
    for layer in s.sorting_network_layers(num):
        touched = [k for pair in layer for k in pair]
        assert len(touched) == len(set(touched))
        i, j = np.array(layer).T
        out[:, i], out[:, j] = np.minimum(out[:, i], out[:, j]), np.maximum(out[:, i], out[:, j])
    np.testing.assert_array_equal(out, np.sort(bits, axis=1))


@pytest.mark.parametrize("num", [2, 7, 16, 24, 33, 48])
def test_sort_hypotheses_values_and_gradient_match_sort(num):
    rng = np.random.default_rng(num)
    t = rng.uniform(size=(2, num, 5, 6)).astype(np.float32)
    t[0, :2] = 1.0  # ties (the clamp at d_min makes them) sort to equal values
    np.testing.assert_array_equal(np.asarray(jax.jit(s.sort_hypotheses)(t)), np.sort(t, axis=1))
    # With ties, the cotangents go where a stable sort sends them (numpy's stable argsort), so
    # the tied inputs' cotangents are not mixed.
    w = rng.normal(size=t.shape).astype(np.float32)
    expected = np.empty_like(t)
    np.put_along_axis(expected, np.argsort(t, axis=1, kind="stable"), w, axis=1)
    np.testing.assert_array_equal(np.asarray(jax.grad(lambda x: jnp.sum(w * s.sort_hypotheses(x)))(t)), expected)
    # With distinct values, each output place passes its cotangent to the input that lands there.
    t = np.argsort(rng.uniform(size=(2, num, 5, 6)), axis=1).astype(np.float32) / num
    w = rng.normal(size=t.shape).astype(np.float32)
    grad = jax.grad(lambda x: jnp.sum(w * s.sort_hypotheses(x)))(jnp.asarray(t))
    expected = np.empty_like(t)
    np.put_along_axis(expected, np.argsort(t, axis=1), w, axis=1)
    np.testing.assert_allclose(np.asarray(grad), expected, rtol=0, atol=0)
    assert len(s.sorting_network(16)) == 63
    assert [len(s.sorting_network_layers(n)) for n in (16, 24, 32)] == [10, 15, 15]


@pytest.mark.parametrize("num", [2, 7, 16, 24])
def test_hypothesis_order_is_a_stable_argsort_and_apply_order_sorts_with_sorts_gradient(num):
    rng = np.random.default_rng(100 + num)
    t = rng.uniform(size=(2, num, 5, 6)).astype(np.float32)
    t[0, : num // 2] = 1.0  # ties (the clamp at d_min makes them)
    t[1, -1] = t[1, 0]
    order, rank = s.hypothesis_order(jnp.asarray(t))
    stable = np.argsort(t, axis=1, kind="stable")
    np.testing.assert_array_equal(order, stable)
    inverse = np.empty_like(stable)
    np.put_along_axis(inverse, stable, np.arange(num)[None, :, None, None], axis=1)
    np.testing.assert_array_equal(rank, inverse)
    np.testing.assert_array_equal(s.apply_order(jnp.asarray(t), order, rank), np.sort(t, axis=1))
    # The gradient is jnp.sort's (ties included: a stable sort's routing), and on a volume with
    # a trailing channel axis each place's cotangent goes back to the entry placed there.
    w = rng.normal(size=t.shape).astype(np.float32)
    np.testing.assert_array_equal(jax.grad(lambda x: jnp.sum(w * s.apply_order(x, order, rank)))(jnp.asarray(t)),
                                  jax.grad(lambda x: jnp.sum(w * jnp.sort(x, axis=1)))(jnp.asarray(t)))
    x = rng.normal(size=t.shape + (3,)).astype(np.float32)
    g = rng.normal(size=x.shape).astype(np.float32)
    y, vjp = jax.vjp(lambda a: s.apply_order(a, order[..., None], rank[..., None], 1), jnp.asarray(x))
    np.testing.assert_array_equal(y, np.take_along_axis(x, stable[..., None], axis=1))
    expected = np.zeros_like(x)
    np.put_along_axis(expected, stable[..., None].repeat(3, axis=-1), g, axis=1)
    np.testing.assert_array_equal(vjp(jnp.asarray(g))[0], expected)


def test_sort_hypotheses_compiles_to_one_minimum_and_maximum_per_layer():
    # XLA:CPU makes no multi-output loops: the network written plane by plane compiled to one
    # loop per output plane, each recomputing the comparators its plane depends on (thousands of
    # them at D = 32), which raised the port's compile peak at 800x600 by about 180 MiB.
    for num in (16, 32):
        hlo = jax.jit(s.sort_hypotheses).lower(jnp.zeros((1, num, 8, 8))).compile().as_text()
        layers = len(s.sorting_network_layers(num))
        counts = (hlo.count(" minimum("), hlo.count(" maximum("))
        assert all(1 <= c <= layers for c in counts), (num, layers, counts)


def test_stratified_init_jitted_and_batched():
    f = jax.jit(chex.assert_max_traces(lambda k: s.stratified_init(k, (1, 4, 5), 16), n=1))
    a, b = f(jax.random.key(3)), f(jax.random.key(4))
    assert not np.allclose(a, b)
    keys = jax.random.split(jax.random.key(0), 3)
    batched = jax.vmap(lambda k: s.stratified_init(k, (1, 4, 5), 16))(keys)
    assert batched.shape == (3, 1, 16, 4, 5)
    np.testing.assert_array_equal(np.asarray(batched[1]), np.asarray(s.stratified_init(keys[1], (1, 4, 5), 16)))
