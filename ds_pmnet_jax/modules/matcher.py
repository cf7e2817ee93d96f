"""The Probabilistic Matcher ``M_theta`` (docs/design.md §4) for one scale.

Per source view: group-wise correlation of the reference features with the source features
warped to every per-pixel hypothesis, the uncertainty branch giving the Laplace mixture
``psi_i = (alpha_1, alpha_2, sigma_2)`` and the eq. 5 visibility ``u_i`` (``visibility`` in the
code). ``sigma_2`` is a scale, not a variance: the standard deviation of the second Laplace
component in hypothesis-index (z) units of the scale, like ``sigma1``. The source views are
processed one at a time (a scan with running sums), so peak memory does not grow with
the number of views. The unified cost ``sum u_i S_i / (sum u_i + 1e-5)`` (the 1e-5 is
``ProbabilisticMatcher.denominator_eps``) goes through a 3D CNN, a softmax over the hypotheses,
and an expectation in normalised inverse depth ``t``.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from ds_pmnet_jax import costs, geometry, samplers
from ds_pmnet_jax.layers import Conv3d, Conv3dBnReLU, PlaneConv2d, conv, pointwise_chain
from ds_pmnet_jax.modules.shared_scan import shared_variable_scan

LAYOUTS = ("auto", "groups_first", "groups_last")
WARP_TAPS = ("auto", "separate", "stacked")
WARP_PARTS = ("auto", "sorted", "split")


def resolve_layout(layout: str, train: bool) -> str:
    """The cost-volume layout a matcher uses: ``"auto"`` is ``"groups_first"`` for inference and
    ``"groups_last"`` for training.

    Both compute the same function with the same variables. Groups first (``[B, G, D, H, W]``)
    lets XLA:CPU fuse the warp, the correlation and the uncertainty branch into a few loops,
    so inference runs faster. Its gradient, though, compiles for much longer without running
    faster, so training keeps groups last (``[B, D, H, W, G]``) and convolutions.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"matcher layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "auto":
        return "groups_last" if train else "groups_first"
    return layout


def resolve_warp_taps(warp_taps: str, train: bool) -> bool:
    """Whether a matcher's channel-row warp gathers its bilinear taps stacked
    (``geometry.bilinear_sample``'s ``stacked_taps``): ``"auto"`` stacks them for training only.

    The same function either way. Stacked, the warp's gradient is one reduction and one scatter
    where separate taps cost eight, each recomputing the incoming gradient, so a training step
    runs faster; evaluated, separate taps fuse into their consumers and run much faster.
    """
    if warp_taps not in WARP_TAPS:
        raise ValueError(f"matcher warp_taps must be one of {WARP_TAPS}, got {warp_taps!r}")
    return warp_taps == "stacked" or (warp_taps == "auto" and train)


def resolve_warp_parts(warp_parts: str, train: bool) -> bool:
    """Whether DS-PMNet hands a matcher its hypotheses as the parts they were made of (the
    perturbation, then the propagation), unsorted: ``"auto"`` does so for training only.

    The same function either way. The perturbation's hypotheses come from the detached previous
    estimate, so they have no gradient; warped on their own, they cost no derivative of their
    sampling positions, which the one sorted stack mixing them with the propagated hypotheses
    (whose gradient trains the plane flow) pays for all of them. The matcher sorts the unified
    cost before its regulariser (``samplers.hypothesis_order``). Evaluated, nothing has a
    gradient and the sorted stack runs the one warp.
    """
    if warp_parts not in WARP_PARTS:
        raise ValueError(f"matcher warp_parts must be one of {WARP_PARTS}, got {warp_parts!r}")
    return warp_parts == "split" or (warp_parts == "auto" and train)


