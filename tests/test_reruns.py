"""Reruns of evaluate.py into one output folder (issue #14): scene-name clashes, a summary that
keeps the scenes evaluated before, and cams whose depth line is ``DEPTH_MIN DEPTH_INTERVAL``.

No network runs here: ``inference.make_predict_fn`` is replaced by a constant-depth predictor
(every pixel at ``scale * (d_min + d_max) / 2`` of the reference's range, confidence 1), so the
depth metrics have a closed form, computed below in numpy from the generator's exact GT.
"""

import csv
import dataclasses
import hashlib
import json
import pathlib

import numpy as np
import pytest
from conftest import REPO_ROOT

from ds_pmnet_jax import checkpoints, evaluate, inference
from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax.data import io, layouts, synthetic
from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig

CONFIG = str(REPO_ROOT / "configs" / "patchmatchnet_dtu_eval.py")
H, W = 32, 48
CFG = evaluate.EvalConfig(model=PatchmatchNetConfig(), num_views=3, fuse=False, pictures=False,
                          abs_thresholds=(0.5,))
WEIGHTS = {"scale": np.float32(1.0)}  # the fake predictor's only "weight"


def _constant_depth(variables, images, K, E, depth_range, key):
    depth_range = np.asarray(depth_range, np.float32)
    depth = np.asarray(variables["scale"], np.float32) * (depth_range[:, 0] + depth_range[:, 1]) / np.float32(2)
    B = images.shape[0]
    return {"depth": np.broadcast_to(depth[:, None, None], (B, H, W)).astype(np.float32),
            "confidence": np.ones((B, H, W), np.float32)}


@pytest.fixture
def fake_predictor(monkeypatch):
    monkeypatch.setattr(inference, "make_predict_fn",
                        lambda model, **_: inference.Predictor(model, ("depth", "confidence"), _constant_depth))


def _scene(path: pathlib.Path, seed: int):
    scene = synthetic.make_scene(synthetic.SceneConfig(height=H, width=W, num_views=3, seed=seed, supersample=1))
    return synthetic.write_scene(scene, path), scene


def _reference(scene, dmin=None, dmax=None, scale=1.0) -> dict:
    """Pooled MAE and valid count of the constant-depth prediction, in numpy (float32 like the maps)."""
    dmin = scene.depth_range[0] if dmin is None else dmin
    dmax = scene.depth_range[1] if dmax is None else dmax
    pred = np.float32(scale) * ((np.float32(dmin) + np.float32(dmax)) / np.float32(2))
    gt = np.stack(scene.depths).astype(np.float64)
    valid = np.isfinite(gt) & (gt > 0) & (gt >= np.float32(dmin)) & (gt <= np.float32(dmax))
    return {"mae": float(np.abs(np.float64(pred) - gt[valid]).mean()), "num_valid": int(valid.sum())}


def _summary(out: pathlib.Path) -> dict:
    with open(out / "summary.csv") as f:
        return {r["scene"]: r for r in csv.DictReader(f)}


# --------------------------------------------------------------------------------------------
# (B) scene folders of the same name
# --------------------------------------------------------------------------------------------


