"""Do ``train.xla_flags`` change the gradients? The feature pyramid's bottom-up trunk in training
mode (BatchNorm with batch statistics), its parameter gradient compiled with XLA's defaults and
with the training flags as the program's own options (``runtime.flags_as_compiler_options``), each
against the same gradient in float64.

    python benchmarks/bench_flag_gradients.py                          # the shapes below
    python benchmarks/bench_flag_gradients.py --cases 6@32x40,6@64x80 --devices 1,2

A case ``N@HxW`` is N images of H x W; ``--devices 2`` shards the images over two CPU devices
(``JAX_NUM_CPU_DEVICES=2`` is set for this process), as a data-parallel step does. The error is
the worst parameter leaf's largest absolute difference to float64, over that leaf's largest
magnitude: float32 rounding gives about 1e-6 here. It is a correctness check of a speed setting,
not a speed measurement.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", default="2@32x40,4@32x40,6@32x40,8@32x40,6@64x80,6@128x160")
    p.add_argument("--devices", default="1,2", help="comma-separated device counts to shard the images over")
    ns = p.parse_args(argv)
    os.environ.setdefault("JAX_NUM_CPU_DEVICES", "2")
    sys.path.insert(0, str(ROOT))
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from ds_pmnet_jax import runtime, training
    from ds_pmnet_jax.experiment import TrainConfig
    from ds_pmnet_jax.modules.features import FeaturePyramid

    jax.config.update("jax_enable_x64", True)
    net = FeaturePyramid(channels=(16,))  # the trunk and one 1x1 output: the gradient runs through all 11 blocks
    flags = runtime.flags_as_compiler_options(TrainConfig.xla_flags)
    print(f"feature trunk gradient against float64; train.xla_flags as options: {flags}; "
          f"CPU: {runtime.cpu_description()}\n")
    print("| images | size | devices | XLA's defaults | train.xla_flags |")
    print("|---|---|---|---|---|")
    for case in ns.cases.split(","):
        count, size = case.split("@")
        height, width = (int(s) for s in size.split("x"))
        rng = np.random.default_rng(0)
        images = rng.uniform(size=(int(count), height, width, 3))
        variables = net.init(jax.random.key(1), images[:1].astype(np.float32))
        cotangent = rng.normal(size=net.apply(variables, images[:1].astype(np.float32))[0].shape[1:])

        def loss(params, x, batch_stats):
            out, _ = net.apply({"params": params, "batch_stats": batch_stats}, x, True, mutable=["batch_stats"])
            return jnp.sum(out[0] * cotangent)

        f64 = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), variables)
        want = jax.device_get(jax.jit(jax.grad(loss))(f64["params"], images, f64["batch_stats"]))
        for devices in (int(d) for d in ns.devices.split(",")):
            mesh = training.make_mesh(jax.devices()[:devices])
            repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
            cells = []
            for options in ({}, flags):
                grad = jax.jit(jax.grad(loss), in_shardings=(repl, data, repl), out_shardings=repl,
                               compiler_options=options or None)
                got = jax.device_get(grad(jax.device_put(variables["params"], repl),
                                          jax.device_put(images.astype(np.float32), data),
                                          jax.device_put(variables["batch_stats"], repl)))
                cells.append(max(float(np.max(np.abs(np.asarray(g, np.float64) - w)) / np.max(np.abs(w)))
                                 for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want))))
            print(f"| {count} | {height}x{width} | {devices} | {cells[0]:.1e} | {cells[1]:.1e} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
