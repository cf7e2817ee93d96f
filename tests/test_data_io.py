"""File formats: cam.txt, pair.txt, PFM, images (ds_pmnet_jax.data.io)."""

import pathlib
import re
import struct
import tempfile

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from ds_pmnet_jax.data import io

# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_camera(rng):
    E = np.eye(4)
    E[:3, :3] = random_rotation(rng)
    E[:3, 3] = rng.normal(scale=100.0, size=3)
    K = np.array([[rng.uniform(200, 3000), rng.normal(scale=0.01), rng.uniform(100, 800)],
                  [0.0, rng.uniform(200, 3000), rng.uniform(100, 600)],
                  [0.0, 0.0, 1.0]])
    return E, K


CAM_TEXT = """extrinsic
0.9702626849 0.007479911257 0.24193878 -191.0196006
-0.01474287049 0.9994929147 0.02822341586 3.288303108
-0.2416049878 -0.03095099935 0.9698809543 22.54012006
0 0 0 1

intrinsic
1446.165229 -0.0001232628359 411.6026477
0 1441.58762 309.5354484
0 0 1

{depth}
"""


def write_text(path: pathlib.Path, text: str) -> pathlib.Path:
    path.write_bytes(text.encode())
    return path


def assert_value_error(fn, path, line=None, match=None):
    with pytest.raises(ValueError) as info:
        fn(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    if line is not None:
        assert f"line {line}:" in msg, msg
    if match is not None:
        assert re.search(match, msg), msg
    return msg


def cam_equal(a: io.Camera, b: io.Camera) -> bool:
    return (np.array_equal(a.extrinsic, b.extrinsic) and np.array_equal(a.intrinsic, b.intrinsic)
            and a.depth_min == b.depth_min and a.depth_max == b.depth_max
            and a.depth_interval == b.depth_interval and a.num_depth == b.num_depth)


# --------------------------------------------------------------------------------------------
# cam.txt
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "form, kwargs, expect_interval, expect_num",
    [
        ("min_max", {}, None, None),
        ("min_interval", {"depth_interval": 2.5}, 2.5, None),
        ("min_interval_num", {"depth_interval": 2.5, "num_depth": 192}, 2.5, 192),
        ("min_interval_num_max", {"depth_interval": 2.5, "num_depth": 192}, 2.5, 192),
    ],
)
def test_cam_round_trip_every_form(tmp_path, form, kwargs, expect_interval, expect_num):
    rng = np.random.default_rng(0)
    E, K = random_camera(rng)
    dmin, dmax = 425.0, 425.0 + 2.5 * 191  # 902.5: consistent with every form
    path = tmp_path / "00000000_cam.txt"
    io.write_cam(path, E, K, dmin, dmax, form=form, **kwargs)
    # num_depth=192; the two-number interval form must be named (auto rejects "425 2.5"), the others read in auto.
    cam = io.read_cam(path, convention="min_interval" if form == "min_interval" else "auto")
    np.testing.assert_array_equal(cam.extrinsic, E)  # repr() round trip is exact
    np.testing.assert_array_equal(cam.intrinsic, K)
    assert cam.extrinsic.dtype == np.float64 and cam.intrinsic.dtype == np.float64
    assert cam.depth_min == dmin and cam.depth_max == dmax
    assert cam.depth_interval == expect_interval and cam.num_depth == expect_num
    n_depth_numbers = len(path.read_text().strip().splitlines()[-1].split())
    assert n_depth_numbers == {"min_max": 2, "min_interval": 2, "min_interval_num": 3, "min_interval_num_max": 4}[form]


def test_cam_two_number_rule(tmp_path):
    # Our shared data: DEPTH_MIN DEPTH_MAX.
    p = write_text(tmp_path / "a.txt", CAM_TEXT.format(depth="425.0 935.0"))
    cam = io.read_cam(p)
    assert (cam.depth_min, cam.depth_max, cam.depth_interval, cam.num_depth) == (425.0, 935.0, None, None)
    # MVSNet's original DTU: DEPTH_MIN DEPTH_INTERVAL; max = min + interval * (num_depth - 1), once
    # the convention says so (auto rejects it: see test_cam_auto_rejects_an_ambiguous_two_number_line).
    p = write_text(tmp_path / "b.txt", CAM_TEXT.format(depth="425 2.5"))
    cam = io.read_cam(p, convention="min_interval")
    assert (cam.depth_min, cam.depth_max, cam.depth_interval, cam.num_depth) == (425.0, 902.5, 2.5, None)
    assert io.read_cam(p, num_depth=256, convention="min_interval").depth_max == 425.0 + 2.5 * 255
    assert_value_error(io.read_cam, p, line=12, match="ambiguous")
    # Forcing the convention.
    assert_value_error(lambda q: io.read_cam(q, convention="min_max"), p, line=12, match="must exceed")
    forced = io.read_cam(tmp_path / "a.txt", convention="min_interval")
    assert forced.depth_interval == 935.0 and forced.depth_max == 425.0 + 935.0 * 191
    # Equal numbers: an interval only when the convention says so (max would not exceed min).
    p = write_text(tmp_path / "c.txt", CAM_TEXT.format(depth="2 2"))
    assert io.read_cam(p, num_depth=3, convention="min_interval").depth_max == 6.0
    assert_value_error(lambda q: io.read_cam(q, num_depth=3), p, line=12, match="ambiguous")
    with pytest.raises(ValueError, match="convention"):
        io.read_cam(p, convention="max_min")


