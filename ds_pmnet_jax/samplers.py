"""Depth-hypothesis samplers of DS-PMNet (pure JAX; no Flax). A public API; the PatchmatchNet
port reads its neighbours and hypotheses with the same functions.

Every function is pure and ``jit``-, ``vmap``- and ``grad``-able; randomness comes only from
an explicit PRNG key argument.

Units and layout (docs/design.md §1-§6):

* Hypotheses live in normalised inverse depth ``t`` (see ``geometry.depth_to_t``): 0 at
  ``d_max``, 1 at ``d_min``. Hypothesis stacks are ``[B, D, H, W]`` (hypothesis axis after
  the batch axis); per-pixel maps are ``[B, H, W]``.
* The per-scale unit is ``delta_level = 1 / (m0 * 2**(level - 1))`` in t. The Laplace mixture
  at a scale is expressed in ``z = (t - t_mu) / delta_level``, so ``sigma = 1`` is about one
  hypothesis interval.
* A Laplace component with "sigma" ``s`` has density ``1/(sqrt(2) s) exp(-sqrt(2)|z-mu|/s)``,
  i.e. scale ``b = s / sqrt(2)`` and standard deviation ``s`` (eq. 4 of the paper with the
  sign typo fixed).
* Offsets and flow fields are in pixels of the map they index, ordered ``(dx, dy)``; a pixel
  centre is at integer coordinates (the gather works in pixel coordinates, so no
  ``align_corners`` convention is involved).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ds_pmnet_jax import geometry

_SQRT2 = math.sqrt(2.0)


# ---------------------------------------------------------------------------------------------
# Stage I: stratified initialisation
# ---------------------------------------------------------------------------------------------


def scale_unit(level: int, m0: int) -> float:
    """``delta_level = 1 / (m0 * 2**(level - 1))``: the hypothesis interval in t at a scale."""
    if level < 1:
        raise ValueError(f"level must be >= 1, got {level}")
    return 1.0 / (m0 * 2.0 ** (level - 1))


def stratified_from_uniform(u: jax.Array) -> jax.Array:
    """Stratified hypotheses from given U[0, 1) draws.

    Args:
      u: ``[..., D, H, W]`` uniform draws, one per interval.

    Returns:
      ``t [..., D, H, W]`` with ``t_k = (k + u_k) / D``: exactly one hypothesis in each of the
      D equal intervals of ``[0, 1]``; index 0 is the farthest (t near 0). This is the
      PatchmatchNet initialisation, so its recorded draws can be fed in for parity.
    """
    num = u.shape[-3]
    k = jnp.arange(num, dtype=u.dtype)[:, None, None]
    return (k + u) / num


def stratified_init(key: jax.Array, shape: tuple[int, int, int], num: int, dtype=jnp.float32) -> jax.Array:
    """Stage I: one uniform draw per inverse-depth interval.

    Args:
      key: PRNG key.
      shape: ``(B, H, W)``.
      num: ``m0``, the number of intervals (hypotheses per pixel).

    Returns:
      ``t [B, num, H, W]`` in ``[0, 1)``, ascending along the hypothesis axis.
    """
    batch, height, width = shape
    u = jax.random.uniform(key, (batch, num, height, width), dtype=dtype)
    return stratified_from_uniform(u)


# ---------------------------------------------------------------------------------------------
# Stage II: propagation
# ---------------------------------------------------------------------------------------------


def ring_offsets(dilations: tuple[int, ...] = (2, 4)) -> np.ndarray:
    """The fixed propagation pattern: one ring of 8 neighbours per dilation.

    Args:
      dilations: ring radii in pixels, inner first. DS-PMNet's default base pattern is rings
        at ``1*d`` and ``2*d`` with ``d = 2`` (M = 16); PatchmatchNet uses ``(2, 4)`` at 1/8 and
        ``(4,)`` at 1/4.

    Returns:
      ``[8 * len(dilations), 2]`` float32 offsets ``(dx, dy)`` in pixels. Within a ring the
      order is row-major over the 3x3 neighbourhood without its centre: (-d,-d), (0,-d),
      (d,-d), (-d,0), (d,0), (-d,d), (0,d), (d,d) as (dx, dy) -- PatchmatchNet's order.
    """
    out = []
    for d in dilations:
        for dy in (-d, 0, d):
            for dx in (-d, 0, d):
                if dx == 0 and dy == 0:
                    continue
                out.append((dx, dy))
    return np.asarray(out, dtype=np.float32)


def flow_to_channels(flow: jax.Array) -> jax.Array:
    """``[B, M, H, W, 2] -> [B, H, W, 2M]``: a flow field as conv channels, neighbour-major
    (channel ``2i`` the x and ``2i + 1`` the y offset of neighbour ``i``)."""
    b, m, h, w, _ = flow.shape
    return flow.transpose(0, 2, 3, 1, 4).reshape(b, h, w, 2 * m)


def flow_from_channels(x: jax.Array) -> jax.Array:
    """``[B, H, W, 2M] -> [B, M, H, W, 2]``: the inverse of :func:`flow_to_channels` (how both
    models read the offsets a convolution predicts)."""
    b, h, w, c = x.shape
    if c % 2:
        raise ValueError(f"a flow field needs an even channel count (2 per neighbour), got {c}")
    return x.reshape(b, h, w, c // 2, 2).transpose(0, 3, 1, 2, 4)


def neighbour_positions(offsets: jax.Array) -> jax.Array:
    """Absolute pixel positions ``p + offsets[p]``: ``[B, M, H, W, 2]`` offsets ``(dx, dy)`` ->
    ``[B, M, H, W, 2]`` coordinates ``(x, y)`` (pixel centres at integers)."""
    _, _, height, width, _ = offsets.shape
    grid = geometry.pixel_grid(height, width, dtype=offsets.dtype, xnp=jnp)
    return grid[None, None] + offsets


def read_at(maps: jax.Array, positions: jax.Array, *, padding: str = "border") -> jax.Array:
    """Bilinear read of ``maps [B, H, W, C]`` at ``positions [B, M, h, w, 2]`` (pixel
    coordinates ``(x, y)``) -> ``[B, M, h, w, C]``; ``padding`` is ``"border"`` (clamp) or
    ``"zeros"``. The one gather behind both models' propagation and neighbour reads."""
    values, _ = geometry.bilinear_sample_batch(maps, positions, padding=padding, xnp=jnp)
    return values