def test_same_scene_names_stop_evaluate_before_anything_is_loaded_or_written(tmp_path, monkeypatch, capsys):
    a, _ = _scene(tmp_path / "a" / "scene_0000", 1)
    b, _ = _scene(tmp_path / "b" / "scene_0000", 2)

    def forbidden(*args, **kwargs):
        raise AssertionError("weights loaded or a model built before the scene names were checked")

    monkeypatch.setattr(inference, "init_variables", forbidden)
    monkeypatch.setattr(inference, "make_predict_fn", forbidden)
    monkeypatch.setattr(checkpoints, "load_variables", forbidden)
    out = tmp_path / "out"
    for weights in (["--init", "random"], ["--checkpoint", str(tmp_path / "nowhere")]):
        rc = evaluate.main(["--config", CONFIG, *weights, "--scene", str(a), "--scene", str(b), "--out", str(out),
                            "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2
        assert f"scene folders {a} and {b} have the same name 'scene_0000'" in err, err
        assert not out.exists()  # nothing computed or written
    # The same folder twice, and twice through --root/--scenes.
    assert evaluate.main(["--config", CONFIG, "--init", "random", "--scene", str(a), "--scene", str(a),
                          "--out", str(out)]) == 2
    assert f"scene folder {a} is given twice" in capsys.readouterr().err
    assert evaluate.main(["--config", CONFIG, "--init", "random", "--root", str(tmp_path / "a"),
                          "--scenes", "scene_0000,scene_0000", "--out", str(out)]) == 2
    assert "is given twice" in capsys.readouterr().err
    assert not out.exists()
    # run() itself refuses, before creating the folder; and a path without a name of its own.
    with pytest.raises(ValueError, match="have the same name 'scene_0000'"):
        evaluate.run(CFG, WEIGHTS, [a, b], out, progress=False)
    with pytest.raises(ValueError, match="has no name of its own"):
        evaluate.run(CFG, WEIGHTS, [a / ".." / ".."], out, progress=False)
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# (C) the summary covers every current scene of the folder
# --------------------------------------------------------------------------------------------


def test_summary_keeps_earlier_scenes_and_a_rerun_replaces_its_row(tmp_path, fake_predictor):
    a, scene_a = _scene(tmp_path / "data" / "scene_a", 1)
    b, scene_b = _scene(tmp_path / "data" / "scene_b", 2)
    out = tmp_path / "out"
    logs = []
    evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=logs.append)
    result = evaluate.run(CFG, WEIGHTS, [b], out, progress=False, log=logs.append)
    rows = _summary(out)
    assert list(rows) == ["scene_b", "scene_a", "mean"]  # this run's scenes, then the earlier ones
    assert [r["scene"] for r in result["rows"]] == ["scene_b", "scene_a"] and result["stale"] == []
    for name, scene in (("scene_a", scene_a), ("scene_b", scene_b)):
        ref = _reference(scene)
        assert ref["num_valid"] > 1000
        assert rows[name]["num_valid"] == str(ref["num_valid"])  # an int read back stays an int
        np.testing.assert_allclose(float(rows[name]["mae"]), ref["mae"], rtol=1e-12)
        assert (rows[name]["views"], rows[name]["done"], rows[name]["inferred"]) == ("3", "3", "3")
    np.testing.assert_allclose(float(rows["mean"]["mae"]), (float(rows["scene_a"]["mae"]) +
                                                            float(rows["scene_b"]["mae"])) / 2, rtol=1e-12)
    md = (out / "summary.md").read_text().splitlines()
    assert len(md) == 5 and md[2].startswith("| scene_b |") and md[3].startswith("| scene_a |")
    assert "(with 1 scene(s) evaluated before)" in "\n".join(logs)

    # A rerun of scene_a (one depth map removed: one view inferred) replaces its row, once.
    (out / "scene_a" / "depth_est" / "00000001.pfm").unlink()
    evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=logs.append)
    rows = _summary(out)
    assert list(rows) == ["scene_a", "scene_b", "mean"]
    assert rows["scene_a"]["inferred"] == "1" and rows["scene_b"]["inferred"] == "3"
    np.testing.assert_allclose(float(rows["scene_a"]["mae"]), _reference(scene_a)["mae"], rtol=1e-12)


