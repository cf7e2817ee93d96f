"""modules.shared_variable_scan: the variables nn.scan creates, the function a Python loop over
the steps computes, and one trace of the body where nn.scan takes two (four when nested)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ds_pmnet_jax.modules.shared_scan import shared_variable_scan


class _Traces:
    """A trace counter (a list field would be frozen into a tuple by Flax)."""

    def __init__(self):
        self.count = 0


class _Step(nn.Module):
    """``carry + BN(Dense(x) * scale)``, and the per-step output ``tanh(carry)``; counts its traces."""

    features: int = 3
    traces: _Traces | None = None

    @nn.compact
    def __call__(self, carry, x, scale):
        if self.traces is not None:
            self.traces.count += 1
        y = nn.BatchNorm(use_running_average=True)(nn.Dense(self.features)(x) * scale)
        carry = carry + y
        return carry, jnp.tanh(carry)


class _Outer(nn.Module):
    traces: _Traces | None = None
    nested: bool = False

    @nn.compact
    def __call__(self, xs, scale):
        carry = jnp.zeros(xs.shape[-2:-1] + (3,), xs.dtype)
        if self.nested:  # an outer scan over the leading axis, each step scanning the next
            return shared_variable_scan(self, _Inner, "inner", carry, xs, scale, traces=self.traces)
        return shared_variable_scan(self, _Step, "step", carry, xs, scale, traces=self.traces)


class _Inner(nn.Module):
    traces: _Traces | None = None

    @nn.compact
    def __call__(self, carry, xs, scale):
        return shared_variable_scan(self, _Step, "step", carry, xs, scale, traces=self.traces)


def _perturbed(variables, seed=0):
    leaves, tree = jax.tree_util.tree_flatten(variables)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return jax.tree_util.tree_unflatten(tree, [x + 0.3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])


def test_the_variables_of_nn_scan_and_the_function_of_a_loop():
    xs = jnp.asarray(np.random.default_rng(0).normal(size=(4, 2, 5)), jnp.float32)
    scale = jnp.float32(1.5)
    init = _Outer().init(jax.random.key(0), xs, scale)
    reference = nn.scan(_Step, variable_broadcast=("params", "batch_stats"), split_rngs={"params": False},
                        in_axes=(0, nn.broadcast), out_axes=0)
    want_init = reference(name="step").init(jax.random.key(0), jnp.zeros((2, 3)), xs, scale)
    assert jax.tree.map(jnp.shape, init) == {k: {"step": jax.tree.map(jnp.shape, v)} for k, v in want_init.items()}
    variables = _perturbed(init)
    carry, ys = jax.jit(_Outer().apply)(variables, xs, scale)

    # numpy, step by step, with the same variables
    p, s = variables["params"]["step"], variables["batch_stats"]["step"]
    kernel, bias = np.asarray(p["Dense_0"]["kernel"]), np.asarray(p["Dense_0"]["bias"])
    gamma, beta = np.asarray(p["BatchNorm_0"]["scale"]), np.asarray(p["BatchNorm_0"]["bias"])
    mean, var = np.asarray(s["BatchNorm_0"]["mean"]), np.asarray(s["BatchNorm_0"]["var"])
    c = np.zeros((2, 3))
    for i in range(xs.shape[0]):
        z = (np.asarray(xs[i]) @ kernel + bias) * 1.5
        c = c + (z - mean) / np.sqrt(var + 1e-5) * gamma + beta
        np.testing.assert_allclose(ys[i], np.tanh(c), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(carry, c, rtol=1e-5, atol=1e-6)

    # and nn.scan's outputs
    want_carry, want_ys = reference(name="step").apply({k: v["step"] for k, v in variables.items()},
                                                      jnp.zeros((2, 3)), xs, scale)
    np.testing.assert_allclose(carry, want_carry, rtol=1e-6)
    np.testing.assert_allclose(ys, want_ys, rtol=1e-6)


def test_the_body_is_traced_once_even_nested():
    xs = jnp.asarray(np.random.default_rng(1).normal(size=(3, 4, 2, 5)), jnp.float32)
    scale = jnp.float32(0.5)
    variables = _perturbed(_Outer(nested=True).init(jax.random.key(1), xs, scale), seed=1)
    traces = _Traces()
    carry, ys = jax.jit(_Outer(traces=traces, nested=True).apply)(variables, xs, scale)
    assert traces.count == 1
    _, flat = jax.jit(_Outer().apply)({k: v["inner"] for k, v in variables.items()},
                                      xs.reshape((12, 2, 5)), scale)
    np.testing.assert_allclose(ys.reshape((12, 2, 3)), flat, rtol=1e-6)  # a scan of scans is the flat scan
    # nn.scan itself, nested the same way, traces the body four times
    counted = _Traces()

    class Nested(nn.Module):
        @nn.compact
        def __call__(self, xs, scale):
            inner = nn.scan(_Step, variable_broadcast=("params", "batch_stats"), split_rngs={"params": False},
                            in_axes=(0, nn.broadcast), out_axes=0)

            def body(mdl, carry, x):
                return inner(traces=counted, name="step", parent=mdl)(carry, x, scale)

            outer = nn.scan(body, variable_broadcast=("params", "batch_stats"), split_rngs={"params": False})
            return outer(self, jnp.zeros((2, 3)), xs)

    jax.jit(Nested().apply)({k: v["inner"] for k, v in variables.items()}, xs, scale)
    assert counted.count == 4
