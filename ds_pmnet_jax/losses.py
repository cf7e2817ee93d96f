"""DS-PMNet's training loss (paper §Loss, docs/design.md §7).

``L = lambda1 L_depth + lambda2 L_NLL`` with

* ``L_depth = sum_l mean_valid |D_gt,l - D_l| / s``, the ground truth nearest-downsampled to
  each level (``gt[::f, ::f]``, as ``cv2.resize(INTER_NEAREST)``). The depth unit ``s`` is
  ``depth_units``: ``"range"`` (the default) measures the error in units of
  ``(d_max - d_min) / depth_range_reference`` of each sample, so the loss and its balance with
  the unit-free NLL do not change when the data's depth unit does (mm or m); with the
  reference 477.5, DTU's training range (425 to 902.5 mm), a DTU sample gets the paper's
  figures in mm. ``"dataset"`` is the paper as printed, in the dataset's units (``s = 1``), whose
  balance with the NLL then depends on the unit;
* ``L_NLL = -1/(N-1) sum_l sum_i mean_valid log p(z_gt | psi_i)``, where
  ``z_gt = (t(gt) - t_mu,l) / delta_l`` is the ground truth in the level's z units;
* valid means ``d_min <= gt <= d_max`` (and the optional mask).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ds_pmnet_jax import geometry, samplers


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over ``mask`` (0 when the mask is empty)."""
    mask = mask.astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def downsample_nearest(x: jax.Array, factor: int) -> jax.Array:
    """``[B, H, W] -> [B, H/f, W/f]`` taking every ``factor``-th pixel."""
    return x[:, ::factor, ::factor]


DEPTH_UNITS = ("range", "dataset")
DTU_TRAIN_RANGE_MM = 477.5  # 425 to 425 + 191 * 2.5 mm: MVSNet's DTU training cams, 192 planes


def depth_unit(depth_range: jax.Array, depth_units: str = "range",
               depth_range_reference: float = DTU_TRAIN_RANGE_MM) -> jax.Array:
    """The per-sample unit ``s [B, 1, 1]`` that ``L_depth`` measures errors in (see the module doc)."""
    if depth_units == "dataset":
        return jnp.ones_like(depth_range[:, :1, None])
    if depth_units != "range":
        raise ValueError(f"depth_units must be one of {DEPTH_UNITS}, got {depth_units!r}")
    return (depth_range[:, 1] - depth_range[:, 0])[:, None, None] / depth_range_reference