class UncertaintyBranch(nn.Module):
    """``S_i`` -> ``alpha [B, H, W, 2]`` (softmax), ``sigma2 [B, H, W]`` (z units).

    1x1x1 Conv3d ``G -> c0 -> c1`` (BN, ReLU; ``layers.pointwise_chain``, as in PatchmatchNet's
    weight nets), max and mean over D, concatenated, then a 3x3 Conv2d to 3 channels:
    ``alpha = softmax(a1, a2)``, ``sigma2 = sigma1 + softplus(s)`` > sigma1. ``S_i`` is
    ``[B, G, D, H, W]`` with ``layout="groups_first"`` (the 1x1x1 layers are then
    :class:`PointwiseConv3dBnReLU`, with the variables of ``Conv3dBnReLU``), else ``[B, D, H, W, G]``.
    ``fused_embedding``: with the groups last, the 1x1x1 layers are
    ``layers.FusedPointwiseConv3dBnReLU`` (the same variables and function; their training
    gradient in closed form); ``tap_products``: in training, the groups-last head is
    ``layers.conv2d``'s tap products (the same function).
    """

    channels: tuple[int, int] = (16, 8)
    sigma1: float = 1.0
    layout: str = "groups_last"
    fused_embedding: bool = False
    tap_products: bool = False

    @nn.compact
    def __call__(self, cost: jax.Array, train: bool = False):
        groups_first = self.layout == "groups_first"
        x = pointwise_chain(cost, self.channels, ("embed0", "embed1"), train, channels_first=groups_first,
                            fused=self.fused_embedding)
        if groups_first:
            # Max and mean over D as elementwise chains over the D planes: one pass over the
            # volume, where two reductions over a non-minor axis read it twice.
            planes = [x[:, :, d] for d in range(x.shape[2])]
            pooled = [functools.reduce(jnp.maximum, planes), sum(planes) / len(planes)]
            # The head reads it channels first: no transpose to channels last.
            embedding = jnp.concatenate(pooled, axis=1)
            out = jnp.moveaxis(PlaneConv2d(3, 3, name="head")(embedding), 1, -1)
        else:
            embedding = jnp.concatenate([jnp.max(x, axis=1), jnp.mean(x, axis=1)], axis=-1)
            out = conv(3, 3, tap_products=train and self.tap_products, name="head")(embedding)
        alpha = jax.nn.softmax(out[..., :2], axis=-1)
        sigma2 = self.sigma1 + jax.nn.softplus(out[..., 2])
        return alpha, sigma2


class SourceViewStep(nn.Module):
    """One source view's contribution, written as a scan body over the source views: the shared
    ``costs.add_weighted_view`` with the uncertainty branch and eq. 5 as the weight net.

    ``carry = (sum u S, sum u [B, H, W], sum u sigma2 [B, H, W])`` with ``u`` the visibility,
    ``sum u S`` in the cost ``layout`` (``[B, G, D, H, W]`` or ``[B, D, H, W, G]``); ``xs =
    (src_features [B, H, W, C], K_src [B, 3, 3], E_src [B, 4, 4])``. Returns the new carry and
    ``(alpha [B, H, W, 2], sigma2 [B, H, W], visibility [B, H, W])``. ``visibility_radius`` is R2;
    ``stacked_taps`` and ``plane_gradient`` are ``costs.view_correlation``'s; ``fused_embedding``
    and ``tap_products`` the uncertainty branch's.
    """

    groups: int
    uncertainty_channels: tuple[int, int] = (16, 8)
    sigma1: float = 1.0
    visibility_radius: float = 1.0
    squared: bool = True
    min_z: float = 1e-3
    train: bool = False
    layout: str = "groups_last"
    warp_channel_planes: bool = False
    stacked_taps: bool = False
    fused_embedding: bool = False
    tap_products: bool = False
    plane_gradient: bool = False

    @nn.compact
    def __call__(self, carry, xs, ref_features, depth, K_ref, E_ref):
        src_features, K_src, E_src = xs

        def visibility(cost):  # the weight net: the uncertainty branch and eq. 5
            alpha, sigma2 = UncertaintyBranch(self.uncertainty_channels, self.sigma1, self.layout,
                                              self.fused_embedding, self.tap_products,
                                              name="uncertainty")(cost, self.train)
            sigma = jnp.stack([jnp.full_like(sigma2, self.sigma1), sigma2], axis=-1)
            return samplers.visibility(alpha, sigma, self.visibility_radius, squared=self.squared), (alpha, sigma2)

        sum_cost, sum_vis, sum_sigma = carry
        (sum_cost, sum_vis), (vis, (alpha, sigma2)) = costs.add_weighted_view(
            (sum_cost, sum_vis), ref_features, src_features, depth, K_ref, E_ref, K_src, E_src, self.groups,
            visibility, layout=self.layout, min_z=self.min_z, channel_planes=self.warp_channel_planes,
            stacked_taps=self.stacked_taps, plane_gradient=self.plane_gradient)
        return (sum_cost, sum_vis, sum_sigma + vis * sigma2), (alpha, sigma2, vis)


