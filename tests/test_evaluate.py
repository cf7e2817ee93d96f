"""Tests of ds_pmnet_jax.inference and ds_pmnet_jax.evaluate (the evaluate.py CLI).

Small and fast: procedural scenes from ``ds_pmnet_jax.data.synthetic`` at 64x80 (exact GT
depth), PatchmatchNet with the paper weights (``../shared/reference/patchmatchnet``, converted
with numpy only). Every scene here has the same input shape, so the forward compiles once (and
twice more in each of the two tests of the models' XLA options).

References: the outputs on disk are compared with an independent route to the same numbers --
``TestFolderDataset`` samples run through the forward with the documented key
``fold_in(key(seed), view_id)``, ``fusion.fuse`` on those in-memory maps, the pictures
recomputed with ``viz`` and MAE/RMSE written out in numpy.

The slow test runs the PatchmatchNet issue's acceptance check on the real DTU scan24 (800x600)
against the official run's per-view fusion masks, on 3 of its 49 views;
``benchmarks/bench_dtu_fused_cloud.py`` runs all 49 against the official fused cloud.
"""

import contextlib
import csv
import io as text_io
import json
import pathlib
import re
import shutil
import time

import cv2
import jax
import numpy as np
import pytest
from conftest import REPO_ROOT, shared_path

from ds_pmnet_jax import checkpoints, evaluate, fusion, inference, viz
from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax.data import io, layouts, synthetic
from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig, params_from_state_dict

CONFIG = str(REPO_ROOT / "configs" / "patchmatchnet_dtu_eval.py")
# Thresholds for 64x80 synthetic scenes (scene units, a depth range of ~2.5 to 8): the DTU
# preset's photo 0.8 / 3 consistent views would keep almost nothing at this size.
OVERRIDES = ["fusion.photo_threshold=0.3", "fusion.min_consistent=1", "abs_thresholds=(0.1, 0.2)"]


def _port_compiles() -> int:
    """How many executables the models' forwards hold in this process: the port's jitted forward
    (with its own options; every predictor with them shares it) and the stored programs that
    evaluate.py runs while the compilation cache is on (inference.STORED_RUNS)."""
    return (inference.make_predict_fn(PatchmatchNetConfig()).fn.func._cache_size()
            + sum(run._cache_size() for run in inference.STORED_RUNS.values()))
H, W = 64, 80


def _scene(root, name, num_views, seed):
    scene = synthetic.make_scene(synthetic.SceneConfig(height=H, width=W, num_views=num_views, seed=seed))
    return synthetic.write_scene(scene, pathlib.Path(root) / name), scene


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    with np.load(shared_path("reference", "patchmatchnet", "model_000007_weights.npz")) as f:
        variables = params_from_state_dict({k: f[k] for k in f.files})
    path = checkpoints.save_variables(tmp_path_factory.mktemp("ckpt") / "pmnet", variables, PatchmatchNetConfig())
    return path, variables


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    good, good_scene = _scene(root, "good", 5, 3)
    bad, _ = _scene(root, "bad", 8, 5)
    # Four kinds of bad input, one view each.
    (bad / "images" / "00000001.png").unlink()  # a missing view image
    gt = bad / "depth_gt" / "00000002.pfm"
    gt.write_bytes(gt.read_bytes()[:1000])  # a corrupt (truncated) GT PFM
    (bad / "cams" / "00000003_cam.txt").unlink()  # a missing cam
    (bad / "images" / "00000004.png").write_bytes(b"\x89PNG but not really")  # an unreadable image
    return {"root": root, "good": good, "good_scene": good_scene, "bad": bad}