def ds_pmnet_loss(outputs: dict, depth_gt: jax.Array, depth_range: jax.Array, *, units: tuple,
                  sigma1: float = 1.0, lambda_depth: float = 1.0, lambda_nll: float = 1.0,
                  mask: jax.Array | None = None, depth_units: str = "range",
                  depth_range_reference: float = DTU_TRAIN_RANGE_MM) -> tuple[jax.Array, dict]:
    """The total loss and its parts.

    Args:
      outputs: the model's outputs (``depths``, ``t``, ``alpha``, ``sigma2`` per level).
      depth_gt: ``[B, H, W]`` full-resolution ground truth (0 or out of range = invalid).
      depth_range: ``[B, 2]``.
      units: ``delta_l`` per level (``DSPMNetConfig.unit``).
      mask: optional ``[B, H, W]`` bool, ANDed with the range test.
      depth_units, depth_range_reference: the unit of ``L_depth`` (:func:`depth_unit`).

    Returns:
      ``(loss, parts)`` with parts ``depth`` (in units ``s``), ``nll``, ``depth_l{l}``, ``nll_l{l}`` and
      ``valid_fraction`` (scalars, for logging).
    """
    dmin = depth_range[:, 0, None, None]
    dmax = depth_range[:, 1, None, None]
    height = depth_gt.shape[1]
    scale = depth_unit(depth_range, depth_units, depth_range_reference)
    parts = {}
    total_depth = 0.0
    total_nll = 0.0
    for level, (depth, t_mu, alpha, sigma2) in enumerate(
            zip(outputs["depths"], outputs["t"], outputs["alpha"], outputs["sigma2"]), start=1):
        factor = height // depth.shape[1]
        gt = downsample_nearest(depth_gt, factor)
        valid = (gt >= dmin) & (gt <= dmax)
        if mask is not None:
            valid = valid & downsample_nearest(mask, factor)
        safe_gt = jnp.where(valid, gt, dmax)
        l_depth = masked_mean(jnp.abs(safe_gt - depth) / scale, valid)
        z = (geometry.depth_to_t(safe_gt, dmin, dmax, xnp=jnp) - t_mu) / units[level - 1]  # [B, H, W]
        sigma = jnp.stack([jnp.full_like(sigma2, sigma1), sigma2], axis=-1)  # [B, S, H, W, 2]
        nll = samplers.mixture_nll(z[:, None], alpha, sigma)  # [B, S, H, W]
        l_nll = masked_mean(jnp.mean(nll, axis=1), valid)  # mean over views == 1/(N-1) sum
        parts[f"depth_l{level}"] = l_depth
        parts[f"nll_l{level}"] = l_nll
        total_depth = total_depth + l_depth
        total_nll = total_nll + l_nll
        if level == len(outputs["depths"]):
            parts["valid_fraction"] = jnp.mean(valid.astype(depth.dtype))
    parts["depth"] = total_depth
    parts["nll"] = total_nll
    loss = lambda_depth * total_depth + lambda_nll * total_nll
    parts["loss"] = loss
    return loss, parts


def patchmatchnet_loss(outputs: dict, depth_gt: jax.Array, depth_range: jax.Array, *, mask: jax.Array | None = None,
                       depth_units: str = "range", depth_range_reference: float = DTU_TRAIN_RANGE_MM
                       ) -> tuple[jax.Array, dict]:
    """PatchmatchNet's training loss (its ``train.py``): the sum, over every PatchMatch
    iteration's depth of every stage and over the refined full-size depth, of the mean smooth-L1
    error (``beta = 1``) over the valid ground truth, errors in units ``s`` (:func:`depth_unit`;
    on DTU in mm, ``s = 1 mm``: the official figures).

    Args:
      outputs: the port's outputs (``depth [B, H, W]`` and ``depths`` per stage).
      depth_gt, depth_range, mask: as for :func:`ds_pmnet_loss`.

    Returns:
      ``(loss, parts)`` with ``depth`` (= ``loss``), ``depth_stage{s}`` (the sum over the stage's
      iterations; ``stage0`` is the refinement) and ``valid_fraction``.
    """
    dmin = depth_range[:, 0, None, None]
    dmax = depth_range[:, 1, None, None]
    height = depth_gt.shape[1]
    scale = depth_unit(depth_range, depth_units, depth_range_reference)
    stages = {int(name.split("_")[1]): tuple(d) for name, d in outputs["depths"].items()}
    stages[0] = (outputs["depth"],)
    parts = {}
    total = 0.0
    for stage in sorted(stages, reverse=True):
        stage_loss = 0.0
        for depth in stages[stage]:
            factor = height // depth.shape[1]
            gt = downsample_nearest(depth_gt, factor)
            valid = (gt >= dmin) & (gt <= dmax)
            if mask is not None:
                valid = valid & downsample_nearest(mask, factor)
            err = jnp.abs(jnp.where(valid, gt, dmax) - depth) / scale
            stage_loss = stage_loss + masked_mean(jnp.where(err < 1.0, 0.5 * err**2, err - 0.5), valid)
            if stage == 0:
                parts["valid_fraction"] = jnp.mean(valid.astype(depth.dtype))
        parts[f"depth_stage{stage}"] = stage_loss
        total = total + stage_loss
    parts["depth"] = total
    parts["loss"] = total
    return total, parts

