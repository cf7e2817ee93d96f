"""Readers and writers for the MVSNet-family file formats (numpy + OpenCV only).

Formats (see ``shared/data/README.md``):

* ``{id:08d}_cam.txt`` -- world->camera extrinsic (4x4), intrinsic (3x3, for the image as stored)
  and a depth line (several conventions, see :func:`read_cam`).
* ``pair.txt`` -- view selection: ``N``, then per reference view a line with its id and a line
  ``K id1 score1 ... idK scoreK`` (best first).
* ``.pfm`` -- float32 images (``Pf`` grey, ``PF`` colour), rows stored bottom-to-top.
* images -- 8-bit RGB, read and written with OpenCV.

Every reader raises ``ValueError`` naming the file (and for text, the 1-based line) for malformed
content; a missing file raises ``FileNotFoundError``. Parsers are strict on purpose: numbers must look
like numbers (no ``1_000``, no ``nan``/``inf``), counts must agree with the entries, and nothing may
trail the expected content, so a damaged file fails loudly instead of giving a wrong value.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import pathlib
import re
import shutil
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator

import cv2
import numpy as np

from ds_pmnet_jax.data.text import fail as _fail
from ds_pmnet_jax.data.text import read_lines as _read_lines

__all__ = [
    "Camera",
    "DEPTH_LINE_CONVENTIONS",
    "check_depth_line",
    "read_cam",
    "write_cam",
    "read_pair",
    "write_pair",
    "pairs_from_scores",
    "read_pfm",
    "write_pfm",
    "read_image",
    "write_image",
    "check_output_folder",
    "write_atomically",
    "staged_folder",
]

# A decimal number as written by C/Python printf (no underscores, no hex, no nan/inf).
_FLOAT_RE = re.compile(r"^[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?$")
_INT_RE = re.compile(r"^[+-]?\d+$")

# Tolerances of the camera checks. Cam files in the wild print R with 6-10 significant digits
# (BlendedMVS: 6), so orthonormality is only good to ~1e-6; 1e-3 leaves headroom while still
# rejecting a garbled row (a wrong digit in the first 3 places or a missing entry).
_ORTHO_TOL = 1e-3
_LAST_ROW_TOL = 1e-9
# 4-number line: colmap2mvsnet writes interval = (max - min) / (num - 1) / interval_scale, so
# min + interval * (num - 1) equals max only when interval_scale == 1. DEPTH_MAX wins; the implied
# span must be within this factor of max - min (published interval_scale values are 0.8-1.06).
_SPAN_RATIO_MAX = 4.0


@dataclasses.dataclass(frozen=True)
class Camera:
    """One view's camera from a ``_cam.txt`` file (frozen; the matrices are read-only).

    Attributes:
        extrinsic: ``[4, 4]`` float64 world->camera, ``x_cam = R @ X_world + t``.
        intrinsic: ``[3, 3]`` float64 for the image as stored (pixel centres at integers,
            x right, y down).
        depth_min: nearest depth of the hypothesis range, dataset units (z along the optical axis).
        depth_max: farthest depth, same units (> depth_min).
        depth_interval: the interval exactly as written in the file, if the file gave one.
        num_depth: the number of depth planes as written in the file, if it gave one.
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float
    depth_max: float
    depth_interval: float | None = None
    num_depth: int | None = None


def _read_text(path) -> list[tuple[int, list[str]]]:
    """Non-blank lines of a text file as (1-based line number, whitespace tokens)
    (:func:`ds_pmnet_jax.data.text.read_lines`: any line end, a leading UTF-8 byte-order mark; trailing whitespace
    and blank lines are fine)."""
    return [(number, tokens) for number, line in enumerate(_read_lines(path), start=1)
            if (tokens := line.split())]


def _parse_float(path, line: int, token: str, what: str) -> float:
    if not _FLOAT_RE.match(token):
        raise _fail(path, line, f"{what}: {token!r} is not a finite decimal number")
    value = float(token)
    if not math.isfinite(value):  # e.g. 1e999
        raise _fail(path, line, f"{what}: {token!r} is not finite")
    return value


def _parse_int(path, line: int, token: str, what: str) -> int:
    if not _INT_RE.match(token):
        raise _fail(path, line, f"{what}: {token!r} is not an integer")
    return int(token)


# --------------------------------------------------------------------------------------------
# cam.txt
# --------------------------------------------------------------------------------------------