def flow_gather(field: jax.Array, offsets: jax.Array, *, padding: str = "border") -> jax.Array:
    """Propagation: sample a map at per-pixel offset positions (the plane-flow gather).

    Args:
      field: ``[B, H, W]`` map to read (e.g. the previous depth or t estimate).
      offsets: ``[B, M, H, W, 2]`` per-pixel offsets ``(dx, dy)`` in pixels (a fixed pattern
        broadcasts as ``ring_offsets()[None, :, None, None, :]``).
      padding: ``"border"`` (clamp positions to the image, docs/design.md §3) or ``"zeros"``.

    Returns:
      ``[B, M, H, W]``: ``out[b, m, y, x] = field[b]`` bilinearly sampled at
      ``(x, y) + offsets[b, m, y, x]``.
    """
    batch, height, width = field.shape
    offsets = jnp.broadcast_to(offsets, (batch, offsets.shape[1], height, width, 2))
    return read_at(field[..., None], neighbour_positions(offsets), padding=padding)[..., 0]


def flow_gather_coarse(coarse: jax.Array, offsets: jax.Array, factor: int = 2, *,
                       padding: str = "border") -> jax.Array:
    """Propagation from the coarser level: read a ``factor``-times smaller map at the coarse
    position of each fine neighbour ``p + offset``.

    Pixel centres are at integer coordinates on both grids, and fine position ``x`` is coarse
    position ``x / factor``: the convention of ``geometry.intrinsics_at_level`` (``K`` scaled
    with no half-pixel shift) and of the stride-2 feature pyramid (coarse pixel ``i`` is centred
    on fine pixel ``factor * i``). Unlike reading the nearest-upsampled map (:func:`flow_gather` of
    :func:`upsample_nearest`), which is constant inside each ``factor x factor`` block, the
    value changes with the offset everywhere, so the offsets get a gradient.

    Args:
      coarse: ``[B, h, w]`` map at the coarser level.
      offsets: ``[B, M, h * factor, w * factor, 2]`` offsets ``(dx, dy)`` in fine pixels.
      factor: the size ratio of the two levels.
      padding: ``"border"`` (clamp) or ``"zeros"``.

    Returns:
      ``[B, M, h * factor, w * factor]``.
    """
    batch, height, width = coarse.shape
    offsets = jnp.broadcast_to(offsets, (batch, offsets.shape[1], height * factor, width * factor, 2))
    return read_at(coarse[..., None], neighbour_positions(offsets) / factor, padding=padding)[..., 0]


