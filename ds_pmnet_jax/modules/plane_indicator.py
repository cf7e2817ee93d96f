"""The Plane Indicator ``P_theta`` (docs/design.md §3): intra-view correlation pyramid and the
densely connected plane-flow decoder, giving plane flow fields at every scale.

Flow fields are ``[B, M, H_l, W_l, 2]``: for each of the M neighbours, the offset ``(dx, dy)``
in pixels of level ``l`` from a pixel to the neighbour it propagates from (the layout
``samplers.flow_gather`` takes).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ds_pmnet_jax import costs, samplers
from ds_pmnet_jax.layers import batch_norm, conv


def base_pattern(num_neighbors: int, dilation: int) -> np.ndarray:
    """The fixed ring pattern at level 1: rings of 8 at ``dilation * k`` for ``k = 1..M/8``.

    Returns ``[M, 2]`` float32 offsets ``(dx, dy)`` in level-1 pixels (inner ring first).
    """
    if num_neighbors % 8:
        raise ValueError(f"the number of neighbours M must be a multiple of 8, got {num_neighbors}")
    return samplers.ring_offsets(tuple(dilation * k for k in range(1, num_neighbors // 8 + 1)))


def fixed_flow(pattern: np.ndarray, batch: int, height: int, width: int, level: int) -> jax.Array:
    """The fixed pattern scaled to level ``level``: ``gamma * base`` with ``gamma = 2**(level-1)``,
    broadcast to ``[B, M, H, W, 2]``."""
    gamma = 2.0 ** (level - 1)
    flow = jnp.asarray(pattern * gamma)[None, :, None, None, :]
    return jnp.broadcast_to(flow, (batch, pattern.shape[0], height, width, 2))


def upsample_flow(flow: jax.Array, factor: int, method: str = "bilinear") -> jax.Array:
    """Upsample a ``[B, M, H, W, 2]`` field spatially by ``factor`` (values unchanged: the caller
    rescales offsets to the new pixel size)."""
    x = samplers.flow_to_channels(flow)
    x = samplers.upsample_bilinear(x, factor) if method == "bilinear" else samplers.upsample_nearest(x, factor)
    return samplers.flow_from_channels(x)


class PlaneFlowDecoder(nn.Module):
    """``D_theta``'s trunk: ``num_blocks`` Conv-BN-LeakyReLU blocks, densely connected (each
    sees the input and every earlier block's output). ``[B, H, W, C_in] -> [B, H, W, C_in +
    num_blocks * width]`` (the concatenation the predictors read).

    The trunk is shared across levels, but what it is fed is not distributed alike at every
    level (the guide ``gamma * F_1`` grows as ``gamma``, and the correlation of finer features
    has other statistics), so one BatchNorm's running statistics would be a mixture that
    normalises no level correctly in eval mode. With ``norm="per_level"`` the convolutions are
    shared and each level ``norm_index`` has its own BatchNorm (``block{k}/bn{norm_index}``);
    ``norm="shared"`` keeps one BatchNorm per block (``block{k}/bn``), the literal reading.
    """

    width: int = 32
    num_blocks: int = 4
    negative_slope: float = 0.1
    norm: str = "per_level"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False, norm_index: int = 1) -> jax.Array:
        feats = [x]
        for k in range(self.num_blocks):
            y = _DecoderBlock(self.width, self.negative_slope, name=f"block{k}")(
                jnp.concatenate(feats, axis=-1), train, "bn" if self.norm == "shared" else f"bn{norm_index}")
            feats.append(y)
        return jnp.concatenate(feats, axis=-1)


class _DecoderBlock(nn.Module):
    """3x3 Conv (no bias) -> the BatchNorm named ``bn_name`` -> LeakyReLU: ``ConvBnLeakyReLU``
    with a choice of BatchNorm, so one convolution can serve several normalisations."""

    features: int
    negative_slope: float

    @nn.compact
    def __call__(self, x: jax.Array, train: bool, bn_name: str) -> jax.Array:
        x = conv(self.features, 3, padding=1, use_bias=False, name="conv")(x)
        return nn.leaky_relu(batch_norm(train, name=bn_name)(x), self.negative_slope)


class PlaneIndicator(nn.Module):
    """Plane flow fields ``F_1, F_2, F_3`` from the reference features at levels 1..3.

    * Level 1: ``F_1 = base + predictor_1(D(C_1 ++ base))`` with ``2M`` output channels.
    * Levels 2, 3 (eq. 3, literally): with ``gamma = 2**(l-1)`` and ``G = gamma * F_1``
      upsampled to level l, ``F_l[p] = G[p] + R_l[p + G[p]]``, where the single 2-channel
      residual field ``R_l = predictor_r(D(C_l ++ G))`` is read bilinearly (border clamp) at each
      neighbour position.
    * ``C_l`` is the intra-view correlation (eq. 2) with radius ``R1`` (``corr_radius``); the
      trunk ``D`` is shared across levels, which is why level 1 is given the base pattern as its
      flow input.
      ``decoder_norm`` (``PlaneFlowDecoder.norm``): one BatchNorm per level (default) or one
      shared by the three levels.
    * Both predictors are zero-initialised, so an untrained model samples exactly the fixed
      ring pattern ``gamma * base``.
    * ``tap_products``: in training, both predictors are ``layers.conv2d``'s tap products (the
      same function, a speed setting).
    """

    num_neighbors: int = 16
    base_dilation: int = 2
    corr_radius: int = 4
    width: int = 32
    num_blocks: int = 4
    negative_slope: float = 0.1
    flow_upsample: str = "bilinear"
    decoder_norm: str = "per_level"
    tap_products: bool = False

    @nn.compact
    def __call__(self, ref_features: tuple[jax.Array, jax.Array, jax.Array], train: bool = False):
        """``ref_features``: ``phi_1 [B, H/8, W/8, c1]``, ``phi_2``, ``phi_3`` of the reference.

        Returns ``(F_1, F_2, F_3)``, each ``[B, M, H_l, W_l, 2]`` in pixels of its level.
        """
        pattern = base_pattern(self.num_neighbors, self.base_dilation)
        trunk = PlaneFlowDecoder(self.width, self.num_blocks, self.negative_slope, self.decoder_norm, name="decoder")
        zeros = nn.initializers.zeros
        phi1 = ref_features[0]
        b, h, w, _ = phi1.shape
        base = fixed_flow(pattern, b, h, w, 1)
        corr = costs.intra_view_correlation(phi1, self.corr_radius)
        hidden = trunk(jnp.concatenate([corr, samplers.flow_to_channels(base)], axis=-1), train, 1)
        taps = train and self.tap_products
        pred = conv(2 * self.num_neighbors, 3, kernel_init=zeros, tap_products=taps, name="predictor_coarse")(hidden)
        flows = [base + samplers.flow_from_channels(pred)]
        residual_head = conv(2, 3, kernel_init=zeros, tap_products=taps, name="predictor_residual")
        for level, phi in ((2, ref_features[1]), (3, ref_features[2])):
            gamma = 2 ** (level - 1)
            guide = gamma * upsample_flow(flows[0], gamma, self.flow_upsample)  # [B, M, H, W, 2]
            corr = costs.intra_view_correlation(phi, self.corr_radius)
            hidden = trunk(jnp.concatenate([corr, samplers.flow_to_channels(guide)], axis=-1), train, level)
            flows.append(samplers.decode_plane_flow(guide, residual_head(hidden)))
        return tuple(flows)