DEPTH_LINE_CONVENTIONS = ("auto", "min_max", "min_interval")


def check_depth_line(convention, what: str = "depth_line") -> str:
    """``convention`` if it is one of :data:`DEPTH_LINE_CONVENTIONS`, else ``ValueError`` naming ``what``."""
    if convention not in DEPTH_LINE_CONVENTIONS:
        raise ValueError(f"{what} must be one of {DEPTH_LINE_CONVENTIONS}, got {convention!r}")
    return convention


def read_cam(path, *, num_depth: int = 192, convention: str = "auto") -> Camera:
    """Read an MVSNet ``_cam.txt`` file.

    Layout (blank lines, trailing whitespace and CRLF/CR line ends are tolerated; the keywords are
    case-insensitive; nothing may follow the depth line)::

        extrinsic
        4 lines of 4 numbers      world->camera, last row 0 0 0 1
        intrinsic
        3 lines of 3 numbers      K for the image as stored, last row 0 0 1
        depth line                2, 3 or 4 numbers, below

    Depth-line conventions:

    * ``DEPTH_MIN DEPTH_MAX`` (our shared data, PatchmatchNet loaders).
    * ``DEPTH_MIN DEPTH_INTERVAL`` (MVSNet's original DTU cams, e.g. ``425 2.5``): then
      ``depth_max = depth_min + interval * (num_depth - 1)`` with the ``num_depth`` argument.
    * ``DEPTH_MIN DEPTH_INTERVAL NUM_DEPTH``: ``depth_max = min + interval * (NUM_DEPTH - 1)``.
    * ``DEPTH_MIN DEPTH_INTERVAL NUM_DEPTH DEPTH_MAX`` (colmap2mvsnet): **DEPTH_MAX wins**.
      colmap2mvsnet writes ``interval = (max - min) / (num - 1) / interval_scale``, so the implied
      span ``interval * (num - 1)`` equals ``max - min`` only for ``interval_scale = 1``; it must
      lie within a factor of 4 of ``max - min`` (else the line is rejected as garbled). NUM_DEPTH
      may be non-integral (colmap2mvsnet's inverse-depth count); it is stored rounded.

    Two numbers ``a b`` with ``convention="auto"``: ``b > a`` means ``b`` is DEPTH_MAX (an
    interval larger than the nearest depth would make a range of ~``num_depth`` times that depth,
    which no data set uses). ``b <= a`` is an error naming both readings: it is either a swapped
    or degenerate ``MIN MAX`` (e.g. ``9.77 2.69``) or an interval (MVSNet's ``425 2.5``), and
    guessing the interval turns the first case into a wrong range without a warning. A file set
    in the interval form must say so: ``convention="min_interval"`` (the data set's
    ``depth_line`` setting) or a third number. ``convention="min_max"`` or ``"min_interval"``
    forces the reading of a two-number line (``"min_max"`` also rejects 3- and 4-number lines,
    which ``"auto"`` and ``"min_interval"`` read as above).

    Checks: extrinsic last row is exactly ``0 0 0 1``; ``R`` orthonormal (``|R R^T - I|`` <= 1e-3
    elementwise) with ``det R > 0``; ``K[2] == (0, 0, 1)``, ``fx, fy > 0``; ``0 < depth_min <
    depth_max``; every number finite.

    Args:
        path: the file.
        num_depth: planes assumed for the two-number ``DEPTH_MIN DEPTH_INTERVAL`` form only.
        convention: the two-number depth line's reading: ``"auto"``, ``"min_max"`` or
            ``"min_interval"`` (:data:`DEPTH_LINE_CONVENTIONS`).

    Returns:
        :class:`Camera` (float64 matrices; ``depth_interval``/``num_depth`` as given in the file).

    Raises:
        ValueError: malformed content, naming the file and the 1-based line; in ``"auto"``, a
            two-number line whose second number is not larger than the first.
    """
    check_depth_line(convention, "convention")
    if not isinstance(num_depth, (int, np.integer)) or num_depth < 2:
        raise ValueError(f"num_depth must be an integer >= 2, got {num_depth!r}")
    (extrinsic, e_lines), (intrinsic, k_lines), (d_line, d_tokens) = _cam_blocks(path)
    _check_pose(path, extrinsic, e_lines, intrinsic, k_lines)
    values = [_parse_float(path, d_line, tok, "depth line") for tok in d_tokens]
    depth_min, depth_max, depth_interval, file_num_depth = _depth_line(path, d_line, d_tokens, values,
                                                                       convention, num_depth)
    extrinsic.setflags(write=False)
    intrinsic.setflags(write=False)
    return Camera(
        extrinsic=extrinsic,
        intrinsic=intrinsic,
        depth_min=float(depth_min),
        depth_max=float(depth_max),
        depth_interval=None if depth_interval is None else float(depth_interval),
        num_depth=file_num_depth,
    )


