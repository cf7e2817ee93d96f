"""Placeholder model inputs, for ``model.init`` and ``jax.eval_shape`` (both models)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