@pytest.fixture(scope="module")
def first_run(weights, scenes, tmp_path_factory):
    """evaluate.py on both scenes (one call), as a user runs it."""
    out = tmp_path_factory.mktemp("eval")
    compiles_before = _port_compiles()
    start = time.perf_counter()
    said = text_io.StringIO()
    with contextlib.redirect_stdout(said):
        rc = evaluate.main(["--config", CONFIG, "--checkpoint", str(weights[0]), "--root", str(scenes["root"]),
                            "--scenes", "good,bad", "--out", str(out), "--no-progress", *OVERRIDES])
    seconds = time.perf_counter() - start
    print(said.getvalue())
    return {"rc": rc, "out": out, "seconds": seconds, "said": said.getvalue(),
            "compiles": _port_compiles() - compiles_before}


def _reference_maps(variables, scene_dir, view_ids, seed=0):
    """Depth and confidence of each view from TestFolderDataset samples and the documented key."""
    ds = layouts.TestFolderDataset(scene_dir, num_views=5)
    predict = inference.make_predict_fn(PatchmatchNetConfig())
    key = jax.random.key(seed)
    maps = {}
    for i in range(len(ds)):
        if ds.items()[i][1] not in view_ids:
            continue
        s = ds[i]
        out = predict(variables, s["images"][None], s["K"][None], s["E"][None], s["depth_range"][None],
                      jax.random.fold_in(key, s["ref_id"]))
        maps[s["ref_id"]] = {k: np.asarray(v[0]) for k, v in out.items()} | {"sample": s}
    return maps


def _png(path):
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert bgr is not None, path
    return bgr[..., ::-1]


def _read_report(out, scene):
    return json.loads((out / scene / "report.json").read_text())


