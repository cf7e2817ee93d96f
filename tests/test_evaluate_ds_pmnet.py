"""evaluate.py with the DS-PMNet model: the uncertainty and plane-flow outputs, end to end."""

import dataclasses
import json
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import REPO_ROOT, shared_path

from ds_pmnet_jax import evaluate, fusion, viz
from ds_pmnet_jax.data import io, synthetic


def test_evaluate_ds_pmnet_random_init_writes_every_output(tmp_path):
    scene = synthetic.make_scene(synthetic.SceneConfig(height=64, width=80, num_views=4, seed=3))
    synthetic.write_scene(scene, tmp_path / "scene")
    out = tmp_path / "out"
    cmd = [sys.executable, "evaluate.py", "--config", "configs/ds_pmnet_dtu_eval.py", "--init", "random",
           "--scene", str(tmp_path / "scene"), "--out", str(out), "height=None", "width=None", "num_views=3"]
    res = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    dmin, dmax = scene.depth_range
    for vid in range(4):
        depth = io.read_pfm(out / "scene" / "depth_est" / f"{vid:08d}.pfm")
        conf = io.read_pfm(out / "scene" / "confidence" / f"{vid:08d}.pfm")
        unc = io.read_pfm(out / "scene" / "uncertainty" / f"{vid:08d}.pfm")
        assert depth.shape == conf.shape == unc.shape == (64, 80)
        # Random weights still give depths inside the range, confidences in [0, 1], and
        # E[sigma2] >= sigma1 = 1 (sigma2 = 1 + softplus > 1 for every view).
        assert depth.min() >= dmin * (1 - 1e-5) and depth.max() <= dmax * (1 + 1e-5)
        assert conf.min() >= 0 and conf.max() <= 1 + 1e-6
        assert unc.min() >= 1.0 - 1e-3
        for kind in ("depth", "confidence", "uncertainty", "flow", "error"):
            img = io.read_image(out / "scene" / "pictures" / kind / f"{vid:08d}.png")
            assert img.ndim == 3 and img.shape[2] == 3
        np.testing.assert_array_equal(io.read_image(out / "scene" / "pictures" / "depth" / f"{vid:08d}.png"),
                                      viz.colorize_depth(depth, dmin, dmax))
    assert (out / "summary.md").read_text().count("| mean |") == 1


@pytest.mark.slow
def test_evaluate_ds_pmnet_on_dtu_scan24_at_800x600(tmp_path):
    """The evaluation issue's real-scene check: ``evaluate.py --scene dtu_scan24`` with random
    DS-PMNet weights at the native 800 x 600, 5 views each. Four neighbouring reference views
    (``--views``; the sources come from the whole scene) keep it within CI's time. The outputs
    on disk are checked against an independent route: the fused PLY against ``fusion.fuse``
    run again on the PFMs read back, the pictures against ``viz`` on the same PFMs."""
    scene = shared_path("data", "dtu_scan24")
    views = (0, 1, 9, 10)  # view 0 and its three best sources in pair.txt
    out = tmp_path / "out"
    start = time.perf_counter()
    rc = evaluate.main(["--config", "configs/ds_pmnet_dtu_eval.py", "--init", "random", "--scene", str(scene),
                        "--out", str(out), "--views", ",".join(map(str, views)), "--no-progress",
                        "height=None", "width=None", "num_views=5",
                        # Random weights are never confident and rarely consistent: with the DTU
                        # preset nothing is fused. Relaxed, the fusion has points to check.
                        "fusion.photo_threshold=0.0", "fusion.min_consistent=2"])
    elapsed = time.perf_counter() - start
    assert rc == 0
    folder = out / "dtu_scan24"
    report = json.loads((folder / "report.json").read_text())
    seconds = {int(k): v for k, v in report["seconds"].items()}
    print(f"\nDS-PMNet (random init) on dtu_scan24 at 800x600, views {views}: wall per view "
          + ", ".join(f"{v}: {seconds[v]:.1f} s" for v in views)
          + f" (the first includes compilation); fusion {report['fusion_s']:.1f} s -> {report['points']:,} points; "
          f"evaluate.py {elapsed:.0f} s")
    assert sorted(report["inferred"]) == list(views) and report["failures"] == []
    depths, confs, images, cams = {}, {}, {}, {}
    for vid in views:
        depth = io.read_pfm(folder / "depth_est" / f"{vid:08d}.pfm")
        conf = io.read_pfm(folder / "confidence" / f"{vid:08d}.pfm")
        unc = io.read_pfm(folder / "uncertainty" / f"{vid:08d}.pfm")
        assert depth.shape == conf.shape == unc.shape == (600, 800)
        cam = io.read_cam(scene / "cams" / f"{vid:08d}_cam.txt")
        dmin, dmax = cam.depth_min, cam.depth_max
        assert depth.min() >= dmin * (1 - 1e-5) and depth.max() <= dmax * (1 + 1e-5)
        assert conf.min() >= 0 and conf.max() <= 1 + 1e-6 and unc.min() >= 1.0 - 1e-3
        for kind in ("depth", "confidence", "uncertainty"):
            img = io.read_image(folder / "pictures" / kind / f"{vid:08d}.png")
            assert img.shape == (600, 800, 3), kind
        flow = io.read_image(folder / "pictures" / "flow" / f"{vid:08d}.png")  # a grid of M full-size tiles
        assert flow.shape[0] % 600 == 0 and flow.shape[1] % 800 == 0 and flow.shape[2] == 3
        np.testing.assert_array_equal(io.read_image(folder / "pictures" / "depth" / f"{vid:08d}.png"),
                                      viz.colorize_depth(depth, dmin, dmax))
        depths[vid], confs[vid] = depth, conf
        images[vid] = io.read_image(scene / "images" / f"{vid:08d}.jpg")
        cams[vid] = (cam.intrinsic, cam.extrinsic)
    pairs = [(r, s) for r, s in io.read_pair(scene / "pair.txt") if r in views]
    relaxed = dataclasses.replace(fusion.PRESETS["dtu"], photo_threshold=0.0, min_consistent=2)
    again = fusion.fuse(depths, confs, images, cams, pairs, relaxed, progress=False)
    points, colors = fusion.read_ply(folder / "fused.ply")
    assert len(points) == len(again) == report["points"] > 0
    np.testing.assert_allclose(points, again.points, atol=1e-4)
    np.testing.assert_array_equal(colors, again.colors)
    assert (out / "summary.md").read_text().count("| mean |") == 1
