"""Tests of ds_pmnet_jax.metrics: depth-map errors by hand, the DTU protocol against a brute-force
NumPy implementation (pairwise distances, sequential pruning loop) and against hand-made
ObsMask/Plane .mat files with a known answer, Tanks & Temples precision/recall by brute force
and by hand, and the summary tables."""

import csv
import io
import math

import numpy as np
import pytest
import scipy.io
import trimesh

from ds_pmnet_jax import metrics as M

# ---------------------------------------------------------------------------------------------
# Brute-force references (no KD-tree)
# ---------------------------------------------------------------------------------------------


def _bf_nn(queries, targets, chunk=256):
    """Nearest-neighbour distance by full pairwise distances, in chunks of queries."""
    out = np.empty(len(queries))
    for s in range(0, len(queries), chunk):
        diff = queries[s:s + chunk, None, :] - targets[None, :, :]
        out[s:s + chunk] = np.sqrt((diff**2).sum(-1).min(axis=1))
    return out


def _bf_downsample(points, radius, seed):
    """DTUeval-python's loop: shuffle, then each surviving point removes its neighbours."""
    p = points[np.random.default_rng(seed).permutation(len(points))]
    removed = np.zeros(len(p), bool)
    keep = []
    for i in range(len(p)):
        if removed[i]:
            continue
        keep.append(i)
        removed |= np.sqrt(((p - p[i]) ** 2).sum(-1)) <= radius
    return p[keep]


def _bf_dtu(data, stl, obs_mask, bb, res, plane, radius, max_dist, patch, seed):
    down = _bf_downsample(data, radius, seed) if radius else data
    bb = bb.astype(np.float32)
    data_in, data_obs = [], []
    for p in down:
        if not all(bb[0, a] - patch <= p[a] < bb[1, a] + 2 * patch for a in range(3)):
            continue
        data_in.append(p)
        g = [int(np.round((p[a] - bb[0, a]) / res)) for a in range(3)]
        if all(0 <= g[a] < obs_mask.shape[a] for a in range(3)) and obs_mask[g[0], g[1], g[2]]:
            data_obs.append(p)
    data_in, data_obs = np.array(data_in), np.array(data_obs)
    above = np.array([s[0] * plane[0] + s[1] * plane[1] + s[2] * plane[2] + plane[3] > 0 for s in stl])
    d2s = _bf_nn(data_obs, stl)
    s2d = _bf_nn(stl[above], data_in)
    acc = d2s[d2s < max_dist].mean()
    comp = s2d[s2d < max_dist].mean()
    return {"acc": acc, "comp": comp, "overall": (acc + comp) / 2, "num_down": len(down),
            "num_in_bb": len(data_in), "num_in_obs": len(data_obs), "num_stl_above": int(above.sum())}, down


@pytest.fixture(scope="module")
def random_dtu_case():
    """~10^4 clustered data points around a 10^3 box, 8000 STL points, a random obs grid and plane."""
    rng = np.random.default_rng(0)
    centres = rng.uniform(-3, 13, (400, 3))
    data = centres[rng.integers(0, 400, 10_000)] + rng.normal(0, 0.4, (10_000, 3))
    stl = rng.uniform(0, 10, (8000, 3))
    obs_mask = rng.random((11, 11, 11)) < 0.5
    bb = np.array([[0, 0, 0], [10, 10, 10]], np.float64)
    normal = rng.normal(size=3)
    plane = np.append(normal, -normal @ np.array([5.0, 5.0, 5.0]))
    return data, stl, obs_mask, bb, 1.0, plane


# ---------------------------------------------------------------------------------------------
# DTU
# ---------------------------------------------------------------------------------------------


