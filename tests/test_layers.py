"""Tests of ds_pmnet_jax.layers against explicit numpy loops written in PyTorch's layouts.

The references take NCHW inputs and OIHW / OIDHW / [in, out, kH, kW] weights, exactly as
``torch.nn`` stores them, so every test also checks the layout mapping documented in the
module (HWIO = OIHW.transpose(2, 3, 1, 0), etc.) and the padding/stride/dilation semantics.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ds_pmnet_jax import layers

EPS = 1e-5


def _ref_conv2d(x, w, stride, pad, dil, bias=None):
    """torch.nn.functional.conv2d by loops: x [B, C, H, W], w [O, C, kH, kW]."""
    b, c, h, wd = x.shape
    o, _, kh, kw = w.shape
    xp = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    ho = (h + 2 * pad - dil * (kh - 1) - 1) // stride + 1
    wo = (wd + 2 * pad - dil * (kw - 1) - 1) // stride + 1
    out = np.zeros((b, o, ho, wo), np.float64)
    for i in range(ho):
        for j in range(wo):
            for ky in range(kh):
                for kx in range(kw):
                    tap = xp[:, :, i * stride + ky * dil, j * stride + kx * dil]  # [B, C]
                    out[:, :, i, j] += tap @ w[:, :, ky, kx].T
    if bias is not None:
        out += bias[None, :, None, None]
    return out


def _ref_conv3d(x, w, stride, pad):
    """conv3d by loops: x [B, C, D, H, W], w [O, C, kD, kH, kW]; stride and pad an int or one per axis."""
    b, c, d, h, wd = x.shape
    o, _, kd, kh, kw = w.shape
    st = (stride,) * 3 if isinstance(stride, int) else tuple(stride)
    pd = (pad,) * 3 if isinstance(pad, int) else tuple(pad)
    xp = np.pad(x, ((0, 0), (0, 0)) + tuple((p, p) for p in pd))
    dims = [(n + 2 * p - k) // s + 1 for n, k, s, p in zip((d, h, wd), (kd, kh, kw), st, pd)]
    out = np.zeros((b, o, *dims), np.float64)
    for z in range(dims[0]):
        for i in range(dims[1]):
            for j in range(dims[2]):
                patch = xp[:, :, z * st[0]:z * st[0] + kd, i * st[1]:i * st[1] + kh, j * st[2]:j * st[2] + kw]
                out[:, :, z, i, j] = np.einsum("bcdhw,ocdhw->bo", patch, w)
    return out


def _ref_conv_transpose2d(x, w, stride, pad, out_pad, dil):
    """conv_transpose2d by scattering: x [B, Cin, H, W], w [Cin, Cout, kH, kW]."""
    b, cin, h, wd = x.shape
    _, cout, kh, kw = w.shape
    ho = (h - 1) * stride - 2 * pad + dil * (kh - 1) + out_pad + 1
    wo = (wd - 1) * stride - 2 * pad + dil * (kw - 1) + out_pad + 1
    full = np.zeros((b, cout, ho + 2 * pad + kh * dil, wo + 2 * pad + kw * dil), np.float64)
    for i in range(h):
        for j in range(wd):
            for ky in range(kh):
                for kx in range(kw):
                    full[:, :, i * stride + ky * dil, j * stride + kx * dil] += x[:, :, i, j] @ w[:, :, ky, kx]
    return full[:, :, pad:pad + ho, pad:pad + wo]


def _ref_bn(x, gamma, beta, mean, var, channel_axis=1):
    shape = [1] * x.ndim
    shape[channel_axis] = -1
    r = lambda a: np.reshape(a, shape)  # noqa: E731
    return (x - r(mean)) / np.sqrt(r(var) + EPS) * r(gamma) + r(beta)


def _bn_vars(rng, n):
    return (rng.uniform(0.5, 1.5, n), rng.normal(0, 0.3, n), rng.normal(0, 0.5, n), rng.uniform(0.2, 2.0, n))


def _nchw(a):
    return np.asarray(a, np.float64).transpose(0, 3, 1, 2)


@pytest.mark.parametrize(
    "cls,kernel,stride,padding,dilation",
    [
        (layers.ConvBnReLU, 3, 1, 1, 1),
        (layers.ConvBnReLU, 5, 2, 2, 1),
        (layers.ConvBnReLU, 3, 1, None, 2),  # None -> dilation * (k - 1) // 2 = 2
        (layers.ConvBn, 3, 2, 1, 1),
        (layers.ConvBnLeakyReLU, 1, 1, 0, 1),
        (layers.ConvBnLeakyReLU, 3, 1, 3, 3),
    ],
)
def test_conv_bn_blocks_match_torch_loops(cls, kernel, stride, padding, dilation):
    rng = np.random.default_rng(kernel * 100 + stride * 10 + dilation)
    cin, cout = 3, 5
    x = rng.normal(size=(2, 9, 11, cin)).astype(np.float32)  # odd sizes exercise the stride arithmetic
    w_torch = rng.normal(0, 0.3, (cout, cin, kernel, kernel)).astype(np.float32)
    gamma, beta, mean, var = _bn_vars(rng, cout)

    module = cls(cout, kernel, stride, padding, dilation)
    variables = module.init(jax.random.key(0), jnp.asarray(x))
    assert variables["params"]["conv"]["kernel"].shape == (kernel, kernel, cin, cout)
    assert "bias" not in variables["params"]["conv"]
    assert set(variables["params"]["bn"]) == {"scale", "bias"}
    assert set(variables["batch_stats"]["bn"]) == {"mean", "var"}
    variables = {
        "params": {"conv": {"kernel": w_torch.transpose(2, 3, 1, 0)},
                   "bn": {"scale": gamma.astype(np.float32), "bias": beta.astype(np.float32)}},
        "batch_stats": {"bn": {"mean": mean.astype(np.float32), "var": var.astype(np.float32)}},
    }
    got = np.asarray(module.apply(variables, jnp.asarray(x), train=False))

    pad = dilation * (kernel - 1) // 2 if padding is None else padding
    pre = _ref_bn(_ref_conv2d(_nchw(x), w_torch.astype(np.float64), stride, pad, dilation), gamma, beta, mean, var)
    if cls is layers.ConvBnReLU:
        want = np.maximum(pre, 0)
    elif cls is layers.ConvBnLeakyReLU:
        want = np.where(pre > 0, pre, 0.01 * pre)
    else:
        want = pre
    assert got.shape == want.transpose(0, 2, 3, 1).shape
    np.testing.assert_allclose(got, want.transpose(0, 2, 3, 1), rtol=1e-4, atol=1e-4)
    if cls is layers.ConvBn:
        assert (got < 0).any()  # no activation


def test_conv_helper_with_bias_matches_torch_loop():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1, 7, 8, 4)).astype(np.float32)
    w = rng.normal(0, 0.3, (6, 4, 3, 3)).astype(np.float32)
    bias = rng.normal(size=6).astype(np.float32)
    module = layers.conv(6, 3, padding=2, dilation=2)
    got = module.apply({"params": {"kernel": w.transpose(2, 3, 1, 0), "bias": bias}}, jnp.asarray(x))
    want = _ref_conv2d(_nchw(x), w.astype(np.float64), 1, 2, 2, bias.astype(np.float64))
    np.testing.assert_allclose(np.asarray(got), want.transpose(0, 2, 3, 1), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("kernel,stride,padding", [(1, 1, 0), (3, 1, 1), (3, 2, 1)])
def test_conv3d_bn_relu_matches_torch_loop(kernel, stride, padding):
    rng = np.random.default_rng(kernel + stride)
    cin, cout = 4, 3
    x = rng.normal(size=(2, 5, 6, 7, cin)).astype(np.float32)  # [B, D, H, W, C]
    w = rng.normal(0, 0.3, (cout, cin, kernel, kernel, kernel)).astype(np.float32)
    gamma, beta, mean, var = _bn_vars(rng, cout)
    module = layers.Conv3dBnReLU(cout, kernel, stride, padding)
    variables = {
        "params": {"conv": {"kernel": w.transpose(2, 3, 4, 1, 0)},
                   "bn": {"scale": gamma.astype(np.float32), "bias": beta.astype(np.float32)}},
        "batch_stats": {"bn": {"mean": mean.astype(np.float32), "var": var.astype(np.float32)}},
    }
    got = np.asarray(module.apply(variables, jnp.asarray(x)))
    pre = _ref_conv3d(np.asarray(x, np.float64).transpose(0, 4, 1, 2, 3), w.astype(np.float64), stride, padding)
    want = np.maximum(_ref_bn(pre, gamma, beta, mean, var), 0).transpose(0, 2, 3, 4, 1)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_pointwise_channels_first_block_is_conv3d_bn_relu():
    """Same variables, outputs (eval and train) and BatchNorm updates as Conv3dBnReLU(1x1x1)."""
    rng = np.random.default_rng(11)
    cin, cout = 4, 6
    x = rng.normal(1.0, 2.0, size=(2, 5, 6, 7, cin)).astype(np.float32)  # [B, D, H, W, C]
    ref_module = layers.Conv3dBnReLU(cout, 1, 1, 0)
    variables = ref_module.init(jax.random.key(0), jnp.asarray(x))
    cf = layers.PointwiseConv3dBnReLU(cout)
    cf_vars = cf.init(jax.random.key(0), jnp.asarray(np.moveaxis(x, -1, 1)))
    assert jax.tree_util.tree_structure(cf_vars) == jax.tree_util.tree_structure(variables)
    for a, b in zip(jax.tree_util.tree_leaves(cf_vars), jax.tree_util.tree_leaves(variables)):
        np.testing.assert_array_equal(a, b)  # the same initial values from the same key
    gamma, beta, mean, var = (a.astype(np.float32) for a in _bn_vars(rng, cout))
    w = rng.normal(0, 0.5, (cout, cin, 1, 1, 1)).astype(np.float32)
    variables = {"params": {"conv": {"kernel": w.transpose(2, 3, 4, 1, 0)}, "bn": {"scale": gamma, "bias": beta}},
                 "batch_stats": {"bn": {"mean": mean, "var": var}}}
    xc = jnp.asarray(np.moveaxis(x, -1, 1))
    # Eval mode against the torch-layout loop.
    got = np.moveaxis(np.asarray(cf.apply(variables, xc)), 1, -1)
    pre = _ref_conv3d(np.asarray(x, np.float64).transpose(0, 4, 1, 2, 3), w.astype(np.float64), 1, 0)
    want = np.maximum(_ref_bn(pre, gamma, beta, mean, var), 0).transpose(0, 2, 3, 4, 1)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    # Train mode against the channels-last block: batch statistics and the running updates.
    got, got_upd = cf.apply(variables, xc, train=True, mutable=["batch_stats"])
    want, want_upd = ref_module.apply(variables, jnp.asarray(x), train=True, mutable=["batch_stats"])
    np.testing.assert_allclose(np.moveaxis(np.asarray(got), 1, -1), want, rtol=1e-5, atol=1e-5)
    for key in ("mean", "var"):
        np.testing.assert_allclose(got_upd["batch_stats"]["bn"][key], want_upd["batch_stats"]["bn"][key], rtol=1e-5)


@pytest.mark.parametrize("cin,cout", [(4, 16), (16, 8)])
def test_fused_pointwise_block_trains_as_conv3d_bn_relu(cin, cout):
    """FusedPointwiseConv3dBnReLU has Conv3dBnReLU(1x1x1)'s variables (the same tree and initial
    values), outputs (eval and train) and BatchNorm updates, and its closed-form training
    gradient is autodiff's of Conv3dBnReLU computed in float64; ``pointwise_bn_relu``'s
    statistics outputs carry their own gradient too."""
    rng = np.random.default_rng(cin)
    x = rng.normal(0.5, 2.0, size=(2, 5, 6, 7, cin)).astype(np.float32)  # [B, D, H, W, C]
    cot = rng.normal(size=(2, 5, 6, 7, cout)).astype(np.float32)
    ref_module, fused = layers.Conv3dBnReLU(cout, 1, 1, 0), layers.FusedPointwiseConv3dBnReLU(cout)
    variables = ref_module.init(jax.random.key(0), jnp.asarray(x))
    fused_vars = fused.init(jax.random.key(0), jnp.asarray(x))
    assert jax.tree_util.tree_structure(fused_vars) == jax.tree_util.tree_structure(variables)
    for a, b in zip(jax.tree_util.tree_leaves(fused_vars), jax.tree_util.tree_leaves(variables)):
        np.testing.assert_array_equal(a, b)  # the same initial values from the same key
    gamma, beta, mean, var = (a.astype(np.float32) for a in _bn_vars(rng, cout))
    w = rng.normal(0, 0.5, (1, 1, 1, cin, cout)).astype(np.float32)
    variables = {"params": {"conv": {"kernel": w}, "bn": {"scale": gamma, "bias": beta}},
                 "batch_stats": {"bn": {"mean": mean, "var": var}}}
    np.testing.assert_allclose(fused.apply(variables, jnp.asarray(x)), ref_module.apply(variables, jnp.asarray(x)),
                               rtol=1e-5, atol=1e-5)

    def loss(module, params, x):
        out, updates = module.apply({"params": params, "batch_stats": variables["batch_stats"]}, x, train=True,
                                    mutable=["batch_stats"])
        return jnp.sum(out * cot.astype(out.dtype)), (out, updates)

    (got_loss, (got, got_upd)), got_grads = jax.value_and_grad(
        lambda p, x: loss(fused, p, x), argnums=(0, 1), has_aux=True)(variables["params"], jnp.asarray(x))
    with jax.enable_x64(True):
        params64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), variables["params"])
        (want_loss, (want, want_upd)), want_grads = jax.value_and_grad(
            lambda p, x: loss(ref_module, p, x), argnums=(0, 1), has_aux=True)(params64, jnp.asarray(x, jnp.float64))
        want_grads = jax.tree_util.tree_map(np.asarray, want_grads)
        want, want_upd = np.asarray(want), jax.tree_util.tree_map(np.asarray, want_upd)
    assert got.dtype == jnp.float32 and float(jnp.mean(got > 0)) > 0.3  # ReLU active and inactive
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    for key in ("mean", "var"):
        np.testing.assert_allclose(got_upd["batch_stats"]["bn"][key], want_upd["batch_stats"]["bn"][key], rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(got_grads), jax.tree_util.tree_leaves(want_grads)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * np.abs(b).max())
    # The statistics' cotangents (zero in a training step, whose loss never reads them).
    a, b = rng.normal(size=(2, cout))
    kernel, scale, bias = w[0, 0, 0], jnp.asarray(gamma), jnp.asarray(beta)

    def with_stats(x, kernel, scale, bias):
        out, mean, var = layers.pointwise_bn_relu(x, kernel, scale, bias, EPS)
        return jnp.sum(out * cot) + jnp.sum(mean * a) + jnp.sum(var * b)

    def plain(x, kernel, scale, bias):
        y = jnp.dot(x, kernel)
        mean = jnp.mean(y, axis=(0, 1, 2, 3))
        var = jnp.mean(jnp.square(y - mean), axis=(0, 1, 2, 3))
        out = jax.nn.relu((y - mean) * scale / jnp.sqrt(var + EPS) + bias)
        return jnp.sum(out * cot) + jnp.sum(mean * a) + jnp.sum(var * b)

    got = jax.grad(with_stats, argnums=(0, 1, 2, 3))(jnp.asarray(x), kernel, scale, bias)
    with jax.enable_x64(True):
        want = jax.grad(plain, argnums=(0, 1, 2, 3))(*(jnp.asarray(v, jnp.float64) for v in (x, kernel, gamma, beta)))
        want = [np.asarray(v) for v in want]
    for g, w_ in zip(got, want):
        np.testing.assert_allclose(g, w_, rtol=1e-4, atol=1e-5 * np.abs(w_).max())


def test_plane_conv2d_is_the_channels_last_conv_on_planes():
    """PlaneConv2d has conv(features, 3)'s variables (the same tree and initial values) and, on a
    channels-first map, its output, checked against a numpy loop over the taps."""
    rng = np.random.default_rng(12)
    cin, cout, k = 5, 3, 3
    x = rng.normal(size=(2, cin, 6, 7)).astype(np.float32)  # [B, C, H, W]
    ref_module = layers.conv(cout, k)
    ref_vars = ref_module.init(jax.random.key(0), jnp.asarray(np.moveaxis(x, 1, -1)))
    planes = layers.PlaneConv2d(cout, k)
    variables = planes.init(jax.random.key(0), jnp.asarray(x))
    assert jax.tree_util.tree_structure(variables) == jax.tree_util.tree_structure(ref_vars)
    for a, b in zip(jax.tree_util.tree_leaves(variables), jax.tree_util.tree_leaves(ref_vars)):
        np.testing.assert_array_equal(a, b)
    kernel = rng.normal(size=(k, k, cin, cout)).astype(np.float32)
    bias = rng.normal(size=(cout,)).astype(np.float32)
    variables = {"params": {"kernel": jnp.asarray(kernel), "bias": jnp.asarray(bias)}}
    got = np.asarray(planes.apply(variables, jnp.asarray(x)))
    padded = np.pad(x.astype(np.float64), ((0, 0), (0, 0), (1, 1), (1, 1)))
    want = np.zeros((2, cout, 6, 7)) + bias[None, :, None, None]
    for ky in range(k):
        for kx in range(k):
            want += np.einsum("bchw,co->bohw", padded[:, :, ky:ky + 6, kx:kx + 7], kernel[ky, kx])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.moveaxis(np.asarray(ref_module.apply(variables, jnp.asarray(np.moveaxis(x, 1, -1)))),
                                           -1, 1), want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="odd"):
        layers.PlaneConv2d(cout, 2).init(jax.random.key(0), jnp.asarray(x))


class _ChainCaller(nn.Module):
    channels_first: bool = False

    @nn.compact
    def __call__(self, x, train=False):
        return layers.pointwise_chain(x, (6, 3), ("first", "second"), train, channels_first=self.channels_first)


def test_pointwise_chain_layers_belong_to_the_caller_in_both_layouts():
    """The chain's layers are the caller's (paths ``first/conv/kernel``, ``first/bn/...``), with
    the same variables and outputs channels last and channels first."""
    x = jnp.asarray(np.random.default_rng(12).normal(1.0, 2.0, size=(2, 3, 4, 5, 4)), jnp.float32)
    xc = jnp.moveaxis(x, -1, 1)
    last, first = _ChainCaller(False), _ChainCaller(True)
    variables = last.init(jax.random.key(0), x)
    assert set(variables["params"]) == {"first", "second"}
    assert variables["params"]["first"]["conv"]["kernel"].shape == (1, 1, 1, 4, 6)
    assert variables["params"]["second"]["conv"]["kernel"].shape == (1, 1, 1, 6, 3)
    cf_vars = first.init(jax.random.key(0), xc)
    assert jax.tree_util.tree_structure(cf_vars) == jax.tree_util.tree_structure(variables)
    for a, b in zip(jax.tree_util.tree_leaves(cf_vars), jax.tree_util.tree_leaves(variables)):
        np.testing.assert_array_equal(a, b)
    want = layers.Conv3dBnReLU(3, 1, 1, 0).apply(
        {c: v["second"] for c, v in variables.items()},
        layers.Conv3dBnReLU(6, 1, 1, 0).apply({c: v["first"] for c, v in variables.items()}, x))
    np.testing.assert_array_equal(last.apply(variables, x), want)
    np.testing.assert_allclose(np.moveaxis(np.asarray(first.apply(variables, xc)), 1, -1), want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="one name per layer"):
        _ChainCaller().init(jax.random.key(0), x, method=lambda m, x: layers.pointwise_chain(x, (6, 3), ("a",)))


def test_depth_block_size_is_the_largest_divisor():
    assert [layers.depth_block_size(16, b) for b in (1, 2, 3, 4, 5, 16, 40)] == [1, 2, 2, 4, 4, 16, 16]
    assert [layers.depth_block_size(5, b) for b in (1, 2, 4, 5, 8)] == [1, 1, 1, 5, 5]
    assert layers.depth_block_size(7, 0) == 1


@pytest.mark.parametrize("depth,block", [(8, 2), (8, 4), (8, 8), (6, 3), (5, 4)])
@pytest.mark.parametrize("kernel,stride,padding",
                         [((3, 3, 3), 1, 1), ((3, 1, 3), 1, (1, 0, 1)), ((1, 3, 3), 2, (0, 1, 1))])
def test_depth_blocked_conv3d_matches_torch_loop(depth, block, kernel, stride, padding):
    rng = np.random.default_rng(depth * 10 + block)
    cin, cout = 3, 2
    x = rng.normal(size=(2, depth, 6, 7, cin)).astype(np.float32)
    w = rng.normal(0, 0.3, (cout, cin) + kernel).astype(np.float32)  # torch OIDHW
    pads = (padding,) * 3 if isinstance(padding, int) else padding
    module = layers.Conv3d(cout, kernel, strides=(1, stride, stride), padding=tuple((p, p) for p in pads),
                           depth_block=block)
    params = {"params": {"kernel": w.transpose(2, 3, 4, 1, 0), "bias": np.float32([0.25, -0.5])}}
    got = np.asarray(module.apply(params, jnp.asarray(x)))
    want = _ref_conv3d(np.asarray(x, np.float64).transpose(0, 4, 1, 2, 3), w.astype(np.float64), (1, stride, stride),
                       pads).transpose(0, 2, 3, 4, 1) + np.float64([0.25, -0.5])
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # The block is really used: one 2D convolution over (b + kD - 1) C_in channels.
    b = layers.depth_block_size(depth, block)
    jaxpr = str(jax.make_jaxpr(lambda a: module.apply(params, a))(jnp.asarray(x)))
    assert f"f32[{2 * depth // b},6,7,{(b + kernel[0] - 1) * cin}]" in jaxpr


def test_depth_blocks_need_a_3d_convolution():
    with pytest.raises(ValueError, match="3D convolutions only"):
        layers.conv(4, 3, depth_block=2)


@pytest.mark.parametrize(
    "kernel,stride,padding,out_pad,dilation",
    [(3, 2, 1, 1, 1), (4, 2, 1, 0, 1), (3, 1, 1, 0, 1), (3, 3, 0, 2, 1), (3, 2, 2, 1, 2)],
)
def test_conv_transpose2d_matches_torch_scatter(kernel, stride, padding, out_pad, dilation):
    rng = np.random.default_rng(kernel * 7 + stride)
    cin, cout = 3, 4
    x = rng.normal(size=(2, 5, 6, cin)).astype(np.float32)
    w = rng.normal(0, 0.3, (cin, cout, kernel, kernel)).astype(np.float32)  # torch [in, out, kH, kW]
    bias = rng.normal(size=cout).astype(np.float32)
    module = layers.ConvTranspose2d(cout, kernel, stride, padding, out_pad, dilation, use_bias=True)
    variables = module.init(jax.random.key(0), jnp.asarray(x))
    assert variables["params"]["transposed_kernel"].shape == (kernel, kernel, cin, cout)
    got = module.apply({"params": {"transposed_kernel": w.transpose(2, 3, 0, 1), "bias": bias}}, jnp.asarray(x))
    want = _ref_conv_transpose2d(_nchw(x), w.astype(np.float64), stride, padding, out_pad, dilation)
    want = want + bias[None, :, None, None]
    assert got.shape == want.transpose(0, 2, 3, 1).shape
    np.testing.assert_allclose(np.asarray(got), want.transpose(0, 2, 3, 1), rtol=1e-4, atol=1e-4)


def test_batch_norm_train_mode_uses_batch_stats_and_torch_momentum():
    rng = np.random.default_rng(3)
    x = rng.normal(2.0, 3.0, (4, 5, 6, 3)).astype(np.float32)
    module = layers.ConvBn(3, 1, 1, 0)
    w = np.eye(3, dtype=np.float32).reshape(1, 1, 3, 3)  # identity 1x1 conv isolates the BN
    gamma, beta, mean, var = (a.astype(np.float32) for a in _bn_vars(rng, 3))
    variables = {"params": {"conv": {"kernel": w}, "bn": {"scale": gamma, "bias": beta}},
                 "batch_stats": {"bn": {"mean": mean, "var": var}}}
    y, updates = module.apply(variables, jnp.asarray(x), train=True, mutable=["batch_stats"])
    xb = x.astype(np.float64)
    bmean, bvar = xb.mean(axis=(0, 1, 2)), xb.var(axis=(0, 1, 2))  # biased, as used for normalising
    np.testing.assert_allclose(np.asarray(y), _ref_bn(xb, gamma, beta, bmean, bvar, channel_axis=-1),
                               rtol=1e-4, atol=1e-4)
    # torch momentum 0.1: running = 0.9 running + 0.1 batch (Flax keeps the biased variance).
    np.testing.assert_allclose(np.asarray(updates["batch_stats"]["bn"]["mean"]), 0.9 * mean + 0.1 * bmean, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(updates["batch_stats"]["bn"]["var"]), 0.9 * var + 0.1 * bvar, rtol=1e-5)
    # Eval mode leaves the statistics alone and uses them.
    y_eval = module.apply(variables, jnp.asarray(x), train=False)
    np.testing.assert_allclose(np.asarray(y_eval), _ref_bn(xb, gamma, beta, mean, var, channel_axis=-1),
                               rtol=1e-4, atol=1e-4)


def test_default_init_is_torch_kaiming_uniform():
    fan_in = 32 * 3 * 3
    variables = layers.ConvBnReLU(64, 3).init(jax.random.key(1), jnp.zeros((1, 8, 8, 32)))
    w = np.asarray(variables["params"]["conv"]["kernel"])
    bound = 1.0 / np.sqrt(fan_in)
    assert np.abs(w).max() <= bound
    assert np.abs(w).max() > 0.99 * bound  # uniform over the whole interval
    np.testing.assert_allclose(w.std(), bound / np.sqrt(3.0), rtol=0.05)
    deconv = layers.ConvTranspose2d(8, 3, 2, 1, 1).init(jax.random.key(2), jnp.zeros((1, 4, 4, 16)))
    # torch's fan_in of a ConvTranspose2d weight [in, out, kH, kW] is out * kH * kW.
    assert np.abs(np.asarray(deconv["params"]["transposed_kernel"])).max() <= 1.0 / np.sqrt(8 * 9)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="kernel_size"):
        layers.torch_padding((3, 3, 3), None, 1, 2)
    with pytest.raises(ValueError, match="padding"):
        layers.ConvTranspose2d(4, 3, 2, padding=3).init(jax.random.key(0), jnp.zeros((1, 4, 4, 2)))
    with pytest.raises(ValueError, match="output_padding"):
        layers.ConvTranspose2d(4, 3, 2, padding=1, output_padding=2).init(jax.random.key(0), jnp.zeros((1, 4, 4, 2)))


@pytest.mark.parametrize("kernel,padding", [(1, 0), (3, 1)])
def test_conv3d_gradients_match_lax_conv3d(kernel, padding):
    """Conv3d's rewritten forms (a matrix product for 1x1x1, the depth fold for 3x3x3) have the
    gradients of XLA's native 3D convolution, with respect to the input and the kernel."""
    rng = np.random.default_rng(kernel)
    x = jnp.asarray(rng.normal(size=(2, 5, 6, 7, 4)), jnp.float32)
    module = layers.Conv3d(3, (kernel,) * 3, padding=((padding, padding),) * 3, use_bias=False)
    kernel_value = module.init(jax.random.key(0), x)["params"]["kernel"]
    cot = jnp.asarray(rng.normal(size=(2, 5, 6, 7, 3)), jnp.float32)

    def ours(x, k):
        return jnp.sum(module.apply({"params": {"kernel": k}}, x) * cot)

    def native(x, k):
        y = jax.lax.conv_general_dilated(x, k, (1, 1, 1), [(padding, padding)] * 3,
                                         dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                         precision=jax.lax.Precision.HIGHEST)
        return jnp.sum(y * cot)

    got = jax.grad(ours, argnums=(0, 1))(x, kernel_value)
    want = jax.grad(native, argnums=(0, 1))(x, kernel_value)
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("cin,cout", [(4, 16), (16, 4)])
def test_channel_product_has_the_gradients_of_the_matrix_product(cin, cout):
    """The 1x1 product's custom kernel gradient (the narrower side transposed, input or incoming
    gradient) and input gradient equal autodiff's of ``jnp.dot``, and its values are the dot's."""
    rng = np.random.default_rng(cin)
    x = jnp.asarray(rng.normal(size=(2, 3, 5, 7, cin)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(cin, cout)), jnp.float32)
    cot = jnp.asarray(rng.normal(size=(2, 3, 5, 7, cout)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(layers.channel_product(x, k)), np.asarray(jnp.dot(x, k)))
    got = jax.grad(lambda a, b: jnp.sum(layers.channel_product(a, b) * cot), argnums=(0, 1))(x, k)
    want = jax.grad(lambda a, b: jnp.sum(jnp.dot(a, b) * cot), argnums=(0, 1))(x, k)
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    # The reference from numpy: sum over the pixels of x^T cot.
    rows = np.asarray(x, np.float64).reshape(-1, cin)
    np.testing.assert_allclose(np.asarray(got[1]), rows.T @ np.asarray(cot, np.float64).reshape(-1, cout),
                               rtol=1e-4, atol=1e-4)


def _conv_primitives(fn, *args) -> dict:
    """How many convolutions and matrix products the jaxpr of ``fn(*args)`` holds, at any depth."""
    counts = {"conv_general_dilated": 0, "dot_general": 0}

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name in counts:
                counts[eqn.primitive.name] += 1
            for param in eqn.params.values():
                for sub in (param if isinstance(param, (tuple, list)) else (param,)):
                    inner = getattr(sub, "jaxpr", sub)
                    if hasattr(inner, "eqns"):
                        walk(inner)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return counts


@pytest.mark.parametrize("shape, padding", [
    ((2, 9, 11, 20, 3, 3, 3), ((1, 1), (1, 1))),   # the 3x3 "same" case: 27 <= 2 * 20 columns
    ((1, 7, 8, 16, 2, 3, 5), ((0, 2), (2, 1))),    # asymmetric padding, a 3x5 kernel
])
def test_conv2d_kernel_gradient_as_one_product_is_the_convolutions(shape, padding):
    """``layers.conv2d`` with a narrow output: its values are ``lax.conv_general_dilated``'s, and
    its custom kernel gradient (one product of the input with the incoming gradient shifted kH kW
    times) and its input gradient equal autodiff's of the convolution and a float64 loop."""
    n, h, w, cin, cout, kh, kw = shape
    rng = np.random.default_rng(cin)
    x = jnp.asarray(rng.normal(size=(n, h, w, cin)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(kh, kw, cin, cout)), jnp.float32)

    def lax_conv(a, b):
        return jax.lax.conv_general_dilated(a, b, (1, 1), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))

    out = layers.conv2d(x, k, (1, 1), padding)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(lax_conv(x, k)))
    cot = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
    got = jax.grad(lambda a, b: jnp.sum(layers.conv2d(a, b, (1, 1), padding) * cot), argnums=(0, 1))(x, k)
    want = jax.grad(lambda a, b: jnp.sum(lax_conv(a, b) * cot), argnums=(0, 1))(x, k)
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
    # The kernel gradient by loops in float64: dk[ky, kx] = sum_p x[p + (ky, kx) - (top, left)]^T cot[p].
    (top, bottom), (left, right) = padding
    xp = np.pad(np.asarray(x, np.float64), ((0, 0), (top, bottom), (left, right), (0, 0)))
    c64 = np.asarray(cot, np.float64)
    ho, wo = c64.shape[1:3]
    ref = np.stack([np.stack([np.einsum("nhwi,nhwo->io", xp[:, ky:ky + ho, kx:kx + wo], c64) for kx in range(kw)])
                    for ky in range(kh)])
    np.testing.assert_allclose(np.asarray(got[1]), ref, rtol=1e-4, atol=1e-3)
    # The gradient takes the product: the forward and input-gradient convolutions, no third.
    counts = _conv_primitives(jax.grad(lambda b: jnp.sum(layers.conv2d(x, b, (1, 1), padding) * cot)), k)
    assert counts == {"conv_general_dilated": 2, "dot_general": 1}