def decode_plane_flow(guide: jax.Array, residual: jax.Array) -> jax.Array:
    """Eq. 3, literally: refine an upsampled coarse plane flow with a residual field.

    ``F[p] = G[p] + R[p + G[p]]`` for each of the M neighbours, with the single 2-channel
    residual field ``R`` read bilinearly (border clamp) at each neighbour position.

    Args:
      guide: ``[B, M, H, W, 2]`` ``G = gamma * F_1`` upsampled to this level, pixels ``(dx, dy)``.
      residual: ``[B, H, W, 2]`` residual field ``R``, pixels.

    Returns:
      ``[B, M, H, W, 2]``.
    """
    return guide + read_at(residual, neighbour_positions(guide))


# ---------------------------------------------------------------------------------------------
# The Laplace mixture (eq. 4)
# ---------------------------------------------------------------------------------------------


def _log_alpha(alpha: jax.Array) -> jax.Array:
    return jnp.log(jnp.maximum(alpha, jnp.finfo(alpha.dtype).tiny))


def laplace_log_prob(z: jax.Array, sigma: jax.Array, loc: jax.Array = 0.0) -> jax.Array:
    """Log density of one Laplace component, ``-log(sqrt(2) s) - sqrt(2)|z - loc| / s``."""
    return -jnp.log(_SQRT2 * sigma) - _SQRT2 * jnp.abs(z - loc) / sigma


def mixture_log_prob(z: jax.Array, alpha: jax.Array, sigma: jax.Array, loc: jax.Array = 0.0) -> jax.Array:
    """Log density of the Laplace mixture ``sum_k alpha_k Laplace(z; loc, sigma_k)``.

    Args:
      z: ``[...]`` points (z units).
      alpha: ``[..., K]`` mixture weights (non-negative, summing to 1 over the last axis).
      sigma: ``[..., K]`` component sigmas (> 0; ``b = sigma / sqrt(2)``).
      loc: ``[...]`` shared location (0 when z is already centred on the estimate).

    Returns:
      ``[...]``, computed as a log-sum-exp, so it stays finite for extreme ``z`` and sigma.
    """
    z = jnp.asarray(z)
    comp = laplace_log_prob(z[..., None], sigma, jnp.asarray(loc)[..., None])
    return jax.scipy.special.logsumexp(comp + _log_alpha(alpha), axis=-1)


def mixture_nll(z: jax.Array, alpha: jax.Array, sigma: jax.Array, loc: jax.Array = 0.0) -> jax.Array:
    """Negative log-likelihood ``-log p(z)`` of the mixture, elementwise ``[...]``."""
    return -mixture_log_prob(z, alpha, sigma, loc)


def laplace_cdf(z: jax.Array, sigma: jax.Array, loc: jax.Array = 0.0) -> jax.Array:
    """CDF of one Laplace component with sigma ``sigma`` (scale ``sigma / sqrt(2)``)."""
    x = _SQRT2 * (z - loc) / sigma
    # Both branches are written with exp of a non-positive argument, so neither overflows.
    half_tail = 0.5 * jnp.exp(-jnp.abs(x))
    return jnp.where(x < 0, half_tail, 1.0 - half_tail)


def mixture_cdf(z: jax.Array, alpha: jax.Array, sigma: jax.Array, loc: jax.Array = 0.0) -> jax.Array:
    """CDF of the mixture: ``sum_k alpha_k F_k(z)``; shapes as in :func:`mixture_log_prob`."""
    z = jnp.asarray(z)
    return jnp.sum(alpha * laplace_cdf(z[..., None], sigma, jnp.asarray(loc)[..., None]), axis=-1)


def laplace_quantile(p: jax.Array, sigma: jax.Array = 1.0, loc: jax.Array = 0.0) -> jax.Array:
    """Inverse CDF ``Phi`` of one Laplace component: ``loc - b sign(p - 1/2) log(1 - 2|p - 1/2|)``.

    ``p`` in ``(0, 1)``; ``b = sigma / sqrt(2)``.
    """
    b = sigma / _SQRT2
    centred = p - 0.5
    return loc - b * jnp.sign(centred) * jnp.log1p(-2.0 * jnp.abs(centred))


def laplace_interval_prob(radius: jax.Array, sigma: jax.Array) -> jax.Array:
    """``P(|z - loc| < radius)`` for one component: ``1 - exp(-sqrt(2) radius / sigma)``."""
    return -jnp.expm1(-_SQRT2 * radius / sigma)