def test_summary_leaves_out_scenes_made_with_other_weights_or_config(tmp_path, fake_predictor):
    a, scene_a = _scene(tmp_path / "data" / "scene_a", 1)
    b, scene_b = _scene(tmp_path / "data" / "scene_b", 2)
    out = tmp_path / "out"
    logs = []
    evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=logs.append)
    # Other weights: scene_a's row is not comparable and is left out, by name.
    other = {"scale": np.float32(1.25)}
    result = evaluate.run(CFG, other, [b], out, progress=False, log=logs.append)
    assert list(_summary(out)) == ["scene_b", "mean"] and result["stale"] == ["scene_a"]
    assert any(line.startswith("summary: left out scene_a (") for line in logs)
    np.testing.assert_allclose(float(_summary(out)["scene_b"]["mae"]), _reference(scene_b, scale=1.25)["mae"],
                               rtol=1e-12)
    # Back to the first weights (pictures and resuming change no number): scene_a is current again.
    cfg = dataclasses.replace(CFG, pictures=True, skip_existing=False)
    evaluate.run(cfg, WEIGHTS, [b], out, progress=False, log=logs.append)
    rows = _summary(out)
    assert list(rows) == ["scene_b", "scene_a", "mean"]
    np.testing.assert_allclose(float(rows["scene_b"]["mae"]), _reference(scene_b)["mae"], rtol=1e-12)
    # Another config (a threshold more): stale. A report without a row (an older version): stale.
    cfg = dataclasses.replace(CFG, abs_thresholds=(0.5, 1.0))
    report_path = out / "scene_b" / "report.json"
    report = json.loads(report_path.read_text())
    del report["row"]
    report_path.write_text(json.dumps(report))
    c, scene_c = _scene(tmp_path / "data" / "scene_c", 3)
    result = evaluate.run(cfg, WEIGHTS, [c], out, progress=False, log=logs.append)
    assert list(_summary(out)) == ["scene_c", "mean"] and result["stale"] == ["scene_a", "scene_b"]
    assert "abs<1" in _summary(out)["scene_c"]


# --------------------------------------------------------------------------------------------
# (A) DEPTH_MIN DEPTH_INTERVAL cams through evaluate
# --------------------------------------------------------------------------------------------


def test_evaluate_reads_interval_cams_with_the_depth_line_setting(tmp_path, fake_predictor):
    s, scene = _scene(tmp_path / "data" / "scene_i", 4)
    # Rewrite the cams as DEPTH_MIN DEPTH_INTERVAL with 11 planes over 60 % of the GT's range, so a
    # good part of the GT lies beyond the cams' max and must be left out of the metrics.
    dmin, dmax = scene.depth_range
    interval = float(np.round(0.6 * (dmax - dmin) / 10, 3))
    top = dmin + interval * 10  # read_cam's max: min + interval * (num_depth - 1)
    for v in range(3):
        io.write_cam(s / "cams" / f"{v:08d}_cam.txt", scene.E[v], scene.K[v], dmin, top, depth_interval=interval)
    ref = _reference(scene, dmin, top)
    everything = _reference(scene)["num_valid"]
    assert 0 < ref["num_valid"] < 0.9 * everything

    # auto: each view fails to load, naming its cam file and the line; nothing is inferred.
    result = evaluate.run(CFG, WEIGHTS, [s], tmp_path / "auto", progress=False, log=lambda m: None)
    failures = result["results"]["scene_i"]["report"].failures
    assert {f.view_id for f in failures} == {0, 1, 2}
    assert all(f.file == str(s / "cams" / f"{f.view_id:08d}_cam.txt") and "line 12: ambiguous depth line" in
               f.message for f in failures), failures

    cfg = dataclasses.replace(CFG, depth_line="min_interval", num_depth=11)
    out = tmp_path / "out"
    evaluate.run(cfg, WEIGHTS, [s], out, progress=False, log=lambda m: None)
    row = _summary(out)["scene_i"]
    assert row["done"] == "3"
    # The metrics mask the GT with the cams' range (the output cams are MIN MAX, read as such).
    assert row["num_valid"] == str(ref["num_valid"])
    np.testing.assert_allclose(float(row["mae"]), ref["mae"], rtol=1e-12)
    cam = io.read_cam(inference.view_output_paths(out / "scene_i", 0)["cam"], convention="min_max")
    assert (cam.depth_min, cam.depth_max) == (dmin, top)
    with pytest.raises(ValueError, match=r"EvalConfig.depth_line must be one of \('auto', 'min_max', 'min_interval'\)"):
        evaluate.EvalConfig(depth_line="interval")


