"""Training: the optimiser's schedule and matcher partition (closed forms), the sharded step
against the single-device step, BatchNorm's batch statistics against a numpy convolution, the
non-finite guard, checkpoints restored onto another device count, TensorBoard event files
decoded with protobuf, and whole runs in subprocesses: the outputs of a run, SIGKILL + resume
against an uninterrupted run, and two ``jax.distributed`` processes on loopback against one.

Shapes are tiny (32 x 40 images, 3 views, reduced model widths, the baseline samplers). Most of
the time is XLA compilation of the train step (~30 s per device layout on the 2-core CPU); the
subprocess runs share a persistent compilation cache.
"""

import dataclasses
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from conftest import REPO_ROOT

from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax import inference, run_log, runtime, training
from ds_pmnet_jax.data import synthetic
from ds_pmnet_jax.experiment import CheckpointConfig, OptimConfig, TrainConfig
from ds_pmnet_jax.models.ds_pmnet import DSPMNet
from ds_pmnet_jax.models.inputs import INIT_COMPILER_OPTIONS
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig

SYNTHETIC_CPU = REPO_ROOT / "configs" / "synthetic_cpu.py"

# Reduced widths, 4 levels; the plane indicator's widths too, for the partition test.
TINY_MODEL = [
    "model.feature_channels=(16, 8, 8, 4)", "model.m0=8", "model.m1=(0, 4, 4, 4)", "model.m2=(0, 4, 4, 4)",
    "model.groups=(4, 4, 4, 2)", "model.num_neighbors=8", "model.corr_radius=2", "model.decoder_width=8",
    "model.decoder_blocks=2", "model.uncertainty_channels=(4, 4)", "model.regulariser_channels=4",
]
# The steps that get compiled use the Table 3 baseline samplers (fixed ring propagation, uniform
# perturbation): the training machinery does not depend on them, and the step compiles in ~60 %
# of the plane-flow model's time (29 s against 49 s measured on the 2-core CPU).
BASELINE_SAMPLERS = ["model.propagation=fixed", "model.perturbation=uniform"]
# Adam's first update is lr * sign(g) wherever |g| >> eps, so a gradient that is zero in exact
# arithmetic (a bias before a softmax, a weight whose contributions cancel) moves by +-lr on
# rounding noise alone, differently for every reduction order. With eps = 1e-3 the update is
# smooth in g and two reduction orders can be compared to 1e-5.
SMOOTH_ADAM = ["optim.adam_eps=1e-3"]
# ... and L_depth in the data's units: in depth-range units the synthetic scenes' gradients are
# ~80 times larger, which makes eps = 1e-3 small again (the layouts then differ by rounding).
DATA_UNITS_LOSS = ["loss.depth_units=dataset"]
H, W, V = 32, 40, 3


def _scene_batch(seeds=(0, 1)) -> dict:
    """A global batch of synthetic references and their two best sources (numpy)."""
    samples = [synthetic.reference_sample(synthetic.make_scene(synthetic.SceneConfig(height=H, width=W, num_views=4,
                                                                                     seed=seed)), 0, V)
               for seed in seeds]
    return {k: np.stack([s[k] for s in samples]) for k in training.BATCH_KEYS}


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(tree))]


def _max_abs_diff(a, b) -> float:
    pairs = zip(_leaves(a), _leaves(b))
    return max(float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))) for x, y in pairs)


# ---------------------------------------------------------------------------------------------
# In-process: one compile per device layout, shared by the tests below
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    assert jax.device_count() == 2, "conftest sets JAX_NUM_CPU_DEVICES=2 before JAX starts"
    cfg = config_lib.load_config(SYNTHETIC_CPU, TINY_MODEL + BASELINE_SAMPLERS + SMOOTH_ADAM + DATA_UNITS_LOSS)
    model = DSPMNet(cfg.model)
    tx = training.make_optimizer(cfg.optim, steps_per_epoch=10)
    schedule = training.piecewise_schedule(cfg.optim.learning_rate, 10, cfg.optim.decay_epochs, cfg.optim.decay_factor)
    meshes = {n: training.make_mesh(jax.devices()[:n]) for n in (2, 1)}
    batch = _scene_batch()
    times = {}
    t0 = time.perf_counter()
    state2 = training.create_train_state(model, tx, jax.random.key(0), meshes[2], num_views=V, height=H, width=W)
    jax.block_until_ready(state2)
    times["init"] = time.perf_counter() - t0
    states = {2: state2, 1: jax.device_put(state2, training.replicated(meshes[1]))}
    steps, new, metrics = {}, {}, {}
    for n, mesh in meshes.items():
        steps[n] = training.make_train_step(model, tx, cfg.loss, jax.random.key(1), mesh, schedule=schedule,
                                            donate=False)
        t0 = time.perf_counter()
        new[n], metrics[n] = steps[n](states[n], training.global_batch(batch, mesh))
        jax.block_until_ready(new[n])
        times[f"first_step_{n}dev"] = time.perf_counter() - t0
    print("compile + first run times (s):", {k: round(v, 1) for k, v in times.items()})
    return SimpleNamespace(cfg=cfg, model=model, tx=tx, meshes=meshes, batch=batch, states=states, steps=steps,
                           new=new, metrics=metrics, times=times)


