"""Warm start of DS-PMNet from the converted official PatchmatchNet checkpoint (train.init_from)."""

import jax
import jax.numpy as jnp
import numpy as np
from conftest import shared_path

from ds_pmnet_jax import checkpoints, convert, training
from ds_pmnet_jax import train as train_lib
from ds_pmnet_jax.experiment import OptimConfig
from ds_pmnet_jax.models.ds_pmnet import DSPMNet, DSPMNetConfig

FEATURE_LAYERS = [f"conv{k}" for k in range(11)] + ["inner1", "inner2", "output1", "output2", "output3"]


def _official_state_dict():
    weights = shared_path("reference", "patchmatchnet", "model_000007_weights.npz")
    with np.load(weights) as f:
        return {k.removeprefix("module."): f[k] for k in f.files}


def test_merge_loads_the_whole_patchmatchnet_feature_trunk(tmp_path):
    out = convert.convert(shared_path("reference", "patchmatchnet", "model_000007.ckpt"), tmp_path / "pmnet")["out"]
    source, _ = checkpoints.load_variables(out)
    model = DSPMNet(DSPMNetConfig())
    zeros = jnp.zeros
    target = jax.eval_shape(lambda k: model.init({"params": k}, zeros((1, 3, 64, 80, 3)), zeros((1, 3, 3, 3)),
                                                 zeros((1, 3, 4, 4)), zeros((1, 2)), key=jax.random.key(0)),
                            jax.random.key(0))
    merged, report = checkpoints.merge_matching(dict(target), source, checkpoints.PATCHMATCHNET_TO_DS_PMNET)
    loaded = set(report["loaded"])
    for layer in FEATURE_LAYERS:
        assert any(n.startswith(f"params/features/{layer}/") for n in loaded), layer
    assert not any("matcher" in n or "plane_indicator" in n for n in loaded)
    # DS-PMNet's fourth level (inner3, output4) has no PatchmatchNet counterpart.
    assert {"params/features/inner3/kernel", "params/features/output4/kernel"} <= set(report["not_in_source"])
    assert not report["shape_mismatch"]
    # Values against the official state dict in PyTorch's layout (OIHW -> HWIO).
    sd = _official_state_dict()
    np.testing.assert_array_equal(merged["params"]["features"]["conv2"]["conv"]["kernel"],
                                  sd["feature.conv2.conv.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(merged["batch_stats"]["features"]["conv10"]["bn"]["var"],
                                  sd["feature.conv10.bn.running_var"])
    np.testing.assert_array_equal(merged["params"]["features"]["inner1"]["bias"], sd["feature.inner1.bias"])
    text = checkpoints.summarize_merge(report)
    assert "loaded 62 arrays" in text and "params/features (40)" in text


def test_init_from_a_patchmatchnet_checkpoint_warm_starts_the_features(tmp_path, capsys):
    out = convert.convert(shared_path("reference", "patchmatchnet", "model_000007.ckpt"), tmp_path / "pmnet")["out"]
    cfg = DSPMNetConfig(m0=8, m1=(0, 4, 4, 4), m2=(0, 4, 4, 4), num_neighbors=8, corr_radius=2, decoder_width=8,
                        decoder_blocks=2, uncertainty_channels=(4, 4), regulariser_channels=4)
    model = DSPMNet(cfg)
    mesh = training.make_mesh()
    tx = training.make_optimizer(OptimConfig(), steps_per_epoch=10)
    state = training.create_train_state(model, tx, jax.random.key(0), mesh, num_views=2, height=32, width=40)
    before = jax.device_get(state.params)
    state = train_lib._init_from(state, str(out), mesh, cfg)
    printed = capsys.readouterr().out
    assert "warm start from" in printed and "loaded 62 arrays" in printed
    sd = _official_state_dict()
    np.testing.assert_array_equal(np.asarray(state.params["features"]["conv0"]["conv"]["kernel"]),
                                  sd["feature.conv0.conv.weight"].transpose(2, 3, 1, 0))
    # Everything outside the trunk keeps its initial value.
    for name in ("plane_indicator", "matcher1", "matcher2", "matcher3", "matcher4"):
        same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(np.asarray(a), b)), state.params[name],
                                      before[name])
        assert all(jax.tree_util.tree_leaves(same)), name
