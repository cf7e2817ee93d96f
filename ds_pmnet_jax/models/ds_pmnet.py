"""DS-PMNet: learned PatchMatch with deformable hypothesis sampling (docs/design.md §2-§6).

The four scales (1/8, 1/4, 1/2, 1) are unrolled with static shapes, one PatchMatch iteration
per scale:

    features = FPN(images)
    F_1..F_3 = PlaneIndicator(phi_1..3 of the reference); F_4 = 2 upsample(F_3)
    t_1      = stratified_init(key, m0)                                   (stage I)
    for l > 1:  t_l = sort(perturb(mu_{l-1}, E[sigma2]_{l-1}) ++ propagate(mu_{l-1}, F_l))
    mu_l, psi_l, u_l, E[sigma2]_l = ProbabilisticMatcher_l(t_l)          (stages III, IV)

``psi = (alpha_1, alpha_2, sigma2)`` is the Laplace mixture of each source view and ``u`` its
visibility (eq. 5). ``sigma2``, like ``sigma1``, is a *scale*, not a variance: the width (the
standard deviation; Laplace scale ``b = sigma2 / sqrt(2)``) of the second Laplace component, in
hypothesis-index units of its level (z units, where ``sigma2 = 1`` is about one hypothesis
interval ``delta_l``; see ``ds_pmnet_jax.samplers``). ``E[sigma2]`` is its visibility-weighted
mean over the source views, in the same units.

Everything between scales (mu and E[sigma2], upsampled nearest) is detached, as in
PatchmatchNet; the samplers themselves stay differentiable. The Table 3 ablation is the two
switches ``propagation`` and ``perturbation`` of :class:`DSPMNetConfig`.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from ds_pmnet_jax import geometry, samplers
from ds_pmnet_jax.modules.features import FeaturePyramid, features_per_view
from ds_pmnet_jax.modules.matcher import (
    LAYOUTS,
    WARP_PARTS,
    WARP_TAPS,
    ProbabilisticMatcher,
    matcher_by_row_tiles,
    resolve_warp_parts,
)
from ds_pmnet_jax.modules.plane_indicator import PlaneIndicator, base_pattern, fixed_flow, upsample_flow

NUM_LEVELS = 4
PROPAGATION_READS = ("coarse", "upsampled")


@dataclasses.dataclass(frozen=True)
class DSPMNetConfig:
    """Every number of the model. Per-scale tuples are ordered by level 1..4 (1/8 .. 1).

    Attributes:
      feature_channels: FPN output channels per level.
      m0: stratified initial hypotheses at level 1 (also sets the unit delta_l = 1/(m0 2^(l-1))).
      m1: propagated hypotheses per level (first m1 of the M plane-flow neighbours; 0 at level 1).
      m2: perturbation hypotheses per level (level 1 unused: it is initialised).
      perturbation_range: the perturbation range ``eps`` of ``mu +- eps E[sigma2] delta_{l-1}``
        per level (Table 4's {-,2,2,1}; the field was called ``eps`` before, see ``RENAMED``).
      groups: group-wise correlation groups G per level.
      num_neighbors: M, the plane-flow neighbours; base_dilation: d of the ring base pattern.
      corr_radius: R1 of the intra-view correlation; decoder_width, decoder_blocks,
        decoder_slope: the plane-flow decoder; flow_upsample: how F_1 is upsampled in eq. 3.
      decoder_norm: ``"per_level"`` (the shared trunk's convolutions with one BatchNorm per
        level, so eval mode normalises each level with its own statistics) or ``"shared"``
        (one BatchNorm for the three levels, whose running statistics mix them).
      propagation_read: how stage II reads the previous estimate at a neighbour ``p + F[p]``:
        ``"coarse"`` samples the previous level's map bilinearly at the corresponding coarse
        position, so the hypothesis varies smoothly with the flow and the flow gets a gradient
        everywhere; ``"upsampled"`` samples the nearest-upsampled map bilinearly, which is
        constant inside each 2x2 block (zero gradient with respect to the flow there).
      uncertainty_channels, regulariser_channels: matcher widths.
      regulariser_depth_blocks: inference only (``train=False``): for each of the regulariser's
        three 3x3x3 convolutions, how many hypothesis planes one 2D convolution computes at once
        (``layers.Conv3d.depth_block``); the same function, a speed setting. Training uses
        ``(1, 1, 1)``, the plain depth fold.
      sigma1: the fixed sigma of the first Laplace component (z units);
      visibility_radius: R2; visibility_squared: eq. 5 as printed (True) or the plain interval
        probability (False).
      propagation: ``"plane_flow"`` (P_theta) or ``"fixed"`` (the ring pattern gamma * base).
      perturbation: ``"laplace"`` (eq. 6) or ``"uniform"`` (m2 bin midpoints over
        ``mu +- perturbation_range kappa delta_{l-1}``).
      uniform_kappa: kappa of the uniform baseline.
      confidence_radius: the confidence is the probability mass within this many hypotheses of
        the expected index at the finest scale.
      min_z: warp validity threshold on the source depth.
      eval_tile_size: inference only (``train=False``): a scale whose hypothesis volume
        ``D_l H_l W_l`` exceeds this runs its matcher on ``ceil(D_l H_l W_l / eval_tile_size)``
        row windows, one at a time (``modules.matcher.matcher_by_row_tiles``: the same
        function, less peak memory); 0 never tiles.
      matcher_layout: how the matchers lay out their cost volumes, ``"auto"`` (groups first for
        inference, groups last for training), ``"groups_first"`` or ``"groups_last"``: the same
        function and variables, a speed and compile-time trade-off
        (``modules.matcher.resolve_layout``).
      warp_channel_planes: per level, with the groups-first layout only: the warp gathers each
        correlation group's channels from their own zero-bordered block, one gather for a point's
        four taps (``geometry.warp_feature_planes`` with ``block = C / G``), the same function.
        It is faster on the finest level, whose 8-channel map is larger than the CPU's caches,
        and slower on the coarse levels' small maps with 16 to 64 channels.
      warp_taps: whether the matchers' channel-row warps gather the four bilinear taps as one
        array: ``"auto"`` (stacked for training, separate for inference), ``"stacked"`` or
        ``"separate"``; the same function, a speed setting (``modules.matcher.resolve_warp_taps``).
      warp_parts: whether the matchers of levels 2-4 get their hypotheses as the perturbation
        and the propagation, unsorted, each part warped on its own (the perturbation's warp then
        has no position gradient) and the cost sorted after the views, or as one sorted stack:
        ``"auto"`` (parts for training, sorted for inference), ``"split"`` or ``"sorted"``; the
        same function, a speed setting (``modules.matcher.resolve_warp_parts``). A matcher on
        row windows always gets the sorted stack.
      fused_embedding: whether training computes the matchers' uncertainty embeddings (the 1x1x1
        layers, groups last) through ``layers.pointwise_bn_relu``: the batch statistics from
        the input's moments and the gradient in closed form. The same function and variables,
        a speed setting; inference (groups first) is unaffected.
      tap_products: whether training computes the narrow 3x3 convolutions (the regulariser's
        output layer, the uncertainty head, the Plane Indicator's two predictors) as one channel
        product to the kernel's taps and a sum of the shifted taps (``layers.conv2d``'s
        ``tap_products``): the same function, a speed setting; inference keeps the convolutions.
      correlation_plane_gradient: whether training differentiates the matchers' group-wise
        correlations (groups last) through the written-out gradient of
        ``costs.groupwise_correlation``'s ``plane_gradient``: the cotangent stored once and the
        reference features' gradient as a sum of the D planes. The same function and gradients
        (to float32 rounding), a speed setting; inference is unaffected.
    """

    feature_channels: tuple = (64, 32, 16, 8)
    m0: int = 48
    m1: tuple = (0, 8, 8, 8)
    m2: tuple = (0, 16, 8, 8)
    perturbation_range: tuple = (0.0, 2.0, 2.0, 1.0)
    groups: tuple = (8, 8, 4, 4)
    num_neighbors: int = 16
    base_dilation: int = 2
    corr_radius: int = 4
    decoder_width: int = 32
    decoder_blocks: int = 4
    decoder_slope: float = 0.1
    flow_upsample: str = "bilinear"
    decoder_norm: str = "per_level"
    propagation_read: str = "coarse"
    uncertainty_channels: tuple = (16, 8)
    regulariser_channels: int = 8
    regulariser_depth_blocks: tuple = (2, 4, 16)
    sigma1: float = 1.0
    visibility_radius: float = 1.0
    visibility_squared: bool = True
    propagation: str = "plane_flow"
    perturbation: str = "laplace"
    uniform_kappa: float = 2.0
    confidence_radius: int = 2
    min_z: float = 1e-3
    eval_tile_size: int = 8_000_000
    matcher_layout: str = "auto"
    warp_channel_planes: tuple = (False, False, False, True)
    warp_taps: str = "auto"
    warp_parts: str = "auto"
    fused_embedding: bool = True
    tap_products: bool = True
    correlation_plane_gradient: bool = True

    # Old field names still read from saved configs and overrides (ds_pmnet_jax.config).
    RENAMED: ClassVar[dict] = {"eps": "perturbation_range"}

    def __post_init__(self):
        for name in ("feature_channels", "m1", "m2", "perturbation_range", "groups", "warp_channel_planes"):
            if len(getattr(self, name)) != NUM_LEVELS:
                raise ValueError(f"DSPMNetConfig.{name} needs one value per level (4), got {getattr(self, name)}")
        if self.propagation not in ("plane_flow", "fixed"):
            raise ValueError(f"DSPMNetConfig.propagation must be 'plane_flow' or 'fixed', got {self.propagation!r}")
        if self.perturbation not in ("laplace", "uniform"):
            raise ValueError(f"DSPMNetConfig.perturbation must be 'laplace' or 'uniform', got {self.perturbation!r}")
        if self.decoder_norm not in ("per_level", "shared"):
            raise ValueError(f"DSPMNetConfig.decoder_norm must be 'per_level' or 'shared', got {self.decoder_norm!r}")
        if self.propagation_read not in PROPAGATION_READS:
            raise ValueError(f"DSPMNetConfig.propagation_read must be one of {PROPAGATION_READS}, got "
                             f"{self.propagation_read!r}")
        if self.matcher_layout not in LAYOUTS:
            raise ValueError(f"DSPMNetConfig.matcher_layout must be one of {LAYOUTS}, got {self.matcher_layout!r}")
        if self.warp_taps not in WARP_TAPS:
            raise ValueError(f"DSPMNetConfig.warp_taps must be one of {WARP_TAPS}, got {self.warp_taps!r}")
        if self.warp_parts not in WARP_PARTS:
            raise ValueError(f"DSPMNetConfig.warp_parts must be one of {WARP_PARTS}, got {self.warp_parts!r}")
        if len(self.regulariser_depth_blocks) != 3 or min(self.regulariser_depth_blocks) < 1:
            raise ValueError("DSPMNetConfig.regulariser_depth_blocks needs three values >= 1, got "
                             f"{self.regulariser_depth_blocks}")
        if self.m1[0] != 0:
            raise ValueError("DSPMNetConfig.m1[0] must be 0: level 1 has no previous estimate to propagate")
        if any(m > self.num_neighbors for m in self.m1):
            raise ValueError(f"DSPMNetConfig.m1 {self.m1} exceeds num_neighbors M = {self.num_neighbors}")
        for c, g in zip(self.feature_channels, self.groups):
            if c % g:
                raise ValueError(f"DSPMNetConfig.groups {self.groups} must divide feature_channels "
                                 f"{self.feature_channels}")
        if self.num_neighbors % 8:
            raise ValueError(f"DSPMNetConfig.num_neighbors must be a multiple of 8, got {self.num_neighbors}")

    def unit(self, level: int) -> float:
        """``delta_level`` in t."""
        return samplers.scale_unit(level, self.m0)

    def num_hypotheses(self, level: int) -> int:
        return self.m0 if level == 1 else self.m2[level - 1] + self.m1[level - 1]


def expected_index_confidence(prob: jax.Array, radius: int) -> jax.Array:
    """Probability mass within ``radius`` hypotheses of the (rounded) expected index.

    ``prob [B, D, H, W]`` (softmax over D) -> ``[B, H, W]`` in [0, 1].
    """
    centre = jnp.round(samplers.expected_index(prob)).astype(jnp.int32)
    return samplers.window_mass(prob, centre, before=radius, after=radius)


class DSPMNet(nn.Module):
    """The whole network.

    Call with ``images [B, V, H, W, 3]`` in [0, 1] (view 0 the reference), ``K [B, V, 3, 3]``
    for the full-size images, ``E [B, V, 4, 4]`` world->camera, ``depth_range [B, 2]``
    (min, max in the dataset's units), a PRNG ``key`` for the stratified initialisation, and
    ``train``. H and W must be multiples of 8.

    Returns a dict (level tuples ordered 1/8 .. 1):
      ``depth [B, H, W]`` (final, dataset units), ``depths`` (per level ``[B, H_l, W_l]``),
      ``t`` (per level, normalised inverse depth), ``hypotheses`` (per level ``[B, D_l, H_l,
      W_l]`` depths, sorted), ``alpha`` (per level ``[B, V-1, H_l, W_l, 2]``), ``sigma2`` and
      ``visibility`` (per level ``[B, V-1, H_l, W_l]``), ``e_sigma2`` (per level ``[B, H_l,
      W_l]``, z units of its level), ``uncertainty [B, H, W]`` (the finest E[sigma2]),
      ``confidence [B, H, W]`` (softmax mass near the expectation), ``mixture_confidence
      [B, H, W]`` (``P(|z - mu| < R2)`` averaged over views), ``flows`` (per level ``[B, M,
      H_l, W_l, 2]`` pixels) and ``flow`` (the finest).
    """

    config: DSPMNetConfig = DSPMNetConfig()

    @nn.compact
    def __call__(self, images, K, E, depth_range, *, key, train: bool = False):
        cfg = self.config
        batch, views, height, width, _ = images.shape
        if views < 2:
            raise ValueError(f"DS-PMNet needs a reference and at least one source view, got V = {views}")
        if train or self.is_initializing():
            feats = FeaturePyramid(cfg.feature_channels, name="features")(
                images.reshape((batch * views,) + images.shape[2:]), train)
            feats = [f.reshape((batch, views) + f.shape[1:]) for f in feats]
        else:  # the same function, one view at a time: a fraction of the peak memory
            feats = list(features_per_view(self, cfg.feature_channels, images, name="features"))
        sizes = [(f.shape[2], f.shape[3]) for f in feats]

        # Stage II's fields for every level.
        pattern = base_pattern(cfg.num_neighbors, cfg.base_dilation)
        if cfg.propagation == "plane_flow":
            f1, f2, f3 = PlaneIndicator(cfg.num_neighbors, cfg.base_dilation, cfg.corr_radius, cfg.decoder_width,
                                        cfg.decoder_blocks, cfg.decoder_slope, cfg.flow_upsample,
                                        cfg.decoder_norm, cfg.tap_products, name="plane_indicator")(
                tuple(f[:, 0] for f in feats[:3]), train)
            flows = (f1, f2, f3, 2.0 * upsample_flow(f3, 2, cfg.flow_upsample))
        else:
            flows = tuple(fixed_flow(pattern, batch, h, w, level) for level, (h, w) in enumerate(sizes, start=1))

        out = {k: [] for k in ("depths", "t", "hypotheses", "alpha", "sigma2", "visibility", "e_sigma2")}
        dmin = depth_range[:, 0, None, None]
        dmax = depth_range[:, 1, None, None]
        mu = e_sigma2 = prob = None
        split = resolve_warp_parts(cfg.warp_parts, train)
        for level in range(1, NUM_LEVELS + 1):
            h, w = sizes[level - 1]
            if level == 1:
                hyps = samplers.stratified_init(key, (batch, h, w), cfg.m0, dtype=images.dtype)
            else:
                mu_up = samplers.upsample_nearest(jax.lax.stop_gradient(mu))
                sigma_up = samplers.upsample_nearest(jax.lax.stop_gradient(e_sigma2))
                prev_unit = cfg.unit(level - 1)
                if cfg.perturbation == "laplace":
                    parts = [samplers.laplace_perturbation(mu_up, sigma_up * prev_unit,
                                                           cfg.perturbation_range[level - 1], cfg.m2[level - 1])]
                else:
                    half = cfg.perturbation_range[level - 1] * cfg.uniform_kappa * prev_unit
                    parts = [samplers.uniform_perturbation(mu_up, half, cfg.m2[level - 1])]
                m1 = cfg.m1[level - 1]
                if m1:
                    flow = flows[level - 1][:, :m1]
                    if cfg.propagation_read == "coarse":
                        parts.append(samplers.flow_gather_coarse(jax.lax.stop_gradient(mu), flow))
                    else:
                        parts.append(samplers.flow_gather(mu_up, flow))
                hyps = tuple(parts)
            K_l = geometry.intrinsics_at_level(K, level, NUM_LEVELS, xnp=jnp)
            matcher_kwargs = dict(groups=cfg.groups[level - 1], uncertainty_channels=cfg.uncertainty_channels,
                                  regulariser_channels=cfg.regulariser_channels,
                                  regulariser_depth_blocks=cfg.regulariser_depth_blocks, sigma1=cfg.sigma1,
                                  visibility_radius=cfg.visibility_radius, squared=cfg.visibility_squared,
                                  min_z=cfg.min_z, layout=cfg.matcher_layout,
                                  warp_channel_planes=bool(cfg.warp_channel_planes[level - 1]),
                                  warp_taps=cfg.warp_taps, fused_embedding=cfg.fused_embedding,
                                  tap_products=cfg.tap_products,
                                  correlation_plane_gradient=cfg.correlation_plane_gradient)
            volume = cfg.num_hypotheses(level) * h * w
            tiles = -(-volume // cfg.eval_tile_size) if cfg.eval_tile_size > 0 else 1
            tiled = tiles > 1 and not train and not self.is_initializing()
            if isinstance(hyps, tuple) and (tiled or not split):  # the row windows slice one stack
                hyps = samplers.sort_hypotheses(jnp.concatenate(hyps, axis=1))
            matcher_in = (feats[level - 1][:, 0], feats[level - 1][:, 1:], hyps, depth_range, K_l, E)
            if tiled:
                res = matcher_by_row_tiles(self, matcher_kwargs, tiles, *matcher_in, name=f"matcher{level}")
            else:
                res = ProbabilisticMatcher(**matcher_kwargs, name=f"matcher{level}")(*matcher_in, train)
            mu, e_sigma2, prob = res["t"], res["e_sigma2"], res["prob"]
            hyps = res["hypotheses"]
            out["depths"].append(geometry.t_to_depth(mu, dmin, dmax, xnp=jnp))
            out["t"].append(mu)
            out["hypotheses"].append(geometry.t_to_depth(hyps, dmin[:, None], dmax[:, None], xnp=jnp))
            for name in ("alpha", "sigma2", "visibility", "e_sigma2"):
                out[name].append(res[name])

        result = {k: tuple(v) for k, v in out.items()}
        alpha, sigma2 = result["alpha"][-1], result["sigma2"][-1]
        sigma = jnp.stack([jnp.full_like(sigma2, cfg.sigma1), sigma2], axis=-1)
        result.update(
            depth=result["depths"][-1],
            uncertainty=result["e_sigma2"][-1],
            confidence=expected_index_confidence(prob, cfg.confidence_radius),
            mixture_confidence=jnp.mean(samplers.mixture_interval_prob(cfg.visibility_radius, alpha, sigma), axis=1),
            flows=flows,
            flow=flows[-1],
        )
        return result