def test_every_output_matches_an_independent_route(first_run, weights, scenes, capsys):
    assert first_run["rc"] == 0
    assert first_run["compiles"] <= 1  # one input shape -> one compilation for both scenes
    # and the user is told once, before it, naming the size (tqdm.write prints to stdout)
    compiling = [line for line in first_run["said"].splitlines() if "compiling" in line]
    assert compiling == [f"good view 0: compiling the model for {W}x{H} with 5 views..."], first_run["said"]
    out = first_run["out"] / "good"
    ids = list(range(5))
    ref = _reference_maps(weights[1], scenes["good"], ids)
    gt_scene = scenes["good_scene"]
    dmin, dmax = gt_scene.depth_range
    for vid in ids:
        paths = inference.view_output_paths(out, vid)
        depth, conf = io.read_pfm(paths["depth"]), io.read_pfm(paths["confidence"])
        assert depth.shape == conf.shape == (H, W)
        np.testing.assert_array_equal(depth, ref[vid]["depth"])
        np.testing.assert_array_equal(conf, ref[vid]["confidence"])
        assert not paths["uncertainty"].exists() and not paths["picture_flow"].exists()  # PatchmatchNet has neither
        # The cam written beside the maps is the scene's own, in full precision (native size: no scaling).
        cam, scene_cam = io.read_cam(paths["cam"]), io.read_cam(scenes["good"] / "cams" / f"{vid:08d}_cam.txt")
        np.testing.assert_array_equal(cam.intrinsic, scene_cam.intrinsic)
        np.testing.assert_array_equal(cam.extrinsic, scene_cam.extrinsic)
        assert (cam.depth_min, cam.depth_max) == (scene_cam.depth_min, scene_cam.depth_max)
        np.testing.assert_array_equal(io.read_image(paths["image"]), gt_scene.images[vid])
        # Pictures: right shape, and exactly what viz makes of the maps.
        for name in ("depth", "confidence", "error"):
            assert _png(paths[f"picture_{name}"]).shape == (H, W, 3), name
        np.testing.assert_array_equal(_png(paths["picture_depth"]), viz.colorize_depth(depth, dmin, dmax))
        np.testing.assert_array_equal(_png(paths["picture_confidence"]), viz.colorize_confidence(conf))
        gt = gt_scene.depths[vid]
        valid = (gt > 0) & (gt >= np.float32(dmin)) & (gt <= np.float32(dmax))
        np.testing.assert_array_equal(_png(paths["picture_error"]),
                                      viz.colorize_error(depth - gt, 0.02 * (dmax - dmin), valid=valid))

    # The fused cloud equals fusion.fuse on the in-memory maps with the overridden DTU preset.
    points, colors = fusion.read_ply(out / "fused.ply")
    scene_cams = {v: io.read_cam(scenes["good"] / "cams" / f"{v:08d}_cam.txt") for v in ids}
    cams = {v: (c.intrinsic, c.extrinsic) for v, c in scene_cams.items()}
    config = fusion.FusionConfig(1.0, 0.01, 1, 0.3, 10)
    expected = fusion.fuse({v: ref[v]["depth"] for v in ids}, {v: ref[v]["confidence"] for v in ids},
                           {v: gt_scene.images[v] for v in ids}, cams, gt_scene.pairs, config, progress=False)
    assert len(expected) > 1000
    assert len(points) == len(expected)
    np.testing.assert_array_equal(points, expected.points)
    np.testing.assert_array_equal(colors, expected.colors)

    # Depth metrics pooled over the scene's valid GT pixels, written out in numpy.
    preds = np.stack([ref[v]["depth"] for v in ids]).astype(np.float64)
    gts = np.stack([gt_scene.depths[v] for v in ids]).astype(np.float64)
    valid = (gts > 0) & (gts >= np.float32(dmin)) & (gts <= np.float32(dmax))
    err = preds[valid] - gts[valid]
    with open(first_run["out"] / "summary.csv") as f:
        rows = {r["scene"]: r for r in csv.DictReader(f)}
    good = rows["good"]
    assert int(good["num_valid"]) == valid.sum()
    np.testing.assert_allclose(float(good["mae"]), np.abs(err).mean(), rtol=1e-12)
    np.testing.assert_allclose(float(good["rmse"]), np.sqrt((err**2).mean()), rtol=1e-12)
    np.testing.assert_allclose(float(good["abs<0.1"]), 100 * (np.abs(err) < 0.1).mean(), rtol=1e-12)
    assert int(good["points"]) == len(expected) and int(good["done"]) == 5 and int(good["failed"]) == 0
    # The mean row averages the two scenes.
    assert list(rows) == ["good", "bad", "mean"]
    for key in ("mae", "points", "done"):
        np.testing.assert_allclose(float(rows["mean"][key]), (float(rows["good"][key]) + float(rows["bad"][key])) / 2)
    md = (first_run["out"] / "summary.md").read_text().splitlines()
    assert md[0].startswith("| scene |") and md[-1].startswith("| mean |") and len(md) == 5
    # The resolved config (checkpoint's model, overrides applied) is kept and loads back.
    resolved = config_lib.load_json(first_run["out"] / "eval_config.json")
    assert resolved.fusion == config and resolved.abs_thresholds == (0.1, 0.2) and resolved.num_views == 5
    assert resolved.model == PatchmatchNetConfig()


def test_bad_inputs_are_reported_and_the_rest_is_fused(first_run, scenes):
    out = first_run["out"] / "bad"
    report = _read_report(first_run["out"], "bad")
    failures = {(f["view_id"], f["stage"]): f for f in report["failures"]}
    bad = scenes["bad"]
    f = failures[(1, "load")]
    assert f["file"].endswith("images/00000001.jpg") and "image missing" in f["message"]
    f = failures[(3, "load")]
    assert f["file"] == str(bad / "cams" / "00000003_cam.txt") and f["message"] == "camera file missing"
    f = failures[(4, "load")]
    assert f["file"] == str(bad / "images" / "00000004.png") and "cannot decode image" in f["message"]
    f = failures[(2, "ground truth")]
    assert f["file"] == str(bad / "depth_gt" / "00000002.pfm") and "truncated" in f["message"]
    assert set(failures) == {(1, "load"), (3, "load"), (4, "load"), (2, "ground truth")}

    # Views 0, 2, 5, 6, 7 are done (view 2 without its error picture), with substitute sources.
    assert sorted(report["inferred"]) == [0, 2, 5, 6, 7]
    for vid in (0, 2, 5, 6, 7):
        assert inference.view_output_paths(out, vid)["depth"].is_file()
    assert not inference.view_output_paths(out, 2)["picture_error"].exists()
    assert inference.view_output_paths(out, 5)["picture_error"].is_file()
    for vid in (1, 3, 4):
        assert not inference.view_output_paths(out, vid)["depth"].exists()
    assert any("source 1 skipped" in n for n in report["notes"])
    pairs = dict(io.read_pair(bad / "pair.txt"))
    for ref_id, sources in pairs.items():
        if ref_id in (0, 2, 5, 6, 7) and any(s in (1, 3, 4) for s, _ in sources[:4]):
            assert any(n.startswith(f"view {ref_id}: source") for n in report["notes"]), ref_id

    # The good views are fused; the bad ones are reported as skipped by the fusion.
    per_view = report["fusion_per_view"]
    assert {int(v) for v, s in per_view.items() if s["status"] == "fused"} == {0, 2, 5, 6, 7}
    points, _ = fusion.read_ply(out / "fused.ply")
    assert len(points) == report["points"] == sum(s["kept"] for s in per_view.values()) > 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert sorted(metrics["per_view"]) == ["0", "5", "6", "7"]  # the corrupt GT of view 2 is left out


