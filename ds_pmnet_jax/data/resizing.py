"""Resizing and cropping of a view's arrays to the network's input size (numpy arrays): the
images, their intrinsics, and the reference's depth and masks, kept consistent.

The geometry (:func:`resize_views`): the MVSNet convention ``K[:2] *= (W'/W, H'/H)`` is
the default, as every MVSNet-family code and the data in ``shared/data`` use it. It maps pixel
``u`` to ``s u``, i.e. it keeps ``u / W`` fixed. OpenCV's resampling instead keeps ``(u + 0.5) /
W`` fixed, so the default is off by ``0.5 (s - 1)`` px against the resampled image
(``half_pixel=True`` gives the exact OpenCV-consistent ``c' = s (c + 0.5) - 0.5``). Cropping
shifts ``cx, cy`` by the crop offset, which is exact in either convention. Depth and masks are
resized with nearest-neighbour sampling consistent with the chosen convention.
"""

from __future__ import annotations

import cv2
import numpy as np

from ds_pmnet_jax import geometry

__all__ = [
    "resize_nearest",
    "scale_intrinsics",
    "resize_views",
    "crop_views",
    "crop_to_multiple",
    "centre_crop_box",
    "check_target_size",
]


def _nearest_index(n_out: int, n_in: int, half_pixel: bool) -> np.ndarray:
    """Source index of each output index for a nearest resize ``n_in -> n_out``."""
    s = n_out / n_in
    x = np.arange(n_out, dtype=np.float64)
    src = (x + 0.5) / s - 0.5 if half_pixel else x / s
    # floor(src + 0.5): nearest, ties to the right (exact on the integer grids of 2x, 4x, 1/2 ...).
    return np.clip(np.floor(src + 0.5 + 1e-9), 0, n_in - 1).astype(np.int64)


def resize_nearest(a: np.ndarray, height: int, width: int, *, half_pixel: bool = False) -> np.ndarray:
    """Nearest-neighbour resize of ``[H, W, ...]`` to ``[height, width, ...]``.

    Output pixel ``(x, y)`` takes the input pixel nearest to ``(x / sx, y / sy)`` (MVSNet
    convention, ``s = out / in``), or to ``((x + 0.5) / s - 0.5, ...)`` with ``half_pixel``: the
    same geometry :func:`resize_views` gives K. For an integer downscale by ``f`` the default is
    ``a[::f, ::f]``.
    """
    a = np.asarray(a)
    rows = _nearest_index(height, a.shape[0], half_pixel)
    cols = _nearest_index(width, a.shape[1], half_pixel)
    return a[rows][:, cols]


def scale_intrinsics(K: np.ndarray, sx: float, sy: float, *, half_pixel: bool = False) -> np.ndarray:
    """K ``[..., 3, 3]`` for an image resized by ``(sx, sy)`` (see the module docstring): a float64
    or float32 copy of :func:`ds_pmnet_jax.geometry.scale_intrinsics` (the MVSNet ``K[:2] *= s``),
    with ``half_pixel`` the shift ``0.5 (s - 1)`` of the principal point on top."""
    K = np.asarray(K, dtype=np.float64 if np.asarray(K).dtype == np.float64 else np.float32)
    # Scaled in numpy's promotion of K with the factors (a NumPy float64 factor scales a float32 K
    # in float64, a Python float in float32), then stored in K's dtype; a new array, so the shift
    # below leaves the input as it was.
    work = np.result_type(K, sx, sy)
    K = geometry.scale_intrinsics(K.astype(work), sx, sy, xnp=np).astype(K.dtype, copy=False)
    if half_pixel:
        K[..., 0, 2] += 0.5 * (sx - 1.0)
        K[..., 1, 2] += 0.5 * (sy - 1.0)
    return K


def _resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    # INTER_AREA anti-aliases a downscale; it is bilinear-like when upscaling, use LINEAR there.
    interp = cv2.INTER_AREA if (height <= h and width <= w) else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interp)


