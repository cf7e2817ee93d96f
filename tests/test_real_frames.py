"""Held-out real frames: the view-id split, the metrics of the real-frames report, calibration."""


import numpy as np
import pytest
from conftest import script_module, shared_path

from ds_pmnet_jax import metrics
from ds_pmnet_jax.data import io, layouts


def test_parse_view_ids():
    assert layouts.parse_view_ids("0-3") == [0, 1, 2, 3]
    assert layouts.parse_view_ids("0-1, 5,7-8") == [0, 1, 5, 7, 8]
    for bad in ("", "a-3", "5-2", "-1", "3-"):
        with pytest.raises(ValueError, match="view ids"):
            layouts.parse_view_ids(bad)


def test_a_view_id_split_of_one_scene_never_mixes_its_parts():
    scene = shared_path("data", "dvmvs_hololens")
    train = layouts.TestFolderDataset(scene, num_views=5, view_ids="0-59", require_gt=True)
    val = layouts.TestFolderDataset(scene, num_views=5, view_ids="65-83", require_gt=True)
    assert [r for _, r in train.items()] == list(range(60))
    assert [r for _, r in val.items()] == list(range(65, 84))
    assert all(set(train.view_ids(i)) <= set(range(60)) for i in range(len(train)))
    assert all(set(val.view_ids(i)) <= set(range(65, 84)) for i in range(len(val)))
    # Without the split, some of the held-out references use training frames as sources.
    whole = layouts.TestFolderDataset(scene, num_views=5, require_gt=True)
    assert any(min(whole.view_ids(i)) < 65 for i in range(65, 84))


def test_delta_threshold_matches_numpy():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 5, 1000)
    pred = gt * rng.uniform(0.6, 1.6, 1000)
    pred[:10] = -1.0  # a non-positive prediction is a miss
    gt[10:20] = 0.0  # no GT
    m = metrics.depth_metrics(pred, gt, delta_thresholds=(1.25,))
    ok = gt > 0
    ratio = np.maximum(pred[ok] / gt[ok], gt[ok] / pred[ok])
    ratio[pred[ok] <= 0] = np.inf
    assert m["delta<1.25"] == pytest.approx(100 * np.mean(ratio < 1.25))


def test_reliability_of_a_hand_made_and_a_calibrated_predictor():
    prob = np.array([0.05, 0.05, 0.05, 0.05, 0.95, 0.95])
    hit = np.array([True, False, False, False, True, True])
    table = metrics.reliability(prob, hit, num_bins=10)
    assert table["bins"][0]["count"] == 4 and table["bins"][0]["frequency"] == 0.25
    assert table["bins"][9]["count"] == 2 and table["bins"][9]["frequency"] == 1.0
    assert table["bins"][5]["count"] == 0 and np.isnan(table["bins"][5]["frequency"])
    assert table["ece"] == pytest.approx(4 / 6 * 0.20 + 2 / 6 * 0.05)
    rng = np.random.default_rng(1)
    p = rng.uniform(size=200_000)
    assert metrics.reliability(p, rng.uniform(size=p.size) < p)["ece"] < 0.01
    assert metrics.reliability(p, rng.uniform(size=p.size) < p ** 2)["ece"] > 0.1


def test_priors_are_fitted_on_the_prior_frames_only():
    scene = shared_path("data", "dvmvs_hololens")
    report = script_module("real_frames_report")
    constant, per_pixel = report.prior_maps(scene, "0-3")
    depths = np.stack([io.read_pfm(scene / "depth_gt" / f"{i:08d}.pfm") for i in range(4)]).astype(np.float64)
    valid = depths > 0
    assert constant == pytest.approx(np.median(depths[valid]))
    count = valid.sum(0)
    expect = np.where(count > 0, np.where(valid, depths, 0).sum(0) / np.maximum(count, 1), constant)
    np.testing.assert_allclose(per_pixel, expect)
    rows = report.evaluate_prior(constant, scene, "65-66")
    gt = io.read_pfm(scene / "depth_gt" / "00000065.pfm").astype(np.float64)
    ok = gt > 0
    assert rows[0]["ref_id"] == 65
    assert rows[0]["absrel"] == pytest.approx(np.mean(np.abs(constant - gt[ok]) / gt[ok]))