def test_second_run_skips_done_views_and_renders_missing_pictures(first_run, weights, scenes, capsys):
    out = first_run["out"]
    (out / "good" / "pictures" / "depth" / "00000003.png").unlink()
    depth_before = io.read_pfm(out / "good" / "depth_est" / "00000001.pfm")
    mtime = (out / "good" / "depth_est" / "00000001.pfm").stat().st_mtime_ns
    start = time.perf_counter()
    rc = evaluate.main(["--config", CONFIG, "--checkpoint", str(weights[0]), "--scene", str(scenes["good"]),
                        "--out", str(out), "--no-progress", *OVERRIDES])
    seconds = time.perf_counter() - start
    assert rc == 0
    report = _read_report(out, "good")
    assert report["inferred"] == [] and report["skipped"] == [0, 1, 2, 3, 4]
    assert (out / "good" / "pictures" / "depth" / "00000003.png").is_file()
    assert (out / "good" / "depth_est" / "00000001.pfm").stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(io.read_pfm(out / "good" / "depth_est" / "00000001.pfm"), depth_before)
    assert "no view to infer (5 done before)" in capsys.readouterr().out
    assert seconds < first_run["seconds"]

    # Removing one depth map reruns exactly that view, with the same result (per-view key).
    (out / "good" / "depth_est" / "00000002.pfm").unlink()
    before = _port_compiles()
    rc = evaluate.main(["--config", CONFIG, "--checkpoint", str(weights[0]), "--scene", str(scenes["good"]),
                        "--out", str(out), "--no-progress", *OVERRIDES])
    assert rc == 0 and _read_report(out, "good")["inferred"] == [2]
    assert _port_compiles() == before  # no recompilation
    ref = _reference_maps(weights[1], scenes["good"], [2])
    np.testing.assert_array_equal(io.read_pfm(out / "good" / "depth_est" / "00000002.pfm"), ref[2]["depth"])


