"""Depth-map fusion: the PatchmatchNet/MVSNet geometric filter, point clouds, PLY and voxel IoU.

The filter is the official PatchmatchNet ``eval.py`` ``filter_depth`` (commit c6d2dce,
unchanged in later commits) reproduced step by step, because parity tests compare our fused
clouds with the official one:

1. For a reference view and each of its first ``num_sources`` pair.txt sources: lift every
   reference pixel with its depth, project it into the source, sample the source depth there
   with ``cv2.remap(INTER_LINEAR)`` (taps outside the image read 0), lift that point with the
   sampled depth, and project it back into the reference view.
2. The source is *consistent* at a pixel when the round trip lands < ``pixel_threshold`` px
   from where it started and ``|d_back - d_ref| / d_ref < depth_threshold``.
3. ``geo`` = (number of consistent sources >= ``min_consistent``); ``photo`` = (confidence >
   ``photo_threshold``); ``final`` = geo AND photo (AND the object mask, if enabled; AND
   depth > 0, which only matters for ``min_consistent = 0``).
4. The fused depth is ``(d_ref + sum of consistent d_back) / (1 + number consistent)``; kept
   pixels are lifted to world with it.
5. Colour is the reference image as ``uint8(float32(rgb_uint8) / 255 * 255)`` -- a truncation,
   exactly as the official ``(img * 255).astype(np.uint8)``, so a few values come out one lower.

The same float dtypes as the official code are used where they decide a threshold (float32
depths, float32 reprojected coordinates and depths, float64 geometry), so masks agree with the
official ones except for pixels within rounding of a threshold.

Conventions (docs/design.md §1): ``K`` 3x3 **for the depth map's resolution** (callers scale it when
the depth map is smaller than the image, e.g. with ``geometry.scale_intrinsics``), ``E`` 4x4
world->camera, pixel centres at integer ``(x, y)``. Depths are camera-z in scene units (mm for
DTU); 0 marks an invalid pixel (it can never be consistent).
"""

from __future__ import annotations

import dataclasses
import os

import cv2
import numpy as np
import trimesh
from tqdm import tqdm

from ds_pmnet_jax import geometry

__all__ = [
    "FusionConfig",
    "PRESETS",
    "TANKS_SCENE_PRESETS",
    "ETH3D_SCENE_PRESETS",
    "FusedCloud",
    "consistency_mask",
    "filter_view",
    "fuse",
    "write_ply",
    "read_ply",
    "voxel_keys",
    "voxel_iou",
]


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FusionConfig:
    """Thresholds of the geometric/photometric filter.

    Attributes:
      pixel_threshold: a source is consistent where the ref -> src -> ref reprojection error is
        strictly below this many pixels (official ``geo_pixel_thres``).
      depth_threshold: ... and the relative depth error ``|d_back - d_ref| / d_ref`` strictly
        below this (official ``geo_depth_thres``).
      min_consistent: keep a pixel when at least this many sources are consistent (official
        ``geo_mask_thres``; hard-coded 3 in the DTU ``eval.py``).
      photo_threshold: keep a pixel only where confidence > this (official ``photo_thres``).
      num_sources: check the first this many sources of each pair.txt entry (the official code
        checks every listed source; MVSNet pair files list at most 10).
      use_object_mask: also require the per-view object mask (``fuse(masks=...)``); off in the
        official DTU evaluation, whose cloud includes the table and background.
    """

    pixel_threshold: float = 1.0
    depth_threshold: float = 0.01
    min_consistent: int = 3
    photo_threshold: float = 0.8
    num_sources: int = 10
    use_object_mask: bool = False

    def __post_init__(self):
        if not self.pixel_threshold > 0:
            raise ValueError(f"FusionConfig.pixel_threshold must be > 0, got {self.pixel_threshold}")
        if not self.depth_threshold > 0:
            raise ValueError(f"FusionConfig.depth_threshold must be > 0, got {self.depth_threshold}")
        if not isinstance(self.min_consistent, (int, np.integer)) or self.min_consistent < 0:
            raise ValueError(f"FusionConfig.min_consistent must be an integer >= 0, got {self.min_consistent!r}")
        if not isinstance(self.num_sources, (int, np.integer)) or self.num_sources < 0:
            raise ValueError(f"FusionConfig.num_sources must be an integer >= 0, got {self.num_sources!r}")