class Regulariser(nn.Module):
    """3D CNN over the unified cost: Conv3d 3x3x3 ``G -> c`` (BN, ReLU), ``c -> c`` (BN, ReLU),
    ``c -> 1``. ``[B, D, H, W, G] -> [B, D, H, W]`` logits. ``depth_blocks`` are the three
    layers' ``Conv3d.depth_block``: the same function, a speed setting. With these few channels,
    blocks of planes make inference faster, but in a training step they only lengthen the
    compilation (the step runs no faster), so training uses ``(1, 1, 1)``. ``tap_products``: in
    training, the output layer (``3 x 8 -> 1`` channels once folded) is ``layers.conv2d``'s tap
    products (the same function)."""

    channels: int = 8
    depth_blocks: tuple[int, int, int] = (1, 1, 1)
    tap_products: bool = False

    @nn.compact
    def __call__(self, cost: jax.Array, train: bool = False) -> jax.Array:
        b0, b1, b2 = self.depth_blocks
        x = Conv3dBnReLU(self.channels, 3, depth_block=b0, name="conv0")(cost, train)
        x = Conv3dBnReLU(self.channels, 3, depth_block=b1, name="conv1")(x, train)
        return Conv3d(1, (3, 3, 3), padding=((1, 1),) * 3, depth_block=b2, tap_products=train and self.tap_products,
                      name="conv2")(x)[..., 0]


