"""Matching costs as explicit einsums (pure JAX, no Flax).

Feature maps are channels-last ``[B, H, W, C]``; cost volumes ``[B, D, H, W, G]``, or
``[B, G, D, H, W]`` (groups first) where a name ends in ``_cf``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def groupwise_correlation(ref: jax.Array, warped: jax.Array, groups: int) -> jax.Array:
    """Group-wise correlation: the mean over the channels of each group of ``ref * warped``.

    Args:
      ref: ``[B, H, W, C]`` reference features (broadcast over D) or ``[..., C]`` matching
        ``warped``.
      warped: ``[B, D, H, W, C]`` source features warped to each hypothesis.
      groups: G, which must divide C. Group ``g`` holds channels ``g*C/G .. (g+1)*C/G - 1``.

    Returns:
      ``[B, D, H, W, G]``.
    """
    channels = warped.shape[-1]
    if channels % groups:
        raise ValueError(f"groups={groups} must divide the channel count {channels}")
    if ref.ndim == warped.ndim - 1:
        ref = ref[:, None]
    prod = ref * warped
    return jnp.mean(prod.reshape(prod.shape[:-1] + (groups, channels // groups)), axis=-1)


def groupwise_correlation_cf(ref: jax.Array, warped: jax.Array, groups: int) -> jax.Array:
    """:func:`groupwise_correlation` with the groups first: ``[B, G, D, H, W]``.

    ``ref [B, H, W, C]`` (broadcast over D), ``warped [B, D, H, W, C]``. The per-group means are
    written as sums of channel planes, so XLA:CPU fuses them with the bilinear warp that makes
    ``warped`` and never stores it, which makes it faster than the channels-last form.
    """
    channels = warped.shape[-1]
    if channels % groups:
        raise ValueError(f"groups={groups} must divide the channel count {channels}")
    per = channels // groups
    ref = ref[:, None]
    return jnp.stack([sum(ref[..., c] * warped[..., c] for c in range(g * per, (g + 1) * per)) / per
                      for g in range(groups)], axis=1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def intra_view_correlation(features: jax.Array, radius: int) -> jax.Array:
    """Self-similarity of a feature map within a square window (eq. 2).

    ``c(p, eta) = <phi[p], phi[p + eta]> / sqrt(C)`` for every integer ``eta = (dx, dy)`` with
    ``max(|dx|, |dy|) <= radius``; neighbours outside the image contribute zeros.

    Args:
      features: ``[B, H, W, C]``.
      radius: R1.

    Returns:
      ``[B, H, W, (2R+1)^2]``; channel ``(dy + R) * (2R + 1) + (dx + R)``.

    Evaluated, it runs channels first, one window row per scan step with each channel a plane,
    which XLA:CPU fuses into one loop per row (faster at DS-PMNet's sizes than a slice and a
    reduction per offset). Differentiated, it is the per-offset form: the fused form's own
    derivative takes far longer to compile.
    """
    batch, height, width, channels = features.shape
    r = radius
    ref = jnp.moveaxis(features, -1, 1)  # [B, C, H, W]
    padded = jnp.pad(ref, ((0, 0), (0, 0), (r, r), (r, r)))

    def row(_, dy):
        rows = jax.lax.dynamic_slice_in_dim(padded, dy, height, axis=2)
        return None, jnp.stack([sum(ref[:, c] * rows[:, c, :, dx:dx + width] for c in range(channels))
                                for dx in range(2 * r + 1)], axis=-1)

    _, out = jax.lax.scan(row, None, jnp.arange(2 * r + 1))  # [2R+1 (dy), B, H, W, 2R+1 (dx)]
    out = jnp.moveaxis(out, 0, 3).reshape(batch, height, width, (2 * r + 1) ** 2)
    return out / jnp.sqrt(jnp.asarray(channels, features.dtype))


def _correlation_by_offsets(features: jax.Array, r: int) -> jax.Array:
    """:func:`intra_view_correlation` as one slice and channel reduction per offset."""
    _, height, width, channels = features.shape
    padded = jnp.pad(features, ((0, 0), (r, r), (r, r), (0, 0)))
    out = [jnp.einsum("bhwc,bhwc->bhw", features, padded[:, r + dy:r + dy + height, r + dx:r + dx + width])
           for dy in range(-r, r + 1) for dx in range(-r, r + 1)]
    return jnp.stack(out, axis=-1) / jnp.sqrt(jnp.asarray(channels, features.dtype))


intra_view_correlation.defvjp(lambda features, r: jax.vjp(lambda f: _correlation_by_offsets(f, r), features),
                              lambda r, vjp_fn, g: vjp_fn(g))