def _cam_blocks(path):
    """The three blocks of a ``_cam.txt``: ``((E [4, 4], line numbers), (K [3, 3], line numbers),
    (depth line number, its tokens))``, float64, with the keywords and row lengths checked."""
    lines = _read_text(path)
    pos = 0

    def next_line(what: str) -> tuple[int, list[str]]:
        nonlocal pos
        if pos >= len(lines):
            last = lines[-1][0] if lines else 0
            raise _fail(path, last + 1, f"unexpected end of file, expected {what}")
        item = lines[pos]
        pos += 1
        return item

    def keyword(word: str) -> None:
        number, tokens = next_line(f"'{word}'")
        if len(tokens) != 1 or tokens[0].lower() != word:
            raise _fail(path, number, f"expected '{word}', got {' '.join(tokens)!r}")

    def matrix(rows: int, cols: int, what: str) -> tuple[np.ndarray, list[int]]:
        out = np.zeros((rows, cols), np.float64)
        numbers = []
        for r in range(rows):
            number, tokens = next_line(f"{what} row {r + 1}")
            if len(tokens) != cols:
                raise _fail(path, number, f"{what} row {r + 1} needs {cols} numbers, got {len(tokens)}")
            for c, tok in enumerate(tokens):
                out[r, c] = _parse_float(path, number, tok, f"{what}[{r},{c}]")
            numbers.append(number)
        return out, numbers

    keyword("extrinsic")
    extrinsic = matrix(4, 4, "extrinsic")
    keyword("intrinsic")
    intrinsic = matrix(3, 3, "intrinsic")
    depth = next_line("the depth line")
    if pos < len(lines):
        raise _fail(path, lines[pos][0], "unexpected content after the depth line")
    return extrinsic, intrinsic, depth


def _check_pose(path, extrinsic: np.ndarray, e_lines: list[int], intrinsic: np.ndarray, k_lines: list[int]) -> None:
    """:func:`read_cam`'s checks of E and K, each error naming the offending line."""
    if np.max(np.abs(extrinsic[3] - np.array([0.0, 0.0, 0.0, 1.0]))) > _LAST_ROW_TOL:
        raise _fail(path, e_lines[3], f"extrinsic last row must be 0 0 0 1, got {extrinsic[3].tolist()}")
    rot = extrinsic[:3, :3]
    ortho = np.max(np.abs(rot @ rot.T - np.eye(3)))
    if ortho > _ORTHO_TOL:
        raise _fail(path, e_lines[0], f"extrinsic rotation is not orthonormal (|R R^T - I| = {ortho:.3g})")
    if np.linalg.det(rot) <= 0:
        raise _fail(path, e_lines[0], "extrinsic rotation has det <= 0 (a reflection)")
    if np.any(intrinsic[2] != np.array([0.0, 0.0, 1.0])):
        raise _fail(path, k_lines[2], f"intrinsic last row must be 0 0 1, got {intrinsic[2].tolist()}")
    if intrinsic[1, 0] != 0.0:
        raise _fail(path, k_lines[1], f"intrinsic[1,0] must be 0, got {intrinsic[1, 0]}")
    for row, name in ((0, "fx"), (1, "fy")):
        if not intrinsic[row, row] > 0:
            raise _fail(path, k_lines[row], f"focal length {name} must be positive, got {intrinsic[row, row]}")