@pytest.mark.parametrize("depth, implied", [("9.77 2.69", "523.56"), ("2.69 2.69", "516.48")])
def test_cam_auto_rejects_an_ambiguous_two_number_line(tmp_path, depth, implied):
    # Issue #14: a swapped (min > max) or equal pair used to be read as MIN INTERVAL without a word
    # (9.77..523.56), so the depth maps went negative. In auto it is an error naming the file, the
    # line and both readings; the implied max is worked out by hand: 9.77 + 2.69 * 191 = 523.56,
    # 2.69 + 2.69 * 191 = 516.48.
    p = write_text(tmp_path / "00000007_cam.txt", CAM_TEXT.format(depth=depth))
    a, b = depth.split()
    msg = assert_value_error(io.read_cam, p, line=12, match="ambiguous")
    assert f"DEPTH_MAX {b} <= DEPTH_MIN {a}" in msg, msg  # the MIN MAX reading
    assert f"DEPTH_MIN DEPTH_INTERVAL with num_depth=192, the range is {a} to {implied}" in msg, msg
    assert "min_interval" in msg and "min_max" in msg, msg  # how to say which
    # num_depth moves the implied max of the interval reading: 9.77 + 2.69 * 127 = 351.4.
    if depth == "9.77 2.69":
        assert "the range is 9.77 to 351.4 " in assert_value_error(lambda q: io.read_cam(q, num_depth=128), p, line=12)
    # Saying which settles it.
    assert io.read_cam(p, convention="min_interval").depth_max == pytest.approx(float(implied), abs=1e-9)
    assert_value_error(lambda q: io.read_cam(q, convention="min_max"), p, line=12, match="must exceed")
    # A third number says "interval" in the file itself: auto reads it.
    p3 = write_text(tmp_path / "three.txt", CAM_TEXT.format(depth=f"{depth} 192"))
    assert io.read_cam(p3).depth_max == pytest.approx(float(implied), abs=1e-9)


def test_cam_auto_non_positive_second_number_is_a_bad_max(tmp_path):
    # "2.69 -5" was reported as a bad interval, though the user wrote a max.
    p = write_text(tmp_path / "c.txt", CAM_TEXT.format(depth="2.69 -5"))
    msg = assert_value_error(io.read_cam, p, line=12, match=r"DEPTH_MAX -5 <= DEPTH_MIN 2\.69")
    assert "DEPTH_INTERVAL must be > 0" not in msg, msg
    # Read as an interval on purpose, it is the interval that is wrong.
    assert_value_error(lambda q: io.read_cam(q, convention="min_interval"), p, line=12,
                       match="DEPTH_INTERVAL must be > 0")


def test_cam_three_and_four_number_lines(tmp_path):
    p = write_text(tmp_path / "a.txt", CAM_TEXT.format(depth="425 2.5 128"))
    cam = io.read_cam(p)
    assert (cam.depth_max, cam.depth_interval, cam.num_depth) == (425 + 2.5 * 127, 2.5, 128)
    # colmap2mvsnet with interval_scale = 1.06: DEPTH_MAX wins.
    interval = (935.0 - 425.0) / 191 / 1.06
    p = write_text(tmp_path / "b.txt", CAM_TEXT.format(depth=f"425 {interval!r} 192 935"))
    cam = io.read_cam(p)
    assert (cam.depth_min, cam.depth_max, cam.num_depth) == (425.0, 935.0, 192)
    assert cam.depth_interval == interval
    # colmap2mvsnet's inverse-depth count is non-integral: stored rounded.
    p = write_text(tmp_path / "c.txt", CAM_TEXT.format(depth="425 2.5 204.6 935"))
    assert io.read_cam(p).num_depth == 205
    # Implied span 5x the stated one: garbled.
    p = write_text(tmp_path / "d.txt", CAM_TEXT.format(depth="425 13.35 192 935"))
    assert_value_error(io.read_cam, p, line=12, match="disagrees")
    for bad, match in [("425 2.5 1", "NUM_DEPTH"), ("425 2.5 12.5", "integer"), ("425 0 192 935", "INTERVAL"),
                       ("425", "2, 3 or 4"), ("425 2.5 192 935 1", "2, 3 or 4"), ("0 935", "DEPTH_MIN"),
                       ("-5 935", "DEPTH_MIN"), ("425 -2.5", r"DEPTH_MAX -2\.5 <= DEPTH_MIN 425")]:
        p = write_text(tmp_path / "e.txt", CAM_TEXT.format(depth=bad))
        assert_value_error(io.read_cam, p, line=12, match=match)
    p = write_text(tmp_path / "f.txt", CAM_TEXT.format(depth="425 2.5 192"))
    assert_value_error(lambda q: io.read_cam(q, convention="min_max"), p, line=12, match="2 numbers")


def test_cam_tolerated_variants(tmp_path):
    ref = io.read_cam(write_text(tmp_path / "ref.txt", CAM_TEXT.format(depth="425.0 935.0")))
    variants = [
        CAM_TEXT.format(depth="425.0 935.0").replace("\n", "\r\n"),  # Windows
        CAM_TEXT.format(depth="425.0 935.0").replace("\n", "\r"),  # old Mac
        CAM_TEXT.format(depth="425.0 935.0").replace("\n", "  \t\n"),  # trailing whitespace
        "\n\n" + CAM_TEXT.format(depth="425.0 935.0").replace("\n\n", "\n\n\n\n") + "\n\n\n",  # blank lines
        CAM_TEXT.format(depth="425.0 935.0").replace("\n\n", "\n").rstrip("\n"),  # none, no final newline
        CAM_TEXT.format(depth="425.0 935.0").replace("extrinsic", "EXTRINSIC").replace(" ", "   "),
        "\ufeff" + CAM_TEXT.format(depth="425.0 935.0"),  # UTF-8 byte-order mark
    ]
    for i, text in enumerate(variants):
        cam = io.read_cam(write_text(tmp_path / f"v{i}.txt", text))
        assert cam_equal(cam, ref), i


def _edit_line(text: str, line: int, new: str) -> str:
    lines = text.split("\n")
    lines[line - 1] = new
    return "\n".join(lines)


