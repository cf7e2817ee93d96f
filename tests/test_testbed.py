"""The synthetic testbed (configs/synthetic_testbed.py): its coarse search is posed like DTU's.

The 1/8-scale epipolar segment of a reference pixel over the depth range, to its best source,
is measured on the testbed's rig and on the real DTU scan24 cameras (../shared), and printed.
"""

import dataclasses

import numpy as np
import pytest
from conftest import REPO_ROOT, shared_path

from ds_pmnet_jax import geometry
from ds_pmnet_jax.config import load_config
from ds_pmnet_jax.data import io, synthetic


def _median_segments(K, E, depth_ranges, pairs, width, height):
    """Per reference view: the median over a grid of its pixels of the 1/8-scale segment length
    to the best source, in 1/8-scale pixels."""
    w8, h8 = width / 8, height / 8
    pixels = (geometry.pixel_grid(8, 8, dtype=np.float64).reshape(-1, 2) + 0.5) * np.array([w8 / 8, h8 / 8])
    out = []
    for ref, sources in pairs:
        src = sources[0][0]
        lengths = geometry.epipolar_segment_lengths(
            geometry.intrinsics_at_level(np.asarray(K[ref], np.float64), 1), np.asarray(E[ref], np.float64),
            geometry.intrinsics_at_level(np.asarray(K[src], np.float64), 1), np.asarray(E[src], np.float64),
            depth_ranges[ref], pixels)
        out.append(float(np.median(lengths)))
    return np.asarray(out)


def _testbed_segments(syn):
    scene_cfg = dataclasses.replace(syn.scene_config(), supersample=1)  # geometry only
    segs = []
    for k in range(3):
        scene = synthetic.make_scene(dataclasses.replace(scene_cfg, seed=synthetic.scene_seed(syn.seed, k)))
        segs.append(_median_segments(scene.K, scene.E, [scene.depth_range] * len(scene.E), scene.pairs,
                                     syn.width, syn.height))
    return np.concatenate(segs)


def test_epipolar_segment_closed_form():
    """A pure sideways baseline b: the segment is f b (1/d_min - 1/d_max) pixels long."""
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    E_src = np.eye(4)
    E_src[0, 3] = -0.5
    lengths = geometry.epipolar_segment_lengths(K, np.eye(4), K, E_src, (2.0, 8.0),
                                                np.array([[10.0, 5.0], [40.0, 30.0]]))
    np.testing.assert_allclose(lengths, 100.0 * 0.5 * (1 / 2.0 - 1 / 8.0), rtol=1e-12)


def test_testbed_coarse_segment_is_within_dtu_range():
    root = shared_path("data", "dtu_scan24")
    cams = [io.read_cam(root / "cams" / f"{i:08d}_cam.txt") for i in range(49)]
    dtu = _median_segments([c.intrinsic for c in cams], [c.extrinsic for c in cams],
                           [(c.depth_min, c.depth_max) for c in cams], io.read_pair(root / "pair.txt"), 800, 600)
    dtu_frac = dtu / (800 / 8)
    testbed = load_config(REPO_ROOT / "configs" / "synthetic_testbed.py").data.synthetic
    old = load_config(REPO_ROOT / "configs" / "synthetic_cpu.py").data.synthetic
    ours, before = _testbed_segments(testbed), _testbed_segments(old)
    ours_frac, before_frac = ours / (testbed.width / 8), before / (old.width / 8)
    print(f"\n1/8-scale epipolar segment (median per view; px, fraction of the 1/8 width):"
          f"\n  DTU scan24 800x600:         {np.median(dtu):5.1f} px [{dtu.min():.1f}, {dtu.max():.1f}]"
          f"  {np.median(dtu_frac):.3f} [{dtu_frac.min():.3f}, {dtu_frac.max():.3f}]"
          f"\n  testbed {testbed.height}x{testbed.width}:          {np.median(ours):5.1f} px [{ours.min():.1f}, "
          f"{ours.max():.1f}]  {np.median(ours_frac):.3f} [{ours_frac.min():.3f}, {ours_frac.max():.3f}]"
          f"\n  synthetic_cpu {old.height}x{old.width}:    {np.median(before):5.1f} px [{before.min():.1f}, "
          f"{before.max():.1f}]  {np.median(before_frac):.3f} [{before_frac.min():.3f}, {before_frac.max():.3f}]")
    assert 26.0 < np.median(dtu) < 31.0  # the figure the testbed is matched to
    # The rig sets the fraction of the image the search spans; the pixel count also scales with
    # the resolution, which the CPU budget sets (96 x 128: 4 to 6 px at 1/8 scale).
    assert dtu_frac.min() <= np.median(ours_frac) <= dtu_frac.max()
    assert not dtu_frac.min() <= np.median(before_frac) <= dtu_frac.max()
    assert np.median(ours) > np.median(before)