# Where the numbers come from (all in github FangjinhuaWang/PatchmatchNet; pixel 1 and relative
# depth 0.01 are the argparse defaults of every script below):
# - "dtu": eval.py at c6d2dce (the paper version): photo_thres 0.8, `geo_mask_sum >= 3`, all
#   (10) pair.txt sources.
# - "tanks": eval_tank.py (stored version 389db9a) sets geo_mask_thres per scene (intermediate
#   4-6, advanced 3-5; see TANKS_SCENE_PRESETS) and photo_thres 0.8 (Horse 0.6). The generic
#   preset takes 5, the most common intermediate value.
# - "eth3d": eval_eth.py (stored version 209819d): photo_thres 0.8, geo_mask_thres 1 for 20 of
#   the 25 scenes (see ETH3D_SCENE_PRESETS).
# - "custom": eval_custom.py (stored version 209819d): photo_thres 0.8, geo_mask_thres 2.
PRESETS: dict[str, FusionConfig] = {
    "dtu": FusionConfig(1.0, 0.01, 3, 0.8, 10),
    "tanks": FusionConfig(1.0, 0.01, 5, 0.8, 10),
    "eth3d": FusionConfig(1.0, 0.01, 1, 0.8, 10),
    "custom": FusionConfig(1.0, 0.01, 2, 0.8, 10),
}

# eval_tank.py per-scene (geo_mask_thres, photo_thres).
TANKS_SCENE_PRESETS: dict[str, FusionConfig] = {
    scene: FusionConfig(1.0, 0.01, n, photo, 10)
    for scene, (n, photo) in {
        "Family": (5, 0.8), "Francis": (6, 0.8), "Horse": (4, 0.6), "Lighthouse": (6, 0.8),
        "M60": (5, 0.8), "Panther": (5, 0.8), "Playground": (6, 0.8), "Train": (5, 0.8),
        "Auditorium": (3, 0.8), "Ballroom": (4, 0.8), "Courtroom": (4, 0.8), "Museum": (4, 0.8),
        "Palace": (5, 0.8), "Temple": (4, 0.8),
    }.items()
}

# eval_eth.py per-scene geo_mask_thres (photo_thres 0.8 everywhere); unlisted scenes use 1.
ETH3D_SCENE_PRESETS: dict[str, FusionConfig] = {
    scene: FusionConfig(1.0, 0.01, n, 0.8, 10)
    for scene, n in {
        "botanical_garden": 1, "boulders": 1, "bridge": 4, "door": 1, "exhibition_hall": 1,
        "lecture_room": 1, "living_room": 2, "lounge": 1, "observatory": 1, "old_computer": 1,
        "statue": 1, "terrace_2": 1, "courtyard": 1, "delivery_area": 1, "electro": 1,
        "facade": 4, "kicker": 1, "meadow": 1, "office": 1, "pipes": 1, "playground": 1,
        "relief": 1, "relief_2": 1, "terrace": 1, "terrains": 1,
    }.items()
}


@dataclasses.dataclass
class FusedCloud:
    """A fused point cloud.

    Attributes:
      points: ``[N, 3]`` float32 world coordinates (scene units).
      colors: ``[N, 3]`` uint8 RGB.
      view_ids: ``[N]`` int32, the reference view each point came from.
      per_view: ``{view_id: stats}`` for every pair.txt reference view. A fused view has
        ``status="fused"``, ``kept`` (points), mask fractions ``geo``, ``photo``, ``final``
        (and ``object`` with object masks), ``sources`` (checked ids),
        ``missing_sources`` (listed but without depth or camera) and ``consistent`` (per checked
        source, the fraction of pixels it is consistent at). A skipped view has
        ``status="skipped"``, ``reason`` and ``kept=0``.
    """

    points: np.ndarray
    colors: np.ndarray
    view_ids: np.ndarray
    per_view: dict

    def __len__(self) -> int:
        return len(self.points)

    @property
    def skipped(self) -> list[int]:
        """Reference views that were not fused (missing depth, confidence, image, camera or mask)."""
        return [v for v, s in self.per_view.items() if s.get("status") != "fused"]


