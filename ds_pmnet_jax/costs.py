"""Matching costs as explicit einsums, and their weighted aggregation over source views (pure
JAX, no Flax).

Feature maps are channels-last ``[B, H, W, C]``; cost volumes ``[B, D, H, W, G]``
(``layout="groups_last"``), or ``[B, G, D, H, W]`` (``layout="groups_first"``, and where a
name ends in ``_cf``).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from ds_pmnet_jax import geometry


def groupwise_correlation(ref: jax.Array, warped: jax.Array, groups: int, *, plane_gradient: bool = False) -> jax.Array:
    """Group-wise correlation: the mean over the channels of each group of ``ref * warped``.

    Args:
      ref: ``[B, H, W, C]`` reference features (broadcast over D) or ``[..., C]`` matching
        ``warped``.
      warped: ``[B, D, H, W, C]`` source features warped to each hypothesis.
      groups: G, which must divide C. Group ``g`` holds channels ``g*C/G .. (g+1)*C/G - 1``.
      plane_gradient: with ``ref`` broadcast over D, differentiate through
        :func:`_broadcast_correlation`: the same values and gradients (to float32 rounding), a
        speed setting for training.

    Returns:
      ``[B, D, H, W, G]``.
    """
    channels = warped.shape[-1]
    if channels % groups:
        raise ValueError(f"groups={groups} must divide the channel count {channels}")
    if ref.ndim == warped.ndim - 1:
        if plane_gradient:
            return _broadcast_correlation(ref, warped, groups)
        ref = ref[:, None]
    return _correlation(ref, warped, groups)


def _correlation(ref: jax.Array, warped: jax.Array, groups: int) -> jax.Array:
    prod = ref * warped
    return jnp.mean(prod.reshape(prod.shape[:-1] + (groups, prod.shape[-1] // groups)), axis=-1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _broadcast_correlation(ref: jax.Array, warped: jax.Array, groups: int) -> jax.Array:
    """:func:`groupwise_correlation` of ``ref [B, H, W, C]`` broadcast over the D of ``warped
    [B, D, H, W, C]``, with a written-out gradient.

    Autodiff's gradient of ``ref`` is a reduction over D (a non-minor axis) of the incoming
    cotangent times ``warped``, which XLA:CPU fuses with everything that makes the cotangent
    (the uncertainty branch's backward, the inverse of the hypothesis sort) and recomputes per
    channel, in scalar loops. Here the cotangent is stored once, and the gradient of ``ref`` is
    an elementwise sum of the D planes ``g[:, d] * warped[:, d]``, whose minor axis is the
    channels.
    """
    return _correlation(ref[:, None], warped, groups)


def _broadcast_correlation_fwd(ref, warped, groups):
    return _broadcast_correlation(ref, warped, groups), (ref, warped)


def _broadcast_correlation_bwd(groups, residuals, g):
    ref, warped = residuals
    per = warped.shape[-1] // groups
    # Stored once: every consumer below reads it instead of recomputing it.
    g = jax.lax.optimization_barrier(g)
    g = jnp.repeat(g / per, per, axis=-1)  # [B, D, H, W, C]: the mean's gradient, per channel
    d_ref = functools.reduce(jnp.add, [g[:, d] * warped[:, d] for d in range(warped.shape[1])])
    return d_ref.astype(ref.dtype), (g * ref[:, None]).astype(warped.dtype)


_broadcast_correlation.defvjp(_broadcast_correlation_fwd, _broadcast_correlation_bwd)


def groupwise_correlation_cf(ref: jax.Array, warped_planes: Sequence[jax.Array], groups: int) -> jax.Array:
    """:func:`groupwise_correlation` with the groups first: ``[B, G, D, H, W]``.

    ``ref [B, H, W, C]`` (broadcast over D), ``warped_planes`` the C warped channels, each
    ``[B, D, H, W]`` (``geometry.warp_feature_planes``). The per-group means are written as
    sums of channel planes, so XLA:CPU fuses them with the bilinear warp that makes the planes
    and never stores them, which makes it faster than the channels-last form.
    """
    channels = len(warped_planes)
    if channels % groups:
        raise ValueError(f"groups={groups} must divide the channel count {channels}")
    per = channels // groups
    ref = ref[:, None]
    return jnp.stack([sum(ref[..., c] * warped_planes[c] for c in range(g * per, (g + 1) * per)) / per
                      for g in range(groups)], axis=1)


def per_pixel(x: jax.Array, layout: str) -> jax.Array:
    """A per-pixel map ``[B, H, W]`` shaped to broadcast against a cost volume in ``layout``:
    ``[B, 1, 1, H, W]`` groups first, ``[B, 1, H, W, 1]`` groups last."""
    return x[:, None, None] if layout == "groups_first" else x[:, None, :, :, None]


def view_correlation(ref_features: jax.Array, src_features: jax.Array, depth: jax.Array, K_ref: jax.Array,
                     E_ref: jax.Array, K_src: jax.Array, E_src: jax.Array, groups: int, *,
                     layout: str = "groups_last", min_z: float = 1e-3, channel_planes: bool = False,
                     stacked_taps: bool = False, plane_gradient: bool = False) -> jax.Array:
    """One source view's matching cost: its features warped to every per-pixel hypothesis
    (``geometry.warp_features``, or ``warp_feature_planes`` with the groups first; zeros
    outside its image) and correlated group-wise with the reference.

    Args:
      ref_features: ``[B, H, W, C]``; src_features: ``[B, H_s, W_s, C]``.
      depth: ``[B, D, H, W]`` hypotheses (depths along the reference z axis).
      K_ref, K_src: ``[B, 3, 3]`` at the two maps' resolutions; E_ref, E_src: ``[B, 4, 4]``
        world->camera.
      groups: G; layout: ``"groups_last"`` or ``"groups_first"``; min_z: the warp's validity
        threshold on the source depth.
      channel_planes: with the groups first, gather each group's channels from their own
        zero-bordered block (``geometry.warp_feature_planes`` with ``block = C / G``): the same
        values, faster where the feature map is larger than the cache. Ignored with the groups
        last.
      stacked_taps: the channel-row warp gathers its four bilinear taps as one array
        (``geometry.bilinear_sample``'s speed setting for differentiation). Ignored with
        ``channel_planes``.
      plane_gradient: with the groups last, :func:`groupwise_correlation`'s speed setting for
        differentiation.

    Returns:
      ``[B, D, H, W, G]`` (groups last) or ``[B, G, D, H, W]`` (groups first).

    ``depth`` may also be a tuple of parts ``[B, D_k, H, W]`` along D: each part is warped on
    its own and the costs are concatenated in that order. The values are the same; the point is
    the gradient: a part that has none (hypotheses made from ``stop_gradient`` inputs) costs no
    derivative of its sampling positions, which one array mixing it with the others would.
    """
    if isinstance(depth, (tuple, list)):
        parts = [view_correlation(ref_features, src_features, d, K_ref, E_ref, K_src, E_src, groups, layout=layout,
                                  min_z=min_z, channel_planes=channel_planes, stacked_taps=stacked_taps,
                                  plane_gradient=plane_gradient)
                 for d in depth]
        return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=2 if layout == "groups_first" else 1)
    if layout == "groups_first" and channel_planes:
        # Read a group's channels together: the fused correlation of a group reads those only.
        planes, _ = geometry.warp_feature_planes(src_features, depth, K_ref, E_ref, K_src, E_src, min_z=min_z,
                                                 block=src_features.shape[-1] // groups)
    else:
        warped, _ = geometry.warp_features(src_features, depth, K_ref, E_ref, K_src, E_src, min_z=min_z,
                                           stacked_taps=stacked_taps, xnp=jnp)
        if layout != "groups_first":
            return groupwise_correlation(ref_features, warped, groups, plane_gradient=plane_gradient)
        planes = [warped[..., c] for c in range(warped.shape[-1])]
    # Stored once: otherwise XLA fuses the gather-based correlation into each channel sum of
    # what reads it (DS-PMNet's uncertainty branch) and recomputes it there, once per sum.
    return jax.lax.optimization_barrier(groupwise_correlation_cf(ref_features, planes, groups))


def add_weighted_view(carry, ref_features, src_features, depth, K_ref, E_ref, K_src, E_src, groups: int,
                      weight_net, *, layout: str = "groups_last", min_z: float = 1e-3, channel_planes: bool = False,
                      stacked_taps: bool = False, plane_gradient: bool = False):
    """One source view of the view-weighted cost ``sum_i w_i S_i / (sum_i w_i + eps)``: the body
    of both models' loops over the source views (DS-PMNet's ``nn.scan``, PatchmatchNet's
    Python loop).

    Args:
      carry: ``(sum_i w_i S_i, sum_i w_i [B, H, W])`` so far; ``(0.0, 0.0)`` (or zeros) before
        the first view.
      ref_features, src_features, depth, K_ref, E_ref, K_src, E_src, groups, layout, min_z, channel_planes,
      stacked_taps, plane_gradient: as for :func:`view_correlation`, which gives ``S_i``.
      weight_net: ``S_i -> (w_i [B, H, W], aux)``, the view-weight net (DS-PMNet's visibility,
        PatchmatchNet's pixel-wise weight or its stored weights); ``aux`` is passed through.

    Returns:
      ``(new carry, (w_i, aux))``; :func:`weighted_view_mean` of the last carry is the cost.
    """
    cost = view_correlation(ref_features, src_features, depth, K_ref, E_ref, K_src, E_src, groups, layout=layout,
                            min_z=min_z, channel_planes=channel_planes, stacked_taps=stacked_taps,
                            plane_gradient=plane_gradient)
    weight, aux = weight_net(cost)
    sum_cost, sum_weight = carry
    return (sum_cost + per_pixel(weight, layout) * cost, sum_weight + weight), (weight, aux)


def weighted_view_mean(carry, eps: float, layout: str = "groups_last") -> jax.Array:
    """``sum_i w_i S_i / (sum_i w_i + eps)`` from the carry of :func:`add_weighted_view`.

    ``eps`` keeps the mean finite where every weight is 0 (DS-PMNet: 1e-5); with ``eps = 0``
    the sum is divided by as it is, as in the official PatchmatchNet (paper version).
    """
    sum_cost, sum_weight = carry
    denominator = per_pixel(sum_weight, layout)
    if eps:
        denominator = denominator + eps
    return sum_cost / denominator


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