def mixture_interval_prob(radius: jax.Array, alpha: jax.Array, sigma: jax.Array) -> jax.Array:
    """``P(|z - loc| < radius)`` of the mixture: ``sum_k alpha_k (1 - exp(-sqrt(2) R / sigma_k))``."""
    return jnp.sum(alpha * laplace_interval_prob(jnp.asarray(radius)[..., None], sigma), axis=-1)


def visibility(alpha: jax.Array, sigma: jax.Array, radius: float = 1.0, *, squared: bool = True) -> jax.Array:
    """Eq. 5: the per-view visibility ``u_i`` from the mixture parameters.

    Args:
      alpha: ``[..., K]`` weights; sigma: ``[..., K]`` sigmas (z units); radius: ``R2``.
      squared: eq. 5 as printed, ``sum_k alpha_k [1 - exp(-sqrt(2) R / sigma_k)]^2``; with
        False, the plain interval probability ``P(|z - mu| < R)``.

    Returns:
      ``[...]`` in ``[0, 1]``.
    """
    inside = laplace_interval_prob(radius, sigma)
    if squared:
        inside = inside * inside
    return jnp.sum(alpha * inside, axis=-1)


# ---------------------------------------------------------------------------------------------
# Stage IV: perturbation
# ---------------------------------------------------------------------------------------------


def laplace_bin_offsets(perturbation_range: float, num: int, dtype=jnp.float32) -> jax.Array:
    """Unit offsets ``q_j`` of the probabilistic perturbation (eq. 6), for ``sigma = 1``.

    The range ``mu +- eps * sigma`` (``eps = perturbation_range``) holds mass
    ``P~ = 1 - exp(-sqrt(2) eps)`` of a Laplace with sigma 1. It is cut into ``num`` bins of
    equal mass with cumulative edges ``P*/2 + (j/num) P~`` (``P* = 1 - P~``), and ``q_j`` is the
    mean of the two edges mapped through the quantile ``Phi``.

    Returns:
      ``[num]`` ascending offsets in ``[-eps, eps]``, symmetric about 0.
    """
    p_in = -math.expm1(-_SQRT2 * perturbation_range)
    p_out = 1.0 - p_in
    edges = p_out / 2.0 + jnp.arange(num + 1, dtype=dtype) / num * p_in
    z_edges = laplace_quantile(edges)
    return 0.5 * (z_edges[:-1] + z_edges[1:])


def laplace_perturbation(mu: jax.Array, sigma_t: jax.Array, perturbation_range: float, num: int) -> jax.Array:
    """Eq. 6: uncertainty-aware hypotheses ``mu + sigma_t * q_j``, clamped to ``[0, 1]``.

    Args:
      mu: ``[B, H, W]`` previous estimate in t.
      sigma_t: ``[B, H, W]`` its uncertainty in t (``E[sigma2] * delta_{level-1}``).
      perturbation_range: ``eps`` of the range ``mu +- eps * sigma_t``; num: ``m2`` bins.

    Returns:
      ``[B, num, H, W]`` ascending in t.
    """
    q = laplace_bin_offsets(perturbation_range, num, dtype=mu.dtype)
    return jnp.clip(mu[:, None] + sigma_t[:, None] * q[None, :, None, None], 0.0, 1.0)


def uniform_perturbation(mu: jax.Array, half_range: jax.Array, num: int) -> jax.Array:
    """The baseline: ``num`` evenly spaced bin midpoints over ``mu +- half_range``, clamped.

    Args:
      mu: ``[B, H, W]`` in t; half_range: scalar or ``[B, H, W]`` in t
        (docs/design.md §6: ``perturbation_range * kappa * delta_{level-1}``).

    Returns:
      ``[B, num, H, W]`` with offsets ``half_range * ((2j + 1) / num - 1)``, ascending.
    """
    q = (2.0 * jnp.arange(num, dtype=mu.dtype) + 1.0) / num - 1.0
    half_range = jnp.broadcast_to(jnp.asarray(half_range, mu.dtype), mu.shape)
    return jnp.clip(mu[:, None] + half_range[:, None] * q[None, :, None, None], 0.0, 1.0)