def _depth_line(path, d_line: int, d_tokens: list[str], values: list[float], convention: str, num_depth: int):
    """``(depth_min, depth_max, depth_interval or None, NUM_DEPTH or None)`` from the depth line's
    numbers, read as :func:`read_cam` documents."""
    depth_interval = None
    file_num_depth = None
    n = len(values)
    if n == 2:
        a, b = values
        if convention == "auto":
            if not b > a:
                raise _ambiguous_two_numbers(path, d_line, d_tokens, a, b, num_depth)
            convention = "min_max"
        if convention == "min_max":
            depth_min, depth_max = a, b
        else:
            depth_min, depth_interval = a, b
            if not depth_interval > 0:
                raise _fail(path, d_line, f"DEPTH_INTERVAL must be > 0, got {depth_interval}")
            depth_max = depth_min + depth_interval * (num_depth - 1)
    elif n in (3, 4):
        if convention == "min_max":
            raise _fail(path, d_line, f"convention 'min_max' expects 2 numbers on the depth line, got {n}")
        depth_min, depth_interval, num_raw = values[:3]
        if not depth_interval > 0:
            raise _fail(path, d_line, f"DEPTH_INTERVAL must be > 0, got {depth_interval}")
        if not num_raw >= 2:
            raise _fail(path, d_line, f"NUM_DEPTH must be >= 2, got {num_raw}")
        if n == 3 and num_raw != round(num_raw):
            raise _fail(path, d_line, f"NUM_DEPTH must be an integer, got {num_raw}")
        file_num_depth = int(round(num_raw))
        span = depth_interval * (num_raw - 1)
        if n == 3:
            depth_max = depth_min + span
        else:
            depth_max = values[3]
            if depth_max > depth_min:
                ratio = span / (depth_max - depth_min)
                if not (1.0 / _SPAN_RATIO_MAX <= ratio <= _SPAN_RATIO_MAX):
                    raise _fail(
                        path,
                        d_line,
                        f"DEPTH_INTERVAL*(NUM_DEPTH-1) = {span:g} disagrees with DEPTH_MAX-DEPTH_MIN = "
                        f"{depth_max - depth_min:g} (ratio {ratio:.3g}, allowed 1/4..4)",
                    )
    else:
        raise _fail(path, d_line, f"depth line needs 2, 3 or 4 numbers, got {n}")
    if not depth_min > 0:
        raise _fail(path, d_line, f"DEPTH_MIN must be > 0, got {depth_min}")
    if not depth_max > depth_min:
        raise _fail(path, d_line, f"DEPTH_MAX ({depth_max}) must exceed DEPTH_MIN ({depth_min})")
    return depth_min, depth_max, depth_interval, file_num_depth


def _ambiguous_two_numbers(path, line: int, tokens: list[str], a: float, b: float, num_depth: int) -> ValueError:
    """The ``"auto"`` error for a two-number depth line ``a b`` with ``b <= a``: both readings."""
    text = " ".join(tokens)
    as_max = f"read as DEPTH_MIN DEPTH_MAX, DEPTH_MAX {tokens[1]} <= DEPTH_MIN {tokens[0]}"
    if not b > 0:  # a non-positive second number cannot be an interval: only the MIN MAX reading remains
        return _fail(path, line, f"depth line {text!r}: {as_max} (and a non-positive number is no interval "
                                 "either); write the depth range as DEPTH_MIN DEPTH_MAX with DEPTH_MAX > DEPTH_MIN")
    implied = a + b * (num_depth - 1)
    return _fail(
        path,
        line,
        f"ambiguous depth line {text!r}: {as_max} (swapped or equal?); read as DEPTH_MIN DEPTH_INTERVAL "
        f"with num_depth={num_depth}, the range is {tokens[0]} to {implied:.6g} (= {tokens[0]} + {tokens[1]} * "
        f"{num_depth - 1}). Say which: depth_line/convention 'min_interval' (MVSNet's DTU cams) or "
        "'min_max' (then fix the numbers)",
    )


def _fmt(x) -> str:
    """Shortest text that parses back to the same float64."""
    return repr(float(x))