def test_testbed_scenes_vary_in_exposure_and_hold_out_their_validation_scenes():
    syn = load_config(REPO_ROOT / "configs" / "synthetic_testbed.py").data.synthetic
    assert syn.num_train_scenes >= 100 and syn.num_val_scenes >= 8
    cfg = dataclasses.replace(syn.scene_config(), supersample=1, seed=synthetic.scene_seed(syn.seed, 0))
    plain = synthetic.make_scene(dataclasses.replace(cfg, exposure_jitter=0.0))
    jittered = synthetic.make_scene(cfg)
    # The same content and cameras; each view's brightness scaled by its own gain within +-25 %.
    np.testing.assert_array_equal(plain.depths, jittered.depths)
    lit = plain.images.astype(np.float64).reshape(len(plain.E), -1)
    ratio = jittered.images.astype(np.float64).reshape(len(plain.E), -1).sum(1) / lit.sum(1)
    assert np.all(ratio > np.exp(-0.25) - 0.02) and np.all(ratio < np.exp(0.25) + 0.02)
    assert np.ptp(ratio) > 0.05
    train_seeds = {synthetic.scene_seed(syn.seed, k) for k in range(syn.num_train_scenes)}
    val_seeds = {synthetic.scene_seed(syn.seed + 1, k) for k in range(syn.num_val_scenes)}
    assert not train_seeds & val_seeds


def test_a_changed_generator_setting_is_not_served_old_scenes(tmp_path):
    from ds_pmnet_jax import train as train_lib

    cfg = load_config(REPO_ROOT / "configs" / "synthetic_testbed.py",
                      ["data.synthetic.num_train_scenes=1", "data.synthetic.num_val_scenes=0",
                       "data.synthetic.height=32", "data.synthetic.width=40", "data.synthetic.num_views=3",
                       "data.synthetic.supersample=1"])
    train_lib._generate_synthetic(tmp_path, cfg, progress=False)
    train_lib._generate_synthetic(tmp_path, cfg, progress=False)  # the same settings: reused
    changed = load_config(REPO_ROOT / "configs" / "synthetic_testbed.py",
                          ["data.synthetic.num_train_scenes=1", "data.synthetic.num_val_scenes=0",
                           "data.synthetic.height=32", "data.synthetic.width=40", "data.synthetic.num_views=3",
                           "data.synthetic.supersample=1", "data.synthetic.view_spacing_deg=5.0"])
    with pytest.raises(ValueError, match="view_spacing_deg"):
        train_lib._generate_synthetic(tmp_path, changed, progress=False)


