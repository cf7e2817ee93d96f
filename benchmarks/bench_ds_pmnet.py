"""DS-PMNet inference benchmark on this machine: compile time, forward time after compilation,
peak RSS of the whole process, and the parameter count, at the paper's evaluation sizes.

    python benchmarks/bench_ds_pmnet.py [--sizes 512x640x5,600x800x5,1152x1600x6] [--runs 3]
    python benchmarks/bench_ds_pmnet.py --sizes 600x800x5 --baseline '' --profile 15   # where the time goes

Each size runs in its own process (peak RSS is per process). The reference is the official
PatchmatchNet in PyTorch on this kind of machine with 2 threads
(../shared/reference/patchmatchnet/perf_cpu.json): 4.0 s and 907 MiB at 800x600 with 5 views.
Figures are printed as ratios against it. The persistent compilation cache is on by default
(``--cache-dir ''`` turns it off); the first run of a size shows the cold compile time.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def synthetic_inputs(height: int, width: int, views: int) -> tuple:
    """Random images on a synthetic camera rig, batch 1: ``images [1, V, H, W, 3]`` float32 in
    [0, 1] (seed 0), ``K [1, V, 3, 3]`` (focal 0.8 W, centred), ``E [1, V, 4, 4]`` (identity
    rotations, baselines -0.1..0.1 along x) and ``depth_range [1, 2]`` = (2, 6), all numpy. A
    forward's time does not depend on the pixels, so the speed benchmarks share these. It does
    depend on the rig: the warps' gathers land on nearby pixels with these small baselines, and
    cost more on real scenes (``bench_variants.py`` and ``bench_vs_official.py`` use scan24)."""
    import numpy as np

    images = np.random.default_rng(0).uniform(size=(1, views, height, width, 3)).astype(np.float32)
    f = 0.8 * width
    K = np.tile(np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float32), (1, views, 1, 1))
    E = np.tile(np.eye(4, dtype=np.float32), (1, views, 1, 1))
    E[0, :, 0, 3] = np.linspace(-0.1, 0.1, views)  # small baselines along x
    return images, K, E, np.array([[2.0, 6.0]], np.float32)


def _profile(compiled, args: tuple, top: int) -> dict:
    """One forward of ``compiled`` under ``jax.profiler``: the time per model module (the first
    two parts of each XLA operation's Flax path, e.g. ``DSPMNet/matcher4``) and the ``top``
    costliest operations (``bench_train_step``'s table)."""
    import collections
    import tempfile

    import bench_train_step
    import jax

    with tempfile.TemporaryDirectory(prefix="bench_ds_pmnet_trace_") as trace_dir:
        with jax.profiler.trace(trace_dir):
            jax.block_until_ready(compiled(*args))
        ops = bench_train_step._profile_table(trace_dir, compiled.as_text())
    modules = collections.Counter()
    for op in ops:
        parts = [x for x in op["op_name"].split("/") if x and not x.startswith("jit(")]
        modules["/".join(parts[:2])] += op["ms"]
    return {"modules": modules.most_common(), "ops": ops[:top]}


def child(height: int, width: int, views: int, runs: int, cache_dir: str | None, model_name: str = "ds_pmnet",
          profile: int = 0) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ds_pmnet_jax import inference, runtime
    from ds_pmnet_jax.models.ds_pmnet import DSPMNet, DSPMNetConfig
    from ds_pmnet_jax.models.patchmatchnet import PatchmatchNet, PatchmatchNetConfig

    runtime.enable_compilation_cache(cache_dir)
    images, Ks, Es, dr = (jnp.asarray(x) for x in synthetic_inputs(height, width, views))
    model = DSPMNet(DSPMNetConfig()) if model_name == "ds_pmnet" else PatchmatchNet(PatchmatchNetConfig())
    t0 = time.perf_counter()
    variables = jax.jit(lambda k: model.init({"params": k}, images[:, :, :64, :64], Ks, Es, dr, key=jax.random.key(1)))(
        jax.random.key(0))
    init_s = time.perf_counter() - t0
    params = sum(x.size for x in jax.tree_util.tree_leaves(variables["params"]))
    # With the model's XLA options, as evaluate.py compiles it (less any this jaxlib lacks).
    options = inference.make_predict_fn(model.config).compiler_options
    fwd = jax.jit(lambda v, i, k, e, d, key: model.apply(v, i, k, e, d, key=key)["depth"],
                  compiler_options=options or None)
    t0 = time.perf_counter()
    compiled = fwd.lower(variables, images, Ks, Es, dr, jax.random.key(2)).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()  # XLA's buffer assignment: what the computation itself holds
    xla_mib = {k: getattr(mem, f"{k}_size_in_bytes", 0) / 2**20 for k in ("temp", "argument", "output")}
    times = []
    for r in range(runs + 1):  # one warm-up
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(variables, images, Ks, Es, dr, jax.random.key(r)))
        times.append(time.perf_counter() - t0)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # before the profiler's own memory
    args = (variables, images, Ks, Es, dr, jax.random.key(0))
    extra = {"profile": _profile(compiled, args, profile)} if profile else {}
    return {**extra, "model": model_name, "size": f"{width}x{height}", "views": views, "params": int(params),
            "init_s": init_s, "compile_s": compile_s, "forward_s": float(np.median(times[1:])), "runs_s": times[1:],
            "peak_rss_mib": rss,
            **{f"xla_{k}_mib": v for k, v in xla_mib.items()}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="512x640x5,600x800x5,1152x1600x6", help="HxWxV,...")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--baseline", default="600x800x5", help="HxWxV for our PatchmatchNet port, run in the "
                        "same session as a same-time baseline ('' = none)")
    parser.add_argument("--profile", type=int, default=0, help="also trace one forward per size and print the time "
                        "per model module and the N costliest XLA operations")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--model", default="ds_pmnet", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        h, w, v = (int(x) for x in args.child.split("x"))
        print(json.dumps(child(h, w, v, args.runs, args.cache_dir, args.model, args.profile)))
        return 0
    ref_path = ROOT.parent / "shared" / "reference" / "patchmatchnet" / "perf_cpu.json"
    ref = json.loads(ref_path.read_text())["headline"]["800x600"] if ref_path.exists() else None
    rows = []
    jobs = [("ds_pmnet", size) for size in args.sizes.split(",") if size]
    if args.baseline:
        jobs.append(("patchmatchnet", args.baseline))
    for model_name, size in jobs:
        cmd = [sys.executable, __file__, "--child", size, "--runs", str(args.runs), "--model", model_name,
               "--profile", str(args.profile)]
        if args.cache_dir is not None:
            cmd += ["--cache-dir", args.cache_dir]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if out.returncode:
            print(f"{size}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
            continue
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"done {size}", file=sys.stderr)
    from ds_pmnet_jax import runtime

    print(f"CPU: {runtime.cpu_description()}")
    print("| model | input (WxH, views) | params | compile (s) | forward (s) | peak RSS (MiB) "
          "| forward / torch PMNet 800x600 | RSS / torch PMNet 800x600 |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio_t = f"{r['forward_s'] / ref['median_s']:.2f}x" if ref else "-"
        ratio_m = f"{r['peak_rss_mib'] / ref['peak_rss_MiB']:.2f}x" if ref else "-"
        print(f"| {r['model']} | {r['size']}, {r['views']} | {r['params']:,} | {r['compile_s']:.1f} | "
              f"{r['forward_s']:.2f} | "
              f"{r['peak_rss_mib']:.0f} | {ratio_t} | {ratio_m} |")
    base = [r for r in rows if r["model"] == "patchmatchnet"]
    if base:
        for r in rows:
            if r["model"] == "ds_pmnet":
                print(f"DS-PMNet {r['size']}: forward {r['forward_s'] / base[0]['forward_s']:.2f}x and peak RSS "
                      f"{r['peak_rss_mib'] / base[0]['peak_rss_mib']:.2f}x our PatchmatchNet port at "
                      f"{base[0]['size']} (same run)")
    for r in rows:
        if "profile" in r:
            total = sum(ms for _, ms in r["profile"]["modules"])
            print(f"\n{r['model']} {r['size']}, {r['views']} views: one profiled forward, by module ({total:.0f} ms "
                  "of operations; the 12 largest)")
            for name, ms in r["profile"]["modules"][:12]:
                print(f"{ms:9.1f} ms  {name}")
            print("the costliest XLA operations:")
            for x in r["profile"]["ops"]:
                print(f"{x['ms']:9.1f} ms {x['count']:4d}x  {x['op'][:28]:28s} {x['op_name'][-90:]}")
    if ref:
        print(f"\nReference (official PatchmatchNet, torch, 2 threads, 800x600, 5 views): {ref['median_s']:.2f} s, "
              f"{ref['peak_rss_MiB']:.0f} MiB.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
