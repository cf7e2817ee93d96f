"""First-call benchmark: how long a new process waits for its first depth map, cold and with
the caches warm, with and without the stored traced programs (``ds_pmnet_jax.program_cache``).

    python benchmarks/bench_first_call.py                       # DS-PMNet, 800x600, 5 views
    python benchmarks/bench_first_call.py --model patchmatchnet --size 1200x1600x5

Four processes, one after the other, each timing its first predictor call (tracing, lowering,
compiling or reading back, and one forward) and then the forward alone (median of
``--runs``); "first call - forward" is the wait the caches remove. The predictor is
``inference.make_predict_fn`` as ``evaluate.py`` makes it, on the shipped weights
(``pretrained:ds_pmnet``, or ``pretrained:patchmatchnet``, the official weights, for the port), with random
images on a synthetic camera rig (the time does not depend on the pixels):

1. no stored programs, empty compilation cache (cold);
2. no stored programs, the cache that run 1 filled (the persistent compilation cache alone);
3. stored programs on, in the same cache: the first run with them traces and stores the program
   (and compiles it once: its HLO is not run 2's);
4. stored programs on, everything warm: what every later ``evaluate.py`` run waits.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile
import time

import bench_ds_pmnet  # stdlib-only at import: the synthetic rig the speed benchmarks share

ROOT = pathlib.Path(__file__).resolve().parents[1]


def child(model_name: str, height: int, width: int, views: int, runs: int, cache_dir: str, programs: bool) -> dict:
    t_start = time.perf_counter()
    import jax
    import numpy as np

    from ds_pmnet_jax import checkpoints, inference, runtime

    runtime.enable_compilation_cache(cache_dir)
    import_s = time.perf_counter() - t_start
    name = "pretrained:ds_pmnet" if model_name == "ds_pmnet" else "pretrained:patchmatchnet"
    variables, config = checkpoints.load_variables(checkpoints.resolve(name))
    args = (variables, *bench_ds_pmnet.synthetic_inputs(height, width, views), jax.random.key(0))
    predict = inference.make_predict_fn(config, program_dir=runtime.program_cache_dir() if programs else None)
    t0 = time.perf_counter()
    jax.block_until_ready(predict(*args))
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(predict(*args))
        times.append(time.perf_counter() - t0)
    return {"import_s": import_s, "first_s": first_s, "forward_s": float(np.median(times)),
            "loaded": bool(predict.programs_loaded)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="ds_pmnet", choices=("ds_pmnet", "patchmatchnet"))
    p.add_argument("--size", default="600x800x5", help="HxWxV")
    p.add_argument("--runs", type=int, default=2, help="forwards after the first (median)")
    p.add_argument("--cache-dir", default="", help="the cache folder to fill (default: a new temporary one)")
    p.add_argument("--child", default="", help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    h, w, v = (int(x) for x in ns.size.split("x"))
    if ns.child:
        print(json.dumps(child(ns.model, h, w, v, ns.runs, ns.cache_dir, ns.child == "programs")))
        return 0
    from ds_pmnet_jax import runtime

    cache = ns.cache_dir or tempfile.mkdtemp(prefix="ds_pmnet_first_call_")
    rows = []
    for label, mode in (("no stored programs, cold", "plain"), ("no stored programs, compilation cache warm", "plain"),
                        ("stored programs, first run", "programs"), ("stored programs, warm", "programs")):
        print(f"measuring: {label} (compiling...)", file=sys.stderr, flush=True)
        cmd = [sys.executable, __file__, "--child", mode, "--model", ns.model, "--size", ns.size,
               "--runs", str(ns.runs), "--cache-dir", cache]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if out.returncode:
            print(f"{label}: the child failed\n{out.stderr[-3000:]}", file=sys.stderr)
            return 1
        rows.append(dict(json.loads(out.stdout.strip().splitlines()[-1]), label=label))
    print(f"first call, {ns.model} at {w}x{h} with {v} views; cache {cache}; CPU: {runtime.cpu_description()}")
    print("| run | first call (s) | forward (s) | first call - forward (s) | program read back |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['label']} | {r['first_s']:.2f} | {r['forward_s']:.2f} | {r['first_s'] - r['forward_s']:.2f} | "
              f"{'yes' if r['loaded'] else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
