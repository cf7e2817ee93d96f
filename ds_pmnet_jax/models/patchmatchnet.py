"""PatchmatchNet (Wang et al., CVPR 2021), paper version, in Flax Linen.

A port of the official code at commit ``c6d2dce`` (the paper checkpoint ``model_000007``) that
reproduces its recorded outputs, quirks included (see ``reference/patchmatchnet/README.md``):

* Stages are numbered as in the official code: stage ``s`` works at ``1 / 2**s`` of the input,
  stage 3 (1/8) first. Config tuples run coarse to fine, ``(stage 3, stage 2, stage 1)``.
* Stage 3, iteration 1: 48 stratified hypotheses in inverse depth, **index 0 the farthest**,
  no propagation; it alone computes the pixel-wise view weights, which every later iteration
  reuses (nearest-upsampled per stage).
* Later iterations: local perturbation in inverse depth (descending depth, index N/2 the
  previous estimate, clamped to the range), then adaptive propagation of the middle hypothesis
  to learned neighbour positions, concatenated and **sorted ascending**. Stage 1 has no
  propagation, so it keeps the descending order that its index regression and the confidence
  window rely on.
* Cost: group-wise correlation per source view, aggregated as ``sum_i w_i S_i / sum_i w_i``
  with **no epsilon**; adaptive spatial aggregation over 9 learned neighbours weighted by
  feature and depth similarity; softmax as ``exp(log_softmax)``.
* Regression: expectation, except stage 1's last iteration (inverse-depth index regression).
* Photometric confidence: the probability mass in the window ``[idx - 1, idx + 2]`` around the
  **truncated** expected index. The refined depth is **not clamped** to the depth range.
* ``official_sampling=True`` reproduces the align_corners mismatch of the propagation and
  evaluation grids: a neighbour meant at pixel ``x`` is read at ``x * W / (W - 1) - 0.5``
  (likewise ``y``), border-clamped. The weights were trained with it.

Layouts: feature maps ``[B, h, w, C]``, hypothesis stacks and probabilities ``[B, D, h, w]``
(``geometry``/``samplers`` convention), matching costs ``[B, D, h, w, G]`` (NDHWC, so the 1x1x1
Conv3d nets see ``G`` channels), offsets ``[B, h, w, 2M]`` with channel ``2i`` the x and
``2i + 1`` the y offset of neighbour ``i`` in pixels of the stage. Depths are in the units of
``depth_range`` (mm for DTU), along the camera z axis.

Gradients follow the official ``detach`` calls: the warp sampling positions, the depth
weights, the reference features of the feature-weight net, the hypotheses' starting depth and
the reused view weights carry no gradient; the propagation offsets learn through the regressed
depth, the evaluation offsets through the sampled features and scores.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ds_pmnet_jax import costs, geometry, samplers
from ds_pmnet_jax.layers import ConvBnReLU, ConvTranspose2d, batch_norm, conv, pointwise_chain
from ds_pmnet_jax.models.inputs import placeholder_inputs
from ds_pmnet_jax.modules.features import FeaturePyramid, features_per_view

STAGES = (3, 2, 1)  # coarse to fine; stage s is at 1 / 2**s of the input
FEATURE_CHANNELS = {3: 64, 2: 32, 1: 16}


@dataclasses.dataclass(frozen=True)
class PatchmatchNetConfig:
    """PatchmatchNet hyper-parameters; every tuple is ``(stage 3, stage 2, stage 1)``.

    Defaults are the paper's DTU settings (eval.sh, listed there fine to coarse as
    ``iteration 1 2 2``, ``num_sample 8 8 16``, ``interval_scale 0.005 0.0125 0.025``,
    ``range 6 4 2``, ``propagate_neighbors 0 8 16``, ``evaluate_neighbors 9 9 9``).

    Attributes:
      iterations: PatchMatch iterations per stage.
      num_sample: hypotheses from local perturbation per stage (N; stage 3 iteration 1 uses
        ``num_init`` random ones instead).
      interval_scale: perturbation step in normalised inverse depth; also the unit of the
        depth weights.
      propagation_range: dilation of the propagation pattern and of ``propa_conv`` /
        ``eval_conv``; the evaluation pattern uses ``propagation_range - 1``.
      propagate_neighbors: 0, 4, 8 or 16 propagated hypotheses.
      evaluate_neighbors: 9 or 17 neighbours of the adaptive spatial aggregation.
      groups: G of the group-wise correlation (must divide the stage's 64/32/16 channels).
      num_init: random hypotheses of stage 3, iteration 1.
      official_sampling: reproduce the official align_corners mismatch of the propagation /
        evaluation grids (positions ``x * W / (W - 1) - 0.5``, border clamp). ``False`` reads
        the neighbours at the intended pixel positions (not what the weights were trained with).
      inference_scans: in inference, run the feature net one view at a time, scan over the
        source views after the first, and run the 1x1x1 weight / similarity nets one hypothesis
        (or neighbour) slice at a time: the same function with one copy of each program and
        one view's or slice's activations, so less memory while running. ``False`` computes
        them all at once, as training does.
    """

    iterations: tuple[int, int, int] = (2, 2, 1)
    num_sample: tuple[int, int, int] = (16, 8, 8)
    interval_scale: tuple[float, float, float] = (0.025, 0.0125, 0.005)
    propagation_range: tuple[int, int, int] = (2, 4, 6)
    propagate_neighbors: tuple[int, int, int] = (16, 8, 0)
    evaluate_neighbors: tuple[int, int, int] = (9, 9, 9)
    groups: tuple[int, int, int] = (8, 8, 4)
    num_init: int = 48
    official_sampling: bool = True
    inference_scans: bool = True

    def __post_init__(self):
        for field in ("iterations", "num_sample", "interval_scale", "propagation_range",
                      "propagate_neighbors", "evaluate_neighbors", "groups"):
            value = getattr(self, field)
            if len(value) != 3:
                raise ValueError(f"PatchmatchNetConfig.{field} needs 3 values (stage 3, 2, 1), got {value}")
        for i, stage in enumerate(STAGES):
            if self.iterations[i] < 1:
                raise ValueError(f"iterations must be >= 1, got {self.iterations}")
            if self.num_sample[i] < 1:
                raise ValueError(f"num_sample must be >= 1, got {self.num_sample}")
            if self.propagate_neighbors[i] not in (0, 4, 8, 16):
                raise ValueError(f"propagate_neighbors must be 0, 4, 8 or 16, got {self.propagate_neighbors}")
            if self.evaluate_neighbors[i] not in (9, 17):
                raise ValueError(f"evaluate_neighbors must be 9 or 17, got {self.evaluate_neighbors}")
            if self.propagation_range[i] < 1:
                raise ValueError(f"propagation_range must be >= 1, got {self.propagation_range}")
            if FEATURE_CHANNELS[stage] % self.groups[i]:
                raise ValueError(f"groups {self.groups[i]} must divide {FEATURE_CHANNELS[stage]} (stage {stage})")
        if self.num_init < 1:
            raise ValueError(f"num_init must be >= 1, got {self.num_init}")

    def index(self, stage: int) -> int:
        """Position of ``stage`` (3, 2 or 1) in the config tuples."""
        return STAGES.index(stage)


# ---------------------------------------------------------------------------------------------
# Neighbour patterns and sampling positions
# ---------------------------------------------------------------------------------------------


def _square(dilation: int) -> np.ndarray:
    """3x3 pattern with its centre, row-major: ``[9, 2]`` offsets ``(dx, dy)``."""
    return np.asarray([(dx, dy) for dy in (-dilation, 0, dilation) for dx in (-dilation, 0, dilation)], np.float32)


def propagation_pattern(neighbors: int, dilation: int) -> np.ndarray:
    """Fixed propagation offsets ``[neighbors, 2]`` ``(dx, dy)`` in the official order."""
    if neighbors == 4:
        return np.asarray([(0, -dilation), (-dilation, 0), (dilation, 0), (0, dilation)], np.float32)
    if neighbors == 8:
        return samplers.ring_offsets((dilation,))
    if neighbors == 16:
        return samplers.ring_offsets((dilation, 2 * dilation))
    raise ValueError(f"propagate_neighbors must be 4, 8 or 16, got {neighbors}")


def evaluation_pattern(neighbors: int, dilation: int) -> np.ndarray:
    """Fixed evaluation offsets ``[neighbors, 2]`` ``(dx, dy)``: the 3x3 square (centre
    included), then for 17 the 8 non-centre points at twice the distance."""
    square = _square(dilation)
    if neighbors == 9:
        return square
    if neighbors == 17:
        outer = 2 * square[np.any(square != 0, axis=1)]
        return np.concatenate([square, outer])
    raise ValueError(f"evaluate_neighbors must be 9 or 17, got {neighbors}")


def sample_positions(pattern: np.ndarray, offsets: jax.Array, official: bool) -> jax.Array:
    """Per-pixel neighbour positions for propagation or evaluation.

    Args:
      pattern: ``[M, 2]`` fixed offsets ``(dx, dy)``.
      offsets: ``[B, h, w, 2M]`` learned offsets (channel ``2i`` x, ``2i + 1`` y) in pixels.
      official: map each position ``p`` to ``((p / ((n - 1) / 2) - 1) + 1) * (n / 2) - 0.5``
        (n = w for x, h for y) in float32, which is what ``grid_sample`` does with the
        official normalisation; otherwise keep ``p``.

    Returns:
      ``[B, M, h, w, 2]`` pixel coordinates ``(x, y)`` for a border-clamped bilinear read
      (``samplers.read_at``).
    """
    _, height, width, channels = offsets.shape
    num = pattern.shape[0]
    if channels != 2 * num:
        raise ValueError(f"offsets have {channels} channels, expected {2 * num}")
    learned = samplers.flow_from_channels(offsets)
    pos = samplers.neighbour_positions(jnp.asarray(pattern, offsets.dtype)[None, :, None, None, :] + learned)
    if official:
        size = jnp.asarray([width, height], offsets.dtype)
        pos = ((pos / ((size - 1.0) / 2.0) - 1.0) + 1.0) * (size / 2.0) - 0.5
    return pos


# ---------------------------------------------------------------------------------------------
# Hypotheses
# ---------------------------------------------------------------------------------------------


def random_hypotheses(u: jax.Array, depth_min: jax.Array, depth_max: jax.Array) -> jax.Array:
    """Stratified initialisation ``d_k = 1 / (1/d_max + (u_k + k) / D (1/d_min - 1/d_max))``.

    Args:
      u: ``[B, D, h, w]`` U[0, 1) draws; depth_min, depth_max: ``[B]``.

    Returns:
      ``[B, D, h, w]`` depths, index 0 the farthest.
    """
    t = samplers.stratified_from_uniform(u)
    return geometry.t_to_depth(t, depth_min[:, None, None, None], depth_max[:, None, None, None], xnp=jnp)


def perturbed_hypotheses(
    depth: jax.Array, depth_min: jax.Array, depth_max: jax.Array, num: int, interval_scale: float
) -> jax.Array:
    """Local perturbation in inverse depth (official ``DepthInitialization``).

    ``inv_k = 1/d + k (1/d_min - 1/d_max) interval_scale`` for ``k = -num//2 .. num//2 - 1``,
    clamped to ``[1/d_max, 1/d_min]``; ``num == 1`` returns ``d`` itself.

    Args:
      depth: ``[B, h, w]`` previous estimate; depth_min, depth_max: ``[B]``.

    Returns:
      ``[B, num, h, w]`` in descending depth; index ``num // 2`` is ``depth``.
    """
    if num == 1:
        return depth[:, None]
    inv_near = (1.0 / depth_min)[:, None, None, None]
    inv_far = (1.0 / depth_max)[:, None, None, None]
    steps = jnp.arange(-num // 2, num // 2, dtype=depth.dtype)[None, :, None, None]
    interval = (inv_near - inv_far) * interval_scale
    inv = 1.0 / depth[:, None] + interval * steps
    return 1.0 / jnp.clip(inv, inv_far, inv_near)


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------


class FeatureNet(FeaturePyramid):
    """Three-output FPN: ``[N, H, W, 3]`` in [0, 1] -> ``{3: [N, H/8, W/8, 64], 2: [N, H/4, W/4, 32],
    1: [N, H/2, W/2, 16]}`` (the shared pyramid with three levels, keyed by stage)."""

    channels: tuple = (64, 32, 16)

    def __call__(self, x: jax.Array, train: bool = False) -> dict[int, jax.Array]:
        coarse, mid, fine = super().__call__(x, train)
        return {3: coarse, 2: mid, 1: fine}


def _pointwise_chain(module: nn.Module, x: jax.Array, head: str, train: bool, sliced: bool) -> jax.Array:
    """1x1x1 Conv3d G->16->8 (BN, ReLU) -> 1 (with bias): ``[B, D, h, w, G] -> [B, D, h, w]``.

    Called inside a compact method of ``module``, so ``conv0``, ``conv1`` and ``head`` belong to
    it. With ``sliced`` (inference only), the layers are scanned over the D (or neighbour)
    slices with the same variables: the 16- and 8-channel activations then exist for one
    slice, where at stage 1 they were the largest buffers of the forward.
    """

    def chain(x: jax.Array) -> jax.Array:  # its layers belong to the module being run
        x = pointwise_chain(x, (16, 8), ("conv0", "conv1"), train)
        return conv(1, 1, ndim=3, padding=0, name=head)(x)[..., 0]

    if train or not sliced:
        return chain(x)
    scan = nn.scan(lambda mdl, carry, xs: (carry, chain(xs[:, None])[:, 0]),
                   variable_broadcast=("params", "batch_stats"), split_rngs={"params": False},
                   in_axes=1, out_axes=1)
    return scan(module, None, x)[1]


class PixelwiseNet(nn.Module):
    """Pixel-wise view weight of one source view: ``[B, D, h, w, G] -> [B, h, w]``
    (max over D of the sigmoid). ``sliced``: see :func:`_pointwise_chain`."""

    sliced: bool = True

    @nn.compact
    def __call__(self, similarity: jax.Array, train: bool = False) -> jax.Array:
        return jnp.max(jax.nn.sigmoid(_pointwise_chain(self, similarity, "conv2", train, self.sliced)), axis=1)


class SimilarityNet(nn.Module):
    """Score of every hypothesis, spatially aggregated over the evaluation neighbours.

    ``cost [B, D, h, w, G]``, ``positions [B, M, h, w, 2]``, ``weight [B, D, M, h, w]``
    -> ``[B, D, h, w]``: the per-hypothesis score read at the neighbours, weighted and summed.
    ``sliced``: see :func:`_pointwise_chain`.
    """

    sliced: bool = True

    @nn.compact
    def __call__(self, cost: jax.Array, positions: jax.Array, weight: jax.Array, train: bool = False):
        score = _pointwise_chain(self, cost, "similarity", train, self.sliced)  # [B, D, h, w]
        at_neighbours = samplers.read_at(score.transpose(0, 2, 3, 1), positions)  # [B, M, h, w, D]
        return jnp.sum(at_neighbours.transpose(0, 4, 1, 2, 3) * weight, axis=2)


class FeatureWeightNet(nn.Module):
    """Feature-similarity weight of each evaluation neighbour: ``[B, M, h, w]`` in (0, 1).

    ``ref_feature [B, h, w, C]`` is read at ``positions [B, M, h, w, 2]`` and correlated
    group-wise with the centre feature. ``sliced``: see :func:`_pointwise_chain`.
    """

    groups: int
    sliced: bool = True

    @nn.compact
    def __call__(self, ref_feature: jax.Array, positions: jax.Array, train: bool = False) -> jax.Array:
        ref_feature = jax.lax.stop_gradient(ref_feature)
        at_neighbours = samplers.read_at(ref_feature, positions)  # [B, M, h, w, C]
        corr = costs.groupwise_correlation(ref_feature[:, None], at_neighbours, self.groups)  # [B, M, h, w, G]
        return jax.nn.sigmoid(_pointwise_chain(self, corr, "similarity", train, self.sliced))


def depth_weight(
    hypotheses: jax.Array, depth_min: jax.Array, depth_max: jax.Array, positions: jax.Array, interval_scale: float
) -> jax.Array:
    """Depth-similarity weight of each evaluation neighbour (official ``depth_weight``).

    ``sigmoid((2 - clip(|t_nb - t| / interval_scale, 0, 4)) * 2)`` with ``t`` the normalised
    inverse depth of each hypothesis. hypotheses ``[B, D, h, w]``, positions ``[B, M, h, w, 2]``
    -> ``[B, D, M, h, w]`` (no gradient).
    """
    hypotheses = jax.lax.stop_gradient(hypotheses)
    positions = jax.lax.stop_gradient(positions)
    t = geometry.depth_to_t(hypotheses, depth_min[:, None, None, None], depth_max[:, None, None, None], xnp=jnp)
    t_nb = samplers.read_at(t.transpose(0, 2, 3, 1), positions).transpose(0, 4, 1, 2, 3)  # [B, D, M, h, w]
    diff = jnp.clip(jnp.abs(t_nb - t[:, :, None]) / interval_scale, 0.0, 4.0)
    return jax.lax.stop_gradient(jax.nn.sigmoid((2.0 - diff) * 2.0))


class Evaluation(nn.Module):
    """Matching cost, view weights and aggregated scores (official ``Evaluation``)."""

    pixel_wise: bool
    sliced: bool = True

    def setup(self):
        if self.pixel_wise:
            self.pixel_wise_net = PixelwiseNet(self.sliced)
        self.similarity_net = SimilarityNet(self.sliced)

    def view_weight(self, similarity: jax.Array, train: bool = False) -> jax.Array:
        """``[B, D, h, w, G] -> [B, h, w]``."""
        return self.pixel_wise_net(similarity, train)

    def score(self, cost: jax.Array, positions: jax.Array, weight: jax.Array, train: bool = False) -> jax.Array:
        """``[B, D, h, w, G] -> [B, D, h, w]``."""
        return self.similarity_net(cost, positions, weight, train)


class PatchMatchStage(nn.Module):
    """All PatchMatch iterations of one stage (official ``PatchMatch``).

    Attributes:
      stage: 3, 2 or 1 (1/8, 1/4, 1/2 of the input).
      config: the network config (this stage's entries are used).
    """

    stage: int
    config: PatchmatchNetConfig

    def _cfg(self, name: str):
        return getattr(self.config, name)[self.config.index(self.stage)]

    @property
    def has_propagation(self) -> bool:
        # The official code drops propagation when stage 1 runs a single iteration.
        return self._cfg("propagate_neighbors") > 0 and not (self.stage == 1 and self._cfg("iterations") == 1)

    def setup(self):
        dilation = self._cfg("propagation_range")
        if self.has_propagation:
            self.propa_conv = conv(2 * self._cfg("propagate_neighbors"), 3, padding=dilation, dilation=dilation,
                                   kernel_init=nn.initializers.zeros)
        self.eval_conv = conv(2 * self._cfg("evaluate_neighbors"), 3, padding=dilation, dilation=dilation,
                              kernel_init=nn.initializers.zeros)
        self.feature_weight_net = FeatureWeightNet(self._cfg("groups"), self.config.inference_scans)
        self.evaluation = Evaluation(pixel_wise=self.stage == 3, sliced=self.config.inference_scans)

    def __call__(
        self,
        ref_feature: jax.Array,
        src_features: jax.Array,
        K_ref: jax.Array,
        E_ref: jax.Array,
        K_src: jax.Array,
        E_src: jax.Array,
        depth_min: jax.Array,
        depth_max: jax.Array,
        depth: jax.Array | None,
        view_weights: jax.Array | None,
        rand_init: jax.Array | None,
        train: bool = False,
        return_intermediates: bool = False,
    ) -> dict:
        """Run the stage.

        Args:
          ref_feature: ``[B, h, w, C]``; src_features: ``[B, S, h, w, C]`` (S source views).
          K_ref ``[B, 3, 3]``, E_ref ``[B, 4, 4]``, K_src ``[B, S, 3, 3]``, E_src ``[B, S, 4, 4]``:
            intrinsics at this stage's resolution and world->camera extrinsics.
          depth_min, depth_max: ``[B]``.
          depth: ``[B, h, w]`` estimate from the previous stage (None for random init).
          view_weights: ``[B, h, w, S]`` from stage 3 (None to compute them here).
          rand_init: ``[B, num_init, h, w]`` U[0, 1) draws for the random initialisation.
          return_intermediates: also return the intermediates (offsets, hypotheses, probabilities).

        Returns:
          dict with ``depths`` (one ``[B, h, w]`` per iteration), ``prob`` (last iteration,
          ``[B, D, h, w]``), ``view_weights`` ``[B, h, w, S]`` and, with ``return_intermediates``, the
          intermediates.
        """
        iterations = self._cfg("iterations")
        num_sample = self._cfg("num_sample")
        interval_scale = self._cfg("interval_scale")
        dilation = self._cfg("propagation_range")
        official = self.config.official_sampling
        random_init = rand_init is not None
        if not random_init and depth is None:
            raise ValueError(f"stage {self.stage} needs a depth estimate or random draws")
        debug: dict = {"ref_feature": ref_feature}

        if self.has_propagation:
            propa_offset = self.propa_conv(ref_feature)
            propa_pos = sample_positions(propagation_pattern(self._cfg("propagate_neighbors"), dilation),
                                         propa_offset, official)
            debug["propa_offset"] = propa_offset
        eval_offset = self.eval_conv(ref_feature)
        eval_pos = sample_positions(evaluation_pattern(self._cfg("evaluate_neighbors"), dilation - 1),
                                    eval_offset, official)
        feature_weight = self.feature_weight_net(ref_feature, eval_pos, train)  # [B, M, h, w]
        debug.update(eval_offset=eval_offset, feature_weight=feature_weight)

        depths, hyp_init, hyp_eval, probs = [], [], [], []
        prob = None
        for it in range(1, iterations + 1):
            if it == 1 and random_init:
                hyp = random_hypotheses(rand_init, depth_min, depth_max)
                hyp_init.append(hyp)
            else:
                start = jax.lax.stop_gradient(depth)
                hyp = perturbed_hypotheses(start, depth_min, depth_max, num_sample, interval_scale)
                hyp_init.append(hyp)
                if self.has_propagation and not (self.stage == 1 and it == iterations):
                    mid = hyp[:, hyp.shape[1] // 2]
                    propagated = samplers.read_at(mid[..., None], propa_pos)[..., 0]  # [B, N, h, w]
                    hyp = samplers.sort_hypotheses(jnp.concatenate([hyp, propagated], axis=1))
            hyp_eval.append(hyp)

            weight = depth_weight(hyp, depth_min, depth_max, eval_pos, interval_scale)
            weight = weight * feature_weight[:, None]
            weight = weight / jnp.sum(weight, axis=2, keepdims=True)

            compute_view_weights = self.stage == 3 and view_weights is None
            cost, new_view_weights = self._cost(ref_feature, src_features, K_ref, E_ref, K_src, E_src, hyp,
                                                None if compute_view_weights else view_weights, train)
            if compute_view_weights:
                view_weights = jax.lax.stop_gradient(new_view_weights)
            score = self.evaluation.score(cost, eval_pos, weight, train)
            prob = jnp.exp(jax.nn.log_softmax(score, axis=1))
            probs.append(prob)

            if self.stage == 1 and it == iterations:
                num = hyp.shape[1]
                index = samplers.expected_index(prob)
                inv_first = 1.0 / hyp[:, 0]
                inv_last = 1.0 / hyp[:, -1]
                depth = 1.0 / (inv_first + index / (num - 1) * (inv_last - inv_first))
            else:
                depth = jnp.sum(hyp * prob, axis=1)
            depths.append(depth)

        out = {"depths": tuple(depths), "prob": prob, "view_weights": view_weights}
        if return_intermediates:
            debug.update(hyp_init=tuple(hyp_init), hyp_eval=tuple(hyp_eval), prob=tuple(probs))
            out["intermediates"] = debug
        return out

    def _cost(self, ref_feature, src_features, K_ref, E_ref, K_src, E_src, hyp, view_weights, train):
        """View-weighted group-wise correlation ``[B, D, h, w, G]`` and the view weights used
        (computed here when ``view_weights`` is None), ``[B, h, w, S]``."""
        hyp = jax.lax.stop_gradient(hyp)  # the official warp grid is built under no_grad
        groups = self._cfg("groups")

        def add_view(mdl, carry, xs):
            src_feature, K_s, E_s, stored = xs

            def view_weight(similarity):  # [B, D, h, w, G] -> [B, h, w]
                if view_weights is None:
                    return mdl.evaluation.view_weight(similarity, train), None
                return stored, None

            carry, (vw, _) = costs.add_weighted_view(carry, ref_feature, src_feature, hyp, K_ref, E_ref, K_s, E_s,
                                                     groups, view_weight)
            return carry, vw

        views = src_features.shape[1]
        stored = view_weights if view_weights is not None else jnp.zeros((views,), hyp.dtype)  # a placeholder
        per_view = [(src_features[:, v], K_src[:, v], E_src[:, v], stored[..., v]) for v in range(views)]
        # The first view starts from a scalar carry, so no zero volume is stored.
        carry, vw = add_view(self, (0.0, 0.0), per_view[0])
        used = [vw]
        if train or not self.config.inference_scans:
            # Unrolled, as in the official code: a scan would sum the views' gradients in another
            # order, and the parity with the recordings is for this form.
            for xs in per_view[1:]:
                carry, vw = add_view(self, carry, xs)
                used.append(vw)
        elif views > 1:
            # Inference scans the other views: XLA then holds one view's volumes at a time,
            # where the unrolled views' volumes overlapped.
            rest = jax.tree.map(lambda *a: jnp.stack(a, axis=0), *per_view[1:])
            scan = nn.scan(add_view, variable_broadcast=("params", "batch_stats"), split_rngs={"params": False})
            carry, rest_vw = scan(self, carry, rest)
            used += [rest_vw[i] for i in range(views - 1)]
        # No epsilon, as in the paper code (HEAD adds 1e-5).
        return costs.weighted_view_mean(carry, 0.0), jnp.stack(used, axis=-1)


class Refinement(nn.Module):
    """Depth refinement at full resolution (official ``Refinement``, paper version).

    ``img [B, H, W, 3]``, ``depth [B, H/2, W/2]``, ``depth_min/max [B]`` -> ``[B, H, W]``, not
    clamped to the range.
    """

    @nn.compact
    def __call__(self, img: jax.Array, depth: jax.Array, depth_min: jax.Array, depth_max: jax.Array,
                 train: bool = False) -> jax.Array:
        dmin = depth_min[:, None, None, None]
        dmax = depth_max[:, None, None, None]
        depth = (depth[..., None] - dmin) / (dmax - dmin)  # [B, h, w, 1] in [0, 1]
        conv0 = ConvBnReLU(8, name="conv0")(img, train)
        x = ConvBnReLU(8, name="conv1")(depth, train)
        x = ConvBnReLU(8, name="conv2")(x, train)
        x = ConvTranspose2d(8, 3, stride=2, padding=1, output_padding=1, use_bias=False, name="deconv")(x)
        x = nn.relu(batch_norm(train, name="bn")(x))
        x = ConvBnReLU(8, name="conv3")(jnp.concatenate([x, conv0], axis=-1), train)
        residual = conv(1, 3, padding=1, use_bias=False, name="res")(x)
        depth = samplers.upsample_nearest(depth) + residual
        return (depth * (dmax - dmin) + dmin)[..., 0]


def photometric_confidence(prob: jax.Array) -> jax.Array:
    """Official confidence from the final stage-1 probabilities ``[B, D, h, w]`` -> ``[B, h, w]``.

    ``s[k] = p[k-1] + p[k] + p[k+1] + p[k+2]`` (zeros outside), read at the expected index
    **truncated** to an integer and clamped to ``[0, D - 1]``.
    """
    index = samplers.expected_index(prob).astype(jnp.int32)  # astype truncates, like .long()
    return samplers.window_mass(prob, jnp.clip(index, 0, prob.shape[1] - 1), before=1, after=2)


class PatchmatchNet(nn.Module):
    """PatchmatchNet, paper version (see the module docstring for the behaviour it reproduces).

    Call with:
      images: ``[B, V, H, W, 3]`` float32 RGB in [0, 1] (no mean/std normalisation); view 0 is
        the reference. H and W must be multiples of 8, at least 16.
      K: ``[B, V, 3, 3]`` intrinsics of the full-size images; stage s uses ``K`` with rows 0, 1
        scaled by ``2**-s``.
      E: ``[B, V, 4, 4]`` world->camera extrinsics.
      depth_range: ``[B, 2]`` ``(depth_min, depth_max)``.
      rand_init: ``[B, num_init, H/8, W/8]`` U[0, 1) draws of the random initialisation (pass the
        official ``rand_000`` for parity), or
      key: a PRNG key from which they are drawn (``jax.random.uniform(key, that shape)``).
      train: BatchNorm with batch statistics (needs ``mutable=['batch_stats']``).
      return_intermediates: also return per-stage internals (costs memory).

    Returns a dict:
      ``depth`` ``[B, H, W]`` refined depth; ``confidence`` ``[B, H, W]`` photometric confidence;
      ``depths`` ``{"stage_3": (it1, it2), "stage_2": (...), "stage_1": (...)}`` each
      ``[B, H/2**s, W/2**s]``; ``view_weights`` ``[B, H/8, W/8, V-1]``; ``prob`` ``[B, D, H/2, W/2]``
      the final stage-1 probabilities; with ``return_intermediates``, ``intermediates`` per
      stage (``ref_feature``, ``eval_offset``, ``propa_offset``, ``feature_weight``,
      ``hyp_init``, ``hyp_eval``, ``prob`` per iteration) and ``refine_input``.
    """

    config: PatchmatchNetConfig = PatchmatchNetConfig()

    @nn.compact
    def __call__(
        self,
        images: jax.Array,
        K: jax.Array,
        E: jax.Array,
        depth_range: jax.Array,
        *,
        rand_init: jax.Array | None = None,
        key: jax.Array | None = None,
        train: bool = False,
        return_intermediates: bool = False,
    ) -> dict:
        images = jnp.asarray(images, jnp.float32)
        K = jnp.asarray(K, jnp.float32)
        E = jnp.asarray(E, jnp.float32)
        depth_range = jnp.asarray(depth_range, jnp.float32)
        if images.ndim != 5 or images.shape[-1] != 3:
            raise ValueError(f"images must be [B, V, H, W, 3], got {images.shape}")
        batch, views, height, width, _ = images.shape
        if views < 2:
            raise ValueError(f"need a reference and at least one source view, got V = {views}")
        if height % 8 or width % 8 or height < 16 or width < 16:
            raise ValueError(f"H and W must be multiples of 8 and at least 16, got {height}x{width}")
        if K.shape != (batch, views, 3, 3) or E.shape != (batch, views, 4, 4):
            raise ValueError(f"K must be {(batch, views, 3, 3)} and E {(batch, views, 4, 4)}, got {K.shape}, {E.shape}")
        if depth_range.shape != (batch, 2):
            raise ValueError(f"depth_range must be {(batch, 2)}, got {depth_range.shape}")
        init_shape = (batch, self.config.num_init, height // 8, width // 8)
        if (rand_init is None) == (key is None):
            raise ValueError("give exactly one of rand_init and key")
        if rand_init is None:
            rand_init = jax.random.uniform(key, init_shape, jnp.float32)
        rand_init = jnp.asarray(rand_init, jnp.float32)
        if rand_init.shape != init_shape:
            raise ValueError(f"rand_init must be {init_shape}, got {rand_init.shape}")
        depth_min, depth_max = depth_range[:, 0], depth_range[:, 1]

        if train:
            # The official net runs FeatureNet once per view, so BatchNorm sees one view at a time.
            feature_net = FeatureNet(name="feature")
            per_view = [feature_net(images[:, v], train) for v in range(views)]
            features = {s: jnp.stack([f[s] for f in per_view], axis=1) for s in STAGES}
        elif self.config.inference_scans:
            # The same function, one view at a time (the same variables): the full-resolution
            # activations exist for one view, and the stored pyramid is the scan's output, which
            # XLA cannot fuse into the stages' reads (it kept their inputs alive until stage 1).
            levels = features_per_view(self, FeatureNet.channels, images, name="feature")
            features = dict(zip(STAGES, levels))
        else:
            flat = FeatureNet(name="feature")(images.reshape((batch * views, height, width, 3)), train)
            features = {s: f.reshape((batch, views) + f.shape[1:]) for s, f in flat.items()}

        stages = {s: PatchMatchStage(s, self.config, name=f"patchmatch_{s}") for s in STAGES}
        depth, view_weights = None, None
        out: dict = {"depths": {}}
        intermediates: dict = {}
        for s in STAGES:
            K_s = geometry.scale_intrinsics(K, 2.0 ** -s, xnp=jnp)
            result = stages[s](
                features[s][:, 0], features[s][:, 1:], K_s[:, 0], E[:, 0], K_s[:, 1:], E[:, 1:],
                depth_min, depth_max, depth, view_weights, rand_init if s == 3 else None,
                train=train, return_intermediates=return_intermediates,
            )
            out["depths"][f"stage_{s}"] = result["depths"]
            if return_intermediates:
                intermediates[f"stage_{s}"] = result["intermediates"]
            if s == 3:
                out["view_weights"] = result["view_weights"]
            depth = jax.lax.stop_gradient(result["depths"][-1])
            view_weights = result["view_weights"]
            if s > 1:
                depth = samplers.upsample_nearest(depth)
                view_weights = samplers.upsample_nearest(view_weights)
            prob = result["prob"]

        out["depth"] = Refinement(name="upsample_net")(images[:, 0], depth, depth_min, depth_max, train)
        out["confidence"] = samplers.upsample_nearest(photometric_confidence(prob))
        out["prob"] = prob
        if return_intermediates:
            intermediates["refine_input"] = depth
            out["intermediates"] = intermediates
        return out


# ---------------------------------------------------------------------------------------------
# PyTorch state_dict <-> Flax variables
# ---------------------------------------------------------------------------------------------

# Flax leaf name -> (PyTorch leaf name, collection).
_LEAVES = {
    "kernel": ("weight", "params"),
    "transposed_kernel": ("weight", "params"),
    "scale": ("weight", "params"),
    "bias": ("bias", "params"),
    "mean": ("running_mean", "batch_stats"),
    "var": ("running_var", "batch_stats"),
}


def _flax_axes(leaf: str, ndim: int) -> tuple[int, ...]:
    """Permutation taking a PyTorch tensor to the Flax layout: ``flax = torch.transpose(perm)``."""
    if leaf == "kernel" and ndim == 4:
        return (2, 3, 1, 0)  # OIHW -> HWIO
    if leaf == "kernel" and ndim == 5:
        return (2, 3, 4, 1, 0)  # OIDHW -> DHWIO
    if leaf == "transposed_kernel":
        return (2, 3, 0, 1)  # ConvTranspose [in, out, kH, kW] -> [kH, kW, in, out]
    return tuple(range(ndim))


def _abstract_variables(config: PatchmatchNetConfig) -> dict:
    """Shapes of the Flax variables (no computation; parameter shapes do not depend on the input)."""
    size = 16
    model = PatchmatchNet(config)
    rng = jnp.zeros((1, config.num_init, size // 8, size // 8), jnp.float32)
    return jax.eval_shape(lambda: model.init(jax.random.key(0), *placeholder_inputs(1, 2, size, size), rand_init=rng))


def _torch_entries(config: PatchmatchNetConfig) -> dict[str, tuple]:
    """``torch key -> (collection, flax path, flax shape, perm)`` for every variable."""
    entries = {}
    for collection, tree in _abstract_variables(config).items():
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            names = tuple(p.key for p in path)
            torch_leaf, expected_collection = _LEAVES[names[-1]]
            if expected_collection != collection:
                raise AssertionError(f"unexpected variable {collection}/{'/'.join(names)}")
            key = ".".join(names[:-1] + (torch_leaf,))
            entries[key] = (collection, names, tuple(leaf.shape), _flax_axes(names[-1], len(leaf.shape)))
    return entries


def _set(tree: dict, path: tuple[str, ...], value) -> None:
    for name in path[:-1]:
        tree = tree.setdefault(name, {})
    tree[path[-1]] = value


def params_from_state_dict(
    state_dict: Mapping[str, np.ndarray], config: PatchmatchNetConfig = PatchmatchNetConfig()
) -> dict:
    """Flax variables from an official PatchmatchNet (paper version) ``state_dict``.

    Keys are the module names without ``nn.DataParallel``'s ``module.`` prefix (a key that still
    has it is stripped). Conv weights OIHW -> HWIO, Conv3d OIDHW -> DHWIO, ConvTranspose
    ``[in, out, kH, kW]`` -> ``[kH, kW, in, out]``; BatchNorm ``weight/bias`` -> ``scale/bias``
    and ``running_mean/var`` -> ``batch_stats`` ``mean/var``; ``num_batches_tracked`` is dropped.

    Returns:
      ``{"params": ..., "batch_stats": ...}`` of float32 numpy arrays.

    Raises:
      ValueError: listing every unknown, missing and mis-shaped key.
    """
    entries = _torch_entries(config)
    given = {}
    for name, value in state_dict.items():
        name = name[len("module."):] if name.startswith("module.") else name
        if name.endswith(".num_batches_tracked"):
            continue
        given[name] = np.asarray(value)
    unknown = sorted(set(given) - set(entries))
    missing = sorted(set(entries) - set(given))
    misshaped = []
    variables: dict = {"params": {}, "batch_stats": {}}
    for name, value in given.items():
        if name not in entries:
            continue
        collection, path, shape, perm = entries[name]
        torch_shape = tuple(shape[perm.index(i)] for i in range(len(shape)))
        if value.shape != torch_shape:
            misshaped.append(f"{name}: expected {list(torch_shape)}, got {list(value.shape)}")
            continue
        _set(variables[collection], path, np.ascontiguousarray(value.astype(np.float32).transpose(perm)))
    if unknown or missing or misshaped:
        parts = []
        if unknown:
            parts.append(f"unknown keys {unknown}")
        if missing:
            parts.append(f"missing keys {missing}")
        if misshaped:
            parts.append(f"mis-shaped keys {misshaped}")
        raise ValueError("PatchmatchNet state_dict does not match the model: " + "; ".join(parts))
    return variables


def state_dict_from_params(
    variables: Mapping, config: PatchmatchNetConfig = PatchmatchNetConfig(), *, prefix: str = ""
) -> dict[str, np.ndarray]:
    """The inverse of :func:`params_from_state_dict`: PyTorch-layout float32 arrays.

    Args:
      variables: ``{"params": ..., "batch_stats": ...}``.
      prefix: prepended to every key (``"module."`` for an ``nn.DataParallel`` checkpoint).

    Returns:
      ``{key: array}`` without ``num_batches_tracked`` entries.
    """
    out = {}
    for name, (collection, path, _, perm) in _torch_entries(config).items():
        value = variables[collection]
        for p in path:
            value = value[p]
        inverse = tuple(perm.index(i) for i in range(len(perm)))
        out[prefix + name] = np.ascontiguousarray(np.asarray(value, np.float32).transpose(inverse))
    return out
