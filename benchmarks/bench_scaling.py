"""How DS-PMNet's (and the PatchmatchNet port's) forward cost grows: measured exponents of time
and memory in the pixel count and in the view count.

    python benchmarks/bench_scaling.py [--model ds_pmnet] [--sizes 400x304,800x600,1600x1200] \\
        [--views 3,5,7] [--at 800x600] [--fixed-views 5] [--runs 2]

Each point is :mod:`bench_ds_pmnet`'s child, in its own process: the median forward after
compilation, the process's peak RSS, and XLA's buffer assignment of the compiled forward
(``memory_analysis()``: temporaries plus arguments and outputs, what the computation itself
holds; the RSS also counts the runtime's fixed cost). The exponent is the least-squares slope of
``log(cost)`` on ``log(pixels)`` (views fixed at ``--fixed-views``) or on ``log(views)`` (size
fixed at ``--at``): 1 is linear growth. Printed as a table with the CPU in the header, one row
per point and one per exponent.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
CHILD = ROOT / "benchmarks" / "bench_ds_pmnet.py"
COSTS = (("forward_s", "forward (s)"), ("peak_rss_mib", "peak RSS (MiB)"), ("xla_mib", "XLA buffers (MiB)"))


def point(model: str, width: int, height: int, views: int, runs: int, cache_dir: str) -> dict:
    cmd = [sys.executable, str(CHILD), "--child", f"{height}x{width}x{views}", "--runs", str(runs), "--model", model,
           "--cache-dir", cache_dir]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if out.returncode:
        raise SystemExit(f"{width}x{height}, {views} views failed:\n{out.stderr[-2000:]}")
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r["xla_mib"] = r["xla_temp_mib"] + r["xla_argument_mib"] + r["xla_output_mib"]
    r["pixels"], r["num_views"] = width * height, views
    return r


def exponent(x, y) -> float:
    """The least-squares slope of ``log y`` on ``log x``."""
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)[0])


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.split("x"))
    return w, h


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="ds_pmnet", choices=("ds_pmnet", "patchmatchnet"))
    parser.add_argument("--sizes", default="400x304,800x600,1600x1200", help="WIDTHxHEIGHT list (multiples of 8)")
    parser.add_argument("--fixed-views", type=int, default=5, help="views of the pixel-count series")
    parser.add_argument("--views", default="3,5,7", help="view counts of the view series")
    parser.add_argument("--at", default="800x600", help="WIDTHxHEIGHT of the view series")
    parser.add_argument("--runs", type=int, default=2, help="timed forwards per point after one warm-up (median)")
    parser.add_argument("--cache-dir", default="", help="persistent compilation cache ('' = off)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    sizes = [_size(s) for s in args.sizes.split(",")]
    views = [int(v) for v in args.views.split(",")]
    at = _size(args.at)
    bad = [f"{w}x{h}" for w, h in sizes + [at] if w % 8 or h % 8]
    if bad:
        parser.error(f"sizes must be multiples of 8 (the models' 1/8 scale): {', '.join(bad)}")
    if len(sizes) < 2 or len(views) < 2:
        parser.error("an exponent needs at least two sizes and two view counts")
    done: dict[tuple, dict] = {}

    def get(w, h, v):
        if (w, h, v) not in done:
            print(f"{args.model}: {w}x{h}, {v} views ...", file=sys.stderr, flush=True)
            done[(w, h, v)] = point(args.model, w, h, v, args.runs, args.cache_dir)
        return done[(w, h, v)]

    by_pixels = [get(w, h, args.fixed_views) for w, h in sizes]
    by_views = [get(*at, v) for v in views]
    from ds_pmnet_jax import runtime

    lines = [f"{args.model}, CPU: {runtime.cpu_description()}", "",
             "| input (WxH) | views | " + " | ".join(t for _, t in COSTS) + " |", "|---|---|" + "---|" * len(COSTS)]
    for r in sorted(done.values(), key=lambda r: (r["pixels"], r["num_views"])):
        lines.append(f"| {r['size']} | {r['num_views']} | {r['forward_s']:.2f} | {r['peak_rss_mib']:.0f} | "
                     f"{r['xla_mib']:.0f} |")
    result = {"points": list(done.values()), "exponents": {}}
    for series, rows, key in (("pixels", by_pixels, "pixels"), ("views", by_views, "num_views")):
        fits = {k: exponent([r[key] for r in rows], [r[k] for r in rows]) for k, _ in COSTS}
        result["exponents"][series] = fits
        what = (f"pixels ({args.fixed_views} views)" if series == "pixels" else f"views (at {args.at})")
        lines.append(f"| exponent in {what} | | " + " | ".join(f"{fits[k]:.2f}" for k, _ in COSTS) + " |")
    print("\n".join(lines))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