@pytest.mark.parametrize(
    "line, new, match",
    [
        (1, "extrinsics", "expected 'extrinsic'"),
        (2, "0.9702626849 0.007479911257 0.24193878", "needs 4 numbers"),
        (2, "0.9702626849 0.007479911257 nan -191.0196006", "not a finite"),
        (2, "0.9702626849 0.007479911257 inf -191.0196006", "not a finite"),
        (2, "0.9702626849 0.007479911257 1e999 -191.0196006", "not finite"),
        (2, "0.9702626849 0.0074_79911257 0.24193878 -191.0196006", "not a finite"),
        (2, "0.9702626849 0.007479911257 0.24193878, -191.0196006", "not a finite"),
        (2, "0.95 0.007479911257 0.24193878 -191.0196006", "orthonormal"),
        (5, "0 0 0 2", "last row"),
        (5, "0 0.1 0 1", "last row"),
        (7, "intrinsic 3x3", "expected 'intrinsic'"),
        (8, "-1446.165229 -0.0001232628359 411.6026477", "focal"),
        (9, "0 0 309.5354484", "focal"),
        (9, "1 1441.58762 309.5354484", r"intrinsic\[1,0\]"),
        (10, "0 0 2", "last row"),
        (10, "0.001 0 1", "last row"),
        (12, "425.0 NaN", "not a finite"),
        (12, "", "end of file"),
    ],
)
def test_cam_malformed(tmp_path, line, new, match):
    text = _edit_line(CAM_TEXT.format(depth="425.0 935.0"), line, new)
    p = write_text(tmp_path / "bad_cam.txt", text)
    expect_line = 11 if match == "end of file" else line  # the line after the last content
    assert_value_error(io.read_cam, p, line=expect_line, match=match)


def test_cam_malformed_structure(tmp_path):
    base = CAM_TEXT.format(depth="425.0 935.0")
    # A reflection (two rows of R swapped) is orthonormal but not a rotation.
    lines = base.split("\n")
    lines[1], lines[2] = lines[2], lines[1]
    assert_value_error(io.read_cam, write_text(tmp_path / "a.txt", "\n".join(lines)), line=2, match="det")
    # Content after the depth line.
    assert_value_error(io.read_cam, write_text(tmp_path / "b.txt", base + "\n7\n"), line=14, match="after the depth")
    # Missing row: the keyword arrives where a row was expected.
    lines = base.split("\n")
    del lines[3]
    # (row 4 is then read from the 'intrinsic' line, line 6)
    assert_value_error(io.read_cam, write_text(tmp_path / "c.txt", "\n".join(lines)), line=6, match="needs 4")
    assert_value_error(io.read_cam, write_text(tmp_path / "d.txt", ""), line=1, match="end of file")
    p = tmp_path / "e.txt"
    p.write_bytes(b"extrinsic\n\xff\xfe\n")
    assert_value_error(io.read_cam, p, match="UTF-8")
    with pytest.raises(FileNotFoundError):
        io.read_cam(tmp_path / "missing.txt")


def test_write_cam_rejects_inconsistent(tmp_path):
    E, K = random_camera(np.random.default_rng(1))
    p = tmp_path / "c.txt"
    with pytest.raises(ValueError, match="whole number"):
        io.write_cam(p, E, K, 425.0, 903.0, depth_interval=2.5)
    with pytest.raises(ValueError, match="num_depth - 1"):
        io.write_cam(p, E, K, 425.0, 903.0, depth_interval=2.5, num_depth=192, form="min_interval_num")
    with pytest.raises(ValueError, match="depth_min < depth_max"):
        io.write_cam(p, E, K, 5.0, 4.0)
    # 4-number form with the interval derived from (max - min) / (num - 1).
    io.write_cam(p, E, K, 1.0, 3.0, num_depth=5)
    cam = io.read_cam(p)
    assert (cam.depth_interval, cam.num_depth, cam.depth_max) == (0.5, 5, 3.0)


# --------------------------------------------------------------------------------------------
# pair.txt
# --------------------------------------------------------------------------------------------

PAIR_TEXT = """3
0
2 1 5785.93 2 10.5
1
1 0 7377.65
2
0
"""


def test_pair_read_known_file(tmp_path):
    pairs = io.read_pair(write_text(tmp_path / "pair.txt", PAIR_TEXT))
    assert pairs == [(0, [(1, 5785.93), (2, 10.5)]), (1, [(0, 7377.65)]), (2, [])]
    crlf = io.read_pair(write_text(tmp_path / "pair2.txt", "\r\n\r\n" + PAIR_TEXT.replace("\n", " \r\n") + "\r\n"))
    assert crlf == pairs


def test_pair_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    pairs = []
    for ref in rng.permutation(20):
        k = int(rng.integers(0, 11))
        src = [int(s) for s in rng.permutation([i for i in range(20) if i != ref])[:k]]
        pairs.append((int(ref), [(s, float(rng.exponential(1000.0))) for s in src]))
    p = tmp_path / "pair.txt"
    io.write_pair(p, pairs)
    assert io.read_pair(p) == pairs


def test_pairs_from_scores_ranks_positive_scores_best_first_ties_by_id(tmp_path):
    scores = np.array([[9.0, 2.0, 5.0, 2.0, 0.0],
                       [2.0, 9.0, 0.0, -1.0, 3.0],
                       [5.0, 0.0, 9.0, 1.0, 1.0],
                       [2.0, -1.0, 1.0, 9.0, np.nan],
                       [0.0, 3.0, 1.0, np.nan, 9.0]], np.float32)
    pairs = io.pairs_from_scores(scores)
    # The diagonal, zero, negative and NaN scores are never listed; equal scores go by the smaller id.
    assert pairs == [(0, [(2, 5.0), (1, 2.0), (3, 2.0)]), (1, [(4, 3.0), (0, 2.0)]),
                     (2, [(0, 5.0), (3, 1.0), (4, 1.0)]), (3, [(0, 2.0), (2, 1.0)]), (4, [(1, 3.0), (2, 1.0)])]
    assert io.pairs_from_scores(scores.tolist(), 1) == [(r, s[:1]) for r, s in pairs]  # nested lists too
    assert io.pairs_from_scores(scores, 0) == [(r, []) for r, _ in pairs]
    with pytest.raises(ValueError, match="max_sources must be >= 0"):
        io.pairs_from_scores(scores, -1)
    io.write_pair(tmp_path / "pair.txt", pairs)
    assert io.read_pair(tmp_path / "pair.txt") == pairs


