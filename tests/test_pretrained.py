"""Shipped checkpoints: the npz export, ``pretrained:NAME`` resolution and evaluation defaults."""

import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import REPO_ROOT, shared_path

from ds_pmnet_jax import checkpoints
from ds_pmnet_jax.evaluate import EvalConfig
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig


def test_npz_export_round_trip_with_evaluation_defaults(tmp_path):
    rng = np.random.default_rng(0)
    variables = {"params": {"a": {"kernel": rng.normal(size=(3, 3, 2, 4)).astype(np.float32)},
                            "b": {"bias": rng.normal(size=4).astype(np.float32)}},
                 "batch_stats": {"a": {"bn": {"mean": rng.normal(size=4).astype(np.float32)}}}}
    cfg = PatchmatchNetConfig()
    ev = EvalConfig(model=cfg, num_views=3, height=64, width=80)
    out = checkpoints.save_variables(tmp_path / "x", variables, cfg, npz=True, eval_config=ev)
    assert sorted(p.name for p in out.iterdir()) == ["eval_config.json", "model_config.json", "variables.npz"]
    loaded, model_config = checkpoints.load_variables(out)
    assert model_config == cfg
    assert jax.tree_util.tree_structure(loaded) == jax.tree_util.tree_structure(variables)
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(variables)):
        np.testing.assert_array_equal(a, b)
    assert checkpoints.eval_defaults(out) == ev
    with pytest.raises(ValueError, match="already there"):
        checkpoints.save_variables(out, variables, cfg, npz=True)
    (out / "variables.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="variables.npz: cannot read the weights"):
        checkpoints.load_variables(out)


def test_unknown_pretrained_name_lists_the_known_ones():
    with pytest.raises(ValueError, match="known: .*pretrained:patchmatchnet"):
        checkpoints.resolve("pretrained:no_such_model")
    assert str(checkpoints.resolve("some/folder")) == "some/folder"


def test_pretrained_patchmatchnet_is_converted_once_into_the_cache(tmp_path, monkeypatch):
    ckpt = shared_path("reference", "patchmatchnet", "model_000007.ckpt")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("DS_PMNET_PATCHMATCHNET_CKPT", str(ckpt))
    path = checkpoints.resolve("pretrained:patchmatchnet")
    assert path == tmp_path / "ds_pmnet_jax" / "patchmatchnet"
    variables, cfg = checkpoints.load_variables("pretrained:patchmatchnet")
    assert isinstance(cfg, PatchmatchNetConfig)
    assert sum(np.size(x) for x in jax.tree_util.tree_leaves(variables["params"])) == 221_925
    ev = checkpoints.eval_defaults("pretrained:patchmatchnet")
    assert ev.num_views == 5 and ev.fusion == "dtu" and ev.model == cfg
    mtime = (path / "model_config.json").stat().st_mtime_ns
    checkpoints.resolve("pretrained:patchmatchnet")  # cached: not converted again
    assert (path / "model_config.json").stat().st_mtime_ns == mtime
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty"))
    monkeypatch.setenv("DS_PMNET_PATCHMATCHNET_CKPT", str(tmp_path / "missing.ckpt"))
    with pytest.raises(ValueError, match="DS_PMNET_PATCHMATCHNET_CKPT"):
        checkpoints.resolve("pretrained:patchmatchnet")


def test_unactionable_library_warnings_are_dropped_and_others_kept(caplog):
    import logging

    from absl import logging as absl_logging

    from ds_pmnet_jax import quiet

    quiet.silence_unactionable_warnings()
    quiet.silence_unactionable_warnings()  # idempotent
    assert sum(isinstance(f, quiet.UnactionableFilter) for f in logging.getLogger("absl").filters) == 1
    with caplog.at_level(logging.WARNING, logger="absl"):
        absl_logging.warning("Requested `tracked_metric`; did not provide metrics.")
        absl_logging.warning("Given directory is read only=/x")
        absl_logging.warning("something the user should read")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == ["something the user should read"]


def test_pretrained_patchmatchnet_conversion_is_whole_under_concurrency(tmp_path):
    # Two processes that find no converted copy convert at once (test workers, two evaluations):
    # both load a whole export and no staging folder is left. A copy cut short (a model config
    # without the rest, as an interrupted conversion left it) is converted again.
    import os
    import subprocess
    import sys

    ckpt = shared_path("reference", "patchmatchnet", "model_000007.ckpt")
    out = tmp_path / "ds_pmnet_jax" / "patchmatchnet"
    out.mkdir(parents=True)
    (out / "model_config.json").write_text("{}")
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path), DS_PMNET_PATCHMATCHNET_CKPT=str(ckpt),
               JAX_PLATFORMS="cpu")
    code = ("import jax, numpy as np; from ds_pmnet_jax import checkpoints; "
            "v, c = checkpoints.load_variables('pretrained:patchmatchnet'); "
            "print(sum(np.size(x) for x in jax.tree_util.tree_leaves(v['params'])), "
            "checkpoints.eval_defaults('pretrained:patchmatchnet').num_views)")
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr[-3000:]
        assert stdout.split()[-2:] == ["221925", "5"], stdout
    assert sorted(p.name for p in out.parent.iterdir()) == ["patchmatchnet"]


def test_npz_weights_load_without_orbax(tmp_path):
    """The shipped weights (npz) load in a process that never imports Orbax or tensorstore,
    which would stay resident for its life; an Orbax export still loads, importing it then."""
    code = (
        "import sys\n"
        "from ds_pmnet_jax import checkpoints, inference\n"
        "variables, cfg = checkpoints.load_variables('pretrained:ds_pmnet')\n"
        "assert variables['params'], 'no parameters'\n"
        "print(sorted(m for m in ('orbax', 'tensorstore') if m in sys.modules))\n"
        f"checkpoints.save_variables({str(tmp_path / 'orbax_export')!r}, variables, cfg)\n"
        f"again, _ = checkpoints.load_variables({str(tmp_path / 'orbax_export')!r})\n"
        "import jax, numpy as np\n"
        "for a, b in zip(jax.tree_util.tree_leaves(again), jax.tree_util.tree_leaves(variables)):\n"
        "    np.testing.assert_array_equal(a, b)\n"
        "print(sorted(m for m in ('orbax', 'tensorstore') if m in sys.modules))\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split("\n")[:2] == ["[]", "['orbax', 'tensorstore']"], run.stdout
