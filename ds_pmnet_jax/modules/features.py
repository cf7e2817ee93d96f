"""The feature pyramid ``F_theta`` (eq. 1).

PatchmatchNet's FeatureNet trunk with a top-down path of 64 channels. With the default four
levels it gives DS-PMNet's pyramid as docs/design.md §2 reads the paper: channels
``(64, 32, 16, 8)`` at 1/8, 1/4, 1/2 and 1. With ``channels=(64, 32, 16)`` it is exactly
PatchmatchNet's three-output FeatureNet (same layers, same parameter names).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ds_pmnet_jax import samplers
from ds_pmnet_jax.layers import ConvBnReLU, PointwiseWeights, conv
from ds_pmnet_jax.modules.shared_scan import shared_variable_scan


class FeaturePyramid(nn.Module):
    """``[N, H, W, 3]`` images in [0, 1] -> one feature map per level, coarsest first.

    Returns a tuple ``(phi_1, ..., phi_L)`` with ``phi_l [N, H/8 * 2^(l-1), W/8 * 2^(l-1),
    channels[l-1]]``, ``L = len(channels)`` (1 to 4). H and W must be multiples of 8.
    """

    channels: Sequence[int] = (64, 32, 16, 8)

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> tuple[jax.Array, ...]:
        if x.shape[1] % 8 or x.shape[2] % 8:
            raise ValueError(f"image height and width must be multiples of 8, got {x.shape[1:3]}")
        if not 1 <= len(self.channels) <= 4:
            raise ValueError(f"FeaturePyramid has 1 to 4 levels, got channels={tuple(self.channels)}")

        def block(features, kernel, stride, name):
            return ConvBnReLU(features, kernel, stride, kernel // 2, name=name)

        x = block(8, 3, 1, "conv0")(x, train)
        conv1 = block(8, 3, 1, "conv1")(x, train)
        x = block(16, 5, 2, "conv2")(conv1, train)
        x = block(16, 3, 1, "conv3")(x, train)
        conv4 = block(16, 3, 1, "conv4")(x, train)
        x = block(32, 5, 2, "conv5")(conv4, train)
        x = block(32, 3, 1, "conv6")(x, train)
        conv7 = block(32, 3, 1, "conv7")(x, train)
        x = block(64, 5, 2, "conv8")(conv7, train)
        x = block(64, 3, 1, "conv9")(x, train)
        conv10 = block(64, 3, 1, "conv10")(x, train)

        outs = [conv(self.channels[0], 1, use_bias=False, name="output1")(conv10)]
        intra = conv10  # the top-down path carries 64 channels, as in PatchmatchNet
        laterals = (conv7, conv4, conv1)[: len(self.channels) - 1]
        for level, lateral in enumerate(laterals[:-1], start=2):
            intra = samplers.upsample_bilinear(intra) + conv(64, 1, name=f"inner{level - 1}")(lateral)
            outs.append(conv(self.channels[level - 1], 1, use_bias=False, name=f"output{level}")(intra))
        if laterals:
            # The finest output, output(up(intra) + inner(lateral)), is linear in both terms, and the
            # bilinear upsampling commutes with a 1x1 convolution: computed as up(intra W_out) +
            # lateral (W_in W_out) + b_in W_out, it never forms the 64-channel sum at this resolution
            # (at full resolution that sum and its 1x1 convolutions were most of the pyramid's work).
            level, lateral = len(laterals) + 1, laterals[-1]
            w_in, b_in = PointwiseWeights(64, lateral.shape[-1], name=f"inner{level - 1}")()
            w_out, _ = PointwiseWeights(self.channels[level - 1], 64, use_bias=False, name=f"output{level}")()
            w_in, b_in, w_out = (a.astype(x.dtype) for a in (w_in, b_in, w_out))
            outs.append(samplers.upsample_bilinear(intra @ w_out) + lateral @ (w_in @ w_out) + b_in @ w_out)
        return tuple(outs)


class _FeatureScanBody(FeaturePyramid):
    """A scan body ``(carry, images [N, H, W, 3]) -> (carry, pyramid)`` with FeaturePyramid's
    exact variables (eval mode: BatchNorm uses its running statistics)."""

    def __call__(self, carry, x):
        return carry, FeaturePyramid.__call__(self, x, False)


def features_per_view(parent: nn.Module, channels: Sequence[int], images: jax.Array,
                      name: str = "features") -> tuple[jax.Array, ...]:
    """FeaturePyramid over ``images [B, V, H, W, 3]`` one view at a time (inference only).

    The same function as the pyramid on all ``B * V`` images at once in eval mode, with the
    same variables, but the full-resolution 64-channel top-down activations exist for one view
    at a time. ``parent`` is the calling module (the pyramid is its child ``name``). Returns the
    levels as ``[B, V, H_l, W_l, C_l]``.
    """
    _, feats = shared_variable_scan(parent, _FeatureScanBody, name, None, jnp.swapaxes(images, 0, 1),
                                    channels=channels)
    return tuple(jnp.swapaxes(f, 0, 1) for f in feats)