def test_nothing_processed_exits_non_zero(weights, scenes, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(scenes["good"], broken)
    shutil.rmtree(broken / "images")
    (tmp_path / "no_scene").mkdir()
    rc = evaluate.main(["--config", CONFIG, "--checkpoint", str(weights[0]), "--scene", str(broken),
                        "--scene", str(tmp_path / "no_scene"), "--out", str(tmp_path / "out"), "--no-progress"])
    captured = capsys.readouterr()
    assert rc == 1
    assert "nothing could be processed" in captured.err
    assert f"{tmp_path / 'no_scene' / 'pair.txt'}" in captured.out  # the scene-level failure is named
    assert "image missing" in captured.out
    assert evaluate.main(["--config", CONFIG, "--checkpoint", str(tmp_path / "nowhere"), "--scene", str(broken),
                          "--out", str(tmp_path / "out")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err


def test_reader_matches_the_dataset_and_flow_grid(tmp_path):
    scene = synthetic.make_scene(synthetic.SceneConfig(height=32, width=48, num_views=4, seed=1, supersample=1))
    scene_dir = synthetic.write_scene(scene, tmp_path / "s")
    for height, width in ((None, None), (24, 32)):
        ds = layouts.TestFolderDataset(scene_dir, num_views=3, height=height, width=width)
        reader = inference.SceneReader(scene_dir, num_views=3, height=height, width=width)
        for i in range(len(ds)):
            a, b = ds[i], reader.load(ds.items()[i][1])
            for k in ("images", "K", "E", "depth_range", "depth_gt", "mask", "view_ids"):
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # A subset of reference views, in pair.txt order; an unknown one names pair.txt.
    assert inference.SceneReader(scene_dir, num_views=3, views=(3, 1)).view_ids == [1, 3]
    with pytest.raises(ValueError, match=r"pair.txt: no reference view \[7\]"):
        inference.SceneReader(scene_dir, num_views=3, views=(1, 7))
    assert evaluate.main(["--config", CONFIG, "--init", "random", "--scene", str(scene_dir), "--out",
                          str(tmp_path / "o"), "--views", "1,x"]) == 2
    # The flow picture tiles each field's colour wheel on one common scale, row-major.
    flow = np.random.default_rng(0).normal(size=(5, 4, 6, 2))
    grid = inference.flow_picture(flow)
    assert grid.shape == (2 * 4, 3 * 6, 3)
    top = np.hypot(flow[..., 0], flow[..., 1]).max()
    np.testing.assert_array_equal(grid[4:8, 6:12], viz.flow_to_color(flow[4], top))
    np.testing.assert_array_equal(grid[4:8, 12:18], 0)


def test_training_and_evaluation_read_a_real_frame_to_the_same_arrays(tmp_path):
    # The real-frame recipe's training data (configs/hololens_finetune.py through train.py's own
    # dataset and batch preparation) and evaluate.py's reader at the same size and view count give
    # the same arrays for frame 10, whose two best sources (15, 16) are both in the training split.
    from ds_pmnet_jax import train, training

    scene = shared_path("data", "dvmvs_hololens")
    cfg = config_lib.load_config(REPO_ROOT / "configs" / "hololens_finetune.py", [f"data.root={scene}"])
    train_ds, _ = train.build_datasets(cfg, tmp_path)
    index = [ref for _, ref in train_ds.items()].index(10)
    sample = train_ds[index]
    trained = train.prepare_sample(sample, cfg.data.use_object_mask)
    ecfg = evaluate.EvalConfig(num_views=cfg.data.num_views, height=cfg.data.height, width=cfg.data.width)
    evaluated = evaluate._reader(ecfg, scene).load(10)
    assert list(evaluated["view_ids"]) == list(sample["view_ids"]) == [10, 15, 16]
    assert trained["images"].shape == (3, 176, 264, 3)
    for k in training.BATCH_KEYS:
        np.testing.assert_array_equal(trained[k], evaluated[k], err_msg=k)
    assert evaluated["mask"].mean() > 0.5  # real GT, mostly valid


def test_reader_takes_the_depth_line_convention(tmp_path):
    # Cams in MVSNet's DEPTH_MIN DEPTH_INTERVAL form (issue #14): "auto" refuses the view, naming the
    # cam file and its line; depth_line="min_interval" reads them (max = min + 0.25 * 15), and a
    # TestFolderDataset hands its setting on to the reader infer_scene makes of it.
    scene = synthetic.make_scene(synthetic.SceneConfig(height=32, width=48, num_views=3, seed=1, supersample=1))
    scene_dir = synthetic.write_scene(scene, tmp_path / "s")
    dmin = scene.depth_range[0]
    for v in range(3):
        io.write_cam(scene_dir / "cams" / f"{v:08d}_cam.txt", scene.E[v], scene.K[v], dmin, dmin + 0.25 * 15,
                     depth_interval=0.25)
    with pytest.raises(inference.ViewError) as info:
        inference.SceneReader(scene_dir, num_views=2).load(0)
    assert info.value.file == str(scene_dir / "cams" / "00000000_cam.txt")
    assert "line 12: ambiguous depth line" in info.value.message, info.value.message
    reader = inference.SceneReader(scene_dir, num_views=2, num_depth=16, depth_line="min_interval")
    np.testing.assert_array_equal(reader.load(0)["depth_range"], np.float32([dmin, dmin + 0.25 * 15]))
    ds = layouts.TestFolderDataset(scene_dir, num_views=2, num_depth=16, depth_line="min_interval")
    from_ds = inference._reader_from(ds, None, None, None)
    assert from_ds.depth_line == "min_interval"
    for i in range(len(ds)):
        np.testing.assert_array_equal(from_ds.load(ds.items()[i][1])["depth_range"], ds[i]["depth_range"])
    with pytest.raises(ValueError, match="depth_line must be one of"):
        inference.SceneReader(scene_dir, num_views=2, depth_line="max_min")


def test_eval_config_and_random_init_shapes(weights):
    cfg = evaluate.EvalConfig()
    assert evaluate.fusion_config(cfg) == fusion.PRESETS["dtu"]
    dtu = config_lib.load_config(CONFIG)
    assert dtu.num_views == 5 and dtu.height is None and isinstance(dtu.model, PatchmatchNetConfig)
    assert evaluate.fusion_config(dtu) == fusion.FusionConfig(1.0, 0.01, 3, 0.8, 10, False)
    assert config_lib.apply_override(dtu, "fusion.num_sources=5").fusion.num_sources == 5
    with pytest.raises(ValueError, match="fusion must be one of"):
        evaluate.EvalConfig(fusion="nope")
    with pytest.raises(ValueError, match="draws must be"):
        evaluate.EvalConfig(draws="torch")
    with pytest.raises(ValueError, match="the model is a DSPMNetConfig"):
        evaluate.EvalConfig(model=DSPMNetConfig(), draws="official_eval")
    with pytest.raises(ValueError, match="no inference for model config type FusionConfig"):
        inference.make_predict_fn(fusion.FusionConfig())
    # --init random gives exactly the checkpoint's tree (traced, not compiled: cheap).
    abstract = jax.eval_shape(lambda k: inference.init_variables(PatchmatchNetConfig(), k), jax.random.key(0))
    expected = jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), weights[1])
    assert jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), abstract) == expected