def resize_views(images, K, depth, height: int, width: int, *, half_pixel: bool = False):
    """Resize every view to ``(height, width)`` and update K to match.

    Args:
        images: ``[V, H, W, 3]`` (any dtype OpenCV resizes: uint8 or float32), or a list of
            ``[H_i, W_i, 3]`` views of different sizes (each gets its own factors).
        K: ``[V, 3, 3]`` intrinsics of the input views.
        depth: reference ``[H_0, W_0]`` map (or None), resized with :func:`resize_nearest`.
        height, width: output size.
        half_pixel: K convention (see the module docstring); default MVSNet ``K[:2] *= s``.

    Returns:
        ``(images [V, height, width, 3], K [V, 3, 3], depth [height, width] or None)``.
    """
    if height < 1 or width < 1:
        raise ValueError(f"resize target must be positive, got {height} x {width}")
    views = list(images)
    K = np.asarray(K)
    if len(views) != K.shape[0]:
        raise ValueError(f"{len(views)} images but {K.shape[0]} intrinsics")
    out_images, out_K = [], []
    for image, k in zip(views, K):
        h, w = image.shape[:2]
        out_images.append(_resize_image(np.asarray(image), height, width))
        out_K.append(scale_intrinsics(k, width / w, height / h, half_pixel=half_pixel))
    out_depth = None
    if depth is not None:
        out_depth = resize_nearest(depth, height, width, half_pixel=half_pixel)
    return np.stack(out_images), np.stack(out_K), out_depth


def crop_views(images, K, depth, top: int, left: int, height: int, width: int):
    """Crop ``[V, H, W, 3]`` views (and the ``[H, W]`` depth, if any) to a window; shift cx, cy.

    Returns:
        ``(images [V, height, width, 3], K [V, 3, 3] with cx -= left, cy -= top, depth or None)``.
    """
    images = np.asarray(images)
    H, W = images.shape[1:3]
    if top < 0 or left < 0 or height < 1 or width < 1 or top + height > H or left + width > W:
        raise ValueError(f"crop window {top}:{top + height} x {left}:{left + width} is outside the {H} x {W} image")
    K = np.array(K, copy=True)
    K[:, 0, 2] -= left
    K[:, 1, 2] -= top
    images = images[:, top : top + height, left : left + width]
    if depth is not None:
        depth = np.asarray(depth)[top : top + height, left : left + width]
    return images, K, depth


def crop_to_multiple(images, K, depth, multiple: int = 8):
    """Centre-crop to the largest size that is a multiple of ``multiple`` (K's cx, cy shifted).

    The top/left offset is ``(H - H') // 2`` (the extra row/column goes to the bottom/right).

    Raises:
        ValueError: the image is smaller than ``multiple`` in either dimension.
    """
    images = np.asarray(images)
    top, left, h, w = centre_crop_box(*images.shape[1:3], multiple)
    if (h, w) == images.shape[1:3]:
        return images, np.array(K, copy=True), depth
    return crop_views(images, K, depth, top, left, h, w)


def centre_crop_box(height: int, width: int, multiple: int = 8) -> tuple[int, int, int, int]:
    """``(top, left, h, w)`` of the centre crop of a ``height x width`` image to the largest
    multiple of ``multiple`` (the extra row/column goes to the bottom/right): the one crop rule
    of training, evaluation and inference.

    Raises:
        ValueError: the image is smaller than ``multiple`` in either dimension.
    """
    h, w = (height // multiple) * multiple, (width // multiple) * multiple
    if h == 0 or w == 0:
        raise ValueError(f"a {height} x {width} image cannot be cropped to a multiple of {multiple}")
    return (height - h) // 2, (width - w) // 2, h, w


def check_target_size(height, width, multiple: int = 8) -> None:
    """Raise ``ValueError`` unless ``(height, width)`` is ``(None, None)`` or both positive
    multiples of ``multiple``."""
    if (height is None) != (width is None):
        raise ValueError("give both height and width, or neither")
    if height is not None and (height % multiple or width % multiple or height < 1 or width < 1):
        raise ValueError(f"requested size {height} x {width} is not a positive multiple of {multiple}")
