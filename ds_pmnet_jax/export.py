"""A compiled model to ship: a serialized ``jax.export`` artifact of DS-PMNet or of our
PatchmatchNet port, for one fixed input shape, with the weights in a separate file.

    python -m ds_pmnet_jax.export --checkpoint pretrained:ds_pmnet --out exported/ds_pmnet_600x800 \\
        --num-views 5 --height 600 --width 800

writes into ``--out``:

    model.jaxexport     the serialized StableHLO function (``jax.export.Exported.serialize``)
    weights.npz         its first argument, the model's variables as a flat list ``w0000, w0001, ...``
    signature.json      the inputs' names, shapes and dtypes, the outputs' names, the model config
                        and the XLA compile options the model runs best with

Running it needs JAX and numpy only, neither Flax nor this package::

    import json, pathlib
    import numpy as np
    from jax import export

    d = pathlib.Path("exported/ds_pmnet_600x800")
    run = export.deserialize(bytearray((d / "model.jaxexport").read_bytes()))
    w = np.load(d / "weights.npz")
    weights = [w[f"w{i:04d}"] for i in range(len(w.files))]
    key = np.array([0, 0], np.uint32)  # the data of jax.random.key(0): [0, seed] for a seed < 2**32
    out = run.call(weights, images, K, E, depth_range, key)   # a dict: out["depth"] [B, H, W], ...

The artifact is StableHLO, compiled where it runs. ``signature.json``'s ``compiler_options`` are
the XLA options ``evaluate.py`` compiles the model with (``inference.MODEL_COMPILER_OPTIONS``;
the port's forward is faster and smaller with them on a CPU); pass them to the compile::

    options = json.loads((d / "signature.json").read_text())["compiler_options"]
    out = jax.jit(run.call, compiler_options=options or None)(weights, images, K, E, depth_range, key)

The function is ``inference.make_predict_fn``'s forward (eval mode) with the variables as an
argument, so it computes what ``model.apply`` computes for the same variables, inputs and key
(``tests/test_export.py`` checks both models). Inputs: ``images [B, V, H, W, 3]`` float32 in
[0, 1], ``K [B, V, 3, 3]`` for the full-size images, ``E [B, V, 4, 4]`` world->camera,
``depth_range [B, 2]`` and the raw threefry key data ``[2]`` uint32. The artifact runs on the
platform it was exported for (``--platform``, default the CPU).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from ds_pmnet_jax import checkpoints, inference
from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax.data import io

__all__ = ["export_model", "main"]

INPUTS = ("images", "K", "E", "depth_range", "key_data")


def _input_specs(batch: int, num_views: int, height: int, width: int) -> list[jax.ShapeDtypeStruct]:
    f32 = jnp.float32
    return [jax.ShapeDtypeStruct((batch, num_views, height, width, 3), f32),
            jax.ShapeDtypeStruct((batch, num_views, 3, 3), f32), jax.ShapeDtypeStruct((batch, num_views, 4, 4), f32),
            jax.ShapeDtypeStruct((batch, 2), f32), jax.ShapeDtypeStruct((2,), jnp.uint32)]


def export_model(checkpoint: str, out_dir, *, num_views: int, height: int, width: int, batch: int = 1,
                 platform: str = "cpu", overwrite: bool = False) -> dict:
    """Export the model of ``checkpoint`` (an export, a workdir or ``pretrained:NAME``) for one
    input shape into ``out_dir`` (module doc). Returns the signature written.

    The folder is written under a temporary name and renamed at the end, so an interrupted
    export leaves no partial artifact.

    Raises:
      ValueError: a size that is not a multiple of 8, fewer than 2 views, or an ``out_dir`` that
        exists (unless ``overwrite``).
    """
    if height % 8 or width % 8 or height <= 0 or width <= 0:
        raise ValueError(f"export: height and width must be positive multiples of 8, got {height}x{width}")
    if num_views < 2 or batch < 1:
        raise ValueError(f"export: need at least 2 views and a batch of 1, got {num_views} views, batch {batch}")
    out = pathlib.Path(out_dir)
    io.check_output_folder(out, "--out")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"{out}: exists and is not empty (pass --overwrite to replace the export)")
    variables, model_config = checkpoints.load_variables(checkpoints.resolve(checkpoint))
    predict = inference.make_predict_fn(model_config)
    leaves, treedef = jax.tree_util.tree_flatten(variables)
    names = predict.outputs

    def forward(weights, images, K, E, depth_range, key_data):
        params = jax.tree_util.tree_unflatten(treedef, weights)
        res = predict.forward(params, images, K, E, depth_range, jax.random.wrap_key_data(key_data))
        return {k: res[k] for k in names}

    weight_specs = [jax.ShapeDtypeStruct(np.shape(w), np.asarray(w).dtype) for w in leaves]
    exported = jax.export.export(jax.jit(forward), platforms=(platform,))(
        weight_specs, *_input_specs(batch, num_views, height, width))
    signature = {
        "format": "jax.export",
        "calling_convention_version": exported.calling_convention_version,
        "platforms": list(exported.platforms),
        "inputs": [{"name": "weights", "count": len(leaves), "file": "weights.npz"}] + [
            {"name": n, "shape": list(s.shape), "dtype": str(s.dtype)}
            for n, s in zip(INPUTS, _input_specs(batch, num_views, height, width))],
        "outputs": {k: {"shape": list(a.shape), "dtype": str(a.dtype)}
                    for k, a in jax.tree_util.tree_unflatten(exported.out_tree, exported.out_avals).items()},
        "model_config": config_lib.to_dict(model_config),
        "compiler_options": predict.compiler_options,
        "checkpoint": str(checkpoint),
        "jax_version": jax.__version__,
    }
    with io.staged_folder(out, replace=True) as staged:
        (staged / "model.jaxexport").write_bytes(exported.serialize())
        np.savez(staged / "weights.npz", **{f"w{i:04d}": np.asarray(w) for i, w in enumerate(leaves)})
        (staged / "signature.json").write_text(json.dumps(signature, indent=1) + "\n")
    return signature


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True,
                        help="an export (convert.py), a training workdir, or pretrained:NAME "
                             f"({', '.join(checkpoints.pretrained_names())})")
    parser.add_argument("--out", required=True, help="the folder to write")
    parser.add_argument("--num-views", type=int, required=True, help="V, the reference included")
    parser.add_argument("--height", type=int, required=True)
    parser.add_argument("--width", type=int, required=True)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--platform", default="cpu", help="cpu, cuda or tpu")
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    try:
        print(f"exporting {args.checkpoint} for {args.batch}x{args.num_views} views of {args.width}x{args.height} "
              "(tracing and lowering)...", file=sys.stderr)
        sig = export_model(args.checkpoint, args.out, num_views=args.num_views, height=args.height, width=args.width,
                           batch=args.batch, platform=args.platform, overwrite=args.overwrite)
    except ValueError as e:
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    print(f"wrote {args.out}: model.jaxexport, weights.npz ({sig['inputs'][0]['count']} arrays), signature.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
