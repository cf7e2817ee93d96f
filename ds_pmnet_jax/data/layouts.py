"""MVS dataset layouts returning numpy samples (no JAX here).

A *sample* is a dict without a batch axis; view 0 is the reference:

==============  =====================  ==============================================================
key             shape / type           meaning
==============  =====================  ==============================================================
``images``      ``[V, H, W, 3]`` f32   RGB in [0, 1]
``K``           ``[V, 3, 3]`` f32      intrinsics for the returned size (pixel centres at integers)
``E``           ``[V, 4, 4]`` f32      world->camera, ``x_cam = R X + t``
``depth_range`` ``[2]`` f32            (min, max) from the reference cam, dataset units
``depth_gt``    ``[H, W]`` f32         reference depth along z; 0 where invalid or absent
``mask``        ``[H, W]`` bool        valid GT: ``depth_min <= depth_gt <= depth_max`` (all False
                                       without GT)
``object_mask`` ``[H, W]`` bool        the layout's object/visibility mask if it has one (DTU
                                       ``masks/`` or ``depth_visual``), else all True
``view_ids``    ``[V]`` int32          the view ids used, reference first
``scene``       str                    scene / scan name
``ref_id``      int                    reference view id
==============  =====================  ==============================================================

View selection (:func:`select_views`): the reference plus the first ``num_views - 1`` sources of
``pair.txt`` (best first), or, with ``random_subset_seed``, ``num_views - 1`` sources drawn without
replacement from the ``random_subset_top_k`` best, seeded by ``(seed, index)`` and kept in pair
order. A reference listing fewer sources than needed repeats its listed sources cyclically, best
first (``short_sources="repeat"``, the default: the cost average just weighs a repeated view twice,
and evaluation of every view still runs), or raises (``short_sources="raise"``). References with
no listed source at all cannot be reconstructed and are left out of the index (listed in
``dataset.skipped``).

Resizing and cropping, with the intrinsics' conventions, are in
:mod:`ds_pmnet_jax.data.resizing`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib

import numpy as np

from ds_pmnet_jax.data import io
from ds_pmnet_jax.data.resizing import (
    centre_crop_box,
    check_target_size,
    crop_views,
    resize_nearest,
    resize_views,
    scale_intrinsics,
)

__all__ = [
    "read_list_file",
    "select_views",
    "clean_depth",
    "depth_in_range",
    "read_mask_png",
    "find_image",
    "ViewError",
    "StoredView",
    "read_stored_view",
    "read_cam_file",
    "read_test_view",
    "view_image_path",
    "fit_views",
    "map_fitter",
    "read_reference_map",
    "TestFolderDataset",
    "SceneReader",
    "DTUTrainDataset",
    "BlendedMVSDataset",
]

_IMAGE_EXTS = (".jpg", ".png", ".jpeg")


# --------------------------------------------------------------------------------------------
# list files and view selection
# --------------------------------------------------------------------------------------------


def read_list_file(path) -> list[str]:
    """Names in a scan/scene list file: one per line; ``#`` comments and blank lines ignored.

    Raises:
        ValueError: a line with more than one name (naming file and 1-based line), a name listed
            twice, or an empty list.
    """
    names = []
    seen: dict[str, int] = {}
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, start=1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            if len(text.split()) != 1:
                raise ValueError(f"{os.fspath(path)}, line {number}: expected one name, got {text!r}")
            if text in seen:
                raise ValueError(f"{os.fspath(path)}, line {number}: {text!r} already listed on line {seen[text]}")
            seen[text] = number
            names.append(text)
    if not names:
        raise ValueError(f"{os.fspath(path)}: the list names no scene")
    return names


def _resolve_names(names, what: str) -> list[str]:
    """``names``: a list of names, or a path to a list file."""
    if isinstance(names, (str, os.PathLike)):
        return read_list_file(names)
    out = [str(n) for n in names]
    if not out:
        raise ValueError(f"empty {what} list")
    if len(set(out)) != len(out):
        raise ValueError(f"duplicate names in the {what} list: {out}")
    return out


def select_views(
    ref_id: int,
    sources,
    num_views: int,
    *,
    seed: int | None = None,
    index: int = 0,
    top_k: int | None = 10,
    short_sources: str = "repeat",
    where: str = "",
) -> list[int]:
    """Reference plus ``num_views - 1`` source ids (see the module docstring for the rules).

    Args:
        ref_id: reference view id.
        sources: pair.txt sources of the reference, ``[(id, score), ...]`` or ``[id, ...]``,
            best first.
        num_views: total views V >= 1 (reference included).
        seed: None for the top ``V - 1``; else draw ``V - 1`` of the ``top_k`` best with
            ``np.random.default_rng([seed, index])`` (deterministic per (seed, index)).
        index: the dataset index, mixed into the seed.
        top_k: candidate pool for the random subset (None = all listed).
        short_sources: ``"repeat"`` (cycle through the listed sources, best first) or ``"raise"``.
        where: context for error messages.

    Returns:
        ``[ref_id, src_1, ..., src_{V-1}]``.
    """
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    if short_sources not in ("repeat", "raise"):
        raise ValueError(f"short_sources must be 'repeat' or 'raise', got {short_sources!r}")
    ids = [int(s[0]) if isinstance(s, (tuple, list)) else int(s) for s in sources]
    need = num_views - 1
    if need == 0:
        return [int(ref_id)]
    if not ids:
        raise ValueError(f"{where}view {ref_id} has no source views in pair.txt")
    if seed is not None:
        pool = ids if top_k is None else ids[: max(int(top_k), 1)]
        if len(pool) >= need:
            rng = np.random.default_rng([int(seed), int(index)])
            pick = np.sort(rng.choice(len(pool), size=need, replace=False))
            return [int(ref_id)] + [pool[int(p)] for p in pick]
        ids = pool
    if len(ids) < need:
        if short_sources == "raise":
            raise ValueError(
                f"{where}view {ref_id} lists {len(ids)} source views, {need} needed for num_views={num_views}"
            )
        ids = [ids[i % len(ids)] for i in range(need)]
    return [int(ref_id)] + ids[:need]


def clean_depth(depth: np.ndarray) -> np.ndarray:
    """A GT depth map as the loss reads it: float32, 0 wherever it is not finite and positive."""
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def depth_in_range(depth_gt: np.ndarray, dmin: float, dmax: float) -> np.ndarray:
    """``[H, W]`` bool: the valid GT pixels, those with a depth inside the view's range
    (compared in float32, as the model's range is)."""
    return (depth_gt > 0) & (depth_gt >= np.float32(dmin)) & (depth_gt <= np.float32(dmax))


def read_mask_png(path, threshold: int = 127) -> np.ndarray:
    """8-bit mask image -> bool ``[H, W]`` (``> threshold`` is object; colour masks use channel 0)."""
    return io.read_image(path)[:, :, 0] > threshold


def find_image(folder, stem: str) -> pathlib.Path | None:
    """``folder/stem`` with the first of the image extensions (.jpg, .png, .jpeg) that exists, or None."""
    for ext in _IMAGE_EXTS:
        p = pathlib.Path(folder) / (stem + ext)
        if p.is_file():
            return p
    return None


# --------------------------------------------------------------------------------------------
# reading one view, and sample assembly shared by the layouts and SceneReader
# --------------------------------------------------------------------------------------------


class ViewError(ValueError):
    """A view's input is unusable: ``file`` is the file being read, ``message`` why.

    A ``ValueError`` whose text is ``"FILE: message"`` (or ``message`` when it starts with the
    file already, as ``"FILE, line 12: ..."`` does), so a dataset's caller sees the file;
    inference catches it to report the one view and go on with the others.
    """

    def __init__(self, file, message: str):
        self.file = os.fspath(file)
        self.message = message
        super().__init__(message if message.startswith(self.file) else f"{self.file}: {message}")


def guard(file, fn, *args, **kwargs):
    """Run a reader; any failure becomes a :class:`ViewError` naming ``file``."""
    try:
        return fn(*args, **kwargs)
    except ViewError:
        raise
    except FileNotFoundError as e:
        raise ViewError(file, f"file missing ({e.strerror})") from e
    except Exception as e:  # readers raise ValueError; cv2/OS errors are caught the same way
        message = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
        prefix = f"{os.fspath(file)}: "  # the readers name the file themselves; ViewError names it once
        raise ViewError(file, message[len(prefix):] if message.startswith(prefix) else message) from e


@dataclasses.dataclass(frozen=True)
class _Entry:
    scene: str
    ref_id: int
    sources: tuple[int, ...]
    light: object = None  # DTU training lighting index


@dataclasses.dataclass(frozen=True)
class StoredView:
    """One view as stored: ``image`` uint8 ``[H0, W0, 3]`` read from ``path``, ``K`` ``[3, 3]``
    float64 for that image, ``E`` ``[4, 4]`` float64 world->camera, ``depth_range`` (min, max)."""

    path: pathlib.Path
    image: np.ndarray
    K: np.ndarray
    E: np.ndarray
    depth_range: tuple[float, float]


def read_stored_view(image_path, cam: io.Camera, K=None) -> StoredView:
    """The view of ``image_path`` with the camera ``cam`` (``K`` replaces its intrinsics, e.g.
    scaled for another image size); an unreadable image is a :class:`ViewError` naming it."""
    image = guard(image_path, io.read_image, image_path)
    return StoredView(pathlib.Path(image_path), image, cam.intrinsic if K is None else K, cam.extrinsic,
                      (cam.depth_min, cam.depth_max))


def _crop_box(image_shape, multiple: int, path) -> tuple[int, int, int, int]:
    try:
        return centre_crop_box(*image_shape, multiple)
    except ValueError as e:
        raise ViewError(path, str(e)) from None


def map_fitter(image_shape: tuple[int, int], path, *, height: int | None, width: int | None, multiple: int,
               half_pixel: bool):
    """The function that brings a ``[H0, W0]`` map of a reference stored at ``image_shape``
    (GT depth, mask) to the network's size as :func:`fit_views` brings its image (nearest);
    ``path`` is the image, named by the :class:`ViewError` of one too small to crop."""
    if height is not None:
        return lambda a: resize_nearest(a, height, width, half_pixel=half_pixel)
    top, left, h, w = _crop_box(image_shape, multiple, path)
    return lambda a: np.asarray(a)[top : top + h, left : left + w]


def fit_views(views: list[StoredView], view_ids: list[int], *, height: int | None, width: int | None, multiple: int,
              half_pixel: bool):
    """Bring the views to the network's size, the one rule of training, evaluation and
    inference: a resize to ``(height, width)`` (:func:`resize_views`), or, with ``height`` None,
    the centre crop to a multiple of ``multiple`` (:func:`centre_crop_box`; the views must share
    one size).

    Returns:
      ``(images uint8 [V, H, W, 3], K float64 [V, 3, 3], prepare)``; ``prepare`` brings a
      ``[H0, W0]`` map of the reference (GT depth, mask) to ``[H, W]`` the same way
      (:func:`map_fitter`).

    Raises:
      ViewError: naming the image that does not fit (a source of another size, or an image
        smaller than ``multiple``).
    """
    images = [v.image for v in views]
    K = np.stack([v.K for v in views]).astype(np.float64)
    (h0, w0), ref_id = images[0].shape[:2], view_ids[0]
    prepare = map_fitter((h0, w0), views[0].path, height=height, width=width, multiple=multiple,
                         half_pixel=half_pixel)
    if height is not None:
        stacked, K, _ = resize_views(images, K, None, height, width, half_pixel=half_pixel)
        return stacked, K, prepare
    for vid, view in zip(view_ids[1:], views[1:]):
        if view.image.shape[:2] != (h0, w0):
            h, w = view.image.shape[:2]
            raise ViewError(view.path, f"source view {vid} is {w}x{h}, the reference {ref_id} {w0}x{h0}; views "
                            "of different sizes need height and width (a resize)")
    stacked, K, _ = crop_views(np.stack(images), K, None, *_crop_box((h0, w0), multiple, views[0].path))
    return stacked, K, prepare


def read_reference_map(path: pathlib.Path, read, image_shape: tuple[int, int], what: str, hint: str = ""):
    """``read(path)`` of a map of the reference (GT depth, mask), None without the file; a map
    whose size is not the stored image's ``image_shape`` is a :class:`ViewError` naming it."""
    if not path.is_file():
        return None
    value = guard(path, read, path)
    if value.shape != tuple(image_shape):
        raise ViewError(path, f"{what} is {value.shape}, the image is {tuple(image_shape)}{hint}")
    return value


def _sample(*, scene: str, ref_id: int, view_ids, stacked: np.ndarray, K: np.ndarray, views: list[StoredView],
            depth_gt: np.ndarray | None, object_mask: np.ndarray | None) -> dict:
    """The sample dict (module docstring) of fitted views; ``depth_gt`` and ``object_mask`` are
    at the fitted size (None: absent)."""
    H, W = stacked.shape[1:3]
    dmin, dmax = views[0].depth_range
    depth_gt = np.zeros((H, W), np.float32) if depth_gt is None else clean_depth(depth_gt)
    return {
        "images": stacked.astype(np.float32) / np.float32(255.0),
        "K": K.astype(np.float32),
        "E": np.stack([v.E for v in views]).astype(np.float32),
        "depth_range": np.array([dmin, dmax], np.float32),
        "depth_gt": depth_gt,
        "mask": depth_in_range(depth_gt, dmin, dmax),
        "object_mask": np.ones((H, W), bool) if object_mask is None else np.asarray(object_mask, bool),
        "view_ids": np.array(view_ids, np.int32),
        "scene": scene,
        "ref_id": int(ref_id),
    }


def _assemble(*, scene: str, ref_id: int, view_ids: list[int], views: list[StoredView], depth: np.ndarray | None,
              object_mask: np.ndarray | None, height: int | None, width: int | None, multiple: int,
              half_pixel: bool) -> dict:
    """The sample of stored views and the reference's stored-size maps (None: absent)."""
    h0, w0 = views[0].image.shape[:2]
    for name, a in (("depth", depth), ("mask", object_mask)):
        if a is not None and a.shape[:2] != (h0, w0):
            raise ValueError(f"{scene} view {ref_id}: {name} map is {a.shape[:2]}, image is {(h0, w0)}")
    stacked, K, prepare = fit_views(views, view_ids, height=height, width=width, multiple=multiple,
                                    half_pixel=half_pixel)
    return _sample(scene=scene, ref_id=ref_id, view_ids=view_ids, stacked=stacked, K=K, views=views,
                   depth_gt=None if depth is None else prepare(depth),
                   object_mask=None if object_mask is None else prepare(object_mask))


class _Base:
    """Index of entries + shared view selection. Subclasses provide ``_load(entry, view_ids)``."""

    def __init__(self, *, num_views, height, width, multiple, half_pixel, random_subset_seed,
                 random_subset_top_k, short_sources, num_depth, depth_line):
        io.check_depth_line(depth_line)  # at construction: a typo must not wait for the first sample
        if num_views < 1:
            raise ValueError(f"num_views must be >= 1, got {num_views}")
        check_target_size(height, width, multiple)
        self.num_views = int(num_views)
        self.height, self.width = height, width
        self.multiple = int(multiple)
        self.half_pixel = bool(half_pixel)
        self.random_subset_seed = random_subset_seed
        self.random_subset_top_k = random_subset_top_k
        self.short_sources = short_sources
        self.num_depth = int(num_depth)
        self.depth_line = depth_line
        self.entries: list[_Entry] = []
        self.skipped: list[tuple[str, int]] = []
        self.view_subset: frozenset[int] | None = None

    def _add_pairs(self, scene: str, pairs, lights=(None,)) -> None:
        if self.view_subset is not None:  # references and sources both from the subset
            pairs = [(ref, [(s, score) for s, score in sources if int(s) in self.view_subset])
                     for ref, sources in pairs if int(ref) in self.view_subset]
        for ref, sources in pairs:
            if not sources and self.num_views > 1:
                self.skipped.append((scene, ref))
                continue
            for light in lights:
                self.entries.append(_Entry(scene, int(ref), tuple(int(s) for s, _ in sources), light))

    def __len__(self) -> int:
        return len(self.entries)

    def items(self) -> list[tuple[str, int]]:
        """``(scene, ref_id)`` of every index, in index order."""
        return [(e.scene, e.ref_id) for e in self.entries]

    def view_ids(self, index: int) -> list[int]:
        """The view ids ``__getitem__(index)`` uses (reference first), without loading anything."""
        e = self.entries[index]
        return select_views(
            e.ref_id,
            e.sources,
            self.num_views,
            seed=self.random_subset_seed,
            index=index,
            top_k=self.random_subset_top_k,
            short_sources=self.short_sources,
            where=f"{e.scene}: ",
        )

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        index %= len(self)
        return self._load(self.entries[index], self.view_ids(index))

    def _load(self, entry: _Entry, view_ids: list[int]) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def _cam(self, path: pathlib.Path) -> io.Camera:
        return read_cam_file(path, num_depth=self.num_depth, depth_line=self.depth_line)


def parse_view_ids(spec: str) -> list[int]:
    """``"0-59"`` -> ``[0, ..., 59]``; ``"0-9,20,30-31"``: comma-separated ids and inclusive ranges.

    Raises:
      ValueError: naming the spec, for anything else (empty, reversed or negative ranges).
    """
    ids: list[int] = []
    for part in str(spec).split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a, b = (int(lo), int(hi)) if sep else (int(part), int(part))
        except ValueError:
            raise ValueError(f"view ids {spec!r}: {part!r} is not an id or a range like 0-59") from None
        if a < 0 or b < a:
            raise ValueError(f"view ids {spec!r}: {part!r} is not an increasing range of ids >= 0")
        ids.extend(range(a, b + 1))
    return ids


def read_cam_file(path: pathlib.Path, *, num_depth: int, depth_line: str) -> io.Camera:
    """``io.read_cam`` of ``path``; a missing or unreadable file is a :class:`ViewError`."""
    if not path.is_file():
        raise ViewError(path, "camera file missing")
    return guard(path, io.read_cam, path, num_depth=num_depth, convention=depth_line)


def read_test_view(scene_dir: pathlib.Path, vid: int, *, cams_dir: str, images_dir: str, num_depth: int,
                   depth_line: str) -> StoredView:
    """View ``vid`` of a scene in the test layout (its cam, then its image); raises
    :class:`ViewError` naming the file that is missing or unreadable."""
    cam = read_cam_file(scene_dir / cams_dir / f"{vid:08d}_cam.txt", num_depth=num_depth, depth_line=depth_line)
    return read_stored_view(view_image_path(scene_dir / images_dir, vid), cam)


def view_image_path(folder: pathlib.Path, vid: int) -> pathlib.Path:
    """The image of view ``vid`` in a test layout's image ``folder`` (:func:`find_image`); a
    :class:`ViewError` naming ``folder/{vid:08d}.jpg`` when there is none."""
    path = find_image(folder, f"{vid:08d}")
    if path is None:
        raise ViewError(folder / f"{vid:08d}.jpg", "image missing (no .jpg, .png or .jpeg)")
    return path


def gt_depth_path(scene_dir: pathlib.Path, vid: int) -> pathlib.Path:
    return scene_dir / "depth_gt" / f"{vid:08d}.pfm"


def object_mask_path(scene_dir: pathlib.Path, vid: int) -> pathlib.Path:
    return scene_dir / "masks" / f"{vid:08d}.png"


# --------------------------------------------------------------------------------------------
# layouts
# --------------------------------------------------------------------------------------------


class TestFolderDataset(_Base):
    """The common MVSNet test layout (DTU test, Tanks & Temples, ETH3D, ``shared/data``, ours)::

        scene/images/{id:08d}.jpg|png      K in scene/cams is for this image as stored
        scene/cams/{id:08d}_cam.txt
        scene/pair.txt
        scene/depth_gt/{id:08d}.pfm        optional GT depth (0 = invalid)
        scene/masks/{id:08d}.png           optional object mask (255 = object)

    Args:
        root_or_scene_dirs: a scene folder (holding ``pair.txt``), a folder of scene folders, or a
            list of scene folders.
        num_views: V, reference included.
        height, width: resize every view to this size (multiples of 8); default: keep the size
            and centre-crop to a multiple of 8.
        scenes: with a root folder, the scene names to use (list or list file); default: every
            sub-folder holding a ``pair.txt``, sorted.
        random_subset_seed, random_subset_top_k, short_sources: view selection (module doc).
        require_gt: raise if a reference has no ``depth_gt`` file.
        cams_dir, images_dir: sub-folder names (e.g. ``cams_1`` of PatchmatchNet's DTU test data).
        num_depth: planes assumed by two-number ``DEPTH_MIN DEPTH_INTERVAL`` cams.
        depth_line: how a two-number cam depth line is read (``io.read_cam``'s ``convention``):
            ``"auto"`` (``MIN MAX``; a second number not above the first is an error),
            ``"min_max"`` or ``"min_interval"`` (MVSNet's ``425 2.5``).
        half_pixel: K convention on resize (module docstring).
        view_ids: optional ids (an iterable of ints, or a string such as ``"0-59"`` or
            ``"0-9,20"``, see :func:`parse_view_ids`): only these views are references, and only
            these are sources (a held-out split of one scene that never sees the other part).
    """

    __test__ = False  # not a pytest test class despite the name

    def __init__(self, root_or_scene_dirs, *, num_views, height=None, width=None, scenes=None,
                 random_subset_seed=None, random_subset_top_k=10, require_gt=False,
                 short_sources="repeat", num_depth=192, half_pixel=False, multiple=8, cams_dir="cams",
                 images_dir="images", view_ids=None, depth_line="auto"):
        super().__init__(num_views=num_views, height=height, width=width, multiple=multiple,
                         half_pixel=half_pixel, random_subset_seed=random_subset_seed,
                         random_subset_top_k=random_subset_top_k, short_sources=short_sources,
                         num_depth=num_depth, depth_line=depth_line)
        if view_ids is not None:
            self.view_subset = frozenset(parse_view_ids(view_ids) if isinstance(view_ids, str) else
                                         (int(v) for v in view_ids))
        self.require_gt = bool(require_gt)
        self.cams_dir, self.images_dir = str(cams_dir), str(images_dir)
        self.scene_dirs: dict[str, pathlib.Path] = {}
        if isinstance(root_or_scene_dirs, (str, os.PathLike)):
            root = pathlib.Path(root_or_scene_dirs)
            if not root.is_dir():
                raise ValueError(f"{root}: not a folder")
            if (root / "pair.txt").is_file():
                if scenes is not None:
                    raise ValueError(f"{root} is a single scene (holds pair.txt); 'scenes' does not apply")
                dirs = [root]
            elif scenes is not None:
                dirs = []
                for name in _resolve_names(scenes, "scene"):
                    d = root / name
                    if not (d / "pair.txt").is_file():
                        raise ValueError(f"scene {name!r}: {d / 'pair.txt'} not found")
                    dirs.append(d)
            else:
                dirs = sorted(d for d in root.iterdir() if (d / "pair.txt").is_file())
                if not dirs:
                    raise ValueError(f"{root}: no scene folder (with a pair.txt) found")
        else:
            if scenes is not None:
                raise ValueError("'scenes' applies to a root folder, not to a list of scene folders")
            dirs = [pathlib.Path(d) for d in root_or_scene_dirs]
            if not dirs:
                raise ValueError("empty list of scene folders")
            for d in dirs:
                if not (d / "pair.txt").is_file():
                    raise ValueError(f"{d / 'pair.txt'} not found")
        for d in dirs:
            name = d.name
            if name in self.scene_dirs:
                raise ValueError(f"two scene folders are named {name!r}")
            self.scene_dirs[name] = d
            self._add_pairs(name, io.read_pair(d / "pair.txt"))
        if self.require_gt:
            for e in self.entries:
                p = gt_depth_path(self.scene_dirs[e.scene], e.ref_id)
                if not p.is_file():
                    raise ValueError(f"{p}: GT depth missing (require_gt=True)")

    def _load(self, entry: _Entry, view_ids: list[int]) -> dict:
        d = self.scene_dirs[entry.scene]
        views = [read_test_view(d, vid, cams_dir=self.cams_dir, images_dir=self.images_dir, num_depth=self.num_depth,
                                depth_line=self.depth_line) for vid in view_ids]
        shape = views[0].image.shape[:2]
        depth = read_reference_map(gt_depth_path(d, entry.ref_id), io.read_pfm, shape, "GT depth",
                                   " (one channel expected)")
        object_mask = read_reference_map(object_mask_path(d, entry.ref_id), read_mask_png, shape, "mask")
        return _assemble(scene=entry.scene, ref_id=entry.ref_id, view_ids=view_ids, views=views, depth=depth,
                         object_mask=object_mask, height=self.height, width=self.width,
                         multiple=self.multiple, half_pixel=self.half_pixel)


class SceneReader:
    """One scene folder in the test layout, read view by view for inference and evaluation.

    It reads views with :class:`TestFolderDataset`'s functions and rules (:func:`read_test_view`,
    :func:`fit_views`, :func:`read_reference_map`), and adds failure isolation: an unusable view
    raises :class:`ViewError` naming the file and is remembered for the run; an unusable source
    is replaced by the next one pair.txt lists; an unreadable GT map costs only the GT outputs.

    Args:
      scene_dir: the folder holding ``pair.txt``.
      num_views: V, reference included.
      height, width: resize every view to this size (multiples of 8), or None to keep the size
        and centre-crop to a multiple of 8.
      cams_dir, images_dir, num_depth, half_pixel, multiple, depth_line: as for
        :class:`TestFolderDataset`.
      views: only these reference views (pair.txt order is kept); default every listed view.
      digests: a ``{(path, mtime, size): SHA-256}`` memo to share with the other readers of one
        run (the pre-run check of ``made_by`` records and the run itself), so each input file is
        hashed once; a new one when None.

    Raises:
      ValueError: no such folder, an unreadable ``pair.txt`` (the whole scene is unusable), or an
        unknown ``depth_line``.
    """

    def __init__(self, scene_dir, *, num_views: int, height: int | None = None, width: int | None = None,
                 cams_dir: str = "cams", images_dir: str = "images", num_depth: int = 192,
                 half_pixel: bool = False, multiple: int = 8, views=None, depth_line: str = "auto",
                 digests: dict | None = None):
        self.depth_line = io.check_depth_line(depth_line)
        self.scene_dir = pathlib.Path(scene_dir)
        if not self.scene_dir.is_dir():
            raise ValueError(f"{self.scene_dir}: not a folder")
        if num_views < 1:
            raise ValueError(f"num_views must be >= 1, got {num_views}")
        check_target_size(height, width, multiple)
        self.name = self.scene_dir.name
        self.num_views, self.height, self.width = int(num_views), height, width
        self.cams_dir, self.images_dir = cams_dir, images_dir
        self.num_depth, self.half_pixel, self.multiple = int(num_depth), bool(half_pixel), int(multiple)
        if not (self.scene_dir / "pair.txt").is_file():
            raise ValueError(f"{self.scene_dir / 'pair.txt'}: not found (not a scene folder)")
        self.pairs = io.read_pair(self.scene_dir / "pair.txt")
        self.sources = {int(ref): [int(s) for s, _ in src] for ref, src in self.pairs}
        self._refs = None
        if views:
            unknown = sorted(set(int(v) for v in views) - set(self.sources))
            if unknown:
                raise ValueError(f"{self.scene_dir / 'pair.txt'}: no reference view {unknown} "
                                 f"(it lists {len(self.sources)} views)")
            wanted = set(int(v) for v in views)
            self._refs = [int(ref) for ref, _ in self.pairs if int(ref) in wanted]
        self._bad: dict[int, ViewError] = {}  # views found unusable in this run, with the reason
        # A source file feeds up to num_views views' records, and a rerun checks those records
        # before it records again: one hash per file and run.
        self._digests = {} if digests is None else digests

    @property
    def view_ids(self) -> list[int]:
        """Reference view ids in pair.txt order (only those of ``views`` when it was given)."""
        return list(self._refs) if self._refs is not None else [int(ref) for ref, _ in self.pairs]

    def file_digest(self, path: pathlib.Path) -> str:
        """SHA-256 (hex) of a file of the scene, hashed once per run while it is unchanged."""
        stat = path.stat()
        key = (str(path), stat.st_mtime_ns, stat.st_size)
        if key not in self._digests:
            self._digests[key] = hashlib.sha256(path.read_bytes()).hexdigest()
        return self._digests[key]

    def image_path(self, vid: int) -> pathlib.Path:
        return view_image_path(self.scene_dir / self.images_dir, vid)

    def gt_path(self, vid: int) -> pathlib.Path:
        return gt_depth_path(self.scene_dir, vid)

    def mask_path(self, vid: int) -> pathlib.Path:
        return object_mask_path(self.scene_dir, vid)

    def _view(self, vid: int) -> StoredView:
        if vid in self._bad:
            raise self._bad[vid]
        try:
            return read_test_view(self.scene_dir, vid, cams_dir=self.cams_dir, images_dir=self.images_dir,
                                  num_depth=self.num_depth, depth_line=self.depth_line)
        except ViewError as e:
            self._bad[vid] = e
            raise

    def _fitter(self, ref: StoredView):
        """The function that brings the reference's stored-size maps to the network's size."""
        return map_fitter(ref.image.shape[:2], ref.path, height=self.height, width=self.width,
                          multiple=self.multiple, half_pixel=self.half_pixel)

    def depth_gt(self, ref_id: int) -> np.ndarray | None:
        """The reference's GT depth at the network's size, ``[H, W]`` float32 with 0 = invalid,
        or None without a ``depth_gt`` file.

        Raises ``ViewError`` naming the file when it is unreadable, has more than one channel,
        or differs in size from the image (or when the reference itself is unusable).
        """
        ref = self._view(ref_id)
        return self._depth_gt(ref_id, ref, self._fitter(ref))

    def object_mask(self, ref_id: int) -> np.ndarray | None:
        """The reference's ``masks/`` object mask (``> 127`` is object) at the network's size,
        ``[H, W]`` bool, or None without one. Raises ``ViewError`` like :meth:`depth_gt`."""
        ref = self._view(ref_id)
        return self._object_mask(ref_id, ref, self._fitter(ref))

    def _depth_gt(self, ref_id: int, ref: StoredView, prepare) -> np.ndarray | None:
        depth = read_reference_map(self.gt_path(ref_id), io.read_pfm, ref.image.shape[:2], "GT depth",
                                   " (one channel expected)")
        return None if depth is None else clean_depth(prepare(depth))

    def _object_mask(self, ref_id: int, ref: StoredView, prepare) -> np.ndarray | None:
        mask = read_reference_map(self.mask_path(ref_id), read_mask_png, ref.image.shape[:2], "mask")
        return None if mask is None else np.asarray(prepare(mask), bool)

    def usable_sources(self, ref_id: int, notes: list[str] | None = None) -> list[tuple[int, StoredView]]:
        """The first ``num_views - 1`` usable pair.txt sources of ``ref_id`` as ``(id, view)``,
        read once here for the sample (unusable ones are skipped and noted; too few usable ones
        repeat cyclically, best first)."""
        need = self.num_views - 1
        if need == 0:
            return []
        listed = self.sources.get(ref_id, [])
        if not listed:
            raise ViewError(self.scene_dir / "pair.txt", f"view {ref_id} has no source views in pair.txt")
        usable = []
        for sid in listed:
            if len(usable) == need:
                break
            try:
                usable.append((sid, self._view(sid)))
            except ViewError as e:
                if notes is not None:
                    notes.append(f"view {ref_id}: source {sid} skipped ({e.file}: {e.message})")
        if not usable:
            raise ViewError(self.scene_dir / "pair.txt", f"view {ref_id}: none of its sources {listed} is usable")
        return [usable[i % len(usable)] for i in range(need)]

    def load(self, ref_id: int, notes: list[str] | None = None) -> dict:
        """The sample of ``ref_id``: :class:`TestFolderDataset`'s keys and arrays, except that
        ``object_mask`` is None without a mask file, plus ``image_uint8`` (the reference as fed,
        ``[H, W, 3]``), ``ref_K64`` / ``ref_E64`` / ``ref_depth_range64`` (its camera in full
        precision, for the cam file written with the maps) and ``gt_error``.

        ``gt_error`` is None, or the ``ViewError`` of an unreadable ``depth_gt`` map (then
        ``depth_gt`` is all 0 and ``mask`` all False). Raises ``ViewError`` for an unusable view.
        """
        ref = self._view(ref_id)
        sources = self.usable_sources(ref_id, notes)
        view_ids = [ref_id] + [sid for sid, _ in sources]
        views = [ref] + [view for _, view in sources]
        stacked, K, prepare = fit_views(views, view_ids, height=self.height, width=self.width,
                                        multiple=self.multiple, half_pixel=self.half_pixel)
        object_mask = self._object_mask(ref_id, ref, prepare)
        depth_gt, gt_error = None, None
        try:
            depth_gt = self._depth_gt(ref_id, ref, prepare)
        except ViewError as e:  # only the GT-dependent outputs are lost
            gt_error = e
        sample = _sample(scene=self.name, ref_id=ref_id, view_ids=view_ids, stacked=stacked, K=K, views=views,
                         depth_gt=depth_gt, object_mask=object_mask)
        sample.update(object_mask=object_mask, image_uint8=stacked[0], ref_K64=K[0].copy(),
                      ref_E64=np.asarray(ref.E, np.float64).copy(),
                      ref_depth_range64=tuple(float(x) for x in ref.depth_range), gt_error=gt_error)
        return sample


class DTUTrainDataset(_Base):
    """DTU training data as preprocessed for MVSNet / PatchmatchNet::

        Cameras/pair.txt                                  shared by all scans
        Cameras/train/{vid:08d}_cam.txt                   K for 160 x 128 (see below)
        Rectified/{scan}_train/rect_{vid+1:03d}_{light}_r5000.png   640 x 512, light 0..6
        Depths_raw/{scan}/depth_map_{vid:04d}.pfm         1600 x 1200 GT depth (PatchmatchNet)
        Depths_raw/{scan}/depth_visual_{vid:04d}.png      1600 x 1200 mask
        Depths/{scan}_train/depth_map_{vid:04d}.pfm       160 x 128 GT depth (MVSNet)
        Depths/{scan}_train/depth_visual_{vid:04d}.png    160 x 128 mask

    Conventions (MVSNet's ``dtu_yao.py``, PatchmatchNet's ``dtu_yao.py`` and its
    ``convert_dtu_dataset.py``):

    * The cams' K is for the 1/4-size 160 x 128 feature map: K for the 640 x 512 images is
      ``K[:2] * 4`` (``intrinsic_scale``). PatchmatchNet's ``Cameras_1/train`` has the same K
      (its loader multiplies by 0.5 for 1/8 and doubles per level) with a ``MIN MAX`` depth line;
      MVSNet's ``Cameras/train`` has ``425 2.5`` (MIN INTERVAL, so ``depth_line="min_interval"``;
      MVSNet uses 192 planes and scales the interval by 1.06 -- pass ``num_depth`` to choose the
      implied max, default 192 -> 902.5).
    * The 640 x 512 images are the 1600 x 1200 originals halved to 800 x 600 and centre-cropped by
      (44 rows, 80 columns). ``Depths_raw`` maps are at 1600 x 1200: nearest half
      (``[::2, ::2]``) then ``[44:556, 80:720]`` -- exactly what PatchmatchNet does.
    * ``Depths`` maps are at 160 x 128; they are brought to 640 x 512 with a nearest x4 upsample
      (:func:`resize_nearest`), which is coarse: prefer ``Depths_raw``.

    Args:
        root: the training folder (holding ``Cameras``, ``Rectified`` ...).
        scan_list: scan names (``scan1`` ...) or a list file.
        num_views: V, reference included.
        light_idx: 0..6, or ``"all"`` (7 samples per (scan, view), light-minor order).
        depth_source: ``"raw"``, ``"lowres"`` or ``"auto"`` (raw if the folder exists).
        cams_dir: ``"Cameras"`` (MVSNet) or ``"Cameras_1"`` (PatchmatchNet).
        depth_line: ``"min_interval"`` for MVSNet's ``Cameras`` (``425 2.5``; ``"auto"`` rejects
            that line as ambiguous), ``"auto"`` or ``"min_max"`` for ``Cameras_1``.
        height, width, random_subset_seed, random_subset_top_k, short_sources, num_depth,
        half_pixel: as for :class:`TestFolderDataset`.
    """

    _RAW_SIZE = (1200, 1600)
    _CROP = (44, 80)  # rows, columns cut at the top/left after halving to 800 x 600
    _IMAGE_SIZE = (512, 640)

    def __init__(self, root, *, scan_list, num_views, light_idx=3, depth_source="auto", cams_dir="Cameras",
                 intrinsic_scale=4.0, height=None, width=None, random_subset_seed=None, random_subset_top_k=10,
                 short_sources="repeat", num_depth=192, half_pixel=False, multiple=8, depth_line="auto"):
        super().__init__(num_views=num_views, height=height, width=width, multiple=multiple,
                         half_pixel=half_pixel, random_subset_seed=random_subset_seed,
                         random_subset_top_k=random_subset_top_k, short_sources=short_sources,
                         num_depth=num_depth, depth_line=depth_line)
        self.root = pathlib.Path(root)
        if light_idx == "all":
            lights = tuple(range(7))
        elif isinstance(light_idx, (int, np.integer)) and 0 <= light_idx <= 6:
            lights = (int(light_idx),)
        else:
            raise ValueError(f"light_idx must be 0..6 or 'all', got {light_idx!r}")
        if depth_source not in ("auto", "raw", "lowres"):
            raise ValueError(f"depth_source must be 'auto', 'raw' or 'lowres', got {depth_source!r}")
        self.cams = self.root / cams_dir
        self.intrinsic_scale = float(intrinsic_scale)
        pairs = io.read_pair(self.cams / "pair.txt")
        self.scans = _resolve_names(scan_list, "scan")
        self.depth_source = {}
        for scan in self.scans:
            if not (self.root / "Rectified" / f"{scan}_train").is_dir():
                raise ValueError(f"scan {scan!r}: {self.root / 'Rectified' / (scan + '_train')} not found")
            raw = self.root / "Depths_raw" / scan
            low = self.root / "Depths" / f"{scan}_train"
            if depth_source == "raw" or (depth_source == "auto" and raw.is_dir()):
                src = "raw" if raw.is_dir() else None
            else:
                src = "lowres" if low.is_dir() else None
            if src is None:
                raise ValueError(f"scan {scan!r}: no GT depth folder ({raw} or {low})")
            self.depth_source[scan] = src
            self._add_pairs(scan, pairs, lights)

    def _depth(self, scan: str, vid: int) -> tuple[np.ndarray, np.ndarray | None]:
        H, W = self._IMAGE_SIZE
        if self.depth_source[scan] == "raw":
            folder = self.root / "Depths_raw" / scan
            depth = io.read_pfm(folder / f"depth_map_{vid:04d}.pfm")
            mask_path = folder / f"depth_visual_{vid:04d}.png"
            # PatchmatchNet's threshold: depth_visual is not strictly 0/255.
            mask = read_mask_png(mask_path, 10) if mask_path.is_file() else None
            for name, a in (("depth", depth), ("mask", mask)):
                if a is not None and a.shape[:2] != self._RAW_SIZE:
                    raise ValueError(f"{folder}: {name} of view {vid} is {a.shape[:2]}, expected {self._RAW_SIZE}")
            top, left = self._CROP

            def prep(a):
                return None if a is None else a[::2, ::2][top : top + H, left : left + W]

            return prep(depth), prep(mask)
        folder = self.root / "Depths" / f"{scan}_train"
        depth = io.read_pfm(folder / f"depth_map_{vid:04d}.pfm")
        mask_path = folder / f"depth_visual_{vid:04d}.png"
        mask = read_mask_png(mask_path, 10) if mask_path.is_file() else None
        return (resize_nearest(depth, H, W, half_pixel=self.half_pixel),
                None if mask is None else resize_nearest(mask, H, W, half_pixel=self.half_pixel))

    def _load(self, entry: _Entry, view_ids: list[int]) -> dict:
        views = []
        for vid in view_ids:
            cam = self._cam(self.cams / "train" / f"{vid:08d}_cam.txt")
            image = self.root / "Rectified" / f"{entry.scene}_train" / f"rect_{vid + 1:03d}_{entry.light}_r5000.png"
            if not image.is_file():
                raise ViewError(image, "image missing")
            K = scale_intrinsics(cam.intrinsic, self.intrinsic_scale, self.intrinsic_scale)
            views.append(read_stored_view(image, cam, K))
        depth, mask = self._depth(entry.scene, entry.ref_id)
        return _assemble(scene=entry.scene, ref_id=entry.ref_id, view_ids=view_ids, views=views, depth=depth,
                         object_mask=mask, height=self.height, width=self.width, multiple=self.multiple,
                         half_pixel=self.half_pixel)


class BlendedMVSDataset(_Base):
    """BlendedMVS (low-res 768 x 576 release)::

        scene/blended_images/{id:08d}.jpg          and {id:08d}_masked.jpg
        scene/cams/{id:08d}_cam.txt                K for the image as stored; 4-number depth line
        scene/cams/pair.txt
        scene/rendered_depth_maps/{id:08d}.pfm

    Args:
        root: folder of scene folders.
        scene_list: scene names or a list file.
        num_views: V.
        use_masked: read ``{id}_masked.jpg`` (background blacked out) instead of ``{id}.jpg``.
        height, width, random_subset_seed, random_subset_top_k, short_sources, num_depth,
        half_pixel, depth_line: as for :class:`TestFolderDataset` (the release's 4-number depth
            lines read the same under ``"auto"`` and ``"min_interval"``).
    """

    def __init__(self, root, *, scene_list, num_views, use_masked=False, height=None, width=None,
                 random_subset_seed=None, random_subset_top_k=10, short_sources="repeat", num_depth=192,
                 half_pixel=False, multiple=8, depth_line="auto"):
        super().__init__(num_views=num_views, height=height, width=width, multiple=multiple,
                         half_pixel=half_pixel, random_subset_seed=random_subset_seed,
                         random_subset_top_k=random_subset_top_k, short_sources=short_sources,
                         num_depth=num_depth, depth_line=depth_line)
        self.root = pathlib.Path(root)
        self.use_masked = bool(use_masked)
        self.scenes = _resolve_names(scene_list, "scene")
        for scene in self.scenes:
            pair = self.root / scene / "cams" / "pair.txt"
            if not pair.is_file():
                raise ValueError(f"scene {scene!r}: {pair} not found")
            self._add_pairs(scene, io.read_pair(pair))

    def _load(self, entry: _Entry, view_ids: list[int]) -> dict:
        d = self.root / entry.scene
        suffix = "_masked" if self.use_masked else ""
        views = []
        for vid in view_ids:
            cam = self._cam(d / "cams" / f"{vid:08d}_cam.txt")
            image = d / "blended_images" / f"{vid:08d}{suffix}.jpg"
            if not image.is_file():
                raise ViewError(image, "image missing")
            views.append(read_stored_view(image, cam))
        depth_path = d / "rendered_depth_maps" / f"{entry.ref_id:08d}.pfm"
        if not depth_path.is_file():
            raise ValueError(f"{depth_path}: GT depth missing")
        depth = io.read_pfm(depth_path)
        if depth.ndim != 2:
            raise ValueError(f"{depth_path}: GT depth must have one channel")
        return _assemble(scene=entry.scene, ref_id=entry.ref_id, view_ids=view_ids, views=views, depth=depth,
                         object_mask=None, height=self.height, width=self.width, multiple=self.multiple,
                         half_pixel=self.half_pixel)
