"""PatchmatchNet forward on CPU: our JAX port against the official PyTorch figures.

    python benchmarks/bench_patchmatchnet.py [--runs 5] [--sizes 800x600,1600x1200] [--cache-dir DIR]

The official protocol of ``../shared/reference/patchmatchnet/perf_cpu.json``: the paper model
with the paper weights, batch 1, 5 views (reference 0 and sources 1, 10, 9, 12 of DTU scan24),
the 800x600 JPEGs (upsampled with ``cv2.INTER_LINEAR`` for 1600x1200; content does not change
the work), one process per resolution, one warm-up forward then ``--runs`` timed ones (median),
peak RSS of the whole process (``resource.getrusage(RUSAGE_SELF).ru_maxrss``).

Each resolution runs twice, each time in a fresh process, with JAX's persistent compilation
cache on (``--cache-dir``, by default ``~/.cache/ds_pmnet_jax/jax_compilation_cache/bench``,
emptied at the start unless ``--keep-cache``): the first process compiles (cold), the second
loads the compiled forward from the cache (warm). Reported per process: trace + lowering time,
compile time (``.lower().compile()``, so the cache hit shows), the time from process start to
the first forward's result, the median forward (wall and process CPU seconds, the latter less
sensitive to other processes on a shared machine), and the peak RSS. Ratios are ours / official.
"""

from __future__ import annotations

import time

_PROCESS_START = time.perf_counter()  # before the heavy imports: "time to first result" counts them

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import pathlib  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
VIEWS = (0, 1, 10, 9, 12)  # the official benchmark's reference and sources


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def child(height: int, width: int, runs: int, cache_dir: str) -> dict:
    """One measurement in this process; returns the figures (printed as JSON by ``main``)."""
    sys.path.insert(0, str(REPO_ROOT))
    import jax
    import numpy as np

    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

    from ds_pmnet_jax import inference
    from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig, params_from_state_dict

    with np.load(SHARED / "reference" / "patchmatchnet" / "model_000007_weights.npz") as f:
        variables = jax.device_put(params_from_state_dict({k: f[k] for k in f.files}))
    size = (None, None) if (height, width) == (600, 800) else (height, width)
    reader = inference.SceneReader(SHARED / "data" / "dtu_scan24", num_views=len(VIEWS), height=size[0],
                                   width=size[1])
    reader.sources[VIEWS[0]] = list(VIEWS[1:])  # exactly the official sources
    sample = reader.load(VIEWS[0])
    assert sample["images"].shape == (len(VIEWS), height, width, 3), sample["images"].shape
    args = (variables, sample["images"][None], sample["K"][None], sample["E"][None], sample["depth_range"][None],
            jax.random.key(0))
    rss_before = _rss_mib()

    predict = inference.make_predict_fn(PatchmatchNetConfig())  # with the port's XLA options, as evaluate.py
    forward = jax.jit(predict.forward, compiler_options=predict.compiler_options or None)
    t0 = time.perf_counter()
    lowered = forward.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(*args))  # the warm-up forward
    t3 = time.perf_counter()
    times, cpu = [], []
    for _ in range(runs):
        start, start_cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return {
        "height": height, "width": width, "runs_s": times, "median_s": float(np.median(times)),
        "process_cpu_s": cpu, "median_process_cpu_s": float(np.median(cpu)),
        "trace_lower_s": t1 - t0, "compile_s": t2 - t1, "warmup_s": t3 - t2,
        "first_result_s": t3 - _PROCESS_START, "peak_rss_MiB": _rss_mib(), "rss_before_forward_MiB": rss_before,
        "jax": jax.__version__, "devices": str(jax.devices()), "cpus": os.cpu_count(),
    }


def _run_child(height, width, runs, cache_dir) -> dict:
    cmd = [sys.executable, __file__, "--child", f"{width}x{height}", "--runs", str(runs), "--cache-dir", cache_dir]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _official() -> dict:
    """``{"800x600": {"median_s", "peak_rss_MiB", "median_process_cpu_s"}, ...}`` from the first
    trial of each resolution in perf_cpu.json."""
    data = json.loads((SHARED / "reference" / "patchmatchnet" / "perf_cpu.json").read_text())
    out = {}
    for key, head in data["headline"].items():
        trial = data["trials"].get(f"{key}_t1", {})
        out[key] = {"median_s": head["median_s"], "peak_rss_MiB": head["peak_rss_MiB"],
                    "median_process_cpu_s": trial.get("median_process_cpu_s")}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=5, help="timed forwards per process (after one warm-up)")
    p.add_argument("--sizes", default="800x600,1600x1200", help="WIDTHxHEIGHT list")
    p.add_argument("--cache-dir", default=str(pathlib.Path.home() / ".cache" / "ds_pmnet_jax"
                                              / "jax_compilation_cache" / "bench"))
    p.add_argument("--keep-cache", action="store_true", help="do not empty the cache first (no cold run)")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args(argv)
    if args.child:
        width, height = (int(x) for x in args.child.split("x"))
        print(json.dumps(child(height, width, args.runs, args.cache_dir)))
        return 0

    official = _official()
    if not args.keep_cache:
        shutil.rmtree(args.cache_dir, ignore_errors=True)
    pathlib.Path(args.cache_dir).mkdir(parents=True, exist_ok=True)
    results = []
    for size in args.sizes.split(","):
        width, height = (int(x) for x in size.split("x"))
        for label in ("first run", "second run"):
            r = _run_child(height, width, args.runs, args.cache_dir)
            r["label"] = label
            results.append(r)
            print(f"{width}x{height} {label}: forward median {r['median_s']:.2f} s, compile {r['compile_s']:.1f} s, "
                  f"first result after {r['first_result_s']:.1f} s, peak RSS {r['peak_rss_MiB']:.0f} MiB", flush=True)

    header = ("| input | process | trace+lower (s) | compile (s) | start to 1st result (s) | forward median (s) "
              "| official (s) | ratio | CPU s / forward | official | ratio | peak RSS (MiB) | official (MiB) | ratio |")
    lines = [header, "|" + "---|" * 14]

    def cells(ours, ref, fmt):
        if ref is None:
            return f"{ours:{fmt}} |  | "
        return f"{ours:{fmt}} | {ref:{fmt}} | {ours / ref:.2f}"

    for r in results:
        key = f"{r['width']}x{r['height']}"
        ref = official.get(key, {})
        lines.append(f"| {key} | {r['label']} | {r['trace_lower_s']:.1f} | {r['compile_s']:.1f} | "
                     f"{r['first_result_s']:.1f} | {cells(r['median_s'], ref.get('median_s'), '.2f')} | "
                     f"{cells(r['median_process_cpu_s'], ref.get('median_process_cpu_s'), '.2f')} | "
                     f"{cells(r['peak_rss_MiB'], ref.get('peak_rss_MiB'), '.0f')} |")
    print()
    print("\n".join(lines))
    from ds_pmnet_jax import runtime

    print(f"\nCPU: {runtime.cpu_description()}")
    print(f"ours: JAX {results[0]['jax']} on {results[0]['devices']} ({results[0]['cpus']} CPUs), "
          f"{args.runs} timed forwards per process; official: torch 2.13.0+cpu, 2 threads (perf_cpu.json)")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
