"""The README's first command: the shipped DS-PMNet on a scene the package renders, scored
against the scene's exact depth.

The figures were measured with ``python -m ds_pmnet_jax.quickstart`` (scene 0): AbsRel 0.1392,
40.6 % of the pixels within 1 % of the exact depth; the constant prior: 0.2403 and 1.0 %.
"""

import numpy as np

from ds_pmnet_jax import quickstart
from ds_pmnet_jax.data import io


def test_quickstart_scores_the_shipped_model_against_exact_depth(tmp_path):
    lines = []
    result = quickstart.run("pretrained:ds_pmnet", 0, tmp_path / "out", log=lines.append,
                            program_dir=tmp_path / "programs")
    assert len(list((tmp_path / "programs").glob("*.jaxexport"))) == 1  # kept for the next run
    depth, gt = result["depth"], result["gt"]
    assert depth.shape == gt.shape == (quickstart.SCENE["height"], quickstart.SCENE["width"])
    # The printed figures are plain numpy functions of the written depth and the exact depth.
    written = io.read_pfm(tmp_path / "out" / "depth.pfm")
    np.testing.assert_allclose(written, depth, rtol=1e-6)
    valid = gt > 0
    rel = np.abs(depth[valid] - gt[valid]) / gt[valid]
    np.testing.assert_allclose(result["model"]["absrel"], rel.mean(), rtol=1e-9)
    np.testing.assert_allclose(result["model"]["rel<0.01"], 100 * np.mean(rel < 0.01), rtol=1e-9)
    np.testing.assert_allclose(result["model"]["delta<1.25"],
                               100 * np.mean(np.maximum(depth[valid] / gt[valid], gt[valid] / depth[valid]) < 1.25),
                               rtol=1e-9)
    # The trained model against the measured figures (+10 %) and far ahead of the prior.
    assert result["model"]["absrel"] <= 0.1392 * 1.1
    assert result["model"]["rel<0.01"] >= 40.6 / 1.1
    assert result["model"]["rel<0.01"] >= 10 * result["prior"]["rel<0.01"]
    assert any(line.startswith("| pretrained:ds_pmnet |") for line in lines)
    for name in ("reference.png", "depth.png", "depth_gt.png", "error.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0

