"""Placeholder model inputs, for ``model.init`` and ``jax.eval_shape`` (both models), and the
XLA options a jitted ``model.init`` compiles with."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# A jitted ``model.init`` computes a few dozen random draws (XLA removes the forward it traces
# for the shapes), yet LLVM's optimisation of that program took most of its compile; without it
# the variables are the same bits (tests/test_training.py checks both models).
INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def init_compiler_options(key: jax.Array) -> dict | None:
    """:data:`INIT_COMPILER_OPTIONS` for a jitted init called with ``key``, or None where ``key``
    is a tracer (inside ``jit`` or ``jax.eval_shape``): XLA takes options at the top level only."""
    return None if isinstance(key, jax.core.Tracer) else INIT_COMPILER_OPTIONS


def placeholder_inputs(batch: int, views: int, height: int, width: int) -> tuple[jax.Array, ...]:
    """``(images [B, V, H, W, 3], K [B, V, 3, 3], E [B, V, 4, 4], depth_range [B, 2])``: black
    images, one pinhole camera (focal ``max(H, W)`` px, principal point at the centre) at the
    world origin for every view, depths 1-2. Parameter shapes do not depend on the input size,
    and a forward on these is finite, which is all ``model.init`` needs."""
    f = float(max(height, width))
    K = jnp.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]], jnp.float32)
    return (jnp.zeros((batch, views, height, width, 3), jnp.float32), jnp.broadcast_to(K, (batch, views, 3, 3)),
            jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (batch, views, 4, 4)),
            jnp.broadcast_to(jnp.array([1.0, 2.0], jnp.float32), (batch, 2)))