@pytest.mark.parametrize("shape, padding", [
    ((4, 9, 11, 24, 1, 3, 3), ((1, 1), (1, 1))),   # the regulariser's output layer, folded
    ((2, 7, 8, 16, 2, 3, 5), ((0, 2), (2, 1))),    # asymmetric padding, a 3x5 kernel: 30 <= 2 x 16
])
def test_conv2d_by_tap_products_is_the_convolution(shape, padding):
    """``conv2d(tap_products=True)`` on a narrow output: the values and both gradients of
    ``lax.conv_general_dilated`` and of a float64 loop over the taps, with no convolution left
    in its program, forward or backward; a wide output keeps the convolution."""
    n, h, w, cin, cout, kh, kw = shape
    rng = np.random.default_rng(cin + 1)
    x = jnp.asarray(rng.normal(size=(n, h, w, cin)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(kh, kw, cin, cout)), jnp.float32)

    def lax_conv(a, b):
        return jax.lax.conv_general_dilated(a, b, (1, 1), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def taps(a, b):
        return layers.conv2d(a, b, (1, 1), padding, tap_products=True)

    (top, bottom), (left, right) = padding
    xp = np.pad(np.asarray(x, np.float64), ((0, 0), (top, bottom), (left, right), (0, 0)))
    ho, wo = h + top + bottom - kh + 1, w + left + right - kw + 1
    loop = sum(np.einsum("nhwi,io->nhwo", xp[:, ky:ky + ho, kx:kx + wo], np.asarray(k, np.float64)[ky, kx])
               for ky in range(kh) for kx in range(kw))
    out = taps(x, k)
    np.testing.assert_allclose(np.asarray(out), loop, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out), np.asarray(lax_conv(x, k)), rtol=1e-5, atol=1e-4)
    cot = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
    got = jax.grad(lambda a, b: jnp.sum(taps(a, b) * cot), argnums=(0, 1))(x, k)
    want = jax.grad(lambda a, b: jnp.sum(lax_conv(a, b) * cot), argnums=(0, 1))(x, k)
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)
    assert _conv_primitives(jax.grad(lambda a, b: jnp.sum(taps(a, b) * cot), argnums=(0, 1)), x, k)[
        "conv_general_dilated"] == 0
    wide = jnp.zeros((3, 3, 4, 8), jnp.float32)  # 72 > 2 x 4 channels: still the convolution
    assert _conv_primitives(lambda a: layers.conv2d(a, wide, (1, 1), ((1, 1), (1, 1)), tap_products=True),
                            jnp.zeros((1, 5, 5, 4)))["conv_general_dilated"] == 1