def write_cam(
    path,
    extrinsic,
    intrinsic,
    depth_min,
    depth_max,
    *,
    depth_interval=None,
    num_depth=None,
    form: str = "auto",
) -> None:
    """Write an MVSNet ``_cam.txt`` file (exact float64 round trip with :func:`read_cam`).

    Args:
        path: output file.
        extrinsic: ``[4, 4]`` (or ``[3, 4]``) world->camera.
        intrinsic: ``[3, 3]`` K for the image as stored.
        depth_min, depth_max: depth range, dataset units.
        depth_interval, num_depth: optional; choose the depth-line form with ``form``.
        form: ``"min_max"`` (``MIN MAX``), ``"min_interval"`` (``MIN INTERVAL``; needs
            ``depth_interval`` and requires ``max = min + interval * (D - 1)`` for an integer D;
            read it back with ``read_cam(convention="min_interval", num_depth=D)``),
            ``"min_interval_num"`` (``MIN INTERVAL NUM``; needs both and
            ``max = min + interval * (num - 1)``), ``"min_interval_num_max"`` (colmap2mvsnet).
            ``"auto"``: ``min_max`` when neither is given, ``min_interval`` when only the interval
            is given, the 4-number form when ``num_depth`` is given (interval computed as
            ``(max - min) / (num - 1)`` if missing).
    """
    ext = np.asarray(extrinsic, np.float64)
    if ext.shape == (3, 4):
        ext = np.concatenate([ext, [[0.0, 0.0, 0.0, 1.0]]], axis=0)
    k = np.asarray(intrinsic, np.float64)
    if ext.shape != (4, 4) or k.shape != (3, 3):
        raise ValueError(f"{os.fspath(path)}: extrinsic must be [4,4] and intrinsic [3,3], got {ext.shape}, {k.shape}")
    if not (np.all(np.isfinite(ext)) and np.all(np.isfinite(k))):
        raise ValueError(f"{os.fspath(path)}: camera matrices must be finite")
    dmin, dmax = float(depth_min), float(depth_max)
    if not (0 < dmin < dmax and math.isfinite(dmax)):
        raise ValueError(f"{os.fspath(path)}: need 0 < depth_min < depth_max, got {dmin}, {dmax}")
    if form == "auto":
        if num_depth is not None:
            form = "min_interval_num_max"
        elif depth_interval is not None:
            form = "min_interval"
        else:
            form = "min_max"
    if form in ("min_interval_num_max",) and depth_interval is None:
        depth_interval = (dmax - dmin) / (int(num_depth) - 1)

    def consistent(n_minus_1: float) -> bool:
        return abs(dmin + float(depth_interval) * n_minus_1 - dmax) <= 1e-9 * max(1.0, abs(dmax))

    if form == "min_max":
        depth = [_fmt(dmin), _fmt(dmax)]
    elif form == "min_interval":
        if depth_interval is None or not depth_interval > 0:
            raise ValueError(f"{os.fspath(path)}: form 'min_interval' needs depth_interval > 0")
        steps = (dmax - dmin) / float(depth_interval)
        if not consistent(round(steps)) or round(steps) < 1:
            raise ValueError(f"{os.fspath(path)}: depth_max - depth_min is not a whole number of intervals")
        if float(depth_interval) > dmin:
            raise ValueError(f"{os.fspath(path)}: an interval > depth_min would read back as DEPTH_MAX")
        depth = [_fmt(dmin), _fmt(depth_interval)]
    elif form == "min_interval_num":
        if depth_interval is None or num_depth is None:
            raise ValueError(f"{os.fspath(path)}: form 'min_interval_num' needs depth_interval and num_depth")
        if not consistent(int(num_depth) - 1):
            raise ValueError(f"{os.fspath(path)}: depth_max != depth_min + depth_interval * (num_depth - 1)")
        depth = [_fmt(dmin), _fmt(depth_interval), str(int(num_depth))]
    elif form == "min_interval_num_max":
        if num_depth is None:
            raise ValueError(f"{os.fspath(path)}: form 'min_interval_num_max' needs num_depth")
        depth = [_fmt(dmin), _fmt(depth_interval), str(int(num_depth)), _fmt(dmax)]
    else:
        raise ValueError(f"unknown cam form {form!r}")
    rows = ["extrinsic"]
    rows += [" ".join(_fmt(v) for v in row) for row in ext]
    rows += ["", "intrinsic"]
    rows += [" ".join(_fmt(v) for v in row) for row in k]
    rows += ["", " ".join(depth), ""]
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(rows))


# --------------------------------------------------------------------------------------------
# pair.txt
# --------------------------------------------------------------------------------------------