class ProbabilisticMatcher(nn.Module):
    """Evaluate the hypotheses of one scale.

    Call with ``ref_features [B, H, W, C]``, ``src_features [B, S, H, W, C]``, hypotheses
    ``t [B, D, H, W]`` (normalised inverse depth, sorted), ``depth_range [B, 2]``, and the
    cameras at this scale ``K [B, V, 3, 3]``, ``E [B, V, 4, 4]`` (view 0 the reference).
    ``t`` may instead be a tuple of parts ``[B, D_k, H, W]`` (``sum D_k = D``), together in any
    order: each part is warped on its own (:func:`resolve_warp_parts` says why) and the matcher
    sorts the hypotheses and the unified cost before its regulariser, a stable sort as
    ``jnp.sort``'s, so the outputs are those of the sorted concatenation (up to the rounding of
    the sums over D, taken in another order).

    Returns a dict: ``t`` ``[B, H, W]`` (the expectation), ``hypotheses`` ``[B, D, H, W]`` (the
    sorted hypotheses ``prob`` is over), ``prob`` ``[B, D, H, W]``,
    ``alpha`` ``[B, S, H, W, 2]``, ``sigma2`` ``[B, S, H, W]``, ``visibility`` ``[B, S, H, W]``,
    ``e_sigma2`` ``[B, H, W]`` (``sum u_i sigma2_i / (sum u_i + 1e-5)``, z units).

    ``layout`` picks how the cost volumes are computed (:func:`resolve_layout`; the same
    function and variables either way). ``regulariser_depth_blocks`` are the regulariser's
    ``depth_blocks`` for inference; training uses ``(1, 1, 1)``. ``visibility_radius`` is R2;
    ``denominator_eps`` keeps the two visibility-weighted means finite where ``sum u_i`` is 0.
    ``warp_channel_planes``: with the groups first, the warp gathers each group's channels from
    their own block (``costs.view_correlation``'s ``channel_planes``; the same function, a speed
    setting).
    ``warp_taps``: whether the channel-row warp gathers its bilinear taps stacked
    (:func:`resolve_warp_taps`; the same function, a speed setting). ``fused_embedding``: with
    the groups last, the uncertainty branch's 1x1x1 layers train through
    ``layers.pointwise_bn_relu`` (the same function and variables, a speed setting).
    ``tap_products``: in training, the narrow convolutions (the uncertainty head, the
    regulariser's output layer) are ``layers.conv2d``'s tap products (a speed setting).
    ``correlation_plane_gradient``: with the groups last, the group-wise correlation's gradient
    of the reference features is written out (``costs.groupwise_correlation``'s
    ``plane_gradient``; the same function and gradients, a speed setting for training).
    """

    groups: int
    uncertainty_channels: tuple[int, int] = (16, 8)
    regulariser_channels: int = 8
    regulariser_depth_blocks: tuple[int, int, int] = (1, 1, 1)
    sigma1: float = 1.0
    visibility_radius: float = 1.0
    squared: bool = True
    min_z: float = 1e-3
    denominator_eps: float = 1e-5
    layout: str = "auto"
    warp_channel_planes: bool = False
    warp_taps: str = "auto"
    fused_embedding: bool = False
    tap_products: bool = False
    correlation_plane_gradient: bool = False

    @nn.compact
    def __call__(self, ref_features, src_features, t, depth_range, K, E, train: bool = False):
        in_parts = isinstance(t, (tuple, list))
        parts = tuple(t) if in_parts else (t,)
        t = parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=1)
        batch, num_hyp, height, width = t.shape
        dmin = depth_range[:, 0, None, None, None]
        dmax = depth_range[:, 1, None, None, None]
        depth = (tuple(geometry.t_to_depth(p, dmin, dmax, xnp=jnp) for p in parts) if in_parts
                 else geometry.t_to_depth(t, dmin, dmax, xnp=jnp))
        # With parts, the source views' steps see the hypotheses unsorted (the uncertainty
        # branch is pointwise along D, then a max and a mean), and the regulariser sorted.
        order = samplers.hypothesis_order(jax.lax.stop_gradient(t)) if in_parts else None
        # Training updates BatchNorm statistics view after view, so they are carried through the
        # scan; otherwise (and at init, when Flax's BatchNorm does not update) they are shared
        # read-only like the parameters.
        carry_stats = train and not self.is_initializing()
        layout = resolve_layout(self.layout, train)
        fields = dict(groups=self.groups, uncertainty_channels=self.uncertainty_channels, sigma1=self.sigma1,
                      visibility_radius=self.visibility_radius, squared=self.squared, min_z=self.min_z,
                      train=train, layout=layout, warp_channel_planes=self.warp_channel_planes,
                      stacked_taps=resolve_warp_taps(self.warp_taps, train), fused_embedding=self.fused_embedding,
                      tap_products=self.tap_products, plane_gradient=self.correlation_plane_gradient)
        dtype = ref_features.dtype
        groups_first = layout == "groups_first"
        volume = ((batch, self.groups, num_hyp, height, width) if groups_first
                  else (batch, num_hyp, height, width, self.groups))
        carry = (jnp.zeros(volume, dtype), jnp.zeros((batch, height, width), dtype),
                 jnp.zeros((batch, height, width), dtype))
        xs = (jnp.swapaxes(src_features, 0, 1), jnp.swapaxes(K[:, 1:], 0, 1), jnp.swapaxes(E[:, 1:], 0, 1))
        consts = (ref_features, depth, K[:, 0], E[:, 0])
        if carry_stats:
            scan = nn.scan(SourceViewStep, variable_broadcast="params", variable_carry="batch_stats",
                           split_rngs={"params": False}, in_axes=(0,) + (nn.broadcast,) * len(consts), out_axes=0,
                           # Training unrolls the few source views: the gradient then needs no
                           # per-iteration residual stacks, which the scan writes and reads back
                           # with dynamic slices.
                           unroll=src_features.shape[1])
            (sum_cost, sum_vis, sum_sigma), (alpha, sigma2, vis) = scan(**fields, name="views")(carry, xs, *consts)
        else:
            (sum_cost, sum_vis, sum_sigma), (alpha, sigma2, vis) = shared_variable_scan(
                self, SourceViewStep, "views", carry, xs, *consts, **fields)
        cost = costs.weighted_view_mean((sum_cost, sum_vis), self.denominator_eps, layout)
        if order is not None:
            expand = (lambda a: a[:, None]) if groups_first else (lambda a: a[..., None])
            cost = samplers.apply_order(cost, *map(expand, order), 2 if groups_first else 1)
            t = samplers.apply_order(t, *order)
        cost = jnp.moveaxis(cost, 1, -1) if groups_first else cost  # the regulariser's convs are channels last
        e_sigma2 = sum_sigma / (sum_vis + self.denominator_eps)
        blocks = (1, 1, 1) if train else tuple(self.regulariser_depth_blocks)
        logits = Regulariser(self.regulariser_channels, depth_blocks=blocks, tap_products=self.tap_products,
                             name="regulariser")(cost, train)
        prob = jax.nn.softmax(logits, axis=1)
        return {
            "t": jnp.sum(prob * t, axis=1),
            "hypotheses": t,
            "prob": prob,
            "alpha": jnp.swapaxes(alpha, 0, 1),
            "sigma2": jnp.swapaxes(sigma2, 0, 1),
            "visibility": jnp.swapaxes(vis, 0, 1),
            "e_sigma2": e_sigma2,
        }