@pytest.mark.parametrize(
    "text, line, match",
    [
        ("4\n0\n2 1 5785.93 2 10.5\n1\n1 0 7377.65\n2\n0\n", 8, "view count says 4"),
        ("2\n0\n2 1 5785.93 2 10.5\n1\n1 0 7377.65\n2\n0\n", 6, "view count says 2"),
        ("3\n0\n3 1 5785.93 2 10.5\n1\n1 0 7377.65\n2\n0\n", 3, "source count 3"),
        ("3\n0\n2 1 5785.93 2\n1\n1 0 7377.65\n2\n0\n", 3, "source count 2"),
        ("3\n0\n2 1.0 5785.93 2 10.5\n1\n1 0 7377.65\n2\n0\n", 3, "not an integer"),
        ("3\n0\n2 1 5785.93 2 nan\n1\n1 0 7377.65\n2\n0\n", 3, "not a finite"),
        ("3\n0\n2 1 5785.93 2 1e400\n1\n1 0 7377.65\n2\n0\n", 3, "not finite"),
        ("3\n0\n2 1 5785.93 1 10.5\n1\n1 0 7377.65\n2\n0\n", 3, "listed twice"),
        ("3\n0\n2 1 5785.93 0 10.5\n1\n1 0 7377.65\n2\n0\n", 3, "itself"),
        ("3\n0\n2 1 5785.93 -2 10.5\n1\n1 0 7377.65\n2\n0\n", 3, ">= 0"),
        ("3\n0\n2 1 5785.93 2 10.5\n0\n1 1 7377.65\n2\n0\n", 4, "listed twice"),
        ("3\n0 1\n2 1 5785.93 2 10.5\n1\n1 0 7377.65\n2\n0\n", 2, "single reference"),
        ("3.0\n0\n2 1 5785.93 2 10.5\n1\n1 0 7377.65\n2\n0\n", 1, "not an integer"),
        ("3 0\n0\n2 1 5785.93 2 10.5\n1\n1 0 7377.65\n2\n0\n", 1, "view count only"),
        ("-1\n", 1, ">= 0"),
        ("", 1, "empty"),
        ("3\n0\nx 1 5785.93 2 10.5\n1\n1 0 7377.65\n2\n0\n", 3, "not an integer"),
    ],
)
def test_pair_malformed(tmp_path, text, line, match):
    p = write_text(tmp_path / "bad_pair.txt", text)
    assert_value_error(io.read_pair, p, line=line, match=match)


# --------------------------------------------------------------------------------------------
# PFM
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_round_trip(tmp_path, channels, little_endian):
    rng = np.random.default_rng(4)
    shape = (7, 5) if channels == 1 else (7, 5, 3)  # H != W catches a swapped header
    a = rng.normal(size=shape).astype(np.float32) * 1000
    a[0, 0] = 0.0
    p = tmp_path / "x.pfm"
    io.write_pfm(p, a, little_endian=little_endian)
    raw = p.read_bytes()
    assert raw.startswith((b"Pf\n" if channels == 1 else b"PF\n") + b"5 7\n" + (b"-1\n" if little_endian else b"1\n"))
    b = io.read_pfm(p)
    assert b.dtype == np.float32 and b.dtype.isnative and b.shape == shape
    np.testing.assert_array_equal(b, a)


def test_pfm_bottom_to_top_by_hand(tmp_path):
    H, W = 3, 4
    a = np.arange(H * W, dtype=np.float32).reshape(H, W)  # row 0 (top) = 0 1 2 3
    # Little-endian, rows bottom-to-top: the first stored float is a[H-1, 0] = 8.
    body = b"".join(struct.pack("<f", float(v)) for v in a[::-1].ravel())
    p = tmp_path / "le.pfm"
    p.write_bytes(b"Pf\n4 3\n-1.000000\n" + body)
    np.testing.assert_array_equal(io.read_pfm(p), a)
    # Big-endian colour, scale magnitude other than 1 (ignored), CRLF header.
    c = np.arange(H * W * 3, dtype=np.float32).reshape(H, W, 3)
    body = b"".join(struct.pack(">f", float(v)) for v in c[::-1].ravel())
    p = tmp_path / "be.pfm"
    p.write_bytes(b"PF\r\n4 3\r\n2.5\r\n" + body)
    np.testing.assert_array_equal(io.read_pfm(p), c)
    # Our writer's bytes are the same hand-made layout.
    io.write_pfm(tmp_path / "w.pfm", a)
    assert (tmp_path / "w.pfm").read_bytes() == b"Pf\n4 3\n-1\n" + b"".join(
        struct.pack("<f", float(v)) for v in a[::-1].ravel())