@pytest.mark.slow
def test_sharded_step_matches_single_device_step(tiny):
    assert jax.device_count() == 2
    batch = training.global_batch(tiny.batch, tiny.meshes[2])
    shards = batch["images"].addressable_shards
    assert len(shards) == 2 and {s.data.shape[0] for s in shards} == {1}  # one sample per device
    assert {d.id for d in tiny.new[2].params["features"]["conv0"]["conv"]["kernel"].devices()} == {0, 1}
    m1, m2 = jax.device_get(tiny.metrics[1]), jax.device_get(tiny.metrics[2])
    assert m1["finite"] == m2["finite"] == 1.0
    np.testing.assert_allclose(m2["loss"], m1["loss"], rtol=1e-5)
    np.testing.assert_allclose(m2["grad_norm"], m1["grad_norm"], rtol=1e-4)
    # The update is real (lr 1e-3) and both layouts give the same new parameters.
    assert _max_abs_diff(tiny.new[1].params, tiny.states[1].params) > 5e-4
    assert _max_abs_diff(tiny.new[2].params, tiny.new[1].params) < 1e-5
    assert _max_abs_diff(tiny.new[2].batch_stats, tiny.new[1].batch_stats) < 1e-5
    assert _max_abs_diff(tiny.new[2].opt_state, tiny.new[1].opt_state) < 1e-5