# ---------------------------------------------------------------------------------------------
# The filter
# ---------------------------------------------------------------------------------------------


def _camera(cam) -> tuple[np.ndarray, np.ndarray]:
    """``(K [3, 3], E [4, 4])`` float64 from a ``(K, E)`` pair or a ``data.io.Camera``."""
    if hasattr(cam, "intrinsic") and hasattr(cam, "extrinsic"):
        K, E = cam.intrinsic, cam.extrinsic
    else:
        K, E = cam
    K = np.asarray(K, np.float64)
    E = np.asarray(E, np.float64)
    if K.shape != (3, 3) or E.shape != (4, 4):
        raise ValueError(f"camera must be (K [3, 3], E [4, 4]), got K {K.shape} and E {E.shape}")
    return K, E


def _as_map(array, what: str) -> np.ndarray:
    """A float32 ``[H, W]`` map (``[H, W, 1]`` is squeezed)."""
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{what} must be a non-empty [H, W] map, got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float32)


def _lift(depth: np.ndarray, K: np.ndarray, E: np.ndarray) -> np.ndarray:
    """World points ``[H*W, 3]`` float64 of every pixel of a depth map (row-major)."""
    grid = geometry.pixel_grid(*depth.shape, dtype=np.float64).reshape(-1, 2)
    return geometry.backproject(grid, depth.reshape(-1).astype(np.float64), K, E)