def sorting_network_layers(num: int) -> tuple[tuple[tuple[int, int], ...], ...]:
    """Batcher's odd-even merge sort for ``num`` inputs, layer by layer: each layer is a tuple of
    compare-exchange pairs ``(i, j)``, ``i < j`` (the smaller value goes to ``i``), no input in
    two pairs of one layer, so a layer's pairs can be applied at once. Any ``num >= 1``; about
    ``log2(num) (log2(num) + 1) / 2`` layers (10 for 16, 15 for 24 to 32)."""
    layers = []
    p = 1
    while p < num:
        k = p
        while k >= 1:
            layer = []
            for j in range(k % p, num - k, 2 * k):
                for i in range(min(k, num - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        layer.append((i + j, i + j + k))
            if layer:
                layers.append(tuple(layer))
            k //= 2
        p *= 2
    return tuple(layers)


def sorting_network(num: int) -> tuple[tuple[int, int], ...]:
    """The pairs of :func:`sorting_network_layers`, in the order to apply them one at a time:
    about ``num log2(num)^2 / 4`` pairs (63 for 16, 132 for 24)."""
    return tuple(pair for layer in sorting_network_layers(num) for pair in layer)


@jax.custom_vjp
def sort_hypotheses(t: jax.Array) -> jax.Array:
    """Sort a hypothesis stack ``[B, D, H, W]`` ascending along D: the values and the gradient
    of ``jnp.sort(t, axis=1)``.

    Evaluated, it is a sorting network, one layer at a time over the whole stack: each layer
    reads every plane's partner plane (a static gather along D) and keeps the minimum or the
    maximum, and the stack is stored between layers. XLA:CPU's sort of a non-minor axis is a
    comparison sort per pixel, far slower. Written as elementwise ``minimum``/``maximum`` on D
    separate planes, the network became one loop per output plane (XLA:CPU makes no
    multi-output loops), each recomputing every comparator its plane depends on, which took
    far more memory and time to compile. The input is stored first too: otherwise
    XLA fuses what makes it (the propagation's gather, say) into the first layer's two reads.
    Differentiated, it is ``jnp.sort`` itself (each place's cotangent goes to the input that
    lands there): differentiating the network takes far longer to compile than ``jnp.sort``'s
    gradient.
    """
    num = t.shape[1]
    t = jax.lax.optimization_barrier(t)
    for layer in sorting_network_layers(num):
        partner = np.arange(num)
        low = np.zeros((1, num, 1, 1), bool)
        high = np.zeros((1, num, 1, 1), bool)
        for i, j in layer:
            partner[i], partner[j] = j, i
            low[0, i], high[0, j] = True, True
        other = t[:, partner]
        t = jnp.where(low, jnp.minimum(t, other), jnp.where(high, jnp.maximum(t, other), t))
        t = jax.lax.optimization_barrier(t)
    return t


sort_hypotheses.defvjp(lambda t: jax.vjp(lambda x: jnp.sort(x, axis=1), t), lambda vjp_fn, g: vjp_fn(g))


def hypothesis_order(t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The ascending order of a hypothesis stack ``t [B, D, H, W]`` along D, ties kept in their
    order (a stable sort's), both ways: ``(order, rank)``, each ``[B, D, H, W]`` int32, with
    ``jnp.take_along_axis(t, order, 1)`` sorted and ``rank`` the inverse permutation (the place
    of each entry: ``rank_i = #{j: t_j < t_i} + #{j < i: t_j = t_i}``). For values without NaN.

    Counted with ``D^2`` elementwise comparisons a pixel: for the few tens of hypotheses a level
    has, cheaper than XLA:CPU's comparison sort of a non-minor axis. Not differentiable
    (integers).
    """
    num = t.shape[1]
    earlier = np.tril(np.ones((num, num), bool), -1)[None, :, :, None, None]  # [i, j]: j < i
    ti, tj = t[:, :, None], t[:, None, :]
    rank = jnp.sum((tj < ti) | ((tj == ti) & earlier), axis=2, dtype=jnp.int32)
    places = jnp.arange(num, dtype=jnp.int32)
    # order[d] is the one i with rank_i = d.
    order = jnp.sum(jnp.where(rank[:, :, None] == places[None, None, :, None, None],
                              places[None, :, None, None, None], 0), axis=1, dtype=jnp.int32)
    return order, rank


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def apply_order(x: jax.Array, order: jax.Array, rank: jax.Array, axis: int = 1) -> jax.Array:
    """``x`` with its entries along ``axis`` put in the order of :func:`hypothesis_order`:
    ``take_along_axis(x, order, axis)``, so ``apply_order(t, *hypothesis_order(t))`` is
    ``jnp.sort(t, axis=1)``.

    ``order`` and ``rank`` have ``x``'s number of dimensions and broadcast against it
    (``order[..., None]`` for a groups-last cost volume ``[B, D, H, W, G]``). The gradient is the
    inverse permutation's gather, ``take_along_axis(g, rank, axis)``, where
    ``take_along_axis``'s own is a scatter-add.
    """
    return _take(x, order, axis)


def _take(x, index, axis):
    return jnp.take_along_axis(x, jnp.broadcast_to(index, x.shape), axis=axis, mode="promise_in_bounds")


apply_order.defvjp(lambda x, order, rank, axis: (_take(x, order, axis), rank),
                   lambda axis, rank, g: (_take(g, rank, axis), None, None))


# ---------------------------------------------------------------------------------------------
# Reading a distribution over the hypotheses
# ---------------------------------------------------------------------------------------------


def expected_index(prob: jax.Array) -> jax.Array:
    """``sum_k k p_k``: the expected hypothesis index of ``prob [B, D, H, W]`` (over D) ->
    ``[B, H, W]``, a float in ``[0, D - 1]`` (both models' confidence windows are centred on it,
    and PatchmatchNet's index regression interpolates at it)."""
    num = prob.shape[1]
    return jnp.sum(jnp.arange(num, dtype=prob.dtype)[None, :, None, None] * prob, axis=1)


def window_mass(prob: jax.Array, centre: jax.Array, before: int, after: int) -> jax.Array:
    """Probability mass of the hypotheses ``centre - before .. centre + after``: both models'
    confidence.

    Args:
      prob: ``[B, D, H, W]`` (a distribution over D).
      centre: ``[B, H, W]`` integer hypothesis indices in ``[0, D - 1]``.
      before, after: how many hypotheses below and above the centre the window holds; indices
        outside ``[0, D - 1]`` count as zero mass.

    Returns:
      ``[B, H, W]``, ``sum_{k = c - before}^{c + after} p_k``.
    """
    num = prob.shape[1]
    # Summed plane by plane in ascending k, the official PatchmatchNet's order: the recorded
    # confidences are bit-equal to this form, not to a masked reduction over D (XLA orders
    # that sum its own way).
    padded = jnp.pad(prob, ((0, 0), (before, after), (0, 0), (0, 0)))
    window = padded[:, 0:num]
    for shift in range(1, before + after + 1):
        window = window + padded[:, shift:shift + num]
    return jnp.take_along_axis(window, centre[:, None], axis=1)[:, 0]


# ---------------------------------------------------------------------------------------------
# Upsampling of depth-like maps
# ---------------------------------------------------------------------------------------------


def upsample_nearest(x: jax.Array, factor: int = 2) -> jax.Array:
    """Nearest upsampling of ``[B, H, W, ...]`` along H and W: ``out[i] = x[i // factor]``."""
    return jnp.repeat(jnp.repeat(x, factor, axis=1), factor, axis=2)


def _linear_weights(size_in: int, size_out: int):
    # Half-pixel centres (align_corners=False): output i sits at input (i + 0.5) * in/out - 0.5.
    pos = (np.arange(size_out) + 0.5) * (size_in / size_out) - 0.5
    pos = np.clip(pos, 0.0, size_in - 1)
    lo = np.floor(pos).astype(np.int32)
    hi = np.minimum(lo + 1, size_in - 1)
    w = (pos - lo).astype(np.float32)
    return lo, hi, w


def upsample_bilinear(x: jax.Array, factor: int = 2) -> jax.Array:
    """Bilinear upsampling of ``[B, H, W, ...]`` with half-pixel centres (edge clamped).

    Matches ``cv2.resize(INTER_LINEAR)`` and ``F.interpolate(mode='bilinear',
    align_corners=False)`` for integer factors.
    """
    height, width = x.shape[1], x.shape[2]
    lo, hi, w = _linear_weights(height, height * factor)
    wy = jnp.asarray(w, x.dtype).reshape((1, -1) + (1,) * (x.ndim - 2))
    x = jnp.take(x, lo, axis=1) * (1 - wy) + jnp.take(x, hi, axis=1) * wy
    lo, hi, w = _linear_weights(width, width * factor)
    wx = jnp.asarray(w, x.dtype).reshape((1, 1, -1) + (1,) * (x.ndim - 3))
    return jnp.take(x, lo, axis=2) * (1 - wx) + jnp.take(x, hi, axis=2) * wx