# Rows of context a tile needs for exact outputs: the uncertainty head's 3x3 conv (1) feeds the
# visibility that weights the cost, then the regulariser's three 3x3x3 convs (3).
ROW_TILE_HALO = 4
# The row axis of each matcher output (without the tile axis).
_ROW_AXIS = {"t": 1, "hypotheses": 2, "prob": 2, "alpha": 2, "sigma2": 2, "visibility": 2, "e_sigma2": 1}


class _MatcherRowTile(ProbabilisticMatcher):
    """A scan body over row windows with ProbabilisticMatcher's exact variables (eval mode)."""

    def __call__(self, carry, xs, src_features, depth_range, E):
        ref_features, t, K = xs
        return carry, ProbabilisticMatcher.__call__(self, ref_features, src_features, t, depth_range, K, E, False)


def window_rows(height: int, tiles: int, halo: int = ROW_TILE_HALO) -> int:
    """The rows of every window of :func:`row_tiles`: ``min(height, ceil(height / tiles) + 2 halo)``."""
    tiles = max(1, min(int(tiles), height))
    return min(height, -(-height // tiles) + 2 * halo)


def row_tiles(height: int, tiles: int, halo: int = ROW_TILE_HALO) -> list[tuple[int, int, int]]:
    """Static row tiling ``[(window_start, out_start, out_stop), ...]`` of ``height`` rows.

    Every window has ``min(height, T + 2 halo)`` rows (``T = ceil(height / tiles)``) and lies
    inside the image; output rows ``[out_start, out_stop)`` are at least ``halo`` rows from any
    window edge that is not an image edge, and together they cover every row once.
    """
    tiles = max(1, min(int(tiles), height))
    rows = -(-height // tiles)
    win = window_rows(height, tiles, halo)
    out, done = [], 0
    for i in range(tiles):
        o = min(i * rows, height - rows)
        s = min(max(o - halo, 0), height - win)
        out.append((s, done, o + rows))
        done = o + rows
    return [(s, a, b) for s, a, b in out if b > a]


def matcher_by_row_tiles(parent: nn.Module, matcher_kwargs: dict, tiles: int, ref_features, src_features, t,
                         depth_range, K, E, *, name: str, halo: int = ROW_TILE_HALO) -> dict:
    """ProbabilisticMatcher (eval mode) on row windows of the reference, one window at a time.

    The same function and variables as ``ProbabilisticMatcher(**matcher_kwargs, name=name)``
    with ``train=False``: each window carries ``halo`` (``ROW_TILE_HALO``) rows of context and the
    reference principal point is shifted to the window, so the kept rows are exact; peak memory
    falls with the window size. ``parent`` is the calling module (the matcher is its child
    ``name``). Shapes as for :class:`ProbabilisticMatcher`.
    """
    height = t.shape[2]
    plan = row_tiles(height, tiles, halo)
    win = window_rows(height, tiles, halo)
    starts = [s for s, _, _ in plan]
    ref_w = jnp.stack([jax.lax.slice_in_dim(ref_features, s, s + win, axis=1) for s in starts])
    t_w = jnp.stack([jax.lax.slice_in_dim(t, s, s + win, axis=2) for s in starts])
    # Pixel row y of a window is row y + s of the image: shift the reference's c_y by -s.
    K_w = jnp.stack([K.at[:, 0, 1, 2].add(-float(s)) for s in starts])
    _, res = shared_variable_scan(parent, _MatcherRowTile, name, None, (ref_w, t_w, K_w), src_features, depth_range,
                                  E, **matcher_kwargs)
    out = {}
    for key, axis in _ROW_AXIS.items():
        parts = [jax.lax.slice_in_dim(res[key][i], a - s, b - s, axis=axis) for i, (s, a, b) in enumerate(plan)]
        out[key] = jnp.concatenate(parts, axis=axis)
    return out