def test_conv2d_keeps_the_convolutions_gradient_for_wide_outputs_and_strides():
    """A wider output (9 * 8 > 2 * 12 columns), a stride or a dilation keep XLA's own kernel
    gradient, and ``layers.conv`` (``nn.Conv``) and the depth-folded Conv3d go through conv2d."""
    x = jnp.ones((1, 8, 8, 12), jnp.float32)
    wide = jnp.ones((3, 3, 12, 8), jnp.float32)
    assert _conv_primitives(jax.grad(lambda b: jnp.sum(layers.conv2d(x, b, (1, 1), ((1, 1), (1, 1))))), wide) == {
        "conv_general_dilated": 2, "dot_general": 0}
    narrow = jnp.ones((3, 3, 12, 2), jnp.float32)
    strided = jax.grad(lambda b: jnp.sum(layers.conv2d(x, b, (2, 2), ((1, 1), (1, 1)))))
    assert _conv_primitives(strided, narrow)["dot_general"] == 0
    dilated = jax.grad(lambda b: jnp.sum(layers.conv2d(x, b, (1, 1), ((2, 2), (2, 2)), rhs_dilation=(2, 2))))
    assert _conv_primitives(dilated, narrow)["dot_general"] == 0
    module = layers.conv(2, 3)
    variables = module.init(jax.random.key(0), x)
    counts = _conv_primitives(jax.grad(lambda v: jnp.sum(module.apply(v, x))), variables)
    assert counts == {"conv_general_dilated": 2, "dot_general": 1}
    vol = jnp.ones((1, 4, 6, 6, 8), jnp.float32)
    head = layers.conv(1, 3, ndim=3)  # the regulariser's output layer: 3 * 8 -> 1 after the fold
    vvars = head.init(jax.random.key(0), vol)
    assert _conv_primitives(jax.grad(lambda v: jnp.sum(head.apply(v, vol))), vvars)["dot_general"] == 1
