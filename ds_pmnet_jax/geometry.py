"""Camera geometry, depth parameterisation and depth-hypothesis warping (pure; numpy or JAX).

Conventions (docs/design.md §1, used everywhere in the package):

* ``K`` is the 3x3 intrinsic matrix for the image as stored; ``E`` is the 4x4 world->camera
  extrinsic, ``x_cam = R @ X_world + t``; ``pixel = K @ x_cam / z`` with x right, y down and
  z forward. Depth is the camera z coordinate, in the dataset's units (mm for DTU).
* Pixel coordinates are ``(x, y)`` with x along the width; the centre of pixel ``[row, col]``
  is at ``(x, y) = (col, row)`` (integer coordinates, no +0.5). Every sampler here works in
  these pixel coordinates, so no ``align_corners`` convention is involved.
* Scale ``level`` 1..4 means 1/8, 1/4, 1/2, 1 of the input size, and
  ``K_level[:2] = K[:2] * 2**(level - 4)``.
* Normalised inverse depth ``t(d) = (1/d - 1/d_max) / (1/d_min - 1/d_max)``: ``t = 0`` at
  ``d_max`` (far) and ``t = 1`` at ``d_min`` (near).

Every function takes an optional ``xnp`` (``numpy`` or ``jax.numpy``). When it is ``None`` the
module is inferred from the inputs: JAX arrays and tracers give ``jax.numpy``, anything else
``numpy``. So the numpy data pipeline and the jitted model share one implementation. The JAX
versions are ``jit``-, ``vmap``- and ``grad``-able.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = Any


def get_xnp(*arrays: Array, xnp=None):
    """The array module for ``arrays``: ``xnp`` if given, else jnp if any input is a JAX array."""
    if xnp is not None:
        return xnp
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


# ---------------------------------------------------------------------------------------------
# Intrinsics and poses
# ---------------------------------------------------------------------------------------------


def scale_intrinsics(K: Array, scale_x: float, scale_y: float | None = None, *, xnp=None) -> Array:
    """Intrinsics for an image resized by ``(scale_x, scale_y)``.

    Args:
      K: ``[..., 3, 3]`` intrinsics.
      scale_x, scale_y: new width / old width and new height / old height (``scale_y``
        defaults to ``scale_x``).

    Returns:
      ``[..., 3, 3]``: rows 0 and 1 scaled (the MVSNet convention: integer pixel centres, no
      half-pixel correction).
    """
    xnp = get_xnp(K, xnp=xnp)
    scale_y = scale_x if scale_y is None else scale_y
    factors = xnp.asarray([scale_x, scale_y, 1.0], dtype=K.dtype)
    return K * factors[:, None]


def intrinsics_at_level(K: Array, level: int, num_levels: int = 4, *, xnp=None) -> Array:
    """``K_level[:2] = K[:2] * 2**(level - num_levels)``; ``level = num_levels`` is full size."""
    if not 1 <= level <= num_levels:
        raise ValueError(f"level must be in 1..{num_levels}, got {level}")
    return scale_intrinsics(K, 2.0 ** (level - num_levels), xnp=xnp)


def invert_extrinsic(E: Array, *, xnp=None) -> Array:
    """Inverse of a rigid ``[..., 4, 4]`` transform, using ``R^T`` (exact for rotations)."""
    xnp = get_xnp(E, xnp=xnp)
    R = E[..., :3, :3]
    t = E[..., :3, 3]
    Rt = xnp.swapaxes(R, -1, -2)
    t_inv = -xnp.einsum("...ij,...j->...i", Rt, t)
    top = xnp.concatenate([Rt, t_inv[..., None]], axis=-1)
    bottom = xnp.broadcast_to(xnp.asarray([0.0, 0.0, 0.0, 1.0], dtype=E.dtype), top.shape[:-2] + (1, 4))
    return xnp.concatenate([top, bottom], axis=-2)


def relative_pose(E_ref: Array, E_src: Array, *, xnp=None) -> tuple[Array, Array]:
    """Rotation and translation that take reference-camera points to the source camera.

    Args:
      E_ref, E_src: ``[..., 4, 4]`` world->camera extrinsics.

    Returns:
      ``R [..., 3, 3]`` and ``t [..., 3]`` with ``x_src = R @ x_ref + t``.
    """
    xnp = get_xnp(E_ref, E_src, xnp=xnp)
    rel = xnp.matmul(E_src, invert_extrinsic(E_ref, xnp=xnp))
    return rel[..., :3, :3], rel[..., :3, 3]


def pixel_grid(height: int, width: int, *, dtype=np.float32, xnp=np) -> Array:
    """Pixel-centre coordinates ``[H, W, 2]`` as ``(x, y)``: ``grid[r, c] = (c, r)``."""
    ys, xs = xnp.meshgrid(xnp.arange(height, dtype=dtype), xnp.arange(width, dtype=dtype), indexing="ij")
    return xnp.stack([xs, ys], axis=-1)


def backproject(pixels: Array, depth: Array, K: Array, E: Array | None = None, *, xnp=None) -> Array:
    """Lift pixels with depth to 3D.

    Args:
      pixels: ``[..., 2]`` pixel coordinates ``(x, y)``.
      depth: ``[...]`` camera-z depth.
      K: ``[3, 3]`` (or broadcastable ``[..., 3, 3]`` batch of) intrinsics.
      E: optional world->camera ``[4, 4]``; when given the result is in world coordinates,
        otherwise in camera coordinates.

    Returns:
      ``[..., 3]`` points.
    """
    xnp = get_xnp(pixels, depth, K, E, xnp=xnp)
    ones = xnp.ones_like(pixels[..., :1])
    homog = xnp.concatenate([pixels, ones], axis=-1)
    rays = xnp.einsum("...ij,...j->...i", xnp.linalg.inv(K), homog)
    cam = rays * depth[..., None]
    if E is None:
        return cam
    E_inv = invert_extrinsic(E, xnp=xnp)
    return xnp.einsum("...ij,...j->...i", E_inv[..., :3, :3], cam) + E_inv[..., :3, 3]


def project(points: Array, K: Array, E: Array | None = None, *, xnp=None) -> tuple[Array, Array]:
    """Project 3D points to pixels.

    Args:
      points: ``[..., 3]`` world points (camera points if ``E`` is None).
      K: ``[3, 3]`` or broadcastable ``[..., 3, 3]``.
      E: optional world->camera ``[4, 4]``.

    Returns:
      ``(pixels [..., 2], z [...])``; pixels are ``(x, y)`` and undefined where ``z <= 0``.
    """
    xnp = get_xnp(points, K, E, xnp=xnp)
    if E is not None:
        points = xnp.einsum("...ij,...j->...i", E[..., :3, :3], points) + E[..., :3, 3]
    uvw = xnp.einsum("...ij,...j->...i", K, points)
    z = uvw[..., 2]
    return uvw[..., :2] / z[..., None], z


# ---------------------------------------------------------------------------------------------
# Depth <-> normalised inverse depth
# ---------------------------------------------------------------------------------------------


def depth_to_t(depth: Array, depth_min: Array, depth_max: Array, *, xnp=None) -> Array:
    """Normalised inverse depth ``t = (1/d - 1/d_max) / (1/d_min - 1/d_max)``.

    ``depth_min`` and ``depth_max`` must broadcast against ``depth`` (e.g. ``[B, 1, 1]`` for a
    ``[B, H, W]`` map). ``t`` is 0 at ``d_max`` and 1 at ``d_min``.
    """
    xnp = get_xnp(depth, depth_min, depth_max, xnp=xnp)
    inv_min, inv_max = 1.0 / depth_max, 1.0 / depth_min
    return (1.0 / depth - inv_min) / (inv_max - inv_min)


def t_to_depth(t: Array, depth_min: Array, depth_max: Array, *, xnp=None) -> Array:
    """Inverse of :func:`depth_to_t`: ``d = 1 / (1/d_max + t (1/d_min - 1/d_max))``."""
    xnp = get_xnp(t, depth_min, depth_max, xnp=xnp)
    inv_min, inv_max = 1.0 / depth_max, 1.0 / depth_min
    return 1.0 / (inv_min + t * (inv_max - inv_min))


# ---------------------------------------------------------------------------------------------
# Sampling and warping
# ---------------------------------------------------------------------------------------------


def _bilinear_taps(x: Array, y: Array, height: int, width: int, dtype, xnp) -> list[tuple[Array, Array]]:
    """The four bilinear taps of the points ``(x, y)`` on a ``height x width`` grid: each tap's
    flat pixel index (clipped into the image) and its weight (0 where the tap is outside)."""
    x0 = xnp.floor(x)
    y0 = xnp.floor(y)
    wx1 = x - x0
    wy1 = y - y0
    x0i = x0.astype(np.int32)
    y0i = y0.astype(np.int32)
    taps = []
    for dy, wy in ((0, 1.0 - wy1), (1, wy1)):
        for dx, wx in ((0, 1.0 - wx1), (1, wx1)):
            xi = x0i + dx
            yi = y0i + dy
            ok = (xi >= 0) & (xi <= width - 1) & (yi >= 0) & (yi <= height - 1)
            index = xnp.clip(yi, 0, height - 1) * width + xnp.clip(xi, 0, width - 1)
            taps.append((index, xnp.where(ok, wx * wy, 0.0).astype(dtype)))
    return taps


def bilinear_sample(
    image: Array, coords: Array, *, padding: str = "zeros", stacked_taps: bool = False, xnp=None
) -> tuple[Array, Array]:
    """Bilinearly sample an image at pixel coordinates.

    Args:
      image: ``[H, W, C]`` (vmap over a batch axis, or use :func:`bilinear_sample_batch`).
      coords: ``[..., 2]`` pixel coordinates ``(x, y)``, pixel centres at integers.
      padding: ``"zeros"`` -- each of the four taps outside the image contributes zero (the
        behaviour of ``grid_sample(padding_mode='zeros')``); ``"border"`` -- coordinates are
        clamped to ``[0, W-1] x [0, H-1]`` first.
      stacked_taps: JAX only: gather the four taps as one ``[..., 4, C]`` array and sum it over
        the tap axis. The same values (to float32 rounding: another summation order), a speed
        setting for differentiation: the gradient is then one channel reduction (the taps'
        weights) and one scatter (the image), where four separate taps make XLA:CPU recompute
        the incoming gradient in each of their eight reductions and scatters. Evaluated inside
        fused consumers (inference) it is much slower, so the default keeps the taps separate.

    Returns:
      ``(values [..., C], inside [...])``. ``inside`` is True where the sample point lies in
      ``[0, W-1] x [0, H-1]`` (for ``"border"`` it reports the unclamped position).
      Differentiable in ``image`` and, almost everywhere, in ``coords``.
    """
    xnp = get_xnp(image, coords, xnp=xnp)
    height, width = image.shape[0], image.shape[1]
    x, y = coords[..., 0], coords[..., 1]
    inside = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    if padding == "border":
        x = xnp.clip(x, 0.0, width - 1.0)
        y = xnp.clip(y, 0.0, height - 1.0)
    elif padding != "zeros":
        raise ValueError(f"padding must be 'zeros' or 'border', got {padding!r}")
    # Gathering whole channel rows of the flattened image by one clipped index: a gather on
    # one axis, which XLA:CPU runs faster than indexing [row, col].
    flat = image.reshape((height * width,) + image.shape[2:])
    taps = _bilinear_taps(x, y, height, width, image.dtype, xnp)
    if stacked_taps and xnp is not np:
        index = jnp.stack([index for index, _ in taps], axis=-1)
        weight = jnp.stack([w for _, w in taps], axis=-1)[..., None]  # broadcast over the channels
        return jnp.sum(flat.at[index].get(mode="promise_in_bounds") * weight, axis=-2), inside
    out = 0.0
    for index, w in taps:
        tap = flat[index] if xnp is np else flat.at[index].get(mode="promise_in_bounds")
        out = out + tap * w[..., None]
    return out, inside


def bilinear_sample_planes(image: Array, coords: Array, *, block: int = 1) -> tuple[list[Array], Array]:
    """:func:`bilinear_sample_batch` (zeros padding, JAX only) returning one array per channel.

    ``image [B, H, W, C]``, ``coords [B, ..., 2]`` (pixels ``(x, y)``) -> ``([C arrays
    [B, ...]], inside [B, ...])``, the same values as the channels of ``bilinear_sample_batch``.

    The map gets a one-pixel zero border and is read in blocks of ``block`` channels (which
    must divide C): block ``k`` is a ``[B (H + 2), (W + 2) block]`` array holding each pixel's
    channels ``k block .. (k + 1) block - 1`` side by side, and one gather of a ``2 x 2 block``
    window at ``(y0, x0)`` reads a point's four taps of them. A point is first clamped into
    ``[-1, W] x [-1, H]`` (NaN to -1), where every tap lies in the bordered map and a tap outside
    the image reads the border's zero, so no tap needs its own index or validity test. Where the
    fused consumer reads a few channels at a time (the group-wise correlation, with ``block``
    its group size), it sweeps only those blocks, where a gather of channel rows brings every
    channel of the map through the cache. The taps are summed in the order of
    :func:`bilinear_sample`'s.
    """
    batch, height, width, channels = image.shape
    if channels % block:
        raise ValueError(f"block={block} must divide the channel count {channels}")
    x, y = coords[..., 0], coords[..., 1]
    inside = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    # Comparisons, not jnp.clip: they send NaN to -1 (a tap of zeros), as the per-tap tests did.
    x = jnp.where(x >= -1.0, jnp.where(x <= width, x, float(width)), -1.0)
    y = jnp.where(y >= -1.0, jnp.where(y <= height, y, float(height)), -1.0)
    x0 = jnp.minimum(jnp.floor(x), width - 1.0)
    y0 = jnp.minimum(jnp.floor(y), height - 1.0)
    wx1, wy1 = x - x0, y - y0
    weights = ((1.0 - wx1) * (1.0 - wy1), wx1 * (1.0 - wy1), (1.0 - wx1) * wy1, wx1 * wy1)
    weights = [w.astype(image.dtype) for w in weights]
    blocks = channels // block
    padded = jnp.pad(image, ((0, 0), (1, 1), (1, 1), (0, 0)))
    rows = padded.reshape(batch, height + 2, width + 2, blocks, block).transpose(3, 0, 1, 2, 4)
    rows = rows.reshape(blocks, batch * (height + 2), (width + 2) * block)
    batch_row = jnp.arange(batch, dtype=jnp.int32).reshape((batch,) + (1,) * (coords.ndim - 2)) * (height + 2)
    start = jnp.stack([batch_row + y0.astype(jnp.int32) + 1, (x0.astype(jnp.int32) + 1) * block], axis=-1)
    # The window of a clamped point is always inside the bordered map; CLIP (XLA's own clamp of
    # the start) keeps any other start in bounds too.
    dims = jax.lax.GatherDimensionNumbers(offset_dims=(coords.ndim - 1, coords.ndim), collapsed_slice_dims=(),
                                          start_index_map=(0, 1))
    out = []
    for k in range(blocks):
        taps = jax.lax.gather(rows[k], start, dims, (2, 2 * block), mode=jax.lax.GatherScatterMode.CLIP)
        for j in range(block):
            out.append(taps[..., 0, j] * weights[0] + taps[..., 0, block + j] * weights[1]
                       + taps[..., 1, j] * weights[2] + taps[..., 1, block + j] * weights[3])
    return out, inside


def bilinear_sample_batch(image: Array, coords: Array, *, padding: str = "zeros", stacked_taps: bool = False,
                          xnp=None):
    """:func:`bilinear_sample` over a leading batch axis: image ``[B, H, W, C]``, coords ``[B, ..., 2]``."""
    xnp = get_xnp(image, coords, xnp=xnp)
    if xnp is np:
        results = [bilinear_sample(i, c, padding=padding, xnp=np) for i, c in zip(image, coords)]
        return np.stack([r[0] for r in results]), np.stack([r[1] for r in results])
    return jax.vmap(lambda i, c: bilinear_sample(i, c, padding=padding, stacked_taps=stacked_taps, xnp=jnp))(
        image, coords)


def warp_feature_planes(src_features: Array, depth: Array, K_ref: Array, E_ref: Array, K_src: Array, E_src: Array,
                        *, min_z: float = 1e-3, block: int = 1) -> tuple[list[Array], Array]:
    """:func:`warp_features` (JAX only) with the warped features as one ``[B, D, H, W]`` array
    per channel (:func:`bilinear_sample_planes`, read ``block`` channels at a time); ``valid``
    as there."""
    coords, in_front = reproject_hypotheses(depth, K_ref, E_ref, K_src, E_src, min_z=min_z, xnp=jnp)
    planes, inside = bilinear_sample_planes(src_features, coords, block=block)
    return planes, in_front & inside


def hypothesis_homography(K_ref: Array, E_ref: Array, K_src: Array, E_src: Array, *, xnp=None):
    """The depth-induced map from reference pixels to source pixels.

    For a reference pixel ``(x, y)`` at depth ``d``, the source homogeneous pixel is
    ``M @ [x, y, 1] * d + b``.

    Args:
      K_ref, K_src: ``[..., 3, 3]``; E_ref, E_src: ``[..., 4, 4]`` world->camera.

    Returns:
      ``(M [..., 3, 3], b [..., 3])`` with ``M = K_src R K_ref^-1`` and ``b = K_src t``.
    """
    xnp = get_xnp(K_ref, E_ref, K_src, E_src, xnp=xnp)
    R, t = relative_pose(E_ref, E_src, xnp=xnp)
    M = xnp.matmul(xnp.matmul(K_src, R), xnp.linalg.inv(K_ref))
    b = xnp.einsum("...ij,...j->...i", K_src, t)
    return M, b


def epipolar_segment_lengths(K_ref: Array, E_ref: Array, K_src: Array, E_src: Array, depth_range, pixels: Array,
                             *, xnp=None) -> Array:
    """Length in source pixels of the epipolar segment that reference ``pixels`` sweep over
    ``depth_range``: the distance between their projections at ``d_min`` and at ``d_max``.

    It is the search range a plane sweep or PatchMatch covers in the source view; divided by
    the number of hypotheses it is the pixel spacing of the hypotheses. Pass ``K`` of the level
    of interest (``intrinsics_at_level``) to measure it there.

    Args:
      K_ref, K_src: ``[3, 3]``; E_ref, E_src: ``[4, 4]`` world->camera.
      depth_range: ``(d_min, d_max)``, camera-z depth of the reference.
      pixels: ``[..., 2]`` reference pixels ``(x, y)``.

    Returns:
      ``[...]`` lengths in source pixels of the level of ``K_src``.
    """
    xnp = get_xnp(K_ref, E_ref, K_src, E_src, pixels, xnp=xnp)
    M, b = hypothesis_homography(K_ref, E_ref, K_src, E_src, xnp=xnp)
    homog = xnp.concatenate([pixels, xnp.ones_like(pixels[..., :1])], axis=-1)
    ends = []
    for depth in depth_range:
        h = xnp.einsum("ij,...j->...i", M, homog) * depth + b
        ends.append(h[..., :2] / h[..., 2:3])
    return xnp.linalg.norm(ends[1] - ends[0], axis=-1)


def reproject_hypotheses(
    depth: Array, K_ref: Array, E_ref: Array, K_src: Array, E_src: Array, *, min_z: float = 1e-3, xnp=None
) -> tuple[Array, Array]:
    """Source-image pixel coordinates of every reference pixel at each of its own depths.

    Args:
      depth: ``[B, D, H, W]`` per-pixel depth hypotheses of the reference view (any values per
        pixel, not only fronto-parallel planes).
      K_ref, K_src: ``[B, 3, 3]`` intrinsics at this resolution; E_ref, E_src: ``[B, 4, 4]``.
      min_z: points with source depth ``z <= min_z`` are invalid (behind or at the camera).

    Returns:
      ``(coords [B, D, H, W, 2], in_front [B, D, H, W])``; coords are source pixels ``(x, y)``,
      set to ``-1e4`` (far outside, so samplers read zeros) where ``in_front`` is False.
    """
    xnp = get_xnp(depth, K_ref, E_ref, K_src, E_src, xnp=xnp)
    _, _, height, width = depth.shape
    M, b = hypothesis_homography(K_ref, E_ref, K_src, E_src, xnp=xnp)
    grid = pixel_grid(height, width, dtype=depth.dtype, xnp=xnp)
    homog = xnp.concatenate([grid, xnp.ones_like(grid[..., :1])], axis=-1)  # [H, W, 3]
    rays = xnp.einsum("bij,hwj->bhwi", M.astype(depth.dtype), homog)  # [B, H, W, 3]
    p = rays[:, None] * depth[..., None] + b.astype(depth.dtype)[:, None, None, None, :]
    z = p[..., 2]
    in_front = z > min_z
    safe_z = xnp.where(in_front, z, 1.0)
    coords = p[..., :2] / safe_z[..., None]
    coords = xnp.where(in_front[..., None], coords, -1e4)
    return coords, in_front


def warp_features(
    src_features: Array,
    depth: Array,
    K_ref: Array,
    E_ref: Array,
    K_src: Array,
    E_src: Array,
    *,
    min_z: float = 1e-3,
    stacked_taps: bool = False,
    xnp=None,
) -> tuple[Array, Array]:
    """Warp source features into the reference view at every per-pixel depth hypothesis.

    Differentiable bilinear sampling with zeros outside the image (each out-of-image tap
    contributes zero, as ``grid_sample(align_corners=True, padding_mode='zeros')`` does in
    the PatchmatchNet warp).

    Args:
      src_features: ``[B, H_s, W_s, C]`` source feature map (channels last).
      depth: ``[B, D, H, W]`` reference depth hypotheses.
      K_ref, K_src: ``[B, 3, 3]`` intrinsics at the two maps' resolutions.
      E_ref, E_src: ``[B, 4, 4]`` world->camera extrinsics.
      stacked_taps: :func:`bilinear_sample`'s speed setting (for training).

    Returns:
      ``(warped [B, D, H, W, C], valid [B, D, H, W])``; ``valid`` means in front of the source
      camera and inside its image.
    """
    xnp = get_xnp(src_features, depth, K_ref, E_ref, K_src, E_src, xnp=xnp)
    coords, in_front = reproject_hypotheses(depth, K_ref, E_ref, K_src, E_src, min_z=min_z, xnp=xnp)
    warped, inside = bilinear_sample_batch(src_features, coords, padding="zeros", stacked_taps=stacked_taps, xnp=xnp)
    return warped, in_front & inside
