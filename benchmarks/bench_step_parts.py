"""What each part of the training step costs in wall time: the step with that part removed or
shrunk, in one process, against the step as configured.

    python benchmarks/bench_step_parts.py                                   # the default parts
    python benchmarks/bench_step_parts.py --part 'model.uncertainty_channels=(4,4)' --part no_batch_stats

On 2 cores XLA:CPU runs independent operations side by side, and the trace that
``bench_train_step.py --profile`` reads leaves out part of the multi-threaded convolutions, so
an operation's share of the profiled time is not its share of the step: a part can fill 17 % of
the profile and cost 4 % of the step. This benchmark measures the share directly. Each
``--part`` is either config overrides (``;``-separated ``key=value`` items as ``train.py`` takes
them, a smaller or simpler model) or one of the named removals:

* ``no_batch_stats``: every BatchNorm normalises with its running statistics in training, so
  the step has no batch-statistics sums, forward or backward;
* ``no_warp_depth_gradient``: the matchers' warps read the hypotheses through
  ``stop_gradient``, so the backward has no derivative of the sampling positions (the
  expectation over the hypotheses keeps its gradient).

Every one computes another function (the table gives its first loss and gradient norm beside
the configured step's): it is a diagnostic of where the time goes, never a speed setting. Only
a part that sets ``train.xla_flags`` (each step compiles its own: ``make_train_step``'s ``xla_flags``)
computes the same function another way: ``'train.xla_flags='`` is the step with XLA's defaults. The
process compiles every step once (``configs/synthetic_cpu.py``'s batch by default, from
``bench_train_step``'s synthetic scenes), then runs ``--rounds`` rounds of ``--steps`` steps of
each in turn, so a slower or faster spell of the machine falls on all of them alike. The table
gives the median step, the median over the rounds of "configured step minus this step" (the
part's cost) with its range, and that cost as a share of the configured step. It runs with
transparent huge pages, as ``train.py`` does (``ds_pmnet_jax.huge_pages``), and its header
names the CPU and the process's share of the machine's busy CPU time.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pathlib
import sys
import time

import bench_train_step
import interleave

ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_PARTS = ("no_batch_stats", "no_warp_depth_gradient", "model.propagation=fixed",
                 "model.uncertainty_channels=(4,4)", "model.regulariser_channels=4",
                 "model.m1=(0,8,8,4);model.m2=(0,16,8,4)")


@contextlib.contextmanager
def _no_batch_stats():
    from ds_pmnet_jax import layers

    batch_norm = layers.batch_norm
    layers.batch_norm = lambda train, name=None: batch_norm(False, name)
    try:
        yield
    finally:
        layers.batch_norm = batch_norm


@contextlib.contextmanager
def _no_warp_depth_gradient():
    import types

    import jax

    from ds_pmnet_jax import geometry
    from ds_pmnet_jax.modules import matcher

    # The matcher reads geometry only for the hypotheses' depths, which only its warps use.
    matcher.geometry = types.SimpleNamespace(
        t_to_depth=lambda t, *args, **kwargs: geometry.t_to_depth(jax.lax.stop_gradient(t), *args, **kwargs))
    try:
        yield
    finally:
        matcher.geometry = geometry


REMOVALS = {"no_batch_stats": _no_batch_stats, "no_warp_depth_gradient": _no_warp_depth_gradient}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/synthetic_cpu.py")
    p.add_argument("--part", action="append", default=[],
                   help=f"a removal ({', '.join(REMOVALS)}) or ';'-separated config overrides "
                   f"(default: {' '.join(DEFAULT_PARTS)})")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--steps", type=int, default=2, help="timed steps of each run per round")
    ns = p.parse_args(argv)
    for part in ns.part:
        if "=" not in part and part not in REMOVALS:
            p.error(f"--part {part!r}: neither a removal ({', '.join(REMOVALS)}) nor key=value overrides")
    sys.path.insert(0, str(ROOT))
    from ds_pmnet_jax import huge_pages

    huge_pages.restart()  # as train.py: glibc reads the tunable at process start
    from ds_pmnet_jax import config as config_lib
    from ds_pmnet_jax import runtime

    base = config_lib.load_config(ROOT / ns.config if not os.path.isabs(ns.config) else pathlib.Path(ns.config))
    # No process-wide XLA flags: each run's step compiles its own train.xla_flags
    # (make_train_step's xla_flags), so a part may set them ('train.xla_flags=' is XLA's defaults).
    import jax
    import numpy as np

    from ds_pmnet_jax import training
    from ds_pmnet_jax.models import build_model

    batch = bench_train_step._batch(base)
    mesh = training.make_mesh()
    gbatch = training.global_batch(batch, mesh)
    height, width = batch["images"].shape[2:4]
    parts = [""] + (ns.part or list(DEFAULT_PARTS))
    runs = []
    for part in parts:
        cfg = config_lib.apply_overrides(base, [o for o in part.split(";") if "=" in o])
        tx = training.make_optimizer(cfg.optim, 100)
        with REMOVALS[part]() if part in REMOVALS else contextlib.nullcontext():
            model = build_model(cfg.model)
            state = training.create_train_state(model, tx, jax.random.key(cfg.seed), mesh,
                                                num_views=cfg.data.num_views, height=height, width=width)
            step = training.make_train_step(model, tx, cfg.loss, jax.random.key(1), mesh, xla_flags=cfg.train.xla_flags)
            print(f"{part or '(as configured)'}: compiling...", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            compiled = step.lower(state, gbatch).compile()  # traced here, inside the removal
            compile_s = time.perf_counter() - t0
        _, metrics = compiled(state, gbatch)
        runs.append(dict(part=part, compiled=compiled, state=state, compile_s=compile_s, times=[],
                         loss=float(metrics["loss"]), grad_norm=float(metrics["grad_norm"])))
    mark = interleave.usage_mark()
    for _ in range(ns.rounds):
        for r in runs:
            def step(r=r):
                jax.block_until_ready(r["compiled"](r["state"], gbatch))

            r["times"].append(float(np.median([interleave.timed_once(step)["wall_s"] for _ in range(ns.steps)])))
    share = interleave.cpu_share_since(mark)
    configured = runs[0]["times"]
    print(f"training step parts, {ns.config}; CPU: {runtime.cpu_description()}; {ns.rounds} rounds of "
          f"{ns.steps} steps; this process had {share:.0%} of the machine's busy CPU time")
    print()
    print("| removed or shrunk | compile (s) | step, median (s) | cost: configured minus this, median (range) (s) "
          "| share of the configured step | first loss | first grad norm |")
    print("|---|---|---|---|---|---|---|")
    for r in runs:
        cost = [c - t for c, t in zip(configured, r["times"])]
        median = float(np.median(r["times"]))
        cells = ("", "") if not r["part"] else (
            f"{np.median(cost):.3f} ({min(cost):.3f} to {max(cost):.3f})",
            f"{np.median(cost) / np.median(configured):.0%}")
        print(f"| {r['part'] or '(nothing: as configured)'} | {r['compile_s']:.1f} | {median:.3f} | {cells[0]} "
              f"| {cells[1]} | {r['loss']:.3f} | {r['grad_norm']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