def read_pair(path) -> list[tuple[int, list[tuple[int, float]]]]:
    """Read an MVSNet ``pair.txt``.

    Format: line ``N``; then N blocks of a line ``ref_id`` and a line ``K id1 s1 ... idK sK``.
    Blank lines, trailing whitespace and CRLF are tolerated.

    Checks: ``N >= 0`` and exactly N blocks (nothing after them); ``K`` equals the number of
    (id, score) pairs on its line; ids are non-negative integers; scores finite; no reference id
    twice; no source equal to its reference or listed twice.

    Returns:
        ``[(ref_id, [(src_id, score), ...]), ...]`` in file order; sources as listed (best first
        by convention -- the order is not re-sorted).
    """
    lines = _read_text(path)
    if not lines:
        raise _fail(path, 1, "empty file, expected the view count")
    number, tokens = lines[0]
    if len(tokens) != 1:
        raise _fail(path, number, f"first line must hold the view count only, got {' '.join(tokens)!r}")
    count = _parse_int(path, number, tokens[0], "view count")
    if count < 0:
        raise _fail(path, number, f"view count must be >= 0, got {count}")
    body = lines[1:]
    if len(body) != 2 * count:
        at = body[2 * count][0] if len(body) > 2 * count else (body[-1][0] + 1 if body else number + 1)
        raise _fail(
            path,
            at,
            f"view count says {count} views ({2 * count} lines), found {len(body)} non-blank lines after it",
        )
    out = []
    seen_refs: set[int] = set()
    for b in range(count):
        ref_line, ref_tokens = body[2 * b]
        src_line, src_tokens = body[2 * b + 1]
        if len(ref_tokens) != 1:
            raise _fail(path, ref_line, f"expected a single reference id, got {' '.join(ref_tokens)!r}")
        ref = _parse_int(path, ref_line, ref_tokens[0], "reference id")
        if ref < 0:
            raise _fail(path, ref_line, f"reference id must be >= 0, got {ref}")
        if ref in seen_refs:
            raise _fail(path, ref_line, f"reference id {ref} listed twice")
        seen_refs.add(ref)
        k = _parse_int(path, src_line, src_tokens[0], "source count")
        if k < 0:
            raise _fail(path, src_line, f"source count must be >= 0, got {k}")
        if len(src_tokens) != 1 + 2 * k:
            raise _fail(
                path,
                src_line,
                f"source count {k} needs {2 * k} values (id score pairs), got {len(src_tokens) - 1}",
            )
        sources = []
        seen_src: set[int] = set()
        for j in range(k):
            sid = _parse_int(path, src_line, src_tokens[1 + 2 * j], f"source id #{j + 1}")
            score = _parse_float(path, src_line, src_tokens[2 + 2 * j], f"score #{j + 1}")
            if sid < 0:
                raise _fail(path, src_line, f"source id must be >= 0, got {sid}")
            if sid == ref:
                raise _fail(path, src_line, f"view {ref} lists itself as a source")
            if sid in seen_src:
                raise _fail(path, src_line, f"source id {sid} listed twice")
            seen_src.add(sid)
            sources.append((sid, score))
        out.append((ref, sources))
    return out


def write_pair(path, pairs) -> None:
    """Write ``pairs`` (as returned by :func:`read_pair`) to ``pair.txt`` (exact round trip)."""
    rows = [str(len(pairs))]
    for ref, sources in pairs:
        rows.append(str(int(ref)))
        items = [str(len(sources))]
        for sid, score in sources:
            if not math.isfinite(float(score)):
                raise ValueError(f"{os.fspath(path)}: score for view {ref} source {sid} is not finite")
            items += [str(int(sid)), _fmt(score)]
        rows.append(" ".join(items))
    with open(path, "w", newline="\n") as f:
        f.write("\n".join(rows) + "\n")


def pairs_from_scores(scores, max_sources: int = 10) -> list[tuple[int, list[tuple[int, float]]]]:
    """pair.txt entries (as :func:`write_pair` takes them) from a view-score matrix ``[N, N]``:
    per view, up to ``max_sources`` other views with score > 0, best first (ties broken by the
    smaller id). The view selection of both the COLMAP import and the synthetic scenes."""
    scores = np.asarray(scores, np.float64)
    if max_sources < 0:
        raise ValueError(f"max_sources must be >= 0, got {max_sources}")
    pairs = []
    for ref in range(scores.shape[0]):
        row = scores[ref]
        cand = np.nonzero(row > 0)[0]
        cand = cand[cand != ref]
        order = cand[np.lexsort((cand, -row[cand]))]
        pairs.append((ref, [(int(j), float(row[j])) for j in order[:max_sources]]))
    return pairs


# --------------------------------------------------------------------------------------------
# PFM
# --------------------------------------------------------------------------------------------