def _reproject(world_ref, shape, K_ref, E_ref, depth_src, K_src, E_src):
    """Round trip ref -> src -> ref (official ``reproject_with_depth``).

    Args:
      world_ref: ``[H*W, 3]`` the reference pixels lifted with their depth (:func:`_lift`).

    Returns:
      ``(depth_back [H, W] float32, x_back [H, W] float32, y_back [H, W] float32)``: the
      reference-camera depth and reference pixel of each reference pixel's point after it has
      been moved onto the source depth map's surface.
    """
    height, width = shape
    with np.errstate(divide="ignore", invalid="ignore"):
        xy_src, _ = geometry.project(world_ref, K_src, E_src)
    # OpenCV samples at float32 coordinates; non-finite ones (z == 0) read 0.
    map_x = xy_src[:, 0].reshape(height, width).astype(np.float32)
    map_y = xy_src[:, 1].reshape(height, width).astype(np.float32)
    sampled = cv2.remap(depth_src, map_x, map_y, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    # The official code lifts with the float64 source pixel, not the float32 sampling position.
    world_back = geometry.backproject(xy_src, sampled.reshape(-1).astype(np.float64), K_src, E_src)
    with np.errstate(divide="ignore", invalid="ignore"):
        xy_back, z_back = geometry.project(world_back, K_ref, E_ref)
    depth_back = z_back.reshape(height, width).astype(np.float32)
    x_back = xy_back[:, 0].reshape(height, width).astype(np.float32)
    y_back = xy_back[:, 1].reshape(height, width).astype(np.float32)
    return depth_back, x_back, y_back


def _consistency(depth_ref, world_ref, K_ref, E_ref, depth_src, K_src, E_src, config):
    depth_back, x_back, y_back = _reproject(world_ref, depth_ref.shape, K_ref, E_ref, depth_src, K_src, E_src)
    height, width = depth_ref.shape
    ys, xs = np.mgrid[0:height, 0:width]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dist = np.sqrt((x_back - xs) ** 2 + (y_back - ys) ** 2)
        relative = np.abs(depth_back - depth_ref) / depth_ref  # float32, as official
        mask = (dist < config.pixel_threshold) & (relative < config.depth_threshold)
    depth_back[~mask] = 0.0
    return mask, depth_back


def consistency_mask(depth_ref, K_ref, E_ref, depth_src, K_src, E_src, config: FusionConfig = FusionConfig()):
    """Where one source view agrees with the reference depth (official ``check_geometric_consistency``).

    Args:
      depth_ref: ``[H, W]`` reference depth (0 = invalid); K_ref ``[3, 3]`` for that
        resolution; E_ref ``[4, 4]`` world->camera.
      depth_src: ``[H_s, W_s]`` source depth; K_src, E_src likewise.
      config: ``pixel_threshold`` and ``depth_threshold`` are used.

    Returns:
      ``(mask [H, W] bool, reprojected_depth [H, W] float32)``: ``mask`` is True where the round
      trip lands within ``pixel_threshold`` px (Euclidean, strict) and ``depth_threshold``
      relative depth (strict); ``reprojected_depth`` is the reference-camera depth of the point
      on the source surface there, and 0 where ``mask`` is False.
    """
    depth_ref = _as_map(depth_ref, "depth_ref")
    depth_src = _as_map(depth_src, "depth_src")
    K_ref, E_ref = _camera((K_ref, E_ref))
    K_src, E_src = _camera((K_src, E_src))
    world_ref = _lift(depth_ref, K_ref, E_ref)
    return _consistency(depth_ref, world_ref, K_ref, E_ref, depth_src, K_src, E_src, config)


def _source_ids(sources, num: int) -> list[int]:
    """The first ``num`` ids of ``[id, ...]`` or ``[(id, score), ...]``."""
    ids = [int(s[0]) if isinstance(s, (tuple, list, np.ndarray)) else int(s) for s in sources]
    return ids[:num]


def _resize_nearest(array: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if array.shape[:2] == shape:
        return array
    return cv2.resize(array, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def filter_view(ref_id, depths, confidences, cams, sources, config: FusionConfig = FusionConfig(), *,
                object_mask=None):
    """The kept pixels and fused depth of one reference view (official ``filter_depth`` body).

    Args:
      ref_id: the reference view id.
      depths: ``{view_id: [H, W]}`` depth maps (float, 0 = invalid); sources without one are
        skipped and reported.
      confidences: ``{view_id: [H, W]}`` in [0, 1]; resized (nearest) to the reference depth's
        size when it differs.
      cams: ``{view_id: (K [3, 3], E [4, 4])}`` (or ``data.io.Camera``), K for the depth
        map's resolution.
      sources: pair.txt sources of ``ref_id``, ``[id, ...]`` or ``[(id, score), ...]``, best
        first; the first ``config.num_sources`` are checked.
      config: the thresholds.
      object_mask: optional ``[H', W']`` bool (or 0/255) mask ANDed into the final mask
        (resized nearest to the depth's size).

    Returns:
      ``(final_mask [H, W] bool, fused_depth [H, W] float64, stats dict)``; ``fused_depth`` is
      the mean of the reference depth and the consistent reprojected depths (defined
      everywhere, meaningful where ``final_mask``); ``stats`` as in :class:`FusedCloud`.
    """
    ref_id = int(ref_id)
    depth_ref = _as_map(depths[ref_id], f"depth of view {ref_id}")
    K_ref, E_ref = _camera(cams[ref_id])
    confidence = _resize_nearest(_as_map(confidences[ref_id], f"confidence of view {ref_id}"), depth_ref.shape)
    reprojected_sum = np.zeros(depth_ref.shape, np.float32)
    num_consistent = np.zeros(depth_ref.shape, np.int32)
    checked, missing, consistent = [], [], {}
    world_ref = _lift(depth_ref, K_ref, E_ref)  # shared by every source
    for src in _source_ids(sources, config.num_sources):
        if depths.get(src) is None or cams.get(src) is None:
            missing.append(src)
            continue
        K_src, E_src = _camera(cams[src])
        depth_src = _as_map(depths[src], f"depth of view {src}")
        mask, depth_back = _consistency(depth_ref, world_ref, K_ref, E_ref, depth_src, K_src, E_src, config)
        num_consistent += mask
        reprojected_sum += depth_back
        checked.append(src)
        consistent[src] = float(mask.mean())
    fused_depth = (reprojected_sum + depth_ref) / (num_consistent + 1)  # float64, as official
    geo = num_consistent >= config.min_consistent
    photo = confidence > config.photo_threshold
    # Invalid depth is never consistent, so this only matters with min_consistent = 0.
    final = geo & photo & np.isfinite(depth_ref) & (depth_ref > 0)
    stats = {"status": "fused", "geo": float(geo.mean()), "photo": float(photo.mean())}
    if object_mask is not None:
        obj = _resize_nearest(np.asarray(object_mask).astype(np.uint8), depth_ref.shape) > 0
        final &= obj
        stats["object"] = float(obj.mean())
    stats.update(final=float(final.mean()), kept=int(final.sum()), sources=checked,
                 missing_sources=missing, consistent=consistent)
    return final, fused_depth, stats


def _colors(image, shape: tuple[int, int]) -> np.ndarray:
    """``[H, W, 3]`` uint8 point colours at the depth's size (official ``read_img`` + truncation)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3] RGB, got shape {img.shape}")
    rgb = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    if rgb.shape[:2] != shape:
        rgb = cv2.resize(rgb, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
    return (np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)


def fuse(depths, confidences, images, cams, pairs, config: FusionConfig = FusionConfig(), *, masks=None,
         progress: bool = True) -> FusedCloud:
    """Fuse every pair.txt reference view's filtered depth into one coloured point cloud.

    Args:
      depths: ``{view_id: [H, W]}`` depth maps (numpy or JAX; 0 = invalid).
      confidences: ``{view_id: [H, W]}`` photometric confidence in [0, 1].
      images: ``{view_id: [H_i, W_i, 3]}`` uint8 RGB (or float in [0, 1]); resized (bilinear)
        to the depth's size when it differs.
      cams: ``{view_id: (K, E)}`` with K **for the depth map's resolution**.
      pairs: pair.txt content ``[(ref_id, [(src_id, score), ...]), ...]`` (``data.io.read_pair``).
      config: the thresholds (see :data:`PRESETS`).
      masks: ``{view_id: [H', W']}`` object masks, used when ``config.use_object_mask``.
      progress: show a tqdm progress bar.

    Returns:
      :class:`FusedCloud`; points are in pair order, then row-major pixel order (as official).
      A reference view without depth, confidence, image or camera (or object mask, when
      ``use_object_mask``) is skipped and reported in ``per_view`` (``status="skipped"``); the
      other views still fuse.

    Raises:
      ValueError: ``use_object_mask`` is set but ``masks`` is None, or an input has a bad shape.
    """
    if config.use_object_mask and masks is None:
        raise ValueError("fuse: config.use_object_mask is set but no masks were given")
    grids: dict[tuple[int, int], np.ndarray] = {}
    points, colors, view_ids, per_view = [], [], [], {}
    for ref_id, sources in tqdm(pairs, desc="fusion", unit="view", disable=not progress):
        ref_id = int(ref_id)
        absent = [name for name, table in (("depth", depths), ("confidence", confidences), ("image", images),
                                           ("camera", cams)) if table.get(ref_id) is None]
        if absent:
            per_view[ref_id] = {"status": "skipped", "reason": "no " + ", ".join(absent), "kept": 0}
            continue
        object_mask = masks.get(ref_id) if config.use_object_mask else None
        if config.use_object_mask and object_mask is None:
            per_view[ref_id] = {"status": "skipped", "reason": "no object mask", "kept": 0}
            continue
        final, fused_depth, stats = filter_view(ref_id, depths, confidences, cams, sources, config,
                                                object_mask=object_mask)
        per_view[ref_id] = stats
        shape = final.shape
        if shape not in grids:
            grids[shape] = geometry.pixel_grid(*shape, dtype=np.float64)
        K, E = _camera(cams[ref_id])
        world = geometry.backproject(grids[shape][final], fused_depth[final], K, E)
        points.append(world.astype(np.float32))
        colors.append(_colors(images[ref_id], shape)[final])
        view_ids.append(np.full(len(world), ref_id, np.int32))
    if not points:
        return FusedCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32), per_view)
    return FusedCloud(np.concatenate(points), np.concatenate(colors), np.concatenate(view_ids), per_view)


# ---------------------------------------------------------------------------------------------
# PLY and voxels
# ---------------------------------------------------------------------------------------------


def write_ply(path, points, colors) -> None:
    """Write a binary little-endian PLY: vertex ``x y z`` float32 and ``red green blue`` uint8.

    Args:
      points: ``[N, 3]`` (cast to float32); colors: ``[N, 3]`` uint8 RGB.
    """
    points = np.asarray(points, np.float32).reshape(-1, 3)
    colors = np.asarray(colors)
    if colors.shape != points.shape or colors.dtype != np.uint8:
        raise ValueError(f"{os.fspath(path)}: colors must be uint8 {points.shape}, got {colors.dtype} {colors.shape}")
    if len(points) == 0:  # trimesh cannot export an empty cloud; the header alone is valid PLY
        data = ("ply\nformat binary_little_endian 1.0\nelement vertex 0\n"
                + "".join(f"property {t} {n}\n" for t, n in (("float", "x"), ("float", "y"), ("float", "z"),
                                                              ("uchar", "red"), ("uchar", "green"), ("uchar", "blue")))
                + "end_header\n").encode()
    else:
        cloud = trimesh.PointCloud(points)
        # PointCloud colours would be written as RGBA; per-vertex attributes give plain RGB.
        cloud.vertex_attributes = {"red": colors[:, 0], "green": colors[:, 1], "blue": colors[:, 2]}
        data = trimesh.exchange.ply.export_ply(cloud, encoding="binary")
    with open(path, "wb") as f:
        f.write(data)


def read_ply(path):
    """Read the vertices of a PLY file (point cloud or mesh).

    Returns:
      ``(points [N, 3] float32, colors [N, 3] uint8 or None)``; colours are None when the file
      has no vertex colour (and for a file with no vertices).

    Raises:
      FileNotFoundError: no such file. ValueError: trimesh cannot read it as PLY.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(path)
    try:
        geom = trimesh.load(os.fspath(path), file_type="ply", process=False)
    except Exception as e:  # trimesh raises assorted errors for damaged files
        raise ValueError(f"{os.fspath(path)}: cannot read PLY ({e})") from None
    if isinstance(geom, trimesh.Scene):  # what trimesh makes of a PLY without vertices
        if geom.geometry:
            raise ValueError(f"{os.fspath(path)}: expected one point cloud or mesh, got a scene")
        return np.zeros((0, 3), np.float32), None
    vertex = geom.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    points = np.asarray(geom.vertices, np.float32).reshape(-1, 3)
    colors = None
    if vertex is not None and vertex.dtype.names and {"red", "green", "blue"} <= set(vertex.dtype.names):
        colors = np.stack([np.asarray(vertex[c]).reshape(-1) for c in ("red", "green", "blue")], axis=-1)
        colors = colors.astype(np.uint8)
    return points, colors


def voxel_keys(points, voxel: float) -> np.ndarray:
    """``floor(xyz / voxel)`` as ``[N, 3]`` int64 (float64 division; the grid is anchored at the origin)."""
    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    points = np.asarray(points, np.float64).reshape(-1, 3)
    return np.floor(points / voxel).astype(np.int64)


def _unique_rows(keys: np.ndarray) -> np.ndarray:
    rows = np.ascontiguousarray(keys).view(np.dtype((np.void, keys.dtype.itemsize * keys.shape[1])))
    return np.unique(rows.reshape(-1))


def voxel_iou(points_a, points_b, voxel: float) -> float:
    """IoU of the sets of occupied ``voxel``-sized cells of two clouds (1.0 for two empty clouds)."""
    a = _unique_rows(voxel_keys(points_a, voxel))
    b = _unique_rows(voxel_keys(points_b, voxel))
    union = len(np.union1d(a, b))
    if union == 0:
        return 1.0
    return len(np.intersect1d(a, b, assume_unique=True)) / union