def test_a_step_takes_the_training_xla_flags_as_its_own_options(tiny, monkeypatch):
    """make_train_step and make_eval_step compile ``xla_flags`` into the step when given
    (runtime.flags_as_compiler_options), so a process that JAX already runs can compile a step as
    train.py's: without XLA:CPU's YNNPACK fusions, which XLA's defaults make even of a small
    reduction. Without ``xla_flags`` a step keeps the process's settings."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    options = runtime.flags_as_compiler_options(TrainConfig.xla_flags)
    assert options == {"xla_cpu_experimental_ynn_fusion_type": ""}

    def sum_of_squares(x):
        return jnp.sum(jnp.square(x), axis=(0, 1))

    x = jnp.ones((64, 64, 16))
    assert "ynn" in jax.jit(sum_of_squares).lower(x).compile().as_text()
    assert "ynn" not in jax.jit(sum_of_squares, compiler_options=options).lower(
        x).compile().as_text()
    # Both steps hand jax.jit the options when given, and none without (read off the call).
    real_jit, seen = jax.jit, []
    monkeypatch.setattr(jax, "jit", lambda *a, **kw: seen.append(kw.get("compiler_options")) or real_jit(*a, **kw))
    for flags in (tiny.cfg.train.xla_flags, None):
        training.make_train_step(tiny.model, tiny.tx, tiny.cfg.loss, jax.random.key(1), tiny.meshes[1],
                                 xla_flags=flags)
        training.make_eval_step(tiny.model, tiny.cfg.loss, jax.random.key(2), tiny.meshes[1], xla_flags=flags)
    monkeypatch.setattr(jax, "jit", real_jit)
    assert seen == [options, options, None, None]
    mesh = tiny.meshes[1]
    batch = training.global_batch(tiny.batch, mesh)
    # The fixture's train step, made without xla_flags (lowering it again reads JAX's cache).
    assert "ynn" in tiny.steps[1].lower(tiny.states[1], batch).compile().as_text()
    step = training.make_eval_step(tiny.model, tiny.cfg.loss, jax.random.key(2), mesh,
                                   xla_flags=tiny.cfg.train.xla_flags)
    assert "ynn" not in step.lower(tiny.states[1], batch).compile().as_text()


def test_the_init_compile_options_give_the_variables_of_xla_defaults(tiny):
    """create_train_state and inference.init_variables compile model.init without LLVM's
    optimisations (models.inputs.INIT_COMPILER_OPTIONS): the same bits as XLA's defaults, for
    DS-PMNet (the tiny fixture's state, optimiser state included) and the PatchmatchNet port."""
    assert INIT_COMPILER_OPTIONS == {"xla_backend_optimization_level": 0}
    init = training.model_init_fn(tiny.model, tiny.tx, V, H, W)
    want = jax.jit(init, out_shardings=training.replicated(tiny.meshes[2]))(jax.random.key(0))
    assert jax.tree_util.tree_structure(want) == jax.tree_util.tree_structure(tiny.states[2])
    for got, ref in zip(_leaves(tiny.states[2]), _leaves(want)):
        np.testing.assert_array_equal(got, ref)
    key = jax.random.key(7)
    got = inference.init_variables(PatchmatchNetConfig(), key)
    defaults = jax.jit(inference._init_model, static_argnames=("model_config",))  # XLA's default options
    want = defaults(*jax.random.split(key), model_config=PatchmatchNetConfig())
    assert jax.tree_util.tree_structure(want) == jax.tree_util.tree_structure(got)
    for a, b in zip(_leaves(got), _leaves(want)):
        np.testing.assert_array_equal(a, b)
    # Inside another trace both leave the options out: XLA takes them at the top level only.
    shapes = jax.eval_shape(lambda k: training.create_train_state(tiny.model, tiny.tx, k, tiny.meshes[2], num_views=V,
                                                                  height=H, width=W), jax.random.key(0))
    assert jax.tree.map(jnp.shape, shapes) == jax.tree.map(jnp.shape, tiny.states[2])
    nested = jax.eval_shape(lambda k: inference.init_variables(PatchmatchNetConfig(), k), key)
    assert jax.tree.map(jnp.shape, nested) == jax.tree.map(jnp.shape, want)


def _conv0_batch_moments(images: np.ndarray, kernel: np.ndarray, samples) -> tuple[np.ndarray, np.ndarray]:
    """Mean and (biased) variance per channel of the 3x3, pad-1 convolution of the given samples'
    views (``[B, V, H, W, 3]``), over (views, y, x): BatchNorm's batch statistics."""
    x = images[list(samples)].reshape((-1,) + images.shape[2:]).astype(np.float64)
    pad = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    out = np.zeros(x.shape[:3] + (kernel.shape[-1],))
    for dy in range(3):
        for dx in range(3):
            out += pad[:, dy:dy + x.shape[1], dx:dx + x.shape[2]] @ kernel[dy, dx].astype(np.float64)
    return out.mean(axis=(0, 1, 2)), out.var(axis=(0, 1, 2))


@pytest.mark.slow
def test_batchnorm_statistics_are_over_the_global_batch(tiny):
    kernel = np.asarray(tiny.states[1].params["features"]["conv0"]["conv"]["kernel"])
    old = jax.device_get(tiny.states[1].batch_stats["features"]["conv0"]["bn"])
    momentum = 0.9  # Flax convention (PyTorch's 0.1): running = 0.9 running + 0.1 batch
    mean, var = _conv0_batch_moments(tiny.batch["images"], kernel, (0, 1))
    for n in (1, 2):
        got = jax.device_get(tiny.new[n].batch_stats["features"]["conv0"]["bn"])
        np.testing.assert_allclose(got["mean"], momentum * old["mean"] + (1 - momentum) * mean, atol=1e-5)
        np.testing.assert_allclose(got["var"], momentum * old["var"] + (1 - momentum) * var, atol=1e-5)
    # Per-device statistics (each device sees one sample) would be far off.
    half_mean, _ = _conv0_batch_moments(tiny.batch["images"], kernel, (0,))
    assert np.max(np.abs((1 - momentum) * (half_mean - mean))) > 1e-3


@pytest.mark.slow
def test_nonfinite_batch_is_skipped_and_counted(tiny):
    mesh, step, state = tiny.meshes[1], tiny.steps[1], tiny.states[1]
    bad = dict(tiny.batch, images=tiny.batch["images"].copy())
    bad["images"][1, 2, 5, 7, 0] = np.nan
    new, m = step(state, training.global_batch(bad, mesh))
    m = jax.device_get(m)
    assert not np.isfinite(m["loss"]) and m["finite"] == 0.0 and m["skipped"] == 1
    assert int(new.step) == 1 and int(new.skipped) == 1
    for name in ("params", "batch_stats", "opt_state"):
        for a, b in zip(_leaves(getattr(new, name)), _leaves(getattr(state, name))):
            np.testing.assert_array_equal(a, b)  # bit for bit, no NaN leaked in
    # The next good batch trains normally from the untouched state; the schedule counts applied updates.
    after, m2 = step(new, training.global_batch(tiny.batch, mesh))
    m2 = jax.device_get(m2)
    assert m2["finite"] == 1.0 and m2["skipped"] == 1 and int(after.step) == 2
    np.testing.assert_allclose(m2["lr"], 1e-3, rtol=1e-6)
    assert all(np.all(np.isfinite(x)) for x in _leaves(after.params))
    assert _max_abs_diff(after.params, state.params) > 5e-4
    assert step._cache_size() == 1  # states the step made feed it again without a recompile


@pytest.mark.slow
def test_checkpoint_restores_onto_another_device_count(tiny, tmp_path):
    model, tx = tiny.model, tiny.tx
    manager = training.make_checkpoint_manager(tmp_path / "two", CheckpointConfig(keep=2, keep_best=False))
    assert training.save_checkpoint(manager, tiny.new[2], data_step=1)
    manager.wait_until_finished()
    target = training.abstract_train_state(model, tx, tiny.meshes[1], num_views=V, height=H, width=W)
    restored, data_step = training.restore_checkpoint(manager, target)
    manager.close()
    assert data_step == 1 and int(restored.step) == 1
    assert restored.params["features"]["conv0"]["conv"]["kernel"].devices() == {jax.devices()[0]}
    for a, b in zip(_leaves(restored), _leaves(tiny.new[2])):
        np.testing.assert_array_equal(a, b)
    # The restored state trains exactly like the saved one moved to one device.
    batch1 = training.global_batch(tiny.batch, tiny.meshes[1])
    cont1, _ = tiny.steps[1](restored, batch1)
    cont_ref, _ = tiny.steps[1](jax.device_put(tiny.new[2], training.replicated(tiny.meshes[1])), batch1)
    for a, b in zip(_leaves(cont1), _leaves(cont_ref)):
        np.testing.assert_array_equal(a, b)
    assert tiny.steps[1]._cache_size() == 1  # a restored state is the same type: no recompile on resume
    # And back: saved from one device, restored onto two.
    manager = training.make_checkpoint_manager(tmp_path / "one", CheckpointConfig(keep=2, keep_best=False))
    assert training.save_checkpoint(manager, cont1, data_step=2)
    manager.wait_until_finished()
    target = training.abstract_train_state(model, tx, tiny.meshes[2], num_views=V, height=H, width=W)
    back, data_step = training.restore_checkpoint(manager, target)
    manager.close()
    assert data_step == 2 and int(back.step) == 2
    assert {d.id for d in back.params["features"]["conv0"]["conv"]["kernel"].devices()} == {0, 1}
    for a, b in zip(_leaves(back), _leaves(cont1)):
        np.testing.assert_array_equal(a, b)


def test_a_damaged_latest_checkpoint_is_moved_aside_and_the_one_before_restores(tiny, tmp_path):
    manager = training.make_checkpoint_manager(tmp_path / "ckpt", CheckpointConfig(keep=3, keep_best=False))
    one = jax.device_put(tiny.new[2], training.replicated(tiny.meshes[1]))
    two, _ = tiny.steps[1](one, training.global_batch(tiny.batch, tiny.meshes[1]))
    assert training.save_checkpoint(manager, one, data_step=1)
    assert training.save_checkpoint(manager, two, data_step=2)
    manager.wait_until_finished()
    data_files = [f for f in (tmp_path / "ckpt" / "2").rglob("*") if f.is_file() and f.stat().st_size > 1000]
    assert data_files
    for f in data_files:  # a copy or a disk that lost the second half of every array file
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    said = []
    target = training.abstract_train_state(tiny.model, tiny.tx, tiny.meshes[1], num_views=V, height=H, width=W)
    restored, data_step, step = training.restore_latest_intact(manager, target, log=said.append)
    assert (step, data_step, int(restored.step)) == (1, 1, 1)
    for a, b in zip(_leaves(restored), _leaves(one)):
        np.testing.assert_array_equal(a, b)
    assert len(said) == 1 and "checkpoint step 2 does not restore" in said[0]
    assert (tmp_path / "ckpt" / "damaged" / "2").is_dir() and not (tmp_path / "ckpt" / "2").exists()
    assert manager.all_steps() == [1]
    assert training.save_checkpoint(manager, two, data_step=2)  # the step number is free again
    manager.wait_until_finished()
    assert training.restore_latest_intact(manager, target, log=said.append)[2] == 2
    # Nothing restores: an error naming the folder; every damaged step is kept, the second
    # damaged step 2 beside the first.
    for step_dir in ("1", "2"):
        for f in (tmp_path / "ckpt" / step_dir).rglob("*"):
            if f.is_file() and f.stat().st_size > 1000:
                f.write_bytes(b"")
    with pytest.raises(ValueError, match=r"ckpt: no checkpoint restores"):
        training.restore_latest_intact(manager, target, log=said.append)
    assert sorted(p.name for p in (tmp_path / "ckpt" / "damaged").iterdir()) == ["1", "2", "2-2"]
    manager.close()


def test_resuming_with_another_model_or_data_config_stops_before_config_json_is_rewritten(tmp_path, capsys):
    """Issue #14 item 5: the check comes first, and config.json is written only when the run goes on."""
    from ds_pmnet_jax import train as train_lib

    workdir = tmp_path / "run"
    base = config_lib.load_config(SYNTHETIC_CPU, ["train.compilation_cache_dir=''"])
    (workdir / "checkpoints" / "30").mkdir(parents=True)  # a step was saved under base
    config_lib.save_json(base, workdir / "config.json")
    written = (workdir / "config.json").read_bytes()
    changed = config_lib.apply_overrides(base, ["model.propagation=fixed", "data.synthetic.num_train_scenes=7"])
    with pytest.raises(ValueError) as info:
        train_lib.train_and_evaluate(changed, workdir)
    message = str(info.value)
    assert "holds checkpoints trained with other settings" in message
    assert "model.propagation: 'plane_flow' -> 'fixed'" in message
    assert f"data.synthetic.num_train_scenes: {base.data.synthetic.num_train_scenes!r} -> 7" in message
    assert f"train.init_from={workdir}" in message and "train.allow_config_change=True" in message
    assert (workdir / "config.json").read_bytes() == written and not (workdir / "data").exists()
    # Loading settings, the loop's own settings, and an explicit allowance pass the check.
    train_lib._check_resumed_config(config_lib.apply_overrides(
        base, ["data.num_workers=7", "data.prefetch=5", "train.num_steps=999", "optim.learning_rate=0.5"]), workdir)
    train_lib._check_resumed_config(config_lib.apply_overrides(changed, ["train.allow_config_change=True"]), workdir)
    assert "resuming with changed settings (train.allow_config_change): model.propagation" in capsys.readouterr().err
    # No saved step: nothing depends on the old config.json.
    shutil.rmtree(workdir / "checkpoints" / "30")
    train_lib._check_resumed_config(changed, workdir)


def test_train_sets_the_heap_reuse_before_the_xla_flags_when_turned_on(tmp_path, monkeypatch):
    """``train.reuse_heap_memory`` reaches ``runtime.reuse_heap_memory`` (tested in test_runtime.py
    against the kernel's page-fault count) first thing, before JAX's flags and backend."""
    from ds_pmnet_jax import runtime
    from ds_pmnet_jax import train as train_lib

    calls = []
    monkeypatch.setattr(runtime, "reuse_heap_memory", lambda: calls.append("reuse") or True)
    monkeypatch.setattr(runtime, "add_xla_flags", lambda flags: calls.append("flags") or [])
    summary = {"step": 0, "skipped": 0, "interrupted": False, "resumed_from": None, "best_step": None,
               "first_step_s": 0.0, "step_s": 0.0}
    monkeypatch.setattr(train_lib, "train_and_evaluate", lambda cfg, workdir: summary)
    for overrides, expected in (([], ["flags"]), (["train.reuse_heap_memory=True"], ["reuse", "flags"])):
        calls.clear()
        assert train_lib.main(["--config", str(SYNTHETIC_CPU), "--workdir", str(tmp_path / "run"), *overrides]) == 0
        assert calls == expected


def test_a_workdir_saved_before_the_eps_renames_resumes_without_a_difference(tmp_path):
    """``config.json`` written before ``model.eps`` became ``model.perturbation_range`` and
    ``optim.eps`` became ``optim.adam_eps`` (e.g. /work/runs/hololens_full) reads as the same config."""
    from ds_pmnet_jax import train as train_lib

    workdir = tmp_path / "run"
    base = config_lib.load_config(SYNTHETIC_CPU, ["train.compilation_cache_dir=''"])
    (workdir / "checkpoints" / "30").mkdir(parents=True)
    tree = config_lib.to_dict(base)
    tree["model"] = {("eps" if k == "perturbation_range" else k): v for k, v in tree["model"].items()}
    tree["optim"] = {("eps" if k == "adam_eps" else k): v for k, v in tree["optim"].items()}
    (workdir / "config.json").write_text(json.dumps(tree, indent=2) + "\n")
    assert config_lib.load_json(workdir / "config.json") == base
    train_lib._check_resumed_config(base, workdir)  # no difference: resumes
    changed = config_lib.apply_overrides(base, ["model.perturbation_range=(0, 3, 2, 1)"])
    with pytest.raises(ValueError) as info:
        train_lib._check_resumed_config(changed, workdir)
    assert "(model.perturbation_range: [0.0, 2.0, 2.0, 1.0] -> [0.0, 3.0, 2.0, 1.0])" in str(info.value)


def test_matcher_partition_on_the_model_params():
    cfg = config_lib.load_config(SYNTHETIC_CPU, TINY_MODEL)
    tx = training.make_optimizer(cfg.optim, steps_per_epoch=10)
    shapes = jax.eval_shape(training.model_init_fn(DSPMNet(cfg.model), tx, V, H, W), jax.random.key(0))
    labels = training.param_labels(shapes.params)
    assert set(labels) == {"features", "plane_indicator", "matcher1", "matcher2", "matcher3", "matcher4"}
    for top, sub in labels.items():
        expected = "matcher" if top.startswith("matcher") else "default"
        assert set(jax.tree_util.tree_leaves(sub)) == {expected}


# ---------------------------------------------------------------------------------------------
# Optimiser (closed forms, no model)
# ---------------------------------------------------------------------------------------------


def test_schedule_and_matcher_rate_closed_form():
    # Adam with a constant gradient g: m_hat = g, v_hat = g^2, so the update is -lr_t g / (|g| + eps)
    # (to float32 rounding of the bias corrections, ~1e-5).
    optim = OptimConfig(learning_rate=1e-3, matcher_learning_rate=1e-5, decay_epochs=(1, 3), decay_factor=0.2,
                        adam_eps=1e-12)
    tx = training.make_optimizer(optim, steps_per_epoch=2)
    params = {"features": {"w": jnp.ones(3)}, "matcher1": {"w": jnp.ones(2)}, "matcher4": {"b": jnp.ones(1)},
              "plane_indicator": {"w": jnp.ones(2)}}
    grads = jax.tree_util.tree_map(lambda p: 0.5 * jnp.ones_like(p), params)
    assert training.param_labels(params) == {"features": {"w": "default"}, "matcher1": {"w": "matcher"},
                                             "matcher4": {"b": "matcher"}, "plane_indicator": {"w": "default"}}
    state = tx.init(params)
    factors = [1, 1, 0.2, 0.2, 0.2, 0.2, 0.04, 0.04]  # epochs 0, 0, 1, 1, 2, 2, 3, 3
    for t, factor in enumerate(factors):
        updates, state = tx.update(grads, state, params)
        for top, base in (("features", 1e-3), ("plane_indicator", 1e-3), ("matcher1", 1e-5), ("matcher4", 1e-5)):
            leaf = jax.tree_util.tree_leaves(updates[top])[0]
            np.testing.assert_allclose(np.asarray(leaf), -base * factor, rtol=1e-4, err_msg=f"{top} at step {t}")
    # The Plane Indicator at a rate of its own (a partition only when it is set).
    optim = dataclasses.replace(optim, plane_indicator_learning_rate=1e-4)
    tx = training.make_optimizer(optim, steps_per_epoch=2)
    state = tx.init(params)
    for t, factor in enumerate(factors):
        updates, state = tx.update(grads, state, params)
        for top, base in (("features", 1e-3), ("plane_indicator", 1e-4), ("matcher1", 1e-5)):
            leaf = jax.tree_util.tree_leaves(updates[top])[0]
            np.testing.assert_allclose(np.asarray(leaf), -base * factor, rtol=1e-4, err_msg=f"{top} at step {t}")
    # A model without a Plane Indicator (fixed propagation) trains as without the rate.
    fixed = {k: v for k, v in params.items() if k != "plane_indicator"}
    ref_tx = training.make_optimizer(dataclasses.replace(optim, plane_indicator_learning_rate=0.0), 2)
    got, _ = tx.update({k: grads[k] for k in fixed}, tx.init(fixed), fixed)
    want, _ = ref_tx.update({k: grads[k] for k in fixed}, ref_tx.init(fixed), fixed)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    sched = training.piecewise_schedule(1e-3, 100, (5, 9, 13), 0.2)
    for step, want in ((0, 1e-3), (499, 1e-3), (500, 2e-4), (899, 2e-4), (900, 4e-5), (1300, 8e-6)):
        np.testing.assert_allclose(float(sched(step)), want, rtol=1e-6)


def test_global_norm_clipping_comes_first():
    # With eps = 1 Adam's first update -lr g / (|g| + 1) depends on the scale of g, so clipping shows.
    base = dict(learning_rate=1e-2, matcher_learning_rate=1e-2, adam_eps=1.0, decay_epochs=())
    params = {"features": {"w": jnp.zeros(4)}}
    grads = {"features": {"w": jnp.array([3.0, 4.0, 0.0, 0.0])}}  # global norm 5
    clipped = training.make_optimizer(OptimConfig(clip_global_norm=1.0, **base), 1)
    plain = training.make_optimizer(OptimConfig(**base), 1)
    up_clip, _ = clipped.update(grads, clipped.init(params), params)
    up_ref, _ = plain.update(jax.tree_util.tree_map(lambda g: g / 5.0, grads), plain.init(params), params)
    np.testing.assert_allclose(up_clip["features"]["w"], up_ref["features"]["w"], rtol=1e-6)
    g = np.array([0.6, 0.8])  # the clipped gradient
    np.testing.assert_allclose(up_ref["features"]["w"][:2], -1e-2 * g / (g + 1.0), rtol=1e-4)


def test_batch_size_must_divide_over_devices():
    mesh = training.make_mesh(jax.devices()[:2])
    assert training.check_batch_size(4, mesh, process_count=2) == 2
    with pytest.raises(ValueError, match="multiple of the device count 2"):
        training.check_batch_size(3, mesh)


# ---------------------------------------------------------------------------------------------
# TensorBoard event files
# ---------------------------------------------------------------------------------------------


def test_crc32c_known_values():
    # RFC 3720 (iSCSI) appendix B.4 test vectors, and the usual check value.
    assert run_log.crc32c(bytes(32)) == 0x8A9136AA
    assert run_log.crc32c(b"\xff" * 32) == 0x62A8AB43
    assert run_log.crc32c(bytes(range(32))) == 0x46DD794E
    assert run_log.crc32c(bytes(range(31, -1, -1))) == 0x113FDB5C
    assert run_log.crc32c(b"123456789") == 0xE3069283


def _event_class():
    """``Event`` built with protobuf from a hand-written descriptor (an independent decoder)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    opt, rep = F.LABEL_OPTIONAL, F.LABEL_REPEATED

    def field(name, number, kind, label=opt, type_name=None):
        f = F(name=name, number=number, type=kind, label=label)
        if type_name:
            f.type_name = type_name
        return f

    fdp = descriptor_pb2.FileDescriptorProto(name="ds_pmnet_test_event.proto", package="tbtest", syntax="proto3")
    fdp.message_type.add(name="Value").field.extend([field("tag", 1, F.TYPE_STRING),
                                                     field("simple_value", 2, F.TYPE_FLOAT)])
    fdp.message_type.add(name="Summary").field.extend([field("value", 1, F.TYPE_MESSAGE, rep, ".tbtest.Value")])
    fdp.message_type.add(name="SessionLog").field.extend([field("status", 1, F.TYPE_INT32)])
    fdp.message_type.add(name="Event").field.extend([
        field("wall_time", 1, F.TYPE_DOUBLE), field("step", 2, F.TYPE_INT64), field("file_version", 3, F.TYPE_STRING),
        field("summary", 5, F.TYPE_MESSAGE, opt, ".tbtest.Summary"),
        field("session_log", 7, F.TYPE_MESSAGE, opt, ".tbtest.SessionLog")])
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("tbtest.Event"))


def _read_events(path) -> list:
    """Parse TFRecord framing (checking both masked CRCs) and decode every Event."""
    Event = _event_class()

    def masked(data):
        crc = run_log.crc32c(data)
        return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF

    raw = path.read_bytes()
    events, pos = [], 0
    while pos < len(raw):
        header = raw[pos:pos + 8]
        (length,), (length_crc,) = struct.unpack("<Q", header), struct.unpack("<I", raw[pos + 8:pos + 12])
        assert length_crc == masked(header)
        data = raw[pos + 12:pos + 12 + length]
        (data_crc,) = struct.unpack("<I", raw[pos + 12 + length:pos + 16 + length])
        assert data_crc == masked(data)
        events.append(Event.FromString(data))
        pos += 16 + length
    assert pos == len(raw)
    return events


def test_event_writer_output_decodes(tmp_path):
    start = time.time()
    writer = run_log.EventWriter(tmp_path)
    writer.scalars(3, {"train/loss": 1.5, "val/mae": 0.1, "skipme": True})
    writer.scalars(2**40, {"train/loss": -2.25})
    writer.session_start(2)
    writer.close()
    (path,) = tmp_path.glob("events.out.tfevents.*")
    events = _read_events(path)
    assert len(events) == 4
    assert events[0].file_version == "brain.Event:2"
    assert events[1].step == 3 and start - 1 <= events[1].wall_time <= time.time() + 1
    assert [(v.tag, v.simple_value) for v in events[1].summary.value] == [("train/loss", 1.5),
                                                                         ("val/mae", np.float32(0.1))]
    assert events[2].step == 2**40 and events[2].summary.value[0].simple_value == -2.25
    assert events[3].step == 2 and events[3].session_log.status == 1  # START


# ---------------------------------------------------------------------------------------------
# Whole runs in subprocesses
# ---------------------------------------------------------------------------------------------

NUM_STEPS = 30  # 6 samples, batch 2: 3 steps per epoch, so the 0.2 decays at epochs 5 and 9 happen


def _run_overrides(root) -> list[str]:
    return TINY_MODEL + BASELINE_SAMPLERS + SMOOTH_ADAM + [
        "optim.decay_epochs=(5, 9, 13)", "optim.matcher_learning_rate=1e-5",  # the DTU recipe's schedule
        f"data.root={root / 'data'}", "data.num_views=3", "data.num_workers=1",
        "data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1", "data.synthetic.num_views=3",
        f"data.synthetic.height={H}", f"data.synthetic.width={W}",
        f"train.num_steps={NUM_STEPS}", "train.log_every_steps=1", f"train.compilation_cache_dir={root / 'jax_cache'}",
        "checkpoint.every_steps=3", "checkpoint.keep=3", "val.every_steps=6", "val.picture_every_steps=6",
    ]


def _launch(workdir, overrides, *, devices=1, extra=()):
    env = dict(os.environ, JAX_NUM_CPU_DEVICES=str(devices),
               PYTHONPATH=os.pathsep.join([str(REPO_ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    workdir.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(REPO_ROOT / "train.py"), "--config", str(SYNTHETIC_CPU), "--workdir", str(workdir),
           "--no-progress", *extra, *overrides]
    with open(f"{workdir}.log", "a") as log:
        return subprocess.Popen(cmd, cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


def _finish(proc, workdir, timeout=600) -> None:
    rc = proc.wait(timeout=timeout)
    if rc != 0:
        tail = open(f"{workdir}.log").read()[-4000:]
        raise AssertionError(f"train.py exited with {rc}:\n{tail}")


def _records(workdir) -> list[dict]:
    out = []
    path = workdir / "metrics.jsonl"
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a line being written
                pass
    return out


def _train_records(workdir) -> dict[int, dict]:
    recs = [r for r in _records(workdir) if "train/loss" in r]
    steps = [r["step"] for r in recs]
    assert len(steps) == len(set(steps)), f"duplicate steps in {workdir / 'metrics.jsonl'}"
    return {r["step"]: r for r in recs}


def _restore_all(workdir, cfg):
    """Every committed step of a workdir, restored (a damaged step raises)."""
    model = DSPMNet(cfg.model)
    tx = training.make_optimizer(cfg.optim, 3)
    mesh = training.make_mesh(jax.devices()[:1])
    target = training.abstract_train_state(model, tx, mesh, num_views=V, height=H, width=W)
    manager = ocp.CheckpointManager(workdir / "checkpoints", options=ocp.CheckpointManagerOptions(read_only=True))
    try:
        return {s: training.restore_checkpoint(manager, target, s) for s in manager.all_steps()}
    finally:
        manager.close()


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """An uninterrupted single-process run (1 device) of NUM_STEPS steps."""
    root = tmp_path_factory.mktemp("runs")
    overrides = _run_overrides(root)
    workdir = root / "reference"
    t0 = time.perf_counter()
    _finish(_launch(workdir, overrides), workdir)
    print(f"reference run: {time.perf_counter() - t0:.1f} s")
    cfg = config_lib.load_config(SYNTHETIC_CPU, overrides + ["train.progress=False"])  # what --no-progress adds
    return SimpleNamespace(root=root, overrides=overrides, workdir=workdir, cfg=cfg)


@pytest.mark.slow
def test_run_writes_config_metrics_events_pictures_checkpoints(reference_run):
    wd, cfg = reference_run.workdir, reference_run.cfg
    assert config_lib.load_json(wd / "config.json") == cfg
    said = open(f"{wd}.log").read().splitlines()
    assert said.count("train: compiling the training step (the first step includes it)...") == 1
    train = _train_records(wd)
    assert sorted(train) == list(range(1, NUM_STEPS + 1))
    assert all(np.isfinite(r["train/loss"]) and r["train/finite"] == 1.0 for r in train.values())
    for step, want in ((1, 1e-3), (15, 1e-3), (16, 2e-4), (27, 2e-4), (28, 4e-5)):  # lr of the update made at step-1
        np.testing.assert_allclose(train[step]["train/lr"], want, rtol=1e-6)
    val = {r["step"]: r for r in _records(wd) if "val/mae" in r}
    assert sorted(val) == [0, 6, 12, 18, 24, 30]  # 0: the initial parameters (val.at_start)
    assert all(r["val/num_valid"] > 0 and 0 <= r["val/rel<0.05"] <= 100 for r in val.values())
    # TensorBoard holds the same numbers (as float32).
    (events_file,) = (wd / "tensorboard").glob("events.out.tfevents.*")
    tb = {}
    for e in _read_events(events_file):
        for v in e.summary.value:
            tb[(e.step, v.tag)] = v.simple_value
    for step, rec in train.items():
        assert tb[(step, "train/loss")] == np.float32(rec["train/loss"])
    assert tb[(30, "val/mae")] == np.float32(val[30]["val/mae"])
    # Pictures of the fixed validation sample.
    import cv2

    for name in ("image", "depth", "depth_gt", "error", "uncertainty", "confidence", "flow"):
        img = cv2.imread(str(wd / "pictures" / f"{30:07d}_{name}.png"))
        assert img is not None and img.shape == (H, W, 3), name
    # Checkpoints: the latest 3 plus the best validated step by val/mae.
    best = min((s for s in val if s), key=lambda s: val[s]["val/mae"])  # step 0 has no checkpoint
    restored = _restore_all(wd, cfg)
    assert set(restored) == {24, 27, 30} | {best}
    state, data_step = restored[30]
    assert int(state.step) == 30 and data_step == 30 and int(state.skipped) == 0
    # The evaluation loader reads the workdir's latest step.
    from ds_pmnet_jax import checkpoints

    variables, model_cfg = checkpoints.load_variables(wd)
    assert model_cfg == cfg.model
    for a, b in zip(_leaves(variables["params"]), _leaves(state.params)):
        np.testing.assert_array_equal(a, b)


def _committed_steps(workdir) -> set[int]:
    folder = workdir / "checkpoints"
    return {int(p.name) for p in folder.iterdir() if p.name.isdigit()} if folder.is_dir() else set()


def _signal_when(proc, workdir, ready, sig) -> int:
    """Send ``sig`` once ``ready(last logged step)`` holds; returns that step."""
    deadline = time.time() + 600
    while True:
        assert time.time() < deadline, "the run never got ready to be signalled"
        assert proc.poll() is None, f"the run ended before the signal:\n{open(f'{workdir}.log').read()[-3000:]}"
        done = [r["step"] for r in _records(workdir) if "train/loss" in r]
        if done and ready(max(done)):
            proc.send_signal(sig)
            return max(done)
        time.sleep(0.01)


@pytest.mark.slow
def test_sigterm_and_sigkill_then_resume_match_uninterrupted_run(reference_run):
    ref = _train_records(reference_run.workdir)
    workdir, overrides = reference_run.root / "killed", reference_run.overrides
    # SIGTERM: the run saves a checkpoint at the step it was on (not a multiple of 3 in general) and exits.
    proc = _launch(workdir, overrides)
    _signal_when(proc, workdir, lambda s: s >= 8, signal.SIGTERM)
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM
    (stopped,) = [r for r in _records(workdir) if r.get("event") == "interrupted"]
    assert stopped["step"] >= 8 and stopped["step"] in _committed_steps(workdir)
    # SIGKILL after the resumed run has written a checkpoint of its own: nothing gets saved.
    proc = _launch(workdir, overrides)
    killed_at = _signal_when(proc, workdir, lambda s: max(_committed_steps(workdir)) > stopped["step"]
                             and s > max(_committed_steps(workdir)), signal.SIGKILL)
    assert proc.wait(timeout=60) == -signal.SIGKILL
    # Every numbered folder is a complete step that restores; unfinished saves stay temporary.
    restored = _restore_all(workdir, reference_run.cfg)
    assert _committed_steps(workdir) == set(restored) and max(restored) > stopped["step"]
    for step, (state, data_step) in restored.items():
        assert int(state.step) == step == data_step
    # Resume again: the losses equal the uninterrupted run's, step for step.
    _finish(_launch(workdir, overrides), workdir)
    resumes = [r["step"] for r in _records(workdir) if r.get("event") == "resume"]
    assert resumes == [stopped["step"], max(restored)]
    got = _train_records(workdir)
    assert sorted(got) == list(range(1, NUM_STEPS + 1))
    for step in range(1, NUM_STEPS + 1):
        for key in ("train/loss", "train/grad_norm", "train/lr"):
            np.testing.assert_allclose(got[step][key], ref[step][key], rtol=1e-6, err_msg=f"{key} at step {step}")
    assert not any((workdir / "checkpoints" / training.TRASH).iterdir())  # deleted steps are gone
    final = _restore_all(workdir, reference_run.cfg)[NUM_STEPS][0]
    final_ref = _restore_all(reference_run.workdir, reference_run.cfg)[NUM_STEPS][0]
    assert _max_abs_diff(final.params, final_ref.params) < 1e-6
    print(f"SIGTERM at step {stopped['step']}, SIGKILL after step {killed_at}, resumed from {resumes}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_on_loopback_match_one_process(reference_run):
    """Two processes x 1 CPU device resume the one-process run's step-24 checkpoint and train
    steps 25..28 (across the x0.2 decay at step 27); their losses match the one-process run's."""
    ref = _train_records(reference_run.workdir)
    workdir = reference_run.root / "two_processes"
    shutil.copytree(reference_run.workdir / "checkpoints" / "24", workdir / "checkpoints" / "24")
    overrides = reference_run.overrides + ["train.num_steps=28", "val.every_steps=0", "val.picture_every_steps=0"]
    port = _free_port()
    procs = [_launch(workdir, overrides, devices=1, extra=("--coordinator_address", f"127.0.0.1:{port}",
                                                          "--num_processes", "2", "--process_id", str(i)))
             for i in (0, 1)]
    for p in procs:
        _finish(p, workdir)
    (resume,) = [r for r in _records(workdir) if r.get("event") == "resume"]
    assert (resume["step"], resume["processes"], resume["devices"]) == (24, 2, 2)
    got = _train_records(workdir)
    assert sorted(got) == [25, 26, 27, 28]
    for step in got:
        np.testing.assert_allclose(got[step]["train/loss"], ref[step]["train/loss"], rtol=1e-5)
        # The two processes' programs (batch 1 each) round otherwise than the one process's (batch
        # 2), and the gradient passes through points where rounding picks the branch (the max over
        # the hypotheses, where clipped hypotheses tie; ReLUs): the gradient norm differed by up
        # to 3.5e-5 in a run before the hypotheses' parts were warped apart (warp_parts) and
        # 4.1e-4 in one after, the losses by at most 9e-7 in both. A process's share lost or
        # counted twice would change it by far more.
        np.testing.assert_allclose(got[step]["train/grad_norm"], ref[step]["train/grad_norm"], rtol=2e-3)
        np.testing.assert_allclose(got[step]["train/lr"], ref[step]["train/lr"], rtol=1e-6)
    state, data_step = _restore_all(workdir, reference_run.cfg)[28]
    assert int(state.step) == 28 == data_step