def _compiled_by_predictors(predictors: dict, args) -> dict:
    """Each predictor's program for ``args``, compiled as ``Predictor`` compiles it ahead of a
    first call (``inference.compile_ahead`` of ``fn``, with its ``compiler_options``); a call
    with ``args`` afterwards finds it in JAX's cache."""
    return {name: inference.compile_ahead(p.fn, args) for name, p in predictors.items()}


def test_predictors_compile_with_their_models_options_and_compute_the_same(weights, scenes):
    """The port's forward with its XLA options (inference.MODEL_COMPILER_OPTIONS) against XLA's
    defaults: the options reach the compiler (no YNNPACK fusion is left, the temporaries
    shrink), the maps agree, and an option XLA does not know fails naming it."""
    tuned = inference.make_predict_fn(PatchmatchNetConfig())
    defaults = inference.make_predict_fn(PatchmatchNetConfig(), {})
    assert tuned.compiler_options == inference.MODEL_COMPILER_OPTIONS["PatchmatchNetConfig"] != {}
    assert defaults.compiler_options == {}
    assert inference.make_predict_fn(DSPMNetConfig()).compiler_options == inference.MODEL_COMPILER_OPTIONS[
        "DSPMNetConfig"]
    # One jit per (forward, options): a second predictor with the same options compiles nothing new.
    assert inference.make_predict_fn(PatchmatchNetConfig(), {}).fn.func is defaults.fn.func is not tuned.fn.func
    s = layouts.TestFolderDataset(scenes["good"], num_views=5)[0]
    args = (weights[1], s["images"][None], s["K"][None], s["E"][None], s["depth_range"][None], jax.random.key(3))
    compiled = _compiled_by_predictors({"tuned": tuned, "defaults": defaults}, args)
    assert "ynn_fusion" in compiled["defaults"].as_text() and "ynn_fusion" not in compiled["tuned"].as_text()
    temp = {k: c.memory_analysis().temp_size_in_bytes for k, c in compiled.items()}
    assert temp["tuned"] < temp["defaults"], temp
    a, b = tuned(*args), defaults(*args)
    np.testing.assert_allclose(np.asarray(a["depth"]), np.asarray(b["depth"]), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(a["confidence"]), np.asarray(b["confidence"]), atol=1e-4)
    np.testing.assert_array_equal(np.asarray(compiled["tuned"](*args)["depth"]), np.asarray(a["depth"]))
    with pytest.raises(Exception, match="xla_no_such_option"):
        inference.make_predict_fn(PatchmatchNetConfig(), {"xla_no_such_option": True})(*args)
    # A model's own options that an older jaxlib does not know are dropped, named in a warning.
    wanted = {"xla_no_such_option": True, **inference.MODEL_COMPILER_OPTIONS["PatchmatchNetConfig"]}
    with pytest.warns(UserWarning, match="xla_no_such_option"):
        kept = inference.known_compiler_options(wanted)
    assert kept == inference.MODEL_COMPILER_OPTIONS["PatchmatchNetConfig"]
    # So is an enum value it does not know (DS-PMNet's YNNPACK fusion type, say), and a known one is kept.
    with pytest.warns(UserWarning, match="LIBRARY_FUSION_TYPE_NO_SUCH"):
        assert inference.known_compiler_options(
            {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_NO_SUCH"}) == {}
    assert (inference.known_compiler_options(inference.MODEL_COMPILER_OPTIONS["DSPMNetConfig"])
            == inference.MODEL_COMPILER_OPTIONS["DSPMNetConfig"])


def _ynn_fusion_bodies(hlo_text: str) -> list[str]:
    """The fused computations of the YNNPACK fusions (``kind=kCustom``) of a compiled program."""
    bodies = dict(re.findall(r"^(%\S+) .*?\{\n(.*?)\n\}", hlo_text, re.S | re.M))
    return [bodies[m] for m in re.findall(r"fusion\([^)]*\), kind=kCustom, calls=(%[\w.\-]+)", hlo_text)]


@pytest.mark.slow
def test_ds_pmnet_compiles_with_its_options_and_computes_the_same(scenes):
    """DS-PMNet's forward with its XLA options (YNNPACK for the convolutions only) against XLA's
    defaults, with the shipped weights on a synthetic scene: the
    options reach the compiler (its YNNPACK fusions are all convolutions, where the defaults
    also make reductions into YNNPACK fusions) and the maps agree."""
    variables, cfg = checkpoints.load_variables("pretrained:ds_pmnet")
    tuned = inference.make_predict_fn(cfg)
    defaults = inference.make_predict_fn(cfg, {})
    assert tuned.compiler_options == inference.MODEL_COMPILER_OPTIONS["DSPMNetConfig"] != {}
    s = layouts.TestFolderDataset(scenes["good"], num_views=3)[0]
    args = (variables, s["images"][None], s["K"][None], s["E"][None], s["depth_range"][None], jax.random.key(3))
    compiled = _compiled_by_predictors({"tuned": tuned, "defaults": defaults}, args)
    bodies = {k: _ynn_fusion_bodies(c.as_text()) for k, c in compiled.items()}
    assert bodies["tuned"] and all(" convolution(" in b and " reduce(" not in b for b in bodies["tuned"])
    assert any(" reduce(" in b for b in bodies["defaults"])
    a, b = tuned(*args), defaults(*args)  # the predictors' own calls run the programs checked above
    assert np.ptp(np.asarray(a["depth"])) > 0.1 * float(np.ptp(np.asarray(s["depth_range"])))  # maps, not constants
    np.testing.assert_allclose(np.asarray(a["depth"]), np.asarray(b["depth"]), rtol=1e-4)
    for key in ("confidence", "uncertainty", "flow"):
        np.testing.assert_allclose(np.asarray(a[key]), np.asarray(b[key]), rtol=1e-4, atol=1e-4, err_msg=key)


@pytest.mark.slow
def test_random_init_runs_end_to_end(scenes, tmp_path):
    a = inference.init_variables(PatchmatchNetConfig(), jax.random.key(0))
    b = inference.init_variables(PatchmatchNetConfig(), jax.random.key(0))
    assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.array_equal, a, b)))
    rc = evaluate.main(["--config", CONFIG, "--init", "random", "--scene", str(scenes["good"]),
                        "--out", str(tmp_path), "--no-progress", *OVERRIDES])
    assert rc == 0
    depth = io.read_pfm(tmp_path / "good" / "depth_est" / "00000000.pfm")
    assert depth.shape == (H, W) and np.isfinite(depth).all()


