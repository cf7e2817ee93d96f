"""Tests of the torch-free converter CLI (ds_pmnet_jax.convert) and the Orbax checkpoints.

References: the official checkpoints and the numpy copy of the paper state dict in
``../shared/reference/patchmatchnet`` (``model_000007_weights.npz``, read with numpy only), the
key listings ``keys.txt`` / ``keys_params_000007.txt`` of both checkpoints, and the README's
parameter count (221,925).
"""

import importlib.abc
import shutil
import subprocess
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from conftest import REPO_ROOT, shared_path

from ds_pmnet_jax import checkpoints, convert
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig, params_from_state_dict

_REF = ("reference", "patchmatchnet")
# A failed Orbax read leaves an asyncio callback behind ("Event loop is closed"), reported
# whenever it is garbage-collected; harmless.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


class _NoTorch(importlib.abc.MetaPathFinder):
    """Fails any ``import torch`` while installed (whether or not torch is installed)."""

    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise AssertionError(f"something imported {name}")
        return None


@pytest.fixture
def no_torch():
    finder = _NoTorch()
    sys.meta_path.insert(0, finder)
    yield
    sys.meta_path.remove(finder)


def _paper_npz():
    with np.load(shared_path(*_REF, "model_000007_weights.npz")) as f:
        return {k: f[k] for k in f.files}


def _listed_keys(name):
    """State-dict keys (``module.`` stripped, ``num_batches_tracked`` dropped) of a key listing."""
    keys = set()
    for line in shared_path(*_REF, name).read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        key = line.split("\t")[0].removeprefix("module.")
        if not key.endswith("num_batches_tracked"):
            keys.add(key)
    return keys


def _same_bits(a, b):
    same = jax.tree_util.tree_map(lambda x, y: x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(),
                                  a, b)
    return jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b) and all(jax.tree_util.tree_leaves(same))


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    out = tmp_path_factory.mktemp("convert") / "pmnet_paper"
    finder = _NoTorch()
    sys.meta_path.insert(0, finder)
    try:
        rc = convert.main([str(shared_path(*_REF, "model_000007.ckpt")), str(out),
                           "--config", str(REPO_ROOT / "configs" / "patchmatchnet_dtu_eval.py")])
    finally:
        sys.meta_path.remove(finder)
    assert rc == 0
    return out


def test_cli_converts_the_paper_checkpoint_bit_exactly(converted, no_torch):
    assert sorted(p.name for p in converted.iterdir()) == ["model_config.json", "variables"]
    variables, model_config = checkpoints.load_variables(converted)
    assert model_config == PatchmatchNetConfig()
    reference = params_from_state_dict(_paper_npz())  # numpy-only route to the same weights
    assert _same_bits(variables, reference)
    assert convert.count_parameters(variables) == 221_925
    n_stats = sum(a.size for a in jax.tree_util.tree_leaves(variables["batch_stats"]))
    assert n_stats == sum(a.size for k, a in _paper_npz().items() if k.endswith(("running_mean", "running_var")))
    assert "torch" not in sys.modules


