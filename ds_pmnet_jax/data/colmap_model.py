"""COLMAP sparse models: the containers and the text and binary readers and writers.

The file format only, numpy only (no JAX); :mod:`ds_pmnet_jax.data.colmap` converts a model to
our cameras and the MVSNet test layout.

What COLMAP stores, and what the readers accept
-----------------------------------------------
* **Pose.** ``images.txt``/``images.bin`` store the world->camera rotation as a Hamilton unit
  quaternion ``(qw, qx, qy, qz)`` and the translation ``t``: ``x_cam = R(q) X + t`` with x right,
  y down, z forward (COLMAP "Output Format" page). :class:`ColmapImage` keeps both as stored; a
  quaternion whose norm is not 1 (to 1e-3) is refused as a garbled record.
* **Pixel centres.** COLMAP puts the upper-left image *corner* at ``(0, 0)``, so the centre of
  the upper-left pixel is at ``(0.5, 0.5)`` (COLMAP "Database Format" page, keypoints; the
  comment in ``src/colmap/sensor/models.h``). Camera parameters and keypoints are kept in that
  convention here.
* **Camera models.** ``CAMERA_MODEL_NAMES`` holds COLMAP's model ids. The readers accept only the
  undistorted ``PINHOLE`` (``fx fy cx cy``) and ``SIMPLE_PINHOLE`` (``f cx cy``) models; any other
  model raises ``ValueError`` telling the user to run ``colmap image_undistorter ...
  --output_type COLMAP`` first. The writers write any model COLMAP knows.

Binary layout (little-endian; checked against COLMAP's ``reconstruction_io_binary.cc``)
---------------------------------------------------------------------------------------
* ``cameras.bin``: ``uint64 n``; per camera ``uint32 camera_id``, ``int32 model_id``,
  ``uint64 width``, ``uint64 height``, ``float64 params[num_params(model)]``.
* ``images.bin``: ``uint64 n``; per image ``uint32 image_id``, ``float64 qvec[4]`` (w, x, y, z),
  ``float64 tvec[3]``, ``uint32 camera_id``, the name as bytes ending in NUL, ``uint64 m``, then
  ``m`` times ``(float64 x, float64 y, uint64 point3D_id)``; ``2**64 - 1`` (read here as -1)
  means "no 3D point".
* ``points3D.bin``: ``uint64 n``; per point ``uint64 point3D_id``, ``float64 xyz[3]``,
  ``uint8 rgb[3]``, ``float64 error``, ``uint64 track_length``, then ``track_length`` times
  ``(uint32 image_id, uint32 point2D_idx)``.

(The ids are unsigned in COLMAP's C++ code; reading them as int32 gives the same values below
2**31.) A directory holding both forms is read as binary, as COLMAP itself does. The ``rigs`` and
``frames`` files of COLMAP >= 3.12 are not needed: ``images`` still holds each image's composed
world->camera pose.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import struct
from collections.abc import Mapping, Sequence

import numpy as np

from ds_pmnet_jax.data.text import fail as _fail
from ds_pmnet_jax.data.text import read_lines

__all__ = [
    "ColmapCamera",
    "ColmapImage",
    "Points3D",
    "ColmapModel",
    "CAMERA_MODEL_NAMES",
    "qvec_to_rotmat",
    "rotmat_to_qvec",
    "read_cameras_text",
    "read_images_text",
    "read_points3d_text",
    "read_cameras_binary",
    "read_images_binary",
    "read_points3d_binary",
    "read_model",
    "write_cameras_text",
    "write_images_text",
    "write_points3d_text",
    "write_cameras_binary",
    "write_images_binary",
    "write_points3d_binary",
    "write_model",
]

# COLMAP's camera-model ids (``CameraModelId`` in src/colmap/sensor/models.h).
CAMERA_MODEL_NAMES: dict[int, str] = {
    0: "SIMPLE_PINHOLE",
    1: "PINHOLE",
    2: "SIMPLE_RADIAL",
    3: "RADIAL",
    4: "OPENCV",
    5: "OPENCV_FISHEYE",
    6: "FULL_OPENCV",
    7: "FOV",
    8: "SIMPLE_RADIAL_FISHEYE",
    9: "RADIAL_FISHEYE",
    10: "THIN_PRISM_FISHEYE",
    11: "RAD_TAN_THIN_PRISM_FISHEYE",
    12: "SIMPLE_DIVISION",
    13: "DIVISION",
    14: "SIMPLE_FISHEYE",
    15: "FISHEYE",
    16: "EUCM",
    17: "EQUIRECTANGULAR",
}
_MODEL_IDS = {name: mid for mid, name in CAMERA_MODEL_NAMES.items()}
# The models we import, with their parameter counts.
_SUPPORTED_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4}

_INVALID_POINT3D_ID = -1  # 2**64 - 1 as uint64
_UINT32_MAX = 2**32 - 1
_INT64_MAX = 2**63 - 1
_FLOAT_RE = re.compile(r"^[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?$")
_INT_RE = re.compile(r"^[+-]?\d+$")


# ---------------------------------------------------------------------------------------------
# Model containers
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ColmapCamera:
    """One COLMAP camera (intrinsics shared by images).

    Attributes:
        camera_id: COLMAP id.
        model: model name, e.g. ``"PINHOLE"``.
        width, height: image size in pixels.
        params: ``[num_params]`` float64 in COLMAP's order and pixel convention (centre of the
            upper-left pixel at ``(0.5, 0.5)``).
    """

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclasses.dataclass(frozen=True)
class ColmapImage:
    """One registered COLMAP image.

    Attributes:
        image_id: COLMAP id.
        qvec: ``[4]`` world->camera rotation, Hamilton quaternion ``(w, x, y, z)``.
        tvec: ``[3]`` world->camera translation (``x_cam = R(q) X + t``).
        camera_id: the :class:`ColmapCamera` it uses.
        name: file name relative to the image folder.
        xys: ``[M, 2]`` float64 keypoints, COLMAP pixel convention.
        point3d_ids: ``[M]`` int64, ``-1`` where a keypoint has no 3D point.
    """

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray
    point3d_ids: np.ndarray


@dataclasses.dataclass(frozen=True)
class Points3D:
    """All sparse points, with their tracks in compressed-row form.

    Attributes:
        ids: ``[P]`` int64 COLMAP point ids.
        xyz: ``[P, 3]`` float64 world coordinates.
        rgb: ``[P, 3]`` uint8 colours.
        error: ``[P]`` float64 reprojection error (pixels).
        track_start: ``[P + 1]`` int64; point ``p``'s track is entries
            ``track_start[p]:track_start[p + 1]`` of the two arrays below.
        track_image_ids: ``[T]`` int64 COLMAP image ids.
        track_point2d_idx: ``[T]`` int64 keypoint indices in those images.
    """

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    track_start: np.ndarray
    track_image_ids: np.ndarray
    track_point2d_idx: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def track(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """``(image_ids [L], point2d_idx [L])`` of the ``p``-th point (an index, not an id)."""
        a, b = int(self.track_start[p]), int(self.track_start[p + 1])
        return self.track_image_ids[a:b], self.track_point2d_idx[a:b]

    @classmethod
    def from_tracks(cls, ids, xyz, rgb, error, tracks: Sequence[Sequence[tuple[int, int]]]) -> Points3D:
        """Build from per-point lists of ``(image_id, point2d_idx)``."""
        lengths = np.array([len(t) for t in tracks], np.int64)
        start = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        flat = np.array([e for t in tracks for e in t], np.int64).reshape(-1, 2)
        return cls(
            ids=np.asarray(ids, np.int64).reshape(-1),
            xyz=np.asarray(xyz, np.float64).reshape(-1, 3),
            rgb=np.asarray(rgb, np.uint8).reshape(-1, 3),
            error=np.asarray(error, np.float64).reshape(-1),
            track_start=start,
            track_image_ids=flat[:, 0].copy(),
            track_point2d_idx=flat[:, 1].copy(),
        )


@dataclasses.dataclass(frozen=True)
class ColmapModel:
    """A sparse model: cameras and images keyed by COLMAP id, and the points."""

    cameras: Mapping[int, ColmapCamera]
    images: Mapping[int, ColmapImage]
    points: Points3D


# ---------------------------------------------------------------------------------------------
# Quaternions
# ---------------------------------------------------------------------------------------------


def qvec_to_rotmat(qvec) -> np.ndarray:
    """``[3, 3]`` rotation of the Hamilton quaternion ``(w, x, y, z)`` (normalised first)."""
    q = np.asarray(qvec, np.float64)
    norm = np.linalg.norm(q)
    if not norm > 0:
        raise ValueError(f"quaternion {q.tolist()} has zero norm")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R) -> np.ndarray:
    """Unit Hamilton quaternion ``[4]`` ``(w, x, y, z)`` with ``w >= 0`` of a rotation ``[3, 3]``.

    Uses the branch on the largest of ``w, x, y, z`` (Shepperd) so that no branch divides by a
    small number.
    """
    m = np.asarray(R, np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    cands = np.array([trace, m[0, 0], m[1, 1], m[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


# ---------------------------------------------------------------------------------------------
# Shared checks
# ---------------------------------------------------------------------------------------------


def _undistort_hint(path) -> str:
    sparse = os.path.dirname(os.fspath(path)) or "."
    return (
        "only undistorted PINHOLE and SIMPLE_PINHOLE cameras can be imported. Undistort the images "
        "and the model first with COLMAP's image_undistorter:\n"
        f"    colmap image_undistorter --image_path IMAGES_DIR --input_path {sparse} "
        "--output_path UNDISTORTED_DIR --output_type COLMAP\n"
        "then import UNDISTORTED_DIR/sparse with the images in UNDISTORTED_DIR/images"
    )


def _check_camera(path, line, camera_id: int, model: str, width: int, height: int, params) -> None:
    if model not in _MODEL_IDS:
        raise _fail(path, line, f"camera {camera_id}: unknown camera model {model!r}")
    if model not in _SUPPORTED_PARAMS:
        raise _fail(path, line, f"camera {camera_id} uses the distorted camera model {model}; " + _undistort_hint(path))
    if len(params) != _SUPPORTED_PARAMS[model]:
        raise _fail(
            path, line, f"camera {camera_id}: {model} needs {_SUPPORTED_PARAMS[model]} parameters, got {len(params)}"
        )
    if not (width > 0 and height > 0):
        raise _fail(path, line, f"camera {camera_id}: width and height must be positive, got {width} x {height}")
    if not all(math.isfinite(p) for p in params):
        raise _fail(path, line, f"camera {camera_id}: parameters must be finite, got {list(params)}")
    focal = params[:2] if model == "PINHOLE" else params[:1]
    if not all(f > 0 for f in focal):
        raise _fail(path, line, f"camera {camera_id}: focal lengths must be positive, got {list(focal)}")


def _check_qvec(path, line, image_id: int, qvec) -> None:
    norm = math.sqrt(sum(float(v) * float(v) for v in qvec))
    # COLMAP writes unit quaternions; a norm far from 1 means a garbled line.
    if not (math.isfinite(norm) and abs(norm - 1.0) <= 1e-3):
        raise _fail(path, line, f"image {image_id}: quaternion norm is {norm:.6g}, expected 1")


# ---------------------------------------------------------------------------------------------
# Text format
# ---------------------------------------------------------------------------------------------


def _text_lines(path) -> list[str]:
    """The file's lines (1-based line ``i`` is element ``i - 1``), whitespace-stripped; a leading
    UTF-8 byte-order mark is dropped (:func:`ds_pmnet_jax.data.text.read_lines`)."""
    return [ln.strip() for ln in read_lines(path, binary_hint="a binary model must be named *.bin")]


def _is_skip(line: str) -> bool:
    return not line or line.startswith("#")


def _float(path, line: int, tok: str, what: str) -> float:
    if not _FLOAT_RE.match(tok):
        raise _fail(path, line, f"{what}: {tok!r} is not a decimal number")
    value = float(tok)
    if not math.isfinite(value):
        raise _fail(path, line, f"{what}: {tok!r} is not finite")
    return value


def _int(path, line: int, tok: str, what: str, lo: int | None = None, hi: int | None = None) -> int:
    if not _INT_RE.match(tok):
        raise _fail(path, line, f"{what}: {tok!r} is not an integer")
    value = int(tok)
    if lo is not None and value < lo:
        raise _fail(path, line, f"{what}: {value} must be >= {lo}")
    if hi is not None and value > hi:
        raise _fail(path, line, f"{what}: {value} must be <= {hi}")
    return value


def read_cameras_text(path) -> dict[int, ColmapCamera]:
    """Read ``cameras.txt``: one line ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` per camera.

    Raises:
        ValueError: naming the file and line, for malformed lines, duplicate ids and any camera
            model other than PINHOLE / SIMPLE_PINHOLE (with the ``image_undistorter`` command).
    """
    cameras: dict[int, ColmapCamera] = {}
    for number, line in enumerate(_text_lines(path), start=1):
        if _is_skip(line):
            continue
        tok = line.split()
        if len(tok) < 4:
            raise _fail(path, number, f"expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {line!r}")
        cid = _int(path, number, tok[0], "CAMERA_ID", 0, _UINT32_MAX)
        model = tok[1]
        width = _int(path, number, tok[2], "WIDTH", 1)
        height = _int(path, number, tok[3], "HEIGHT", 1)
        if model in _SUPPORTED_PARAMS:  # parse numbers only for models we accept
            params = [_float(path, number, t, f"camera {cid} parameter") for t in tok[4:]]
        else:
            params = []
        _check_camera(path, number, cid, model, width, height, params)
        if cid in cameras:
            raise _fail(path, number, f"camera id {cid} appears twice")
        cameras[cid] = ColmapCamera(cid, model, width, height, np.array(params, np.float64))
    return cameras


def read_images_text(path, camera_ids=None) -> dict[int, ColmapImage]:
    """Read ``images.txt``: two lines per image.

    Line 1: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` (10 fields; names with spaces are
    not representable, as in COLMAP). Line 2, the next line whatever it holds:
    ``X Y POINT3D_ID`` triples, possibly none (an empty line, or a comment, means no keypoints;
    end of file after line 1 too). Blank and ``#`` lines between images are skipped.

    Args:
        path: the file.
        camera_ids: optional set of valid camera ids (from ``cameras.txt``) to check against.

    Raises:
        ValueError: naming the file and line.
    """
    lines = _text_lines(path)
    images: dict[int, ColmapImage] = {}
    names: dict[str, int] = {}
    i = 0
    while i < len(lines):
        number, line = i + 1, lines[i]
        i += 1
        if _is_skip(line):
            continue
        tok = line.split()
        if len(tok) != 10:
            raise _fail(
                path,
                number,
                f"expected 10 fields 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {len(tok)}",
            )
        iid = _int(path, number, tok[0], "IMAGE_ID", 0, _UINT32_MAX)
        qvec = [_float(path, number, t, f"image {iid} quaternion") for t in tok[1:5]]
        tvec = [_float(path, number, t, f"image {iid} translation") for t in tok[5:8]]
        cid = _int(path, number, tok[8], "CAMERA_ID", 0, _UINT32_MAX)
        name = tok[9]
        _check_qvec(path, number, iid, qvec)
        if camera_ids is not None and cid not in camera_ids:
            raise _fail(path, number, f"image {iid} uses camera {cid}, which cameras.txt does not define")
        if iid in images:
            raise _fail(path, number, f"image id {iid} appears twice")
        if name in names:
            raise _fail(path, number, f"image name {name!r} appears twice (also image {names[name]})")
        # The keypoint line.
        pts_number = i + 1
        pts_line = lines[i] if i < len(lines) else ""
        i += 1
        pts_tok = [] if pts_line.startswith("#") else pts_line.split()
        if len(pts_tok) % 3:
            raise _fail(
                path, pts_number, f"image {iid}: keypoints need X Y POINT3D_ID triples, got {len(pts_tok)} values"
            )
        xys = np.array(
            [_float(path, pts_number, t, f"image {iid} keypoint") for j, t in enumerate(pts_tok) if j % 3 != 2],
            np.float64,
        ).reshape(-1, 2)
        p3d = np.array(
            [_int(path, pts_number, t, f"image {iid} POINT3D_ID", -1, _INT64_MAX) for t in pts_tok[2::3]],
            np.int64,
        )
        images[iid] = ColmapImage(iid, np.array(qvec), np.array(tvec), cid, name, xys, p3d)
        names[name] = iid
    return images


def read_points3d_text(path, image_ids=None) -> Points3D:
    """Read ``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...`` per line.

    Args:
        path: the file.
        image_ids: optional set of valid image ids (from ``images.txt``) to check tracks against.

    Raises:
        ValueError: naming the file and line.
    """
    ids, xyz, rgb, err, tracks = [], [], [], [], []
    seen: set[int] = set()
    for number, line in enumerate(_text_lines(path), start=1):
        if _is_skip(line):
            continue
        tok = line.split()
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise _fail(
                path,
                number,
                "expected 'POINT3D_ID X Y Z R G B ERROR' and (IMAGE_ID, POINT2D_IDX) pairs, "
                f"got {len(tok)} fields",
            )
        pid = _int(path, number, tok[0], "POINT3D_ID", 0, _INT64_MAX)
        if pid in seen:
            raise _fail(path, number, f"point id {pid} appears twice")
        seen.add(pid)
        ids.append(pid)
        xyz.append([_float(path, number, t, f"point {pid} XYZ") for t in tok[1:4]])
        rgb.append([_int(path, number, t, f"point {pid} colour", 0, 255) for t in tok[4:7]])
        err.append(_float(path, number, tok[7], f"point {pid} ERROR"))
        track = []
        for a, b in zip(tok[8::2], tok[9::2]):
            iid = _int(path, number, a, f"point {pid} track IMAGE_ID", 0, _UINT32_MAX)
            idx = _int(path, number, b, f"point {pid} track POINT2D_IDX", 0, _UINT32_MAX)
            if image_ids is not None and iid not in image_ids:
                raise _fail(path, number, f"point {pid} is seen by image {iid}, which images.txt does not define")
            track.append((iid, idx))
        tracks.append(track)
    return Points3D.from_tracks(ids, xyz, rgb, err, tracks)


def _fmt(x) -> str:
    """Shortest text that parses back to the same float64."""
    return repr(float(x))


def write_cameras_text(path, cameras: Mapping[int, ColmapCamera]) -> None:
    """Write ``cameras.txt`` (any model; params as the shortest exact float text)."""
    rows = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cameras)}",
    ]
    for cid in sorted(cameras):
        c = cameras[cid]
        fields = [str(int(c.camera_id)), c.model, str(int(c.width)), str(int(c.height))]
        rows.append(" ".join(fields + [_fmt(p) for p in c.params]))
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(rows) + "\n")


def write_images_text(path, images: Mapping[int, ColmapImage]) -> None:
    """Write ``images.txt`` (two lines per image; names must not contain whitespace)."""
    mean_obs = float(np.mean([len(im.point3d_ids) for im in images.values()])) if images else 0.0
    rows = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(images)}, mean observations per image: {mean_obs:g}",
    ]
    for iid in sorted(images):
        im = images[iid]
        if not im.name or any(ch.isspace() for ch in im.name):
            raise ValueError(f"{os.fspath(path)}: image {iid} name {im.name!r} is empty or has whitespace")
        head = [str(int(im.image_id))] + [_fmt(v) for v in im.qvec] + [_fmt(v) for v in im.tvec]
        rows.append(" ".join(head + [str(int(im.camera_id)), im.name]))
        xys = np.asarray(im.xys, np.float64).reshape(-1, 2)
        rows.append(" ".join(f"{_fmt(x)} {_fmt(y)} {int(p)}" for (x, y), p in zip(xys, im.point3d_ids)))
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(rows) + "\n")


def write_points3d_text(path, points: Points3D) -> None:
    """Write ``points3D.txt``."""
    n = len(points)
    mean_track = float(np.mean(np.diff(points.track_start))) if n else 0.0
    rows = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {n}, mean track length: {mean_track:g}",
    ]
    for p in range(n):
        image_ids, idx = points.track(p)
        fields = [str(int(points.ids[p]))] + [_fmt(v) for v in points.xyz[p]]
        fields += [str(int(v)) for v in points.rgb[p]] + [_fmt(points.error[p])]
        fields += [f"{int(a)} {int(b)}" for a, b in zip(image_ids, idx)]
        rows.append(" ".join(fields))
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(rows) + "\n")


# ---------------------------------------------------------------------------------------------
# Binary format
# ---------------------------------------------------------------------------------------------


class _Cursor:
    """Reads little-endian records from a whole file, naming the file when it runs out."""

    def __init__(self, path):
        self.path = os.fspath(path)
        with open(path, "rb") as f:
            self.buf = f.read()
        self.pos = 0

    def _need(self, size: int, what: str) -> None:
        if self.pos + size > len(self.buf):
            raise _fail(
                self.path,
                None,
                f"truncated file: {what} needs {size} bytes at byte {self.pos}, "
                f"but the file has {len(self.buf)} bytes",
            )

    def unpack(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        self._need(size, what)
        values = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += size
        return values

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        dtype = np.dtype(dtype)
        self._need(dtype.itemsize * count, what)
        out = np.frombuffer(self.buf, dtype=dtype, count=count, offset=self.pos)
        self.pos += dtype.itemsize * count
        return out

    def cstring(self, what: str) -> str:
        end = self.buf.find(b"\x00", self.pos)
        if end < 0:
            raise _fail(self.path, None, f"truncated file: {what} has no terminating NUL byte (from byte {self.pos})")
        raw = self.buf[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise _fail(self.path, None, f"{what} is not UTF-8: {raw[:40]!r}") from None

    def finish(self) -> None:
        if self.pos != len(self.buf):
            extra = len(self.buf) - self.pos
            raise _fail(self.path, None, f"{extra} unexpected bytes after the last record (from byte {self.pos})")


def read_cameras_binary(path) -> dict[int, ColmapCamera]:
    """Read ``cameras.bin`` (layout in the module docstring).

    Raises:
        ValueError: naming the file, for truncation, trailing bytes, duplicate ids, unknown model
            ids and any model other than PINHOLE / SIMPLE_PINHOLE.
    """
    cur = _Cursor(path)
    (count,) = cur.unpack("<Q", "the camera count")
    cameras: dict[int, ColmapCamera] = {}
    for k in range(count):
        cid, model_id, width, height = cur.unpack("<IiQQ", f"camera record #{k}")
        if model_id not in CAMERA_MODEL_NAMES:
            raise _fail(path, None, f"camera {cid}: unknown camera model id {model_id}")
        model = CAMERA_MODEL_NAMES[model_id]
        if model not in _SUPPORTED_PARAMS:
            # The parameter count of a model we do not import is irrelevant: stop here.
            _check_camera(path, None, cid, model, width, height, [])
        params = cur.array("<f8", _SUPPORTED_PARAMS[model], f"camera {cid} parameters").astype(np.float64)
        _check_camera(path, None, cid, model, width, height, params.tolist())
        if cid in cameras:
            raise _fail(path, None, f"camera id {cid} appears twice")
        cameras[cid] = ColmapCamera(cid, model, int(width), int(height), params)
    cur.finish()
    return cameras


_POINT2D_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK_DTYPE = np.dtype([("image_id", "<u4"), ("idx", "<u4")])


def read_images_binary(path, camera_ids=None) -> dict[int, ColmapImage]:
    """Read ``images.bin`` (layout in the module docstring).

    Args:
        path: the file.
        camera_ids: optional set of valid camera ids to check against.

    Raises:
        ValueError: naming the file (truncation, trailing bytes, bad records).
    """
    cur = _Cursor(path)
    (count,) = cur.unpack("<Q", "the image count")
    images: dict[int, ColmapImage] = {}
    names: dict[str, int] = {}
    for k in range(count):
        rec = cur.unpack("<I7dI", f"image record #{k}")
        iid, qvec, tvec, cid = rec[0], rec[1:5], rec[5:8], rec[8]
        name = cur.cstring(f"image {iid} name")
        (m,) = cur.unpack("<Q", f"image {iid} keypoint count")
        pts = cur.array(_POINT2D_DTYPE, m, f"image {iid} keypoints")
        if not all(math.isfinite(v) for v in qvec + tvec):
            raise _fail(path, None, f"image {iid}: pose is not finite")
        _check_qvec(path, None, iid, qvec)
        if camera_ids is not None and cid not in camera_ids:
            raise _fail(path, None, f"image {iid} uses camera {cid}, which cameras.bin does not define")
        if iid in images:
            raise _fail(path, None, f"image id {iid} appears twice")
        if not name or name in names:
            raise _fail(path, None, f"image {iid}: name {name!r} is empty or appears twice")
        xys = np.stack([pts["x"], pts["y"]], axis=-1).astype(np.float64)
        images[iid] = ColmapImage(iid, np.array(qvec), np.array(tvec), cid, name, xys, pts["id"].astype(np.int64))
        names[name] = iid
    cur.finish()
    return images


def read_points3d_binary(path, image_ids=None) -> Points3D:
    """Read ``points3D.bin`` (layout in the module docstring).

    Args:
        path: the file.
        image_ids: optional set of valid image ids to check the tracks against.

    Raises:
        ValueError: naming the file (truncation, trailing bytes, bad records).
    """
    cur = _Cursor(path)
    (count,) = cur.unpack("<Q", "the point count")
    head = struct.Struct("<Q3d3BdQ")  # 51 bytes per point before its track
    # Reject absurd counts before allocating.
    if count * head.size > len(cur.buf) - cur.pos:
        raise _fail(
            path, None, f"truncated file: {count} points need at least {count * head.size} bytes, has {len(cur.buf)}"
        )
    # One sequential pass over the variable-length records; the tracks are gathered afterwards.
    buf, pos, size = cur.buf, cur.pos, len(cur.buf)
    view = memoryview(buf)
    records, track_bytes = [], []
    for k in range(count):
        if pos + head.size > size:
            raise _fail(path, None, f"truncated file: point record #{k} needs {head.size} bytes at byte {pos}")
        rec = head.unpack_from(buf, pos)
        pos += head.size
        end = pos + 8 * rec[8]
        if end > size:
            raise _fail(path, None, f"truncated file: the track of point {rec[0]} (record #{k}) ends past byte {size}")
        records.append(rec)
        track_bytes.append(view[pos:end])
        pos = end
    cur.pos = pos
    cur.finish()
    if any(r[0] > _INT64_MAX for r in records):
        raise _fail(path, None, "a point id does not fit in int64")
    ids = np.array([r[0] for r in records], np.int64)
    xyz = np.array([r[1:4] for r in records], np.float64).reshape(-1, 3)
    rgb = np.array([r[4:7] for r in records], np.uint8).reshape(-1, 3)
    err = np.array([r[7] for r in records], np.float64)
    lengths = np.array([r[8] for r in records], np.int64)
    start = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    # Track entries are (uint32 image_id, uint32 point2D_idx).
    flat = np.frombuffer(b"".join(track_bytes), "<u4").reshape(-1, 2).astype(np.int64)
    if len(np.unique(ids)) != count:
        raise _fail(path, None, "a point id appears twice")
    if not np.all(np.isfinite(xyz)):
        raise _fail(path, None, "a point has non-finite coordinates")
    if image_ids is not None and flat.size:
        missing = ~np.isin(flat[:, 0], np.array(sorted(image_ids), np.int64))
        if missing.any():
            k = int(np.argmax(missing))
            pid = int(ids[np.searchsorted(start, k, side="right") - 1])
            raise _fail(path, None, f"point {pid} is seen by image {int(flat[k, 0])}, which images.bin does not define")
    return Points3D(
        ids=ids,
        xyz=xyz,
        rgb=rgb,
        error=err,
        track_start=start,
        track_image_ids=flat[:, 0].copy(),
        track_point2d_idx=flat[:, 1].copy(),
    )


def write_cameras_binary(path, cameras: Mapping[int, ColmapCamera]) -> None:
    """Write ``cameras.bin`` (any model known to COLMAP; params written as given)."""
    out = [struct.pack("<Q", len(cameras))]
    for cid in sorted(cameras):
        c = cameras[cid]
        if c.model not in _MODEL_IDS:
            raise ValueError(f"{os.fspath(path)}: camera {cid}: unknown camera model {c.model!r}")
        out.append(struct.pack("<IiQQ", int(c.camera_id), _MODEL_IDS[c.model], int(c.width), int(c.height)))
        out.append(np.asarray(c.params, "<f8").tobytes())
    with open(path, "wb") as f:
        f.write(b"".join(out))


def write_images_binary(path, images: Mapping[int, ColmapImage]) -> None:
    """Write ``images.bin``."""
    out = [struct.pack("<Q", len(images))]
    for iid in sorted(images):
        im = images[iid]
        name = im.name.encode("utf-8")
        if not name or b"\x00" in name:
            raise ValueError(f"{os.fspath(path)}: image {iid} name {im.name!r} is empty or has a NUL byte")
        pose = [float(v) for v in (*im.qvec, *im.tvec)]
        out.append(struct.pack("<I7dI", int(im.image_id), *pose, int(im.camera_id)))
        out.append(name + b"\x00")
        pts = np.zeros(len(im.point3d_ids), _POINT2D_DTYPE)
        xys = np.asarray(im.xys, np.float64).reshape(-1, 2)
        pts["x"], pts["y"], pts["id"] = xys[:, 0], xys[:, 1], im.point3d_ids
        out.append(struct.pack("<Q", len(pts)) + pts.tobytes())
    with open(path, "wb") as f:
        f.write(b"".join(out))


def write_points3d_binary(path, points: Points3D) -> None:
    """Write ``points3D.bin``."""
    out = [struct.pack("<Q", len(points))]
    for p in range(len(points)):
        image_ids, idx = points.track(p)
        out.append(
            struct.pack(
                "<Q3d3BdQ",
                int(points.ids[p]),
                *map(float, points.xyz[p]),
                *map(int, points.rgb[p]),
                float(points.error[p]),
                len(image_ids),
            )
        )
        track = np.zeros(len(image_ids), _TRACK_DTYPE)
        track["image_id"], track["idx"] = image_ids, idx
        out.append(track.tobytes())
    with open(path, "wb") as f:
        f.write(b"".join(out))


# ---------------------------------------------------------------------------------------------
# Whole models
# ---------------------------------------------------------------------------------------------

_FILES = ("cameras", "images", "points3D")


def _detect_format(directory) -> str:
    d = os.fspath(directory)
    has = {ext: all(os.path.isfile(os.path.join(d, f"{n}.{ext}")) for n in _FILES) for ext in ("bin", "txt")}
    if has["bin"]:  # COLMAP prefers the binary files when both are present
        return "bin"
    if has["txt"]:
        return "txt"
    if not os.path.isdir(d):
        raise FileNotFoundError(f"{d}: no such directory (expected a COLMAP sparse model)")
    present = sorted(f for f in os.listdir(d) if f.split(".")[0] in _FILES)
    raise ValueError(
        f"{d}: not a COLMAP sparse model: need cameras/images/points3D as .bin or as .txt, found {present or 'none'}"
        " (COLMAP writes models to sparse/0, sparse/1, ...)"
    )


def read_model(directory, fmt: str = "auto") -> ColmapModel:
    """Read a sparse model directory; ``fmt`` is ``"auto"`` (binary if present), ``"bin"`` or ``"txt"``.

    Cross-file references are checked: every image's camera and every track's image must exist.
    Keypoint indices in tracks are not checked against the keypoints (the import does not use
    them).
    """
    if fmt == "auto":
        fmt = _detect_format(directory)
    if fmt not in ("bin", "txt"):
        raise ValueError(f"fmt must be 'auto', 'bin' or 'txt', got {fmt!r}")
    d = os.fspath(directory)
    path = {n: os.path.join(d, f"{n}.{fmt}") for n in _FILES}
    if fmt == "txt":
        cameras = read_cameras_text(path["cameras"])
        images = read_images_text(path["images"], camera_ids=set(cameras))
        points = read_points3d_text(path["points3D"], image_ids=set(images))
    else:
        cameras = read_cameras_binary(path["cameras"])
        images = read_images_binary(path["images"], camera_ids=set(cameras))
        points = read_points3d_binary(path["points3D"], image_ids=set(images))
    return ColmapModel(cameras=cameras, images=images, points=points)


def write_model(model: ColmapModel, directory, fmt: str = "bin") -> None:
    """Write ``cameras``, ``images`` and ``points3D`` as ``.bin`` (``fmt="bin"``) or ``.txt``."""
    os.makedirs(directory, exist_ok=True)
    d = os.fspath(directory)
    if fmt == "txt":
        write_cameras_text(os.path.join(d, "cameras.txt"), model.cameras)
        write_images_text(os.path.join(d, "images.txt"), model.images)
        write_points3d_text(os.path.join(d, "points3D.txt"), model.points)
    elif fmt == "bin":
        write_cameras_binary(os.path.join(d, "cameras.bin"), model.cameras)
        write_images_binary(os.path.join(d, "images.bin"), model.images)
        write_points3d_binary(os.path.join(d, "points3D.bin"), model.points)
    else:
        raise ValueError(f"fmt must be 'bin' or 'txt', got {fmt!r}")