@pytest.mark.parametrize(
    "data, line, match",
    [
        (b"P6\n4 3\n-1\n" + bytes(48), 1, "not a PFM"),
        (b"pf\n4 3\n-1\n" + bytes(48), 1, "not a PFM"),
        (b"Pf\n4 x\n-1\n" + bytes(48), 2, "width height"),
        (b"Pf\n4\n-1\n" + bytes(48), 2, "width height"),
        (b"Pf\n4 3 1\n-1\n" + bytes(48), 2, "width height"),
        (b"Pf\n-4 3\n-1\n" + bytes(48), 2, "width height"),
        (b"Pf\n0 3\n-1\n" + bytes(48), 2, "positive"),
        (b"Pf\n4 3\n0\n" + bytes(48), 3, "non-zero"),
        (b"Pf\n4 3\nabc\n" + bytes(48), 3, "not a finite"),
        (b"Pf\n4 3\nnan\n" + bytes(48), 3, "not a finite"),
        (b"Pf\n4 3", 2, "truncated"),
        (b"", 1, "truncated"),
        (b"Pf\n4 3\n-1\n" + bytes(47), None, "truncated"),
        (b"Pf\n4 3\n-1\n" + bytes(49), None, "trailing"),
        (b"PF\n4 3\n-1\n" + bytes(48), None, "truncated"),
    ],
)
def test_pfm_malformed(tmp_path, data, line, match):
    p = tmp_path / "bad.pfm"
    p.write_bytes(data)
    assert_value_error(io.read_pfm, p, line=line, match=match)
    assert match in io.pfm_problem(p)  # the same reason, for deciding whether to keep an output
    io.write_pfm(p, np.zeros((3, 4), np.float32))
    assert io.pfm_problem(p) is None


def test_write_pfm_shapes(tmp_path):
    io.write_pfm(tmp_path / "a.pfm", np.ones((2, 3, 1)))
    assert io.read_pfm(tmp_path / "a.pfm").shape == (2, 3)
    for bad in (np.ones((2, 3, 2)), np.ones(4), np.ones((0, 3))):
        with pytest.raises(ValueError, match="PFM needs"):
            io.write_pfm(tmp_path / "b.pfm", bad)


# --------------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------------

# IJG (libjpeg) standard luminance table, Annex K.1, natural order.
_LUMA = np.array([
    [16, 11, 10, 16, 24, 40, 51, 61], [12, 12, 14, 19, 26, 58, 60, 55],
    [14, 13, 16, 24, 40, 57, 69, 56], [14, 17, 22, 29, 51, 87, 80, 62],
    [18, 22, 37, 56, 68, 109, 103, 77], [24, 35, 55, 64, 81, 104, 113, 92],
    [49, 64, 78, 87, 103, 121, 120, 101], [72, 92, 95, 98, 112, 100, 103, 99]])


def _zigzag(table: np.ndarray) -> list[int]:
    order = sorted(((i, j) for i in range(8) for j in range(8)),
                   key=lambda ij: (ij[0] + ij[1], -ij[0] if (ij[0] + ij[1]) % 2 == 0 else ij[0]))
    return [int(table[i, j]) for i, j in order]


def _jpeg_segments(data: bytes) -> dict[int, list[bytes]]:
    """Marker -> payloads of the header segments (up to start of scan)."""
    assert data[:2] == b"\xff\xd8"
    pos, out = 2, {}
    while pos < len(data):
        assert data[pos] == 0xFF
        marker = data[pos + 1]
        length = struct.unpack(">H", data[pos + 2 : pos + 4])[0]
        out.setdefault(marker, []).append(data[pos + 4 : pos + 2 + length])
        if marker == 0xDA:
            break
        pos += 2 + length
    return out


def test_image_png_exact(tmp_path):
    rng = np.random.default_rng(5)
    a = rng.integers(0, 256, size=(13, 17, 3), dtype=np.uint8)
    io.write_image(tmp_path / "a.png", a)
    np.testing.assert_array_equal(io.read_image(tmp_path / "a.png"), a)
    # RGB order on disk: OpenCV reading the file gives BGR.
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a.png"))[:, :, ::-1], a)
    g = rng.integers(0, 256, size=(9, 8), dtype=np.uint8)
    io.write_image(tmp_path / "g.png", g)
    np.testing.assert_array_equal(io.read_image(tmp_path / "g.png"), np.repeat(g[:, :, None], 3, axis=2))