def test_ctrl_c_in_evaluate_ends_with_one_line_and_how_to_resume(tmp_path, monkeypatch, capsys):
    """Ctrl-C prints what is done and how to resume, not a traceback, and exits 130."""
    import ds_pmnet_jax.evaluate as evaluate_mod

    scene = tmp_path / "scene_a"
    (scene / "images").mkdir(parents=True)
    (scene / "pair.txt").write_text("0\n")
    out = tmp_path / "out"
    (out / "scene_a" / "depth_est").mkdir(parents=True)
    for i in range(3):
        (out / "scene_a" / "depth_est" / f"{i:08d}.pfm").write_bytes(b"")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate_mod, "run", interrupted)
    monkeypatch.setattr(evaluate_mod.inference, "init_variables", lambda *a, **k: {})
    config = tmp_path / "cfg.py"
    config.write_text("from ds_pmnet_jax.evaluate import EvalConfig\n\ndef get_config():\n    return EvalConfig()\n")
    code = evaluate_mod.main(["--config", str(config), "--init", "random", "--scene", str(scene), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 130
    assert "interrupted: 3 depth maps on disk" in err and "run the same command again to resume" in err
    assert "Traceback" not in err


def test_an_existing_file_as_output_folder_is_a_clear_error(tmp_path, capsys):
    from ds_pmnet_jax import convert
    from ds_pmnet_jax import train as train_lib

    taken = tmp_path / "a_file"
    taken.write_text("keep me\n")
    scene = tmp_path / "scene_a"
    scene.mkdir()
    code = evaluate.main(["--config", CONFIG, "--init", "random", "--scene", str(scene), "--out", str(taken)])
    assert code == 2 and f"--out {taken}: an existing file, not a folder" in capsys.readouterr().err
    assert convert.main([str(tmp_path / "x.ckpt"), str(taken)]) == 1
    assert f"output folder {taken}: an existing file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        train_lib.main(["--config", str(REPO_ROOT / "configs" / "synthetic_cpu.py"), "--workdir", str(taken)])
    assert exit_info.value.code == 2 and f"--workdir {taken}: an existing file" in capsys.readouterr().err
    assert taken.read_text() == "keep me\n"


# --------------------------------------------------------------------------------------------
# damaged outputs are computed again, never kept
# --------------------------------------------------------------------------------------------


def test_a_damaged_depth_map_is_computed_again_on_rerun(tmp_path, fake_predictor, capsys):
    a, scene_a = _scene(tmp_path / "data" / "scene_a", 1)
    out = tmp_path / "out"
    evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=lambda m: None)
    damaged = out / "scene_a" / "depth_est" / "00000001.pfm"
    whole = damaged.read_bytes()
    damaged.write_bytes(whole[: len(whole) // 2])  # a disk or another program cut it short
    capsys.readouterr()
    result = evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=lambda m: None)
    row = result["rows"][0]
    assert (row["inferred"], row["done"]) == (1, 3)  # only the damaged view ran again
    said = [line for line in capsys.readouterr().out.splitlines() if "damaged" in line]
    assert len(said) == 1 and "view 1: a damaged output, computed again:" in said[0]
    assert f"{damaged}: PFM data truncated" in said[0]
    assert damaged.read_bytes() == whole
    np.testing.assert_allclose(row["mae"], _reference(scene_a)["mae"], rtol=1e-12)


# --------------------------------------------------------------------------------------------
# (1) resuming keys a done view on what made it: settings, weights and input files
# --------------------------------------------------------------------------------------------


def _snapshot(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_outputs_made_otherwise_stop_a_rerun_before_anything_runs_and_overwrite_replaces_them(
        tmp_path, fake_predictor, monkeypatch, capsys):
    a, scene_a = _scene(tmp_path / "data" / "scene_a", 1)
    out = tmp_path / "out"
    monkeypatch.setattr(inference, "init_variables", lambda *args, **kwargs: WEIGHTS)
    args = ["--config", CONFIG, "--init", "random", "--scene", str(a), "--out", str(out), "--no-progress",
            "pictures=False", "fuse=False"]
    assert evaluate.main(args + ["--num-views", "3"]) == 0
    record = json.loads((out / "scene_a" / "made_by" / "00000000.json").read_text())
    assert record["settings"] == evaluate.maps_settings(
        dataclasses.replace(evaluate.EvalConfig(), num_views=3, pictures=False, fuse=False),
        inference.weights_digest(WEIGHTS))
    assert record["view_ids"] == [0] + record["listed_sources"][:2]
    for rel, digest in record["inputs"].items():  # an independent SHA-256 of each file read
        assert hashlib.sha256((a / rel).read_bytes()).hexdigest() == digest
    assert sorted(record["inputs"]) == sorted(
        [f"cams/{v:08d}_cam.txt" for v in record["view_ids"]] + [f"images/{v:08d}.png" for v in record["view_ids"]])
    before = _snapshot(out)
    capsys.readouterr()

    def forbidden(*args, **kwargs):
        raise AssertionError("a forward ran although the outputs were made otherwise")

    monkeypatch.setattr(inference, "make_predict_fn",
                        lambda model: inference.Predictor(model, ("depth", "confidence"), forbidden))
    # Other settings (the case: another view count), other weights, an edited input:
    # each stops with exit 2 naming the difference, and the folder is byte-identical after.
    assert evaluate.main(args + ["--num-views", "2"]) == 2
    err = capsys.readouterr().err
    assert f"{out / 'scene_a'}: 3 view(s) were made otherwise: num_views: 3 then, 2 now (views 0, 1, 2)" in err
    assert "pass --overwrite" in err and "give another --out" in err
    monkeypatch.setattr(inference, "init_variables", lambda *args, **kwargs: {"scale": np.float32(1.25)})
    assert evaluate.main(args + ["--num-views", "3"]) == 2
    assert "weights_sha256: " in capsys.readouterr().err
    monkeypatch.setattr(inference, "init_variables", lambda *args, **kwargs: WEIGHTS)
    image = a / "images" / "00000002.png"
    original = image.read_bytes()
    io.write_image(image, np.zeros((H, W, 3), np.uint8))
    assert evaluate.main(args + ["--num-views", "3"]) == 2
    err = capsys.readouterr().err
    assert "images/00000002.png: changed since" in err and "3 view(s)" in err  # a source of views 0 and 1 too
    assert _snapshot(out) == before  # eval_config.json included: not rewritten for outputs it did not make
    image.write_bytes(original)

    # Another model is named by the dotted key of its config class.
    cfg = evaluate.EvalConfig(model=PatchmatchNetConfig(), num_views=3, fuse=False, pictures=False)
    made_by = evaluate.maps_settings(dataclasses.replace(cfg, model=DSPMNetConfig()),
                                     inference.weights_digest(WEIGHTS))
    reader = inference.SceneReader(a, num_views=3)
    found = inference.outputs_made_otherwise(reader, out / "scene_a", made_by)
    assert any(line.startswith("model.__class__: 'ds_pmnet_jax.models.patchmatchnet.PatchmatchNetConfig' then, "
                               "'ds_pmnet_jax.models.ds_pmnet.DSPMNetConfig' now") for line in found)

    # --overwrite computes every view again with the new settings and records them.
    monkeypatch.setattr(inference, "make_predict_fn",
                        lambda model, **_: inference.Predictor(model, ("depth", "confidence"), _constant_depth))
    assert evaluate.main(args + ["--num-views", "2", "--overwrite"]) == 0
    record = json.loads((out / "scene_a" / "made_by" / "00000000.json").read_text())
    assert record["settings"]["num_views"] == 2 and len(record["view_ids"]) == 2
    assert config_lib.load_json(out / "eval_config.json").num_views == 2
    report = json.loads((out / "scene_a" / "report.json").read_text())
    assert sorted(report["inferred"]) == [0, 1, 2]
    # ... and the same command again resumes: nothing runs.
    assert evaluate.main(args + ["--num-views", "2"]) == 0
    assert sorted(json.loads((out / "scene_a" / "report.json").read_text())["skipped"]) == [0, 1, 2]


def test_a_view_without_its_record_is_computed_again(tmp_path, fake_predictor):
    """Outputs whose record is missing (stopped after the maps, or an older version) or damaged
    are not trusted: the view runs again and gets one."""
    a, scene_a = _scene(tmp_path / "data" / "scene_a", 1)
    out = tmp_path / "out"
    evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=lambda m: None)
    (out / "scene_a" / "made_by" / "00000001.json").unlink()
    whole = (out / "scene_a" / "made_by" / "00000002.json").read_text()
    (out / "scene_a" / "made_by" / "00000002.json").write_text(whole[: len(whole) // 2])  # damaged since
    logs = []
    result = evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=logs.append)
    report = result["results"]["scene_a"]["report"]
    assert report.inferred == [1, 2] and report.skipped == [0]
    assert (out / "scene_a" / "made_by" / "00000001.json").is_file()
    assert (out / "scene_a" / "made_by" / "00000002.json").read_text() == whole
    np.testing.assert_allclose(result["rows"][0]["mae"], _reference(scene_a)["mae"], rtol=1e-12)


def test_records_made_before_the_eps_rename_match_the_same_settings(tmp_path, fake_predictor):
    """Per-view records written when ``DSPMNetConfig.perturbation_range`` was still called
    ``eps`` (``settings.model.eps``) are not "made otherwise" by the same values: a rerun skips
    the views; other values are reported under the new name; both names make a damaged record."""
    a, _ = _scene(tmp_path / "data" / "scene_a", 1)
    out = tmp_path / "out"
    cfg = dataclasses.replace(CFG, model=DSPMNetConfig())
    evaluate.run(cfg, WEIGHTS, [a], out, progress=False, log=lambda m: None)
    records = sorted((out / "scene_a" / "made_by").glob("*.json"))
    assert len(records) == 3
    for path in records:  # as the older version wrote them
        record = json.loads(path.read_text())
        model = record["settings"]["model"]
        assert model["perturbation_range"] == [0.0, 2.0, 2.0, 1.0] and "eps" not in model
        record["settings"]["model"] = {("eps" if k == "perturbation_range" else k): v for k, v in model.items()}
        path.write_text(json.dumps(record))
    reader = inference.SceneReader(a, num_views=3)
    made_by = evaluate.maps_settings(cfg, inference.weights_digest(WEIGHTS))
    assert [inference.record_differences(reader, out / "scene_a", vid, made_by) for vid in reader.view_ids] == \
        [[], [], []]
    assert inference.outputs_made_otherwise(reader, out / "scene_a", made_by) == {}
    other = evaluate.maps_settings(dataclasses.replace(cfg, model=DSPMNetConfig(perturbation_range=(0, 3, 2, 1))),
                                   inference.weights_digest(WEIGHTS))
    assert inference.record_differences(reader, out / "scene_a", 0, other) == [
        "model.perturbation_range: [0.0, 2.0, 2.0, 1.0] then, [0, 3, 2, 1] now"]
    before = {p.name: p.read_bytes() for p in records}
    result = evaluate.run(cfg, WEIGHTS, [a], out, progress=False, log=lambda m: None)
    assert result["results"]["scene_a"]["report"].skipped == [0, 1, 2]
    assert {p.name: p.read_bytes() for p in records} == before  # skipped views keep their records
    # An old and a new name in one record: damaged, like an unreadable one (computed again).
    record = json.loads(records[0].read_text())
    record["settings"]["model"]["perturbation_range"] = record["settings"]["model"]["eps"]
    records[0].write_text(json.dumps(record))
    assert inference.record_differences(reader, out / "scene_a", 0, made_by) is None



def test_each_input_file_is_hashed_once_per_run_and_again_when_it_changes(tmp_path, fake_predictor, monkeypatch):
    """Every view's record lists the SHA-256 of the 3 cams and 3 images it read: 6 files, each
    read by all 3 views. A run hashes each once (not 18 times), a rerun's pre-check once again,
    and a file edited between two runs is hashed anew and found changed."""
    a, _ = _scene(tmp_path / "data" / "scene_a", 1)
    out = tmp_path / "out"
    hashed = []

    class CountingHashlib:  # the scene reader's hashlib, counting the hashes of file contents
        @staticmethod
        def sha256(data=b""):
            if data:
                hashed.append(hashlib.sha256(data).hexdigest())
            return hashlib.sha256(data)

    monkeypatch.setattr(layouts, "hashlib", CountingHashlib)
    evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=lambda m: None)
    files = sorted((a / "cams").glob("*_cam.txt")) + sorted((a / "images").glob("*.png"))
    assert len(files) == 6 and sorted(hashed) == sorted(hashlib.sha256(f.read_bytes()).hexdigest() for f in files)
    hashed.clear()
    result = evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=lambda m: None)  # all done: checked, skipped
    assert result["results"]["scene_a"]["report"].skipped == [0, 1, 2] and len(hashed) == 6
    hashed.clear()
    cam = a / "cams" / "00000001_cam.txt"
    cam.write_text(cam.read_text() + "\n")
    with pytest.raises(ValueError, match="cams/00000001_cam.txt: changed since"):
        evaluate.run(CFG, WEIGHTS, [a], out, progress=False, log=lambda m: None)
    assert len(hashed) == 6 and hashlib.sha256(cam.read_bytes()).hexdigest() in hashed

# --------------------------------------------------------------------------------------------
# unusable scenes stop the run before random weights compile; --strict fails on any failure
# --------------------------------------------------------------------------------------------


def test_no_usable_scene_stops_before_the_model_is_built_and_strict_fails_on_a_failed_view(
        tmp_path, fake_predictor, monkeypatch, capsys):
    def forbidden(*args, **kwargs):
        raise AssertionError("random weights were initialised (compiled) for scenes that cannot be read")

    monkeypatch.setattr(inference, "init_variables", forbidden)
    (tmp_path / "no_pair").mkdir()
    args = ["--config", CONFIG, "--init", "random", "--out", str(tmp_path / "out"), "--no-progress"]
    assert evaluate.main(args + ["--scene", str(tmp_path / "nowhere"), "--scene", str(tmp_path / "no_pair")]) == 2
    err = capsys.readouterr().err
    assert f"no scene to evaluate: {tmp_path / 'nowhere'}: not a folder; {tmp_path / 'no_pair' / 'pair.txt'}: " \
           "not found (not a scene folder)" in err
    assert not (tmp_path / "out").exists()

    a, _ = _scene(tmp_path / "data" / "scene_a", 1)
    (a / "images" / "00000001.png").unlink()  # view 1 fails; views 0 and 2 use another source
    monkeypatch.setattr(inference, "init_variables", lambda *args, **kwargs: WEIGHTS)
    args += ["--scene", str(a), "--num-views", "2", "fuse=False", "pictures=False"]
    assert evaluate.main(args) == 0
    assert evaluate.main(args + ["--strict"]) == 3
    captured = capsys.readouterr()
    assert "error: --strict: 1 problem(s)" in captured.err and "image missing" in captured.out
    # The substituted source is said when it happens, not only in report.json.
    said = captured.out.splitlines()
    assert any(line.startswith("scene_a view 0: source 1 skipped (") for line in said), captured.out

    # The failure names the file once (the readers name their file themselves).
    missing = [line for line in said if "FAILED to load" in line]
    assert len(missing) == 2 and all(line.count(str(a / "images" / "00000001.jpg")) == 1 for line in missing), missing

    # A source of another size names that source's image (here every view has one: exit 1).
    io.write_image(a / "images" / "00000001.png", np.zeros((H, W + 8, 3), np.uint8))
    assert evaluate.main(args[:-4] + ["--num-views", "3", "fuse=False", "pictures=False", "--overwrite"]) == 1
    out = capsys.readouterr().out
    wrong = [line for line in out.splitlines() if "FAILED to load" in line and "view 2:" in line]
    assert wrong and f"({a / 'images' / '00000001.png'}: source view 1 is {W + 8}x{H}, the reference 2 {W}x{H}" \
        in wrong[0], out
