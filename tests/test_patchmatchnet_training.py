"""Training the PatchmatchNet port with the same machinery as DS-PMNet: its loss, and a step that
starts from the official feature trunk alone."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REPO_ROOT, shared_path

from ds_pmnet_jax import checkpoints, convert, training
from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax import train as train_lib
from ds_pmnet_jax.data import synthetic
from ds_pmnet_jax.losses import patchmatchnet_loss
from ds_pmnet_jax.models import PatchmatchNet, PatchmatchNetConfig, build_model


def _smooth_l1(x):
    return np.where(x < 1.0, 0.5 * x**2, x - 0.5)


@pytest.mark.parametrize("depth_units", ["dataset", "range"])
def test_patchmatchnet_loss_matches_numpy(depth_units):
    rng = np.random.default_rng(0)
    B, H, W = 2, 32, 32
    dmin, dmax = 400.0, 900.0
    gt = rng.uniform(350, 950, (B, H, W)).astype(np.float32)
    mask = rng.uniform(size=(B, H, W)) > 0.2
    outputs = {"depth": jnp.asarray(gt + rng.normal(scale=3.0, size=gt.shape), jnp.float32), "depths": {}}
    for s, n in ((3, 2), (2, 2), (1, 1)):
        h = H // 2**s
        outputs["depths"][f"stage_{s}"] = tuple(jnp.asarray(rng.uniform(dmin, dmax, (B, h, h)), jnp.float32)
                                                for _ in range(n))
    dr = jnp.asarray([[dmin, dmax]] * B, jnp.float32)
    loss, parts = patchmatchnet_loss(outputs, jnp.asarray(gt), dr, mask=jnp.asarray(mask), depth_units=depth_units)
    unit = 1.0 if depth_units == "dataset" else (dmax - dmin) / 477.5
    ref = {}
    for s, depths in [(s, outputs["depths"][f"stage_{s}"]) for s in (3, 2, 1)] + [(0, (outputs["depth"],))]:
        ref[s] = 0.0
        for d in depths:
            f = H // d.shape[1]
            g = gt[:, ::f, ::f].astype(np.float64)
            v = (g >= dmin) & (g <= dmax) & mask[:, ::f, ::f]
            ref[s] += _smooth_l1(np.abs(g - np.asarray(d, np.float64)) / unit)[v].mean()
    assert float(loss) == pytest.approx(sum(ref.values()), rel=1e-5)
    for s, value in ref.items():  # each stage's part: its iterations' terms (stage 0 is the refined depth)
        assert float(parts[f"depth_stage{s}"]) == pytest.approx(value, rel=1e-5)


def test_a_patchmatchnet_training_step_from_the_official_feature_trunk(tmp_path, capsys):
    out = convert.convert(shared_path("reference", "patchmatchnet", "model_000007.ckpt"), tmp_path / "pmnet")["out"]
    official, _ = checkpoints.load_variables(out)
    cfg = config_lib.load_config(REPO_ROOT / "configs" / "hololens_patchmatchnet.py")
    assert isinstance(cfg.model, PatchmatchNetConfig) and cfg.train.init_modules == ("feature",)
    model = build_model(cfg.model)
    assert isinstance(model, PatchmatchNet)
    mesh = training.make_mesh(jax.devices()[:1])
    tx = training.make_optimizer(cfg.optim, steps_per_epoch=10)
    state = training.create_train_state(model, tx, jax.random.key(0), mesh, num_views=3, height=32, width=40)
    before = jax.device_get(state.params)
    state = train_lib._init_from(state, str(out), mesh, cfg.model, cfg.train.init_modules)
    assert "warm start from" in capsys.readouterr().out
    np.testing.assert_array_equal(np.asarray(state.params["feature"]["conv3"]["conv"]["kernel"]),
                                  official["params"]["feature"]["conv3"]["conv"]["kernel"])
    np.testing.assert_array_equal(np.asarray(state.params["patchmatch_1"]["evaluation"]["similarity_net"]["conv0"]
                                             ["conv"]["kernel"]),
                                  before["patchmatch_1"]["evaluation"]["similarity_net"]["conv0"]["conv"]["kernel"])
    scene = synthetic.make_scene(synthetic.SceneConfig(height=32, width=40, num_views=3, seed=0, supersample=1))
    gt = scene.depths[0]
    batch = {"images": scene.images[None].astype(np.float32) / 255.0, "K": scene.K[None].astype(np.float32),
             "E": scene.E[None].astype(np.float32), "depth_range": np.asarray([scene.depth_range], np.float32),
             "depth_gt": gt[None], "mask": ((gt >= scene.depth_range[0]) & (gt <= scene.depth_range[1]))[None]}
    step = training.make_train_step(model, tx, cfg.loss, jax.random.key(1), mesh)
    new, metrics = step(state, training.global_batch(batch, mesh))
    assert np.isfinite(float(metrics["loss"])) and float(metrics["loss"]) > 0
    assert int(new.step) == 1 and int(new.skipped) == 0
    moved = np.asarray(new.params["patchmatch_1"]["evaluation"]["similarity_net"]["conv0"]["conv"]["kernel"])
    assert not np.array_equal(moved, before["patchmatch_1"]["evaluation"]["similarity_net"]["conv0"]["conv"]["kernel"])