def _fake_run(workdir, root, synthetic_settings, lasts):
    """A workdir as train.py leaves it: config.json naming ``root``, and validations in metrics.jsonl."""
    import json

    workdir.mkdir(parents=True)
    cfg = {"model": {"propagation": "plane_flow", "perturbation": "laplace"},
           "data": {"root": str(root), "synthetic": synthetic_settings}}
    (workdir / "config.json").write_text(json.dumps(cfg))
    records = [{"step": 10 * (i + 1), "train/loss": 1.0, "time": float(i)} for i in range(2)]
    records += [{"step": 10 * (i + 1), "time": 2.0 + i, **val} for i, val in enumerate(lasts)]  # at 10, 20
    (workdir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def test_testbed_report_priors_and_seed_rows(tmp_path, capsys):
    # scripts/testbed_report.py: the constant prior against its closed form on a generated scene
    # (validation = the training scene), seed rows as mean +- sample sd, the within-1 % ratio to
    # the per-pixel prior, and runs on different data refused.
    from conftest import script_module

    report = script_module("testbed_report")
    scene = synthetic.make_scene(synthetic.SceneConfig(height=24, width=32, num_views=2, seed=3, supersample=1))
    root = tmp_path / "data"
    for split in ("train", "val"):
        synthetic.write_scene(scene, root / split / "s0")
    ts, gts = [], []
    for v in range(2):
        gt = io.read_pfm(root / "train" / "s0" / "depth_gt" / f"{v:08d}.pfm").astype(np.float64)
        cam = io.read_cam(root / "train" / "s0" / "cams" / f"{v:08d}_cam.txt")
        dmin, dmax = cam.depth_min, cam.depth_max
        ok = (gt >= dmin) & (gt <= dmax)
        ts.append(geometry.depth_to_t(gt[ok], dmin, dmax))
        gts.append((gt[ok], dmin, dmax))
    t_const = np.median(np.concatenate(ts))
    err = np.concatenate([np.abs(geometry.t_to_depth(t_const, lo, hi) - g) for g, lo, hi in gts])
    priors = report.prior_metrics(root)
    const = next(v for k, v in priors.items() if k.startswith("constant t prior"))
    np.testing.assert_allclose(const["mae"], err.mean(), rtol=1e-5)

    settings = {"seed": 0, "height": 24}
    rows = {"full": [(0.40, 30.0), (0.42, 28.0), (0.44, 26.0)], "baseline": [(0.50, 20.0), (0.52, 24.0)]}
    for name, values in rows.items():
        for seed, (mae, within) in enumerate(values):
            _fake_run(tmp_path / f"{name}_seed{seed}", root, settings,
                      [{"val/mae": 9.0, "val/absrel": 0.5, "val/rel<0.01": 1.0, "val/rel<0.05": 2.0},
                       {"val/mae": mae, "val/absrel": mae / 4, "val/rel<0.01": within, "val/rel<0.05": 50.0}])
    runs = [report.run_records(tmp_path / f"{n}_seed{s}") for n, v in rows.items() for s in range(len(v))]
    groups = report.seed_groups(runs)
    assert groups["full"]["seeds"] == 3 and groups["baseline"]["seeds"] == 2
    np.testing.assert_allclose(groups["full"]["val/mae"], (0.42, 0.02), rtol=1e-12)
    np.testing.assert_allclose(groups["baseline"]["val/rel<0.01"], (22.0, np.sqrt(8.0)), rtol=1e-12)
    text = report.seed_table(runs, prior_within=2.0)
    assert "| full | 3 | 0.4200 ± 0.0200 |" in text and "| 14.0x |" in text  # 28 / 2
    assert "| baseline | +0.0900 (0.0200) | -6.00 (2.83) |" in text
    # --at-step: the validation at that step stands for the last (the fake validations are at
    # steps 10 and 20, so ignoring it would give the step-20 one).
    at10 = report.run_records(tmp_path / "full_seed1", at_step=10)
    assert at10["last"]["val/mae"] == 9.0 and at10["steps"] == 10
    assert report.run_records(tmp_path / "full_seed1", at_step=20)["last"]["val/mae"] == 0.42
    with pytest.raises(ValueError, match="no validation at step 100"):
        report.run_records(tmp_path / "full_seed1", at_step=100)
    _fake_run(tmp_path / "other", tmp_path / "elsewhere", settings, [{"val/mae": 1.0}])
    assert report.main([str(tmp_path / "full_seed0"), str(tmp_path / "other")]) == 2
    assert "did not train on the same data" in capsys.readouterr().err