# Three reference views whose ten pair.txt sources all lie in one set of 12 views: the smallest
# such set of scan24, so 12 forwards check three views' fusion exactly as in the 49-view run.
FUSION_REFS = (3, 4, 6)


@pytest.mark.slow
def test_dtu_scan24_fusion_masks_match_the_official_run(tmp_path):
    """The PatchmatchNet issue's acceptance check on three of scan24's 49 views at 800x600, 5
    views each, with the official DTU fusion (all 10 pair.txt sources, photo 0.8, 3 consistent).

    A view's geometric, photometric and final masks depend only on its own depth and confidence
    and on its sources' depths, so inferring the views of ``FUSION_REFS`` and their sources gives
    those three views' masks as the whole-scene run does. The whole scene (the fused cloud's
    point count and voxel IoU against the official cloud) is
    ``benchmarks/bench_dtu_fused_cloud.py``."""
    scene = shared_path("data", "dtu_scan24")
    stats = json.loads(shared_path("reference", "patchmatchnet", "summary_stats.json").read_text())
    official = {e["view"]: e for e in stats["fusion_49_views_800x600"]["per_view_mask_fraction"]}
    sources = {ref: [s for s, _ in src] for ref, src in io.read_pair(scene / "pair.txt")}
    views = sorted(set(FUSION_REFS).union(*(sources[ref][:10] for ref in FUSION_REFS)))
    assert len(views) == 12
    ckpt = tmp_path / "ckpt"
    from ds_pmnet_jax import convert

    assert convert.main([str(shared_path("reference", "patchmatchnet", "model_000007.ckpt")), str(ckpt)]) == 0
    # The official run's own random draws (torch_rng.OfficialEvalDraws, by each view's position in
    # pair.txt, so a subset draws what the whole run drew): with another draw, sparse isolated
    # points land elsewhere.
    rc = evaluate.main(["--config", CONFIG, "--checkpoint", str(ckpt), "--scene", str(scene),
                        "--out", str(tmp_path / "out"), "--no-progress", "draws=official_eval",
                        f"views={tuple(views)}"])
    assert rc == 0
    report = _read_report(tmp_path / "out", "dtu_scan24")
    assert sorted(report["inferred"]) == views and report["failures"] == []
    for ref in FUSION_REFS:
        ours = report["fusion_per_view"][str(ref)]
        assert ours["missing_sources"] == [] and ours["sources"] == sources[ref][:10]
        for k in ("geo", "photo", "final"):
            print(f"view {ref} {k} mask fraction: ours {ours[k]:.6f}, official {official[ref][k]:.6f}")
            assert abs(ours[k] - official[ref][k]) <= 0.002, (ref, k)  # the 49-view run measured 1e-4
    # Every other view has sources outside the set: it is fused from fewer, as the report says.
    for v in set(views) - set(FUSION_REFS):
        ours = report["fusion_per_view"][str(v)]
        assert ours["missing_sources"] == [s for s in sources[v][:10] if s not in views], v