def test_head_checkpoint_fails_listing_every_key(tmp_path, capsys, no_torch):
    """HEAD's architecture (view-weight nets in stages 2 and 1, stage-1 propagation) cannot be
    represented by the paper port: the CLI fails and lists exactly the keys that differ."""
    head = _listed_keys("keys_params_000007.txt")
    paper = _listed_keys("keys.txt")
    unknown, missing = sorted(head - paper), sorted(paper - head)
    assert len(unknown) > 0
    out = tmp_path / "head"
    rc = convert.main([str(shared_path(*_REF, "params_000007.ckpt")), str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "params_000007.ckpt" in err and "242 keys" in err
    for key in unknown:
        assert f"'{key}'" in err, key
    if missing:
        assert "missing keys" in err
    else:
        assert "missing keys" not in err
    for key in paper & head:  # keys both share map fine and are not listed
        assert f"'{key}'" not in err, key
    assert not out.exists()
    assert "torch" not in sys.modules


def test_cli_subprocess_never_imports_torch(tmp_path):
    probe = ("import sys, runpy; sys.argv = ['convert'] + sys.argv[1:]\n"
             "try:\n    runpy.run_module('ds_pmnet_jax.convert', run_name='__main__')\n"
             "except SystemExit as e:\n    print('rc', e.code, 'torch' in sys.modules)\n")
    out = tmp_path / "npz_export"
    proc = subprocess.run([sys.executable, "-c", probe, str(shared_path(*_REF, "model_000007_weights.npz")), str(out)],
                          capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert proc.stdout.strip().endswith("rc 0 False"), proc.stdout + proc.stderr
    assert "221,925 parameters" in proc.stdout
    variables, _ = checkpoints.load_variables(out)
    assert _same_bits(variables, params_from_state_dict(_paper_npz()))


def test_existing_export_is_not_overwritten(converted, tmp_path, capsys):
    out = tmp_path / "again"
    shutil.copytree(converted, out)
    rc = convert.main([str(shared_path(*_REF, "model_000007.ckpt")), str(out)])
    assert rc == 1 and "already there" in capsys.readouterr().err
    assert convert.main([str(shared_path(*_REF, "model_000007.ckpt")), str(out), "--overwrite"]) == 0


def test_corrupt_or_missing_inputs_give_clear_errors(converted, tmp_path, capsys):
    # A truncated torch checkpoint.
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(shared_path(*_REF, "model_000007.ckpt").read_bytes()[:100_000])
    assert convert.main([str(truncated), str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert str(truncated) in err and "truncated" in err
    # Not a checkpoint at all.
    junk = tmp_path / "junk.ckpt"
    junk.write_text("hello")
    assert convert.main([str(junk), str(tmp_path / "y")]) == 1
    assert f"{junk}: not a torch checkpoint" in capsys.readouterr().err
    # A folder where the checkpoint file belongs is named as a folder, not as missing.
    for folder in (tmp_path / "ckpt_dir", tmp_path / "sd.npz"):
        folder.mkdir()
        assert convert.main([str(folder), str(tmp_path / "z")]) == 1
        assert f"{folder}: a folder, not a" in capsys.readouterr().err
    assert convert.main([str(tmp_path / "absent.ckpt"), str(tmp_path / "z")]) == 1
    assert f"{tmp_path / 'absent.ckpt'}: no such file" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()

    with pytest.raises(ValueError, match="no such checkpoint"):
        checkpoints.load_variables(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="not a checkpoint"):
        checkpoints.load_variables(tmp_path)
    # Damaged array data inside the Orbax export.
    damaged = tmp_path / "damaged"
    shutil.copytree(converted, damaged)
    chunks = [p for p in (damaged / "variables").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert chunks
    for p in chunks:
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ValueError) as info:
        checkpoints.load_variables(damaged)
    assert str(damaged / "variables") in str(info.value) and "cannot read the Orbax checkpoint" in str(info.value)
    # Garbled tree metadata.
    garbled = tmp_path / "garbled"
    shutil.copytree(converted, garbled)
    (garbled / "variables" / "_METADATA").write_text("{not json")
    with pytest.raises(ValueError, match="garbled/variables: cannot read the Orbax checkpoint"):
        checkpoints.load_variables(garbled)
    # A missing model config.
    no_config = tmp_path / "no_config"
    shutil.copytree(converted, no_config)
    (no_config / "model_config.json").unlink()
    with pytest.raises(ValueError, match="no_config: no model_config.json"):
        checkpoints.load_variables(no_config)


def test_training_workdir_loads_the_latest_step(tmp_path):
    """The layout a training run writes: CheckpointManager steps with optimizer state too."""
    config = PatchmatchNetConfig(official_sampling=False)
    rng = np.random.default_rng(0)
    workdir = tmp_path / "workdir"
    (workdir).mkdir()
    from ds_pmnet_jax import config as config_lib

    config_lib.save_json(config, workdir / "model_config.json")
    trees = {}
    manager = ocp.CheckpointManager((workdir / "checkpoints").absolute())
    for step in (100, 250):
        trees[step] = {
            "params": {"a": {"kernel": rng.normal(size=(3, 3, 4, 8)).astype(np.float32)}},
            "batch_stats": {"bn": {"mean": rng.normal(size=8).astype(np.float32)}},
            "opt_state": ({"mu": rng.normal(size=8)}, {"count": np.int32(step)}),
            "step": step,
        }
        manager.save(step, args=ocp.args.StandardSave(trees[step]))
    manager.wait_until_finished()
    manager.close()

    assert checkpoints.latest_step(workdir / "checkpoints") == 250
    variables, model_config = checkpoints.load_variables(workdir)
    assert model_config == config
    assert set(variables) == {"params", "batch_stats"}
    assert _same_bits(variables, {k: trees[250][k] for k in ("params", "batch_stats")})
    early, _ = checkpoints.load_variables(workdir, step=100)
    assert _same_bits(early, {k: trees[100][k] for k in ("params", "batch_stats")})
    with pytest.raises(ValueError, match="no such step"):
        checkpoints.load_variables(workdir, step=7)
    # A training run keeps its whole config in config.json; the model is its ``model`` section.
    from ds_pmnet_jax.evaluate import EvalConfig

    (workdir / "model_config.json").unlink()
    config_lib.save_json(EvalConfig(model=PatchmatchNetConfig(groups=(4, 4, 4))), workdir / "config.json")
    assert checkpoints.load_variables(workdir)[1] == PatchmatchNetConfig(groups=(4, 4, 4))


def test_save_and_load_round_trip_any_tree(tmp_path):
    tree = {"params": {"x": np.arange(12, dtype=np.float32).reshape(3, 4), "y": {"z": np.float32([1.5])}},
            "batch_stats": {}}
    path = checkpoints.save_variables(tmp_path / "export", tree, PatchmatchNetConfig(groups=(4, 4, 4)))
    loaded, model_config = checkpoints.load_variables(path)
    assert model_config == PatchmatchNetConfig(groups=(4, 4, 4))
    assert _same_bits(loaded["params"], tree["params"]) and loaded["batch_stats"] == {}
    with pytest.raises(ValueError, match="already there"):
        checkpoints.save_variables(path, tree, PatchmatchNetConfig())
    with pytest.raises(ValueError, match="no 'params'"):
        checkpoints.save_variables(tmp_path / "other", {"batch_stats": {}}, PatchmatchNetConfig())
