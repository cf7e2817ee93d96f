"""``python -m ds_pmnet_jax.export``: the serialized artifact runs with JAX and numpy alone (Flax and
this package blocked from importing) and gives what ``model.apply`` gives, for both models."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from ds_pmnet_jax import checkpoints, export, inference
from ds_pmnet_jax.data import synthetic
from ds_pmnet_jax.models import build_model

H, W, V = 32, 48, 3

# The module docstring's loader, in a process where importing flax or ds_pmnet_jax fails.
RUNNER = r"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("flax", "ds_pmnet_jax"):
            raise ImportError(f"{name} is blocked in this test")
sys.meta_path.insert(0, Block())
import json, pathlib
import jax
import numpy as np
from jax import export
d, io = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
run = export.deserialize(bytearray((d / "model.jaxexport").read_bytes()))
w = np.load(d / "weights.npz")
weights = [w[f"w{i:04d}"] for i in range(len(w.files))]
x = np.load(io / "inputs.npz")
options = json.loads((d / "signature.json").read_text())["compiler_options"]
out = jax.jit(run.call, compiler_options=options or None)(weights, x["images"], x["K"], x["E"], x["depth_range"],
                                                          np.array([0, 7], np.uint32))
np.savez(io / "outputs.npz", **{k: np.asarray(v) for k, v in out.items()})
print(json.dumps(sorted(out)))
"""


@pytest.mark.parametrize("name", ["ds_pmnet", "patchmatchnet"])
def test_exported_model_runs_without_flax_and_equals_model_apply(name, tmp_path):
    out_dir = tmp_path / name
    signature = export.export_model(f"pretrained:{name}", out_dir, num_views=V, height=H, width=W)
    assert json.loads((out_dir / "signature.json").read_text()) == signature
    assert [i["name"] for i in signature["inputs"]] == ["weights", *export.INPUTS]
    scene = synthetic.make_scene(synthetic.SceneConfig(height=H, width=W, num_views=4, seed=5, supersample=1))
    sample = synthetic.reference_sample(scene, 0, V)
    inputs = {k: sample[k][None] for k in ("images", "K", "E", "depth_range")}
    np.savez(tmp_path / "inputs.npz", **inputs)
    proc = subprocess.run([sys.executable, "-c", RUNNER, str(out_dir), str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(tmp_path / "outputs.npz")
    assert sorted(got.files) == sorted(signature["outputs"])

    variables, model_config = checkpoints.load_variables(checkpoints.resolve(f"pretrained:{name}"))
    assert signature["compiler_options"] == inference.MODEL_COMPILER_OPTIONS[type(model_config).__name__]
    # jax.random.key(7)'s data is [0, 7]: the runner's key. Jitted, as a user runs the model
    # (op by op, most of the time goes to compiling single operations), with the export's
    # compile options, so XLA compiles the same program to the same loops.
    model = build_model(model_config)
    want = jax.jit(lambda v, *a: model.apply(v, *a, key=jax.random.key(7)),
                   compiler_options=signature["compiler_options"] or None)(variables, *inputs.values())
    for k in got.files:
        np.testing.assert_allclose(got[k], np.asarray(want[k]), rtol=1e-5, atol=1e-5, err_msg=k)
    assert np.all(got["depth"] > 0)


def test_export_refuses_bad_sizes_and_an_existing_export(tmp_path):
    with pytest.raises(ValueError, match="multiples of 8"):
        export.export_model("pretrained:ds_pmnet", tmp_path / "x", num_views=3, height=30, width=40)
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "model.jaxexport").write_bytes(b"old")
    with pytest.raises(ValueError, match="exists and is not empty"):
        export.export_model("pretrained:ds_pmnet", tmp_path / "y", num_views=3, height=32, width=40)
    assert (tmp_path / "y" / "model.jaxexport").read_bytes() == b"old"
