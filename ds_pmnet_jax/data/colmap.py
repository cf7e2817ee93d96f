"""Import a COLMAP sparse model into the MVSNet test layout.

Reading and writing the model files is :mod:`ds_pmnet_jax.data.colmap_model` (its docstring has
COLMAP's conventions and the binary layout).

Usage::

    python -m ds_pmnet_jax.data.colmap SPARSE_DIR IMAGES_DIR OUT_DIR \
        [--max-sources 10] [--percentiles 1 99] [--margin 0.2] [--scale W H | --max-size S]

writes ``OUT_DIR/images/{id:08d}.jpg``, ``OUT_DIR/cams/{id:08d}_cam.txt``, ``OUT_DIR/pair.txt``
and ``OUT_DIR/image_names.txt`` (``id name`` per line). New ids are contiguous ``0..N-1`` in
sorted image-name order.

COLMAP's cameras in ours (docs/design.md §1)
--------------------------------------------
* **Pose.** COLMAP's world->camera ``(R(q), t)`` is our ``E = [[R, t], [0, 1]]`` as is.
* **Pixel centres.** COLMAP's pixel centres are at half-integers, ours at integers, so
  ``cx_ours = cx_colmap - 0.5`` and ``cy_ours = cy_colmap - 0.5``; focal lengths are unchanged.

Depth range per view
--------------------
From the camera-z depths of the sparse points the view observes (the points whose track lists
it; those with ``z <= 0`` are dropped): ``p_lo, p_hi`` = the ``percentiles`` of those depths
(``numpy.percentile``, linear interpolation), then ``depth_min = p_lo / (1 + margin)`` and
``depth_max = p_hi * (1 + margin)``. Widening by the same factor at both ends is scale-free and
keeps ``depth_min > 0`` for every ``margin >= 0``. A view with fewer than ``min_points`` observed
points falls back to every sparse point in its frustum (``z > 0`` and projecting inside the
image); a view with none raises ``ValueError``.

View selection (pair.txt)
-------------------------
The colmap2mvsnet score: for views ``i != j``, ``score(i, j) = sum over the 3D points seen by both
of G(theta)``, theta the angle (degrees) at the point between the rays to the two camera centres,
``G(theta) = exp(-(theta - 5)^2 / (2 sigma^2))`` with ``sigma = 1`` for ``theta <= 5`` and
``sigma = 10`` above. Each view lists up to ``max_sources`` views with ``score > 0``, best first
(ties: smaller id first; :func:`ds_pmnet_jax.data.io.pairs_from_scores`, shared with the synthetic scenes).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from collections.abc import Mapping, Sequence

import cv2
import numpy as np
from tqdm import tqdm as _tqdm

from ds_pmnet_jax import geometry
from ds_pmnet_jax.data import io
from ds_pmnet_jax.data.colmap_model import ColmapCamera, ColmapImage, ColmapModel, Points3D, qvec_to_rotmat, read_model

__all__ = [
    "MVSViews",
    "camera_intrinsics",
    "image_extrinsic",
    "resize_intrinsics",
    "depth_range",
    "triangulation_angle_weight",
    "pair_scores",
    "build_views",
    "import_colmap",
    "main",
]

# Triangulation-angle prior of colmap2mvsnet (degrees).
_THETA0 = 5.0
_SIGMA_LOW = 1.0
_SIGMA_HIGH = 10.0
# Work size of one vectorised block in pair_scores (point-pairs).
_PAIR_BLOCK = 1 << 20


# ---------------------------------------------------------------------------------------------
# COLMAP -> our camera conventions
# ---------------------------------------------------------------------------------------------

# Moves the origin from the upper-left corner (COLMAP) to the upper-left pixel centre (ours).
_CORNER_TO_CENTRE = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])


def camera_intrinsics(camera: ColmapCamera) -> np.ndarray:
    """Our ``K [3, 3]`` (integer pixel centres) of a PINHOLE / SIMPLE_PINHOLE camera.

    ``fx, fy`` as in COLMAP; ``cx = cx_colmap - 0.5``, ``cy = cy_colmap - 0.5`` (COLMAP's
    upper-left pixel centre is ``(0.5, 0.5)``, ours ``(0, 0)``).
    """
    p = np.asarray(camera.params, np.float64)
    if camera.model == "PINHOLE":
        fx, fy, cx, cy = p
    elif camera.model == "SIMPLE_PINHOLE":
        fx, cx, cy = p
        fy = fx
    else:
        raise ValueError(f"camera {camera.camera_id}: model {camera.model} is not PINHOLE/SIMPLE_PINHOLE")
    K_colmap = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return _CORNER_TO_CENTRE @ K_colmap


def image_extrinsic(image: ColmapImage) -> np.ndarray:
    """``E [4, 4]`` world->camera: ``[[R(qvec), tvec], [0, 0, 0, 1]]`` (COLMAP's pose as is)."""
    E = np.eye(4)
    E[:3, :3] = qvec_to_rotmat(image.qvec)
    E[:3, 3] = np.asarray(image.tvec, np.float64)
    return E


def resize_intrinsics(K, old_size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """``K [3, 3]`` (ours) for an image resized from ``(w, h)`` to ``(w', h')`` by ``cv2.resize``.

    ``cv2.resize`` maps pixel *areas*: a point at corner-origin coordinate ``u`` moves to
    ``u * w' / w``. So the scaling is exact in COLMAP's corner-origin convention; in ours (pixel
    centres at integers) it is ``c' = (c + 0.5) * s - 0.5``. (This differs from
    :func:`ds_pmnet_jax.geometry.scale_intrinsics` alone, which scales without the half-pixel
    shift, the MVSNet convention for feature pyramids; it is the map of
    ``resizing.scale_intrinsics(K, sx, sy, half_pixel=True)``, computed here through the corner
    origin, so the two agree to rounding.)
    """
    sx = new_size[0] / old_size[0]
    sy = new_size[1] / old_size[1]
    K_corner = np.linalg.inv(_CORNER_TO_CENTRE) @ np.asarray(K, np.float64)
    return _CORNER_TO_CENTRE @ geometry.scale_intrinsics(K_corner, sx, sy, xnp=np)


# ---------------------------------------------------------------------------------------------
# Depth ranges and view selection
# ---------------------------------------------------------------------------------------------


def _check_percentiles(percentiles, margin) -> tuple[float, float, float]:
    lo, hi = (float(v) for v in percentiles)
    if not 0.0 <= lo < hi <= 100.0:
        raise ValueError(f"percentiles must satisfy 0 <= lo < hi <= 100, got {lo}, {hi}")
    margin = float(margin)
    if not (margin >= 0.0 and math.isfinite(margin)):
        raise ValueError(f"margin must be >= 0, got {margin}")
    return lo, hi, margin


def depth_range(depths, percentiles=(1.0, 99.0), margin: float = 0.2) -> tuple[float, float]:
    """``(p_lo / (1 + margin), p_hi * (1 + margin))`` of the depths ``[P]`` (all must be > 0).

    ``p_lo, p_hi`` are ``numpy.percentile`` (linear interpolation) at ``percentiles``.
    """
    lo, hi, margin = _check_percentiles(percentiles, margin)
    z = np.asarray(depths, np.float64).reshape(-1)
    if z.size == 0 or not np.all(z > 0):
        raise ValueError("depth_range needs at least one depth, all > 0")
    p_lo, p_hi = np.percentile(z, [lo, hi])
    return float(p_lo) / (1.0 + margin), float(p_hi) * (1.0 + margin)


def triangulation_angle_weight(theta_deg) -> np.ndarray:
    """colmap2mvsnet's ``G(theta) = exp(-(theta - 5)^2 / (2 sigma^2))``, sigma 1 (<= 5 deg) or 10."""
    theta = np.asarray(theta_deg, np.float64)
    sigma = np.where(theta <= _THETA0, _SIGMA_LOW, _SIGMA_HIGH)
    return np.exp(-((theta - _THETA0) ** 2) / (2.0 * sigma**2))


def _observations(points: Points3D, image_index: Mapping[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Unique ``(point index, view index)`` observations, sorted by point then view: ``[O]`` each."""
    lengths = np.diff(points.track_start)
    point_idx = np.repeat(np.arange(len(points), dtype=np.int64), lengths)
    keys = np.array(sorted(image_index), np.int64)
    values = np.array([image_index[k] for k in keys], np.int64)
    pos = np.clip(np.searchsorted(keys, points.track_image_ids), 0, len(keys) - 1)
    unknown = keys[pos] != points.track_image_ids
    if unknown.any():
        raise ValueError(f"a track refers to image {int(points.track_image_ids[np.argmax(unknown)])}, not in the model")
    view_idx = values[pos]
    n_views = max(len(keys), 1)
    flat = np.unique(point_idx * n_views + view_idx)  # drops repeated observations in one image
    return flat // n_views, flat % n_views


def pair_scores(centers, xyz, obs_point, obs_view) -> np.ndarray:
    """The colmap2mvsnet score matrix ``[N, N]`` (symmetric, zero diagonal).

    Args:
        centers: ``[N, 3]`` camera centres (world).
        xyz: ``[P, 3]`` sparse points (world).
        obs_point, obs_view: ``[O]`` unique observations, sorted by point then view (a point
            seen by views ``a`` and ``b`` contributes ``G(theta_ab)`` to ``S[a, b]`` and ``S[b, a]``).

    Returns:
        ``S [N, N]`` float64.
    """
    centers = np.asarray(centers, np.float64)
    xyz = np.asarray(xyz, np.float64)
    n = centers.shape[0]
    scores = np.zeros((n, n), np.float64)
    if obs_point.size == 0:
        return scores
    counts = np.bincount(obs_point, minlength=xyz.shape[0])
    starts = np.concatenate([[0], np.cumsum(counts)])
    for length in np.unique(counts[counts >= 2]):
        pts = np.nonzero(counts == length)[0]
        ia, ib = np.triu_indices(int(length), 1)
        block = max(1, _PAIR_BLOCK // len(ia))
        for s in range(0, len(pts), block):
            chunk = pts[s : s + block]
            views = obs_view[starts[chunk][:, None] + np.arange(length)]  # [B, L]
            va, vb = views[:, ia], views[:, ib]  # [B, C]
            p = xyz[chunk][:, None, :]
            ra, rb = centers[va] - p, centers[vb] - p  # rays point -> camera centre, [B, C, 3]
            cos = np.einsum("bci,bci->bc", ra, rb) / np.maximum(
                np.linalg.norm(ra, axis=-1) * np.linalg.norm(rb, axis=-1), np.finfo(np.float64).tiny
            )
            theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            np.add.at(scores, (va.ravel(), vb.ravel()), triangulation_angle_weight(theta).ravel())
    return scores + scores.T


@dataclasses.dataclass(frozen=True)
class MVSViews:
    """A COLMAP model in our conventions, views in sorted-name order.

    Attributes:
        names: ``[N]`` original image names; the index is the new view id.
        colmap_ids: ``[N]`` int64 COLMAP image ids.
        sizes: ``[N, 2]`` int64 ``(width, height)`` of the images as the model describes them.
        intrinsics: ``[N, 3, 3]`` K for those sizes, integer pixel centres.
        extrinsics: ``[N, 4, 4]`` world->camera.
        depth_ranges: ``[N, 2]`` ``(depth_min, depth_max)``, model units.
        depth_from_track: ``[N]`` bool; False where the frustum fallback was used.
        scores: ``[N, N]`` colmap2mvsnet scores.
        pairs: pair.txt entries ``[(ref, [(src, score), ...best first]), ...]``.
    """

    names: list[str]
    colmap_ids: np.ndarray
    sizes: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    depth_ranges: np.ndarray
    depth_from_track: np.ndarray
    scores: np.ndarray
    pairs: list


def build_views(
    model: ColmapModel,
    *,
    max_sources: int = 10,
    percentiles=(1.0, 99.0),
    margin: float = 0.2,
    min_points: int = 10,
    source: str = "the model",
) -> MVSViews:
    """Cameras, depth ranges and view selection of every image (module docstring has the rules).

    Args:
        model: the sparse model.
        max_sources: most source views per reference in ``pairs``.
        percentiles: ``(lo, hi)`` in [0, 100] for the depth range.
        margin: relative widening of the depth range (>= 0).
        min_points: fewest observed points (in front) for a track-based range; below it the
            frustum fallback is used.
        source: how to name the model in error messages (e.g. its directory).

    Raises:
        ValueError: no images, or a view with no sparse point in front of it.
    """
    _check_percentiles(percentiles, margin)
    if not model.images:
        raise ValueError(f"{source}: the model has no registered images")
    order = sorted(model.images.values(), key=lambda im: im.name)
    index = {im.image_id: v for v, im in enumerate(order)}
    n = len(order)
    cams = [model.cameras[im.camera_id] for im in order]
    K = np.stack([camera_intrinsics(c) for c in cams])
    E = np.stack([image_extrinsic(im) for im in order])
    sizes = np.array([[c.width, c.height] for c in cams], np.int64)
    xyz = model.points.xyz
    obs_point, obs_view = _observations(model.points, index)
    by_view = np.argsort(obs_view, kind="stable")
    view_start = np.searchsorted(obs_view[by_view], np.arange(n + 1))

    ranges = np.zeros((n, 2))
    from_track = np.zeros(n, bool)
    for v, im in enumerate(order):
        seen = obs_point[by_view[view_start[v] : view_start[v + 1]]]
        _, z = geometry.project(xyz[seen], K[v], E[v], xnp=np)
        z = z[z > 0]
        from_track[v] = z.size >= min_points
        if not from_track[v]:
            with np.errstate(divide="ignore", invalid="ignore"):
                pix, z_all = geometry.project(xyz, K[v], E[v], xnp=np)
            w, h = sizes[v]
            inside = (
                (z_all > 0)
                & (pix[:, 0] >= -0.5)
                & (pix[:, 0] <= w - 0.5)
                & (pix[:, 1] >= -0.5)
                & (pix[:, 1] <= h - 0.5)
            )
            z = z_all[inside]
        if z.size == 0:
            raise ValueError(
                f"{source}: image {im.name!r} (COLMAP id {im.image_id}) sees no sparse point in front of it; "
                "cannot choose its depth range"
            )
        ranges[v] = depth_range(z, percentiles, margin)
        if not ranges[v, 1] > ranges[v, 0]:
            raise ValueError(
                f"{source}: image {im.name!r}: all its points are at depth {ranges[v, 0]:g}; use a margin > 0"
            )

    centers = geometry.invert_extrinsic(E, xnp=np)[:, :3, 3]
    scores = pair_scores(centers, xyz, obs_point, obs_view)
    return MVSViews(
        names=[im.name for im in order],
        colmap_ids=np.array([im.image_id for im in order], np.int64),
        sizes=sizes,
        intrinsics=K,
        extrinsics=E,
        depth_ranges=ranges,
        depth_from_track=from_track,
        scores=scores,
        pairs=io.pairs_from_scores(scores, max_sources),
    )


# ---------------------------------------------------------------------------------------------
# Import into the MVSNet test layout
# ---------------------------------------------------------------------------------------------


def _target_size(size_wh, scale, max_size) -> tuple[int, int]:
    w, h = int(size_wh[0]), int(size_wh[1])
    if scale is not None:
        return int(scale[0]), int(scale[1])
    if max_size is not None and max(w, h) > max_size:
        s = max_size / max(w, h)
        return max(1, round(w * s)), max(1, round(h * s))
    return w, h


def import_colmap(
    sparse_dir,
    images_dir,
    out_dir,
    *,
    max_sources: int = 10,
    percentiles=(1.0, 99.0),
    margin: float = 0.2,
    min_points: int = 10,
    scale: tuple[int, int] | None = None,
    max_size: int | None = None,
    image_ext: str = "jpg",
    fmt: str = "auto",
    overwrite: bool = False,
    progress: bool = True,
) -> MVSViews:
    """Convert a COLMAP sparse model and its images into the MVSNet test layout.

    Writes ``out_dir/images/{id:08d}.{image_ext}`` (re-encoded with :func:`io.write_image`: JPEG
    quality 95, 4:4:4, or lossless PNG), ``out_dir/cams/{id:08d}_cam.txt`` (``DEPTH_MIN
    DEPTH_MAX`` form), ``out_dir/pair.txt`` and ``out_dir/image_names.txt`` (``id name`` lines).

    Args:
        sparse_dir: the model directory (``cameras``/``images``/``points3D`` as .bin or .txt).
        images_dir: the folder the model's image names are relative to.
        out_dir: output folder; must be empty or absent unless ``overwrite`` (which replaces our
            files and leaves any others in place). Everything is written into a hidden sibling
            ``.NAME.partial`` first and moved into place only when the whole import succeeded,
            so a failed or interrupted import leaves ``out_dir`` as it was.
        max_sources, percentiles, margin, min_points: see :func:`build_views`.
        scale: ``(W, H)``: resize every image to this size.
        max_size: resize so that the longer side is at most this (aspect kept, sizes rounded).
        image_ext: ``"jpg"`` or ``"png"``.
        fmt: model format, ``"auto"``, ``"bin"`` or ``"txt"``.
        progress: show a tqdm bar over the images.

    Returns:
        :class:`MVSViews` with ``intrinsics`` and ``sizes`` for the images as written.

    Raises:
        ValueError: bad model or arguments (naming the file); an image whose size differs from
            its camera's; FileNotFoundError: a missing image.
    """
    if scale is not None and max_size is not None:
        raise ValueError("give at most one of scale and max_size")
    if scale is not None and not (int(scale[0]) > 0 and int(scale[1]) > 0):
        raise ValueError(f"scale must be positive (W, H), got {scale}")
    if max_size is not None and not int(max_size) > 0:
        raise ValueError(f"max_size must be positive, got {max_size}")
    if image_ext not in ("jpg", "png"):
        raise ValueError(f"image_ext must be 'jpg' or 'png', got {image_ext!r}")
    out_dir = os.fspath(out_dir)
    if os.path.isdir(out_dir) and os.listdir(out_dir) and not overwrite:
        raise ValueError(f"{out_dir}: output directory is not empty (pass overwrite=True / --overwrite)")

    model = read_model(sparse_dir, fmt)
    views = build_views(
        model,
        max_sources=max_sources,
        percentiles=percentiles,
        margin=margin,
        min_points=min_points,
        source=os.fspath(sparse_dir),
    )
    sources = [os.path.join(os.fspath(images_dir), name) for name in views.names]
    missing = [s for s in sources if not os.path.isfile(s)]
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} image(s) named in {os.fspath(sparse_dir)} are missing under {os.fspath(images_dir)}, "
            f"e.g. {missing[0]}"
        )

    with io.staged_folder(out_dir) as staged:
        return _write_views(views, sources, os.fspath(staged), scale, max_size, image_ext, progress)


def _write_views(views, sources, out_dir, scale, max_size, image_ext, progress) -> MVSViews:
    os.makedirs(os.path.join(out_dir, "images"), exist_ok=True)
    os.makedirs(os.path.join(out_dir, "cams"), exist_ok=True)
    intrinsics = views.intrinsics.copy()
    sizes = views.sizes.copy()
    items = enumerate(sources)
    if progress:
        items = _tqdm(items, total=len(sources), desc="images", unit="img")
    for v, src in items:
        image = io.read_image(src)
        w, h = (int(x) for x in views.sizes[v])
        if image.shape[:2] != (h, w):
            raise ValueError(
                f"{src}: image is {image.shape[1]}x{image.shape[0]} but its COLMAP camera says {w}x{h} "
                "(distorted originals instead of image_undistorter's output? EXIF rotation?)"
            )
        new_w, new_h = _target_size((w, h), scale, max_size)
        if (new_w, new_h) != (w, h):
            shrink = new_w <= w and new_h <= h
            image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            intrinsics[v] = resize_intrinsics(views.intrinsics[v], (w, h), (new_w, new_h))
            sizes[v] = (new_w, new_h)
        io.write_image(os.path.join(out_dir, "images", f"{v:08d}.{image_ext}"), image)
        io.write_cam(
            os.path.join(out_dir, "cams", f"{v:08d}_cam.txt"),
            views.extrinsics[v],
            intrinsics[v],
            views.depth_ranges[v, 0],
            views.depth_ranges[v, 1],
        )
    io.write_pair(os.path.join(out_dir, "pair.txt"), views.pairs)
    with open(os.path.join(out_dir, "image_names.txt"), "w", newline="\n") as f:
        f.writelines(f"{v} {name}\n" for v, name in enumerate(views.names))
    return dataclasses.replace(views, intrinsics=intrinsics, sizes=sizes)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (see the module docstring); returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m ds_pmnet_jax.data.colmap",
        description="Import an undistorted COLMAP sparse model into the MVSNet test layout.",
    )
    parser.add_argument("sparse_dir", help="COLMAP model folder (cameras/images/points3D .bin or .txt)")
    parser.add_argument("images_dir", help="folder the model's image names are relative to")
    parser.add_argument("out_dir", help="output folder (images/, cams/, pair.txt, image_names.txt)")
    parser.add_argument("--max-sources", type=int, default=10, help="source views per reference (default 10)")
    parser.add_argument("--percentiles", type=float, nargs=2, default=(1.0, 99.0), metavar=("LO", "HI"))
    parser.add_argument("--margin", type=float, default=0.2, help="depth range = (p_lo/(1+m), p_hi*(1+m))")
    parser.add_argument("--min-points", type=int, default=10, help="fewest track points before the frustum fallback")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--scale", type=int, nargs=2, metavar=("W", "H"), help="resize every image to W x H")
    size.add_argument("--max-size", type=int, metavar="S", help="resize so the longer side is at most S")
    parser.add_argument("--image-ext", choices=("jpg", "png"), default="jpg")
    parser.add_argument("--format", choices=("auto", "bin", "txt"), default="auto", help="model format")
    parser.add_argument("--overwrite", action="store_true", help="write into a non-empty OUT_DIR")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        views = import_colmap(
            args.sparse_dir,
            args.images_dir,
            args.out_dir,
            max_sources=args.max_sources,
            percentiles=tuple(args.percentiles),
            margin=args.margin,
            min_points=args.min_points,
            scale=None if args.scale is None else tuple(args.scale),
            max_size=args.max_size,
            image_ext=args.image_ext,
            fmt=args.format,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    fallback = int(np.sum(~views.depth_from_track))
    print(
        f"wrote {len(views.names)} views to {args.out_dir} "
        f"(depth {views.depth_ranges[:, 0].min():.6g}..{views.depth_ranges[:, 1].max():.6g}"
        + (f"; {fallback} view(s) used the frustum fallback" if fallback else "")
        + ")"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