def test_image_jpeg_quality_95_444(tmp_path):
    H, W = 64, 64
    y, x = np.mgrid[0:H, 0:W]
    smooth = np.stack([x * 4, y * 4, (x + y) * 2], axis=-1).astype(np.uint8)
    io.write_image(tmp_path / "s.jpg", smooth)
    back = io.read_image(tmp_path / "s.jpg")
    assert back.shape == (H, W, 3) and back.dtype == np.uint8
    assert np.abs(back.astype(int) - smooth).mean() < 1.5
    segments = _jpeg_segments((tmp_path / "s.jpg").read_bytes())
    # SOF0: precision, H, W, components, then (id, sampling HV, table) each: 0x11 = 4:4:4.
    sof = segments[0xC0][0]
    assert struct.unpack(">HH", sof[1:5]) == (H, W) and sof[5] == 3
    assert [sof[6 + 3 * c + 1] for c in range(3)] == [0x11, 0x11, 0x11]
    # Luminance table = IJG quality 95 scaling: q = (T * (200 - 2*95) + 50) // 100, >= 1.
    tables = {}
    for payload in segments[0xDB]:
        pos = 0
        while pos < len(payload):
            tid, pos = payload[pos] & 0x0F, pos + 1
            tables[tid] = list(payload[pos : pos + 64])
            pos += 64
    expect = np.maximum((_LUMA * 10 + 50) // 100, 1)
    assert tables[0] == _zigzag(expect)
    # 4:4:4 keeps one-pixel colour detail that 4:2:0 blurs away.
    checker = np.zeros((H, W, 3), np.uint8)
    checker[(x + y) % 2 == 0] = (255, 0, 0)
    checker[(x + y) % 2 == 1] = (0, 0, 255)
    io.write_image(tmp_path / "c.jpg", checker)
    err444 = np.abs(io.read_image(tmp_path / "c.jpg").astype(int) - checker).mean()
    ok, enc = cv2.imencode(".jpg", checker[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95,
                                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
    err420 = np.abs(cv2.imdecode(enc, cv2.IMREAD_COLOR)[:, :, ::-1].astype(int) - checker).mean()
    assert err444 < 10 and err420 > 4 * err444


def test_image_errors(tmp_path):
    p = tmp_path / "x.jpg"
    p.write_bytes(b"not an image")
    assert_value_error(io.read_image, p, match="cannot decode")
    (tmp_path / "e.png").write_bytes(b"")
    assert_value_error(io.read_image, tmp_path / "e.png", match="cannot decode")
    with pytest.raises(FileNotFoundError):
        io.read_image(tmp_path / "none.png")
    with pytest.raises(ValueError, match="uint8"):
        io.write_image(tmp_path / "f.png", np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="extension"):
        io.write_image(tmp_path / "f.bmpx", np.zeros((4, 4, 3), np.uint8))


# --------------------------------------------------------------------------------------------
# property-based: mutations of valid files
# --------------------------------------------------------------------------------------------

_SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# Characters that never form or continue a number, whitespace or a keyword in another case.
_BAD_CHARS = "abcdfghjklmnopqrsuvwxyzABCDFGHJKLMNOPQRSUVWXYZ#@!,;:_/\\|()[]{}<>?%&*=~'\""
_GARBAGE = ["nan", "NaN", "inf", "-inf", "1_0", "1.2.3", "0x10", "--1", "1e", "e5", "abc", ".", "+", "1,5", "½"]


@pytest.fixture(scope="module")
def scratch():
    with tempfile.TemporaryDirectory() as d:
        yield pathlib.Path(d)


@st.composite
def cam_files(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    E, K = random_camera(rng)
    dmin = float(rng.uniform(0.1, 1000))
    dmax = dmin * float(rng.uniform(1.01, 10))
    return E, K, dmin, dmax


def _cam_text(E, K, dmin, dmax) -> str:
    def f(v):
        return repr(float(v))
    rows = ["extrinsic"] + [" ".join(f(v) for v in r) for r in E] + ["", "intrinsic"]
    rows += [" ".join(f(v) for v in r) for r in K] + ["", f"{f(dmin)} {f(dmax)}", ""]
    return "\n".join(rows)


def _check_error(err: ValueError, path: pathlib.Path, n_lines: int | None):
    msg = str(err)
    assert str(path) in msg, msg
    if n_lines is not None and ", line " in msg:
        line = int(re.search(r", line (\d+):", msg).group(1))
        assert 1 <= line <= n_lines + 1, msg


def _tokens(text: str) -> list[tuple[int, int]]:
    return [(m.start(), m.end()) for m in re.finditer(r"\S+", text)]


@_SETTINGS
@given(cam=cam_files(), data=st.data())
def test_cam_property_mutations(scratch, cam, data):
    text = _cam_text(*cam)
    path = scratch / "prop_cam.txt"
    original = io.read_cam(write_text(path, text), convention="min_max")
    assert np.array_equal(original.extrinsic, cam[0]) and original.depth_max == cam[3]
    kind = data.draw(st.sampled_from(["drop_token", "garbage", "bad_char", "delete_line", "duplicate_line",
                                      "swap_rows", "truncate", "whitespace"]))
    tokens = _tokens(text)
    lines = text.split("\n")
    nonblank = [i for i, l in enumerate(lines) if l.strip()]
    must_fail = True
    if kind == "drop_token":
        s, e = tokens[data.draw(st.integers(0, len(tokens) - 1))]
        mutated = text[:s] + text[e:]
    elif kind == "garbage":
        s, e = tokens[data.draw(st.integers(2, len(tokens) - 1))]  # a number (not 'extrinsic')
        mutated = text[:s] + data.draw(st.sampled_from(_GARBAGE)) + text[e:]
    elif kind == "bad_char":
        i = data.draw(st.integers(0, len(text.rstrip()) - 1))
        c = data.draw(st.sampled_from(_BAD_CHARS))
        mutated = text[:i] + c + text[i + 1 :]
        must_fail = c.lower() != text[i].lower()
    elif kind == "delete_line":
        i = data.draw(st.sampled_from(nonblank))
        mutated = "\n".join(lines[:i] + lines[i + 1 :])
    elif kind == "duplicate_line":
        i = data.draw(st.sampled_from(nonblank))
        mutated = "\n".join(lines[: i + 1] + [lines[i]] + lines[i + 1 :])
    elif kind == "swap_rows":  # two rows of [R | t]: a reflection
        i, j = data.draw(st.lists(st.integers(1, 3), min_size=2, max_size=2, unique=True))
        lines[i], lines[j] = lines[j], lines[i]
        mutated = "\n".join(lines)
    elif kind == "whitespace":
        mutated = text.replace("\n", data.draw(st.sampled_from(["\r\n", "\n\n", " \n", "\t\r\n"])))
        mutated = data.draw(st.sampled_from(["", "\n", "  \n\n"])) + mutated
        must_fail = False
    else:  # truncate
        # anywhere, or near the end where a cut can leave a valid (shorter) last number
        cut = data.draw(st.integers(0, len(text) - 1) | st.integers(max(0, len(text) - 25), len(text) - 1))
        mutated = text[:cut]
        must_fail = None
    write_text(path, mutated)
    try:
        got = io.read_cam(path, convention="min_max")
    except ValueError as err:
        assert must_fail is not False, f"{kind}: valid variant rejected: {err}"
        _check_error(err, path, mutated.count("\n") + 1)
        event(f"{kind}: ValueError")
        return
    assert must_fail is not True, f"{kind}: malformed file accepted:\n{mutated!r}"
    event(f"{kind}: parsed")
    if kind == "truncate":
        # Only a cut inside (or right after) the last number can parse; it then reads the prefix.
        last_s, last_e = tokens[-1]
        assert cut > last_s, mutated
        prefix = text[last_s:cut].strip()
        assert got.depth_max == float(prefix)
        assert np.array_equal(got.extrinsic, original.extrinsic) and np.array_equal(got.intrinsic, original.intrinsic)
        assert got.depth_min == original.depth_min
    else:
        assert cam_equal(got, original)


@st.composite
def pair_lists(draw):
    n = draw(st.integers(1, 8))
    ids = draw(st.permutations(list(range(n + 3))))[:n]
    pairs = []
    for ref in ids:
        others = [i for i in range(n + 3) if i != ref]
        k = draw(st.integers(0, min(4, len(others))))
        src = draw(st.permutations(others))[:k]
        scores = draw(st.lists(st.floats(0, 1e6, allow_nan=False, allow_infinity=False), min_size=k, max_size=k))
        pairs.append((int(ref), [(int(s), float(v)) for s, v in zip(src, scores)]))
    return pairs


@_SETTINGS
@given(pairs=pair_lists(), data=st.data())
def test_pair_property_mutations(scratch, pairs, data):
    path = scratch / "prop_pair.txt"
    io.write_pair(path, pairs)
    text = path.read_text()
    assert io.read_pair(path) == pairs
    kind = data.draw(st.sampled_from(["drop_token", "garbage", "bad_char", "delete_line", "duplicate_line",
                                      "count", "truncate", "whitespace"]))
    tokens = _tokens(text)
    lines = text.split("\n")
    nonblank = [i for i, l in enumerate(lines) if l.strip()]
    must_fail = True
    if kind == "drop_token":
        s, e = tokens[data.draw(st.integers(0, len(tokens) - 1))]
        mutated = text[:s] + text[e:]
    elif kind == "garbage":
        s, e = tokens[data.draw(st.integers(0, len(tokens) - 1) | st.just(len(tokens) - 1))]
        mutated = text[:s] + data.draw(st.sampled_from(_GARBAGE + ["1.5", "-3"])) + text[e:]
        # "1.5" is a valid score; only flag tokens that must be integers or where garbage is non-numeric.
        must_fail = None
    elif kind == "bad_char":
        i = data.draw(st.integers(0, len(text.rstrip()) - 1))
        mutated = text[:i] + data.draw(st.sampled_from(_BAD_CHARS)) + text[i + 1 :]
    elif kind == "delete_line":
        i = data.draw(st.sampled_from(nonblank))
        mutated = "\n".join(lines[:i] + lines[i + 1 :])
    elif kind == "duplicate_line":
        i = data.draw(st.sampled_from(nonblank))
        mutated = "\n".join(lines[: i + 1] + [lines[i]] + lines[i + 1 :])
    elif kind == "count":  # the view count, or one source count K, off by +-1
        i = data.draw(st.sampled_from([0] + [2 * b + 2 for b in range(len(pairs))]))
        head, *rest = lines[i].split(" ")
        delta = data.draw(st.sampled_from([-1, 1]))
        lines[i] = " ".join([str(int(head) + delta)] + rest)
        mutated = "\n".join(lines)
    elif kind == "whitespace":
        mutated = text.replace("\n", data.draw(st.sampled_from(["\r\n", "\n\n", " \n"]))).replace(" ", "  ")
        must_fail = False
    else:
        # anywhere, or near the end where a cut can leave a valid (shorter) last number
        cut = data.draw(st.integers(0, len(text) - 1) | st.integers(max(0, len(text) - 25), len(text) - 1))
        mutated = text[:cut]
        must_fail = None
    write_text(path, mutated)
    try:
        got = io.read_pair(path)
    except ValueError as err:
        assert must_fail is not False, f"{kind}: valid variant rejected: {err}"
        _check_error(err, path, mutated.count("\n") + 1)
        event(f"{kind}: ValueError")
        return
    assert must_fail is not True, f"{kind}: malformed file accepted:\n{mutated!r}"
    event(f"{kind}: parsed")
    if kind == "garbage":
        # Accepted only if the replacement is a valid score written where a score was.
        diff = [(a, b) for (ra, sa), (rb, sb) in zip(pairs, got) for a, b in zip(sa, sb) if a != b]
        assert [r for r, _ in got] == [r for r, _ in pairs] and len(diff) <= 1
        for (ia, _), (ib, vb) in diff:
            assert ia == ib and vb in (1.5, -3.0)
    elif kind == "truncate":
        # Only a cut inside the last token parses (it is a score, or the last K=0 of an empty line).
        last_s, _ = tokens[-1]
        assert cut > last_s, mutated
        if pairs[-1][1]:
            assert got[:-1] == pairs[:-1] and got[-1][1][:-1] == pairs[-1][1][:-1]
            assert got[-1][1][-1] == (pairs[-1][1][-1][0], float(text[last_s:cut]))
        else:
            assert got == pairs
    else:
        assert got == pairs


@st.composite
def pfm_arrays(draw):
    h, w = draw(st.integers(1, 6)), draw(st.integers(1, 6))
    c = draw(st.sampled_from([1, 3]))
    seed = draw(st.integers(0, 2**31 - 1))
    a = np.random.default_rng(seed).normal(size=(h, w) if c == 1 else (h, w, 3)).astype(np.float32)
    return a, draw(st.booleans())


@_SETTINGS
@given(arr=pfm_arrays(), data=st.data())
def test_pfm_property_mutations(scratch, arr, data):
    a, little = arr
    path = scratch / "prop.pfm"
    io.write_pfm(path, a, little_endian=little)
    raw = path.read_bytes()
    np.testing.assert_array_equal(io.read_pfm(path), a)
    header_len = raw.index(b"\n", raw.index(b"\n", raw.index(b"\n") + 1) + 1) + 1
    kind = data.draw(st.sampled_from(["truncate", "append", "header_char", "header_line"]))
    if kind == "truncate":
        mutated = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif kind == "append":
        mutated = raw + data.draw(st.binary(min_size=1, max_size=9))
    elif kind == "header_char":  # any header byte (newlines included) -> a non-numeric character
        i = data.draw(st.integers(0, header_len - 1))
        c = data.draw(st.sampled_from([ch for ch in _BAD_CHARS if ch.isascii()]))
        mutated = raw[:i] + c.encode() + raw[i + 1 :]
        if mutated == raw:
            return
    else:  # drop one of the three header lines
        lines = raw[:header_len].split(b"\n")[:3]
        i = data.draw(st.integers(0, 2))
        mutated = b"\n".join(lines[:i] + lines[i + 1 :]) + b"\n" + raw[header_len:]
    path.write_bytes(mutated)
    with pytest.raises(ValueError) as info:
        io.read_pfm(path)
    _check_error(info.value, path, None)


@_SETTINGS
@given(cam=cam_files(), data=st.data())
def test_cam_property_truncated_depth_line(scratch, cam, data):
    """A cut inside the depth line: an error, or exactly the shortened number as DEPTH_MAX."""
    text = _cam_text(*cam)
    path = scratch / "prop_cam_cut.txt"
    original = io.read_cam(write_text(path, text), convention="min_max")
    start = text.rstrip("\n").rfind("\n") + 1  # the depth line
    cut = data.draw(st.integers(start, len(text) - 1))
    write_text(path, text[:cut])
    try:
        got = io.read_cam(path, convention="min_max")
    except ValueError as err:
        _check_error(err, path, text[:cut].count("\n") + 1)
        event("ValueError")
        return
    event("parsed")
    last = text[start:cut].split()
    assert len(last) == 2 and got.depth_max == float(last[1]) > got.depth_min == original.depth_min
    assert np.array_equal(got.extrinsic, original.extrinsic) and np.array_equal(got.intrinsic, original.intrinsic)


def test_truncated_last_number_reads_the_prefix(tmp_path):
    # The documented limit of text formats: a cut inside the last number still parses as that prefix.
    p = write_text(tmp_path / "c.txt", CAM_TEXT.format(depth="425.0 935.0").rstrip("\n")[:-3])  # "425.0 93"
    assert_value_error(lambda q: io.read_cam(q, convention="min_max"), p, line=12, match="must exceed")
    assert_value_error(io.read_cam, p, line=12, match="ambiguous")  # "auto" no longer guesses an interval
    assert io.read_cam(p, convention="min_interval").depth_interval == 93.0  # read as one on request
    p = write_text(tmp_path / "d.txt", CAM_TEXT.format(depth="425.0 9350.0").rstrip("\n")[:-3])  # "425.0 935"
    assert io.read_cam(p).depth_max == 935.0
    p = write_text(tmp_path / "p.txt", PAIR_TEXT.replace("2\n0\n", "2\n1 0 7.25").rstrip("\n")[:-1])
    assert io.read_pair(p)[-1] == (2, [(0, 7.2)])


def _tree(root: pathlib.Path) -> dict:
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


def test_staged_folder_moves_into_place_and_a_failure_leaves_the_target_as_it_was(tmp_path):
    target = tmp_path / "out"
    (tmp_path / ".out.partial").mkdir()
    (tmp_path / ".out.partial" / "stale.txt").write_text("from a killed run")
    with io.staged_folder(target) as staged:
        assert staged == tmp_path / ".out.partial" and not any(staged.iterdir())  # the stale copy is gone
        (staged / "sub").mkdir()
        (staged / "sub" / "a.txt").write_text("1")
    assert _tree(target) == {"sub/a.txt": "1"} and sorted(p.name for p in tmp_path.iterdir()) == ["out"]

    # a non-empty target: staged files move over it, files only the target has stay
    (target / "mine.txt").write_text("keep")
    with io.staged_folder(target) as staged:
        (staged / "sub").mkdir()
        (staged / "sub" / "a.txt").write_text("2")
    assert _tree(target) == {"mine.txt": "keep", "sub/a.txt": "2"}

    with pytest.raises(RuntimeError, match="boom"):
        with io.staged_folder(target) as staged:
            (staged / "sub").mkdir()
            (staged / "sub" / "a.txt").write_text("3")
            raise RuntimeError("boom")
    assert _tree(target) == {"mine.txt": "keep", "sub/a.txt": "2"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]

    with io.staged_folder(target, replace=True) as staged:
        (staged / "b.txt").write_text("4")
    assert _tree(target) == {"b.txt": "4"}


def test_write_atomically_keeps_the_extension_and_leaves_no_temporary(tmp_path):
    seen = []

    def write(p):
        seen.append(p)
        io.write_image(p, np.full((2, 3, 3), 7, np.uint8))

    io.write_atomically(tmp_path / "deep" / "x.png", write)
    assert seen == [tmp_path / "deep" / ".x.partial.png"]
    assert [p.name for p in (tmp_path / "deep").iterdir()] == ["x.png"]
    np.testing.assert_array_equal(io.read_image(tmp_path / "deep" / "x.png"), 7)


def test_a_jpeg_the_decoder_only_warns_about_is_an_error_naming_the_file(tmp_path, capfd):
    rng = np.random.default_rng(0)
    good = tmp_path / "good.jpg"
    io.write_image(good, (rng.random((48, 64, 3)) * 255).astype(np.uint8))
    data = bytearray(good.read_bytes())
    flipped = tmp_path / "flipped.jpg"  # 40 bytes of the entropy-coded data inverted
    for i in rng.choice(np.arange(len(data) // 2, len(data) - 2), 40, replace=False):
        data[i] ^= 0xFF
    flipped.write_bytes(bytes(data))
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(good.read_bytes()[: len(data) * 3 // 4])
    assert cv2.imread(str(flipped)) is not None  # OpenCV alone decodes it: the damage is only a warning
    capfd.readouterr()
    with pytest.raises(ValueError, match=rf"{re.escape(str(flipped))}: the JPEG decoder reports damaged data "
                                         r"\(Corrupt JPEG data: "):
        io.read_image(flipped)
    with pytest.raises(ValueError, match=rf"{re.escape(str(cut))}: cannot decode image"):
        io.read_image(cut)  # cut short: imdecode gives up (imread would warn and pad it with grey)
    assert io.read_image(good).shape == (48, 64, 3)
    assert capfd.readouterr().err == ""  # the warnings became the errors, not noise on stderr