def test_downsample_equals_sequential_loop(random_dtu_case):
    data = random_dtu_case[0]
    expected = _bf_downsample(data, 0.5, seed=3)
    for chunk_size in (1_000_000, 1234):  # one chunk, and the cross-chunk path
        got = M.downsample(data, 0.5, seed=3, chunk_size=chunk_size)
        np.testing.assert_array_equal(got, expected)
    assert 0.3 * len(data) < len(expected) < 0.9 * len(data)  # the pruning really prunes
    # No two kept points within the radius; every dropped point has a kept one within it.
    d = np.sqrt(((expected[:, None] - expected[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.5
    assert _bf_nn(data, expected).max() <= 0.5


def test_dtu_metrics_equal_brute_force(random_dtu_case):
    data, stl, obs_mask, bb, res, plane = random_dtu_case
    kwargs = dict(downsample_density=0.5, max_dist=1.0, patch=1.5, seed=7)
    got = M.dtu_accuracy_completeness(data, stl, obs_mask, bb, res, plane, **kwargs)
    expected, _ = _bf_dtu(data, stl, obs_mask, bb, res, plane, 0.5, 1.0, 1.5, 7)
    print({k: got[k] for k in ("acc", "comp", "overall", "num_down", "num_in_bb", "num_in_obs")})
    for key in ("acc", "comp", "overall"):
        assert abs(got[key] - expected[key]) < 1e-6
    for key in ("num_down", "num_in_bb", "num_in_obs", "num_stl_above"):
        assert got[key] == expected[key]
    # The case exercises every branch: pruning, BB, mask, plane and the max_dist cut.
    assert got["num_down"] < len(data) and got["num_in_bb"] < got["num_down"]
    assert got["num_in_obs"] < got["num_in_bb"] and 0 < got["num_stl_above"] < len(stl)
    assert 0.2 < got["acc_inlier_fraction"] < 1.0 and 0.2 < got["comp_inlier_fraction"] < 1.0
    # Without downsampling as well.
    got = M.dtu_accuracy_completeness(data, stl, obs_mask, bb, res, plane, downsample_density=None,
                                      max_dist=1.0, patch=1.5)
    expected, _ = _bf_dtu(data, stl, obs_mask, bb, res, plane, None, 1.0, 1.5, 0)
    assert abs(got["overall"] - expected["overall"]) < 1e-6 and got["num_down"] == len(data)


def _write_dtu_files(root, scan, obs_mask, bb, res, plane, stl):
    (root / "ObsMask").mkdir(parents=True)
    (root / "Points" / "stl").mkdir(parents=True)
    scipy.io.savemat(root / "ObsMask" / f"ObsMask{scan}_10.mat",
                     {"ObsMask": obs_mask.astype(np.uint8), "BB": bb, "Res": np.array([[res]])})
    scipy.io.savemat(root / "ObsMask" / f"Plane{scan}.mat", {"P": np.asarray(plane, float).reshape(4, 1)})
    trimesh.PointCloud(stl).export(root / "Points" / "stl" / f"stl{scan:03d}_total.ply")


def test_dtu_obsmask_bb_plane_known_answer(tmp_path):
    """Hand-placed points: which are in the BB, the mask and above the plane, and their NN distances,
    are worked out in the comments."""
    obs_mask = np.zeros((10, 10, 10), bool)
    obs_mask[0, 0, 0] = obs_mask[1, 0, 0] = obs_mask[8, 8, 8] = True
    bb = np.array([[0.0, 0, 0], [90, 90, 90]])  # Res 10; BB test: [-60, 90 + 120) per axis
    plane = [0, 0, 1, 10]  # above: z > -10
    data = np.array([
        [1, 1, 1],      # d1 cell (0,0,0) in mask
        [11, 1, 1],     # d2 cell (1,0,0) in mask
        [80, 80, 80],   # d3 cell (8,8,8) in mask, but > 20 from every STL point
        [40, 40, 40],   # d4 in BB, cell (4,4,4) not in mask
        [-30, 1, 1],    # d5 in BB, cell -3 outside the grid
        [1, 1, 150],    # d6 in BB only thanks to the 2 * patch upper margin; cell 15 outside
        [1, 1, 250],    # d7 outside the BB
        [-61, 1, 1],    # d8 outside the BB
        [20, 20, -40],  # d9 in BB, outside the grid
    ], float)
    stl = np.array([
        [1, 1, 4],      # s1: d1 at 3
        [11, 1, 6],     # s2: d2 at 5
        [40, 40, 47],   # s3: d4 at 7 (completeness uses BB points, mask or not)
        [-30, 1, 9],    # s4: d5 at 8
        [1, 1, 138],    # s5: d6 at 12
        [20, 20, -42],  # s6: below the plane (d9 at 2 would count otherwise)
        [60, 1, 1],     # s7: above, but 49 from d2: left out by max_dist
    ], float)
    _write_dtu_files(tmp_path, 24, obs_mask, bb, 10.0, plane, stl)
    loaded = M.load_dtu_eval_data(24, tmp_path)
    np.testing.assert_array_equal(loaded["obs_mask"], obs_mask)
    np.testing.assert_array_equal(loaded["stl_points"], stl)
    assert loaded["res"] == 10.0 and loaded["bb"].dtype == np.float32
    np.testing.assert_array_equal(loaded["plane"], plane)
    got = M.dtu_accuracy_completeness(data, **loaded)  # default 0.2 mm density: all points kept
    # acc: d1 -> s1 3, d2 -> s2 5 (d3 at 65.5 is cut); comp: s1..s5 at 3, 5, 7, 8, 12 (s7 cut).
    assert got["acc"] == pytest.approx(4.0, abs=1e-12)
    assert got["comp"] == pytest.approx(7.0, abs=1e-12)
    assert got["overall"] == pytest.approx(5.5, abs=1e-12)
    assert (got["num_data"], got["num_down"], got["num_in_bb"], got["num_in_obs"]) == (9, 9, 7, 3)
    assert (got["num_stl"], got["num_stl_above"]) == (7, 6)
    assert got["acc_inlier_fraction"] == pytest.approx(2 / 3)
    assert got["comp_inlier_fraction"] == pytest.approx(5 / 6)


def test_load_dtu_eval_data_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        M.load_dtu_eval_data(1, tmp_path)
    _write_dtu_files(tmp_path, 1, np.ones((2, 2, 2), bool), np.zeros((2, 3)), 1.0, [0, 0, 1, 0], np.zeros((3, 3)))
    scipy.io.savemat(tmp_path / "ObsMask" / "ObsMask1_10.mat", {"ObsMask": np.ones((2, 2, 2))})
    with pytest.raises(ValueError, match=r"ObsMask1_10\.mat.*'BB'"):
        M.load_dtu_eval_data(1, tmp_path)


# ---------------------------------------------------------------------------------------------
# Depth maps
# ---------------------------------------------------------------------------------------------


def test_depth_metrics_by_hand():
    pred = np.array([[1.0, 2.0], [3.0, 4.0], [np.nan, 5.0]])
    gt = np.array([[1.1, 2.0], [0.0, 4.5], [3.0, 5.05]])
    # Valid: (0,0) err -0.1, (0,1) 0, (1,1) -0.5, (2,1) -0.05 ((1,0) has no GT, (2,0) pred NaN).
    m = M.depth_metrics(pred, gt, abs_thresholds=(0.06, 0.2), rel_thresholds=(0.01, 0.1))
    assert m["num_valid"] == 4
    assert m["mae"] == pytest.approx((0.1 + 0 + 0.5 + 0.05) / 4)
    assert m["rmse"] == pytest.approx(math.sqrt((0.01 + 0 + 0.25 + 0.0025) / 4))
    assert m["absrel"] == pytest.approx((0.1 / 1.1 + 0 + 0.5 / 4.5 + 0.05 / 5.05) / 4)
    assert m["abs<0.06"] == 50.0 and m["abs<0.2"] == 75.0   # {0, 0.05}; {0.1, 0, 0.05}
    assert m["rel<0.01"] == 50.0 and m["rel<0.1"] == 75.0   # {0, 0.0099}; {0.0909, 0, 0.0099}
    mask = np.array([[True, False], [True, True], [True, True]])
    m = M.depth_metrics(pred, gt, mask, rel_thresholds=())
    assert m["num_valid"] == 3 and m["mae"] == pytest.approx((0.1 + 0.5 + 0.05) / 3)
    assert set(m) == {"mae", "rmse", "absrel", "num_valid"}
    empty = M.depth_metrics(pred, np.zeros_like(gt), abs_thresholds=(2,))
    assert empty["num_valid"] == 0 and math.isnan(empty["mae"]) and math.isnan(empty["abs<2"])


# ---------------------------------------------------------------------------------------------
# Tanks & Temples
# ---------------------------------------------------------------------------------------------


def test_tanks_precision_recall():
    pred = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0]], float)
    gt = np.array([[0, 0, 0.05], [1.2, 0, 0], [10, 0, 0], [20, 0, 0]], float)
    r = M.tanks_precision_recall(pred, gt, 0.1)
    assert r["precision"] == pytest.approx(1 / 3) and r["recall"] == pytest.approx(1 / 4)
    assert r["fscore"] == pytest.approx(2 / 7)  # 2 (1/12) / (7/12)
    rng = np.random.default_rng(1)
    pred, gt = rng.uniform(0, 1, (2000, 3)), rng.uniform(0, 1, (1500, 3))
    r = M.tanks_precision_recall(pred, gt, 0.05)
    p = np.mean(_bf_nn(pred, gt) < 0.05)
    q = np.mean(_bf_nn(gt, pred) < 0.05)
    assert r["precision"] == p and r["recall"] == q and r["fscore"] == pytest.approx(2 * p * q / (p + q))
    assert 0.1 < p < 0.9
    assert M.tanks_precision_recall(np.zeros((0, 3)), gt, 0.05) == {"precision": 0.0, "recall": 0.0, "fscore": 0.0}


# ---------------------------------------------------------------------------------------------
# Summary tables
# ---------------------------------------------------------------------------------------------


def test_summary_table_and_files(tmp_path):
    rows = [{"scan": "scan1", "acc": 0.5, "comp": 0.25, "n": 10},
            {"scan": "scan2", "acc": 0.3, "comp": float("nan"), "n": 20},
            {"scan": "scan3", "acc": 0.1, "n": 30}]
    csv_text, md_text = M.summary_table(rows, ["scan", "acc", "comp", "n"])
    table = list(csv.reader(io.StringIO(csv_text)))
    assert table[0] == ["scan", "acc", "comp", "n"]
    assert table[1] == ["scan1", "0.5", "0.25", "10"] and table[3] == ["scan3", "0.1", "", "30"]
    assert table[-1][0] == "mean" and len(table) == 5
    assert float(table[-1][1]) == pytest.approx(0.3) and float(table[-1][2]) == 0.25  # NaN and missing skipped
    assert float(table[-1][3]) == 20.0
    lines = md_text.strip().split("\n")
    assert lines[0] == "| scan | acc | comp | n |" and len(lines) == 6
    assert lines[-1] == "| mean | 0.3000 | 0.2500 | 20.0000 |"
    csv_path, md_path = M.write_summary(rows, tmp_path / "out", keys=["scan", "acc", "comp", "n"])
    assert csv_path.read_text() == csv_text and md_path.read_text() == md_text
    csv_path, _ = M.write_summary(rows, tmp_path / "auto")
    assert csv_path.read_text().split("\n")[0] == "scan,acc,comp,n"


def _isotonic_min_max(y):
    """The isotonic fit by its min-max formula, ``max_{j<=i} min_{k>=i} mean(y[j..k])`` (O(n^3))."""
    n = len(y)
    return np.array([max(min(np.mean(y[j:k + 1]) for k in range(i, n)) for j in range(i + 1)) for i in range(n)])


def test_isotonic_recalibration_is_the_least_squares_monotone_fit():
    # By hand: the violator pair (1 at 0.1, 0 at 0.2) pools to 0.5, kept at both ends; the tie at
    # 0.3 is one block (0.5).
    knots, values = M.fit_isotonic([0.1, 0.2, 0.3, 0.3], [True, False, True, False])
    np.testing.assert_allclose(knots, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(values, [0.5, 0.5, 0.5])
    # Against the min-max formula on random outcomes at distinct predictions.
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = np.sort(rng.random(25))
        y = rng.random(25) < p
        knots, values = M.fit_isotonic(p, y)
        np.testing.assert_allclose(M.apply_isotonic(p, knots, values), _isotonic_min_max(y.astype(float)),
                                   atol=1e-12)
    # Overconfident predictions (the event happens at a quarter of the stated rate): a map fitted
    # on one half recalibrates the other half, whose ECE falls below 0.02.
    p = rng.random(40000)
    y = rng.random(40000) < p / 4
    knots, values = M.fit_isotonic(p[:20000], y[:20000])
    before = M.reliability(p[20000:], y[20000:])["ece"]
    after = M.reliability(M.apply_isotonic(p[20000:], knots, values), y[20000:])["ece"]
    assert before > 0.3 and after < 0.02, (before, after)