def read_pfm(path) -> np.ndarray:
    """Read a PFM file.

    Header: three text lines ``Pf`` (1 channel) or ``PF`` (3 channels); ``W H``; the scale, whose
    sign gives the byte order (negative = little-endian) -- its magnitude is ignored. Then exactly
    ``W*H*C`` float32 values, rows **bottom-to-top** (flipped here). Header lines may end in CRLF.

    Returns:
        float32 ``[H, W]`` or ``[H, W, 3]`` in native byte order, rows top-to-bottom.

    Raises:
        ValueError: bad magic, malformed dims or scale (naming the header line), or a data size
            other than ``W*H*C*4`` bytes (truncated or trailing bytes).
    """
    with open(path, "rb") as f:
        raw = f.read()
    header = []
    start = 0
    for line in range(1, 4):
        end = raw.find(b"\n", start)
        if end < 0:
            raise _fail(path, line, "truncated PFM header")
        header.append(raw[start:end].rstrip(b"\r"))
        start = end + 1
    magic = header[0].rstrip()
    if magic == b"Pf":
        channels = 1
    elif magic == b"PF":
        channels = 3
    else:
        raise _fail(path, 1, f"not a PFM file (magic {magic[:16]!r}, expected b'Pf' or b'PF')")
    try:
        dims = header[1].decode("ascii").split()
        scale_text = header[2].decode("ascii").strip()
    except UnicodeDecodeError:
        raise _fail(path, 2, "non-ASCII bytes in the PFM header") from None
    if len(dims) != 2 or not all(re.fullmatch(r"\d+", d) for d in dims):
        raise _fail(path, 2, f"expected 'width height', got {header[1][:40]!r}")
    width, height = int(dims[0]), int(dims[1])
    if width <= 0 or height <= 0:
        raise _fail(path, 2, f"width and height must be positive, got {width} x {height}")
    scale = _parse_float(path, 3, scale_text, "PFM scale")
    if scale == 0:
        raise _fail(path, 3, "PFM scale must be non-zero (its sign gives the byte order)")
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    expected = width * height * channels * 4
    got = len(raw) - start
    if got != expected:
        kind = "truncated" if got < expected else "has trailing bytes"
        raise _fail(path, None,
                    f"PFM data {kind}: expected {expected} bytes for {width}x{height}x{channels}, got {got}")
    data = np.frombuffer(raw, dtype=dtype, count=width * height * channels, offset=start)
    shape = (height, width) if channels == 1 else (height, width, 3)
    return np.ascontiguousarray(np.flipud(data.reshape(shape)).astype(np.float32))


def pfm_problem(path) -> str | None:
    """Why the PFM at ``path`` cannot be read whole (``read_pfm``'s error), or None when it can:
    for deciding whether an existing output may be kept."""
    try:
        read_pfm(path)
    except (ValueError, OSError) as e:
        return str(e)
    return None


def write_pfm(path, array, *, little_endian: bool = True) -> None:
    """Write ``array`` (``[H, W]``, ``[H, W, 1]`` or ``[H, W, 3]``, cast to float32) as PFM.

    Header ``Pf``/``PF``, ``W H``, scale ``-1`` (little-endian) or ``1`` (big-endian); rows are
    written bottom-to-top as the format requires.
    """
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{os.fspath(path)}: PFM needs a non-empty [H, W] or [H, W, 3] array, got {a.shape}")
    magic = b"Pf" if a.ndim == 2 else b"PF"
    dtype = np.dtype("<f4") if little_endian else np.dtype(">f4")
    header = magic + b"\n" + f"{a.shape[1]} {a.shape[0]}\n".encode() + (b"-1\n" if little_endian else b"1\n")
    with open(path, "wb") as f:
        f.write(header)
        f.write(np.ascontiguousarray(np.flipud(a).astype(dtype)).tobytes())


# --------------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------------


def read_image(path) -> np.ndarray:
    """Read an 8-bit image as uint8 RGB ``[H, W, 3]`` (grey is replicated, alpha dropped).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: OpenCV cannot decode it (names the file).
    """
    with open(path, "rb") as f:
        buf = np.frombuffer(f.read(), np.uint8)
    if buf[:2].tobytes() == b"\xff\xd8":  # JPEG: libjpeg reports damage only as a warning
        image, said = _decode_jpeg(buf)
        if said:
            raise _fail(path, None, f"the JPEG decoder reports damaged data ({said}); its rows would be garbage")
    else:
        image = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if image is None or image.ndim != 3 or image.shape[2] != 3:
        raise _fail(path, None, "cannot decode image (corrupt or unsupported format)")
    return np.ascontiguousarray(image[:, :, ::-1])


# libjpeg's warnings about damaged data (jerror.h), which it prints to stderr and then decodes on.
_JPEG_DAMAGE = re.compile(r"Corrupt JPEG data|Premature end of JPEG file|Invalid JPEG|Bogus|"
                          r"Unsupported marker|Warning: unknown JFIF|Inconsistent progression")
# One JPEG decode at a time: stderr (file descriptor 2) is the process's, so it is redirected
# only under this lock, and what other threads write meanwhile is passed on.
_STDERR_LOCK = threading.Lock()


def _decode_jpeg(buf: np.ndarray) -> tuple[np.ndarray | None, str]:
    """``cv2.imdecode`` with libjpeg's stderr warnings captured: ``(image, damage warnings)``."""
    with _STDERR_LOCK, tempfile.TemporaryFile() as caught:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(caught.fileno(), 2)
        try:
            image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        text = caught.read().decode(errors="replace")
    damage = [line.strip() for line in text.splitlines() if _JPEG_DAMAGE.search(line)]
    other = "".join(line + "\n" for line in text.splitlines() if line.strip() and not _JPEG_DAMAGE.search(line))
    if other:  # not the decoder's: another thread's output, kept
        sys.stderr.write(other)
    return image, "; ".join(damage)


def write_image(path, image) -> None:
    """Write uint8 ``[H, W, 3]`` RGB or ``[H, W]`` grey; the format follows the extension.

    JPEG: quality 95, 4:4:4 chroma (no subsampling). PNG: lossless.
    """
    a = np.asarray(image)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"{os.fspath(path)}: need uint8 [H, W, 3] or [H, W], got {a.dtype} {a.shape}")
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext in (".jpg", ".jpeg"):
        params = [
            cv2.IMWRITE_JPEG_QUALITY,
            95,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
        ]
    elif ext == ".png":
        params = []
    else:
        raise ValueError(f"{os.fspath(path)}: unsupported image extension {ext!r} (use .jpg or .png)")
    bgr = a if a.ndim == 2 else np.ascontiguousarray(a[:, :, ::-1])
    ok, encoded = cv2.imencode(ext, bgr, params)
    if not ok:
        raise ValueError(f"{os.fspath(path)}: OpenCV failed to encode the image")
    with open(path, "wb") as f:
        f.write(encoded.tobytes())


def check_output_folder(path, what: str) -> None:
    """Raise ``ValueError`` when the output folder ``path`` (named ``what`` in the message, e.g.
    ``"--out"``) is an existing file, before anything is computed."""
    path = os.fspath(path)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"{what} {path}: an existing file, not a folder; give a folder (it is created if missing)")



def write_atomically(path, write: Callable[[pathlib.Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it to ``path``: a
    file that exists is complete, which is what resuming relies on. The temporary
    (``.STEM.partial.EXT``) keeps the extension, because OpenCV picks the format from it."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    write(tmp)
    os.replace(tmp, path)


@contextlib.contextmanager
def staged_folder(final, *, replace: bool = False) -> Iterator[pathlib.Path]:
    """Yield a hidden sibling ``.NAME.partial`` of the folder ``final`` to write into; when the
    ``with`` body returns, move it into place.

    A body that raises (or is interrupted) removes the staged folder and leaves ``final`` as it
    was; one left by a killed process is removed on entry. An absent or empty ``final`` is
    replaced by a rename. A non-empty one is removed first when ``replace``; otherwise the staged
    files are moved over ``final``'s, and files that only ``final`` has stay.
    """
    final = pathlib.Path(os.path.abspath(os.fspath(final)))
    staged = final.with_name(f".{final.name}.partial")
    shutil.rmtree(staged, ignore_errors=True)
    staged.mkdir(parents=True)
    try:
        yield staged
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    if final.is_dir() and any(final.iterdir()) and not replace:
        for root, _, files in os.walk(staged):
            target = final / os.path.relpath(root, staged)
            target.mkdir(parents=True, exist_ok=True)
            for name in files:
                os.replace(os.path.join(root, name), target / name)
        shutil.rmtree(staged)
        return
    if final.is_dir():
        shutil.rmtree(final)
    os.replace(staged, final)
