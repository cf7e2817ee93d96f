"""Training-step benchmark: the time to create the train state (``training.create_train_state``,
which compiles ``model.init``), the compile time and step time of the jitted training step,
against a baseline measured in the same run, and where the step's time goes.

    python benchmarks/bench_train_step.py                                  # configs/synthetic_cpu.py
    python benchmarks/bench_train_step.py --baseline-tree /tmp/base        # + an older checkout
    python benchmarks/bench_train_step.py --variant model.matcher_layout=groups_first
    python benchmarks/bench_train_step.py --profile 25                     # the 25 costliest ops
    python benchmarks/bench_train_step.py --profile 25 --one-core          # ranked by CPU work

Every measurement runs in its own process, one after the other, on one fixed batch of the
config's synthetic scenes (``data.synthetic``: the step's cost does not depend on the pixels).
``--baseline-tree`` imports the package from another checkout (for instance ``git worktree add
/tmp/base <commit>``), so "x times faster than before" is a ratio from one run on one CPU.
``--variant`` runs the same tree with config overrides. ``--rounds N`` measures every run N
times, alternating them, and the table gives the median with its range. ``--interleave`` keeps
every run's process waiting after its compile and first step, and times single steps of each in
turn (``interleave.take_turns``, ``--runs`` per run): the speed-up is then the median of the
ratios between steps of one turn, taken seconds apart, where this VM's speed moves by tens of
percent between processes started minutes apart. The table's header names the CPU and
its vector extensions; a measurement during which other processes used the CPU (the process's
CPU time below ``--min-cpu-share`` of the machine's busy time) is repeated, and the count of
discarded runs is printed.

Each child runs as its tree's ``train.py`` runs: with transparent huge pages
(``ds_pmnet_jax.huge_pages``) where the tree has them, with glibc's defaults where it does not.
``--variant env:DS_PMNET_HUGE_PAGES=0`` measures this tree without them. The table gives the
minor page faults of a step (median), most of them XLA's temporaries faulted in anew.

``--profile N`` traces a few steps with ``jax.profiler`` and prints the N XLA operations that
took the most time, each with the source line and the Flax module path it came from, then the
time of every operation totalled by pass (forward or backward) and module (``--profile-depth``
levels of the path: ``matcher4/views``, say). On several cores XLA:CPU runs independent
operations side by side, so those times overlap: ``--one-core`` runs every measurement on one
core with one XLA thread, where each operation's time is its own CPU work (the step time is then
the one-core step's, not the one to compare with other runs).
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import time

import interleave  # stdlib-only, as this module at import: both run under any interpreter

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _batch(cfg):
    import dataclasses

    import numpy as np

    from ds_pmnet_jax import training
    from ds_pmnet_jax.data import synthetic

    samples = [synthetic.reference_sample(synthetic.make_scene(dataclasses.replace(
        cfg.data.synthetic.scene_config(), seed=seed)), 0, cfg.data.num_views) for seed in range(cfg.optim.batch_size)]
    return {k: np.stack([s[k] for s in samples]) for k in training.BATCH_KEYS}


INSERTED = "(no metadata: inserted or rewritten by XLA)"


def _profile_table(trace_dir: str, hlo_text: str, top: int | None = None) -> list[dict]:
    """The ``top`` XLA operations (all of them when None) by total time in the trace, with their
    HLO metadata. Operations XLA inserted or rewrote itself carry none (the layout copies
    ``transpose_copy_fusion.*``, some convolutions of a kernel gradient); they are listed with
    ``INSERTED`` as their path, and :func:`_profile_groups` totals them as the pass
    ``inserted``. Loops (``while``) are left out: their events span their bodies' operations."""
    import jax

    meta, loops = {}, set()
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (.*)", line)
        if m:
            if re.search(r"\bwhile\(", m.group(2)):
                loops.add(m.group(1))
            found = re.search(r"metadata=\{([^}]*)\}", m.group(2))
            fields = dict(re.findall(r'(\w+)="?([^" ]*(?: [^=" ]+)*)"?', found.group(1))) if found else {}
            meta[m.group(1)] = fields or {"op_name": INSERTED}
    files = list(pathlib.Path(trace_dir).rglob("*.xplane.pb"))
    data = jax.profiler.ProfileData.from_file(str(files[0]))
    totals: dict[str, list] = {}
    for plane in data.planes:
        for line in plane.lines:
            for event in line.events:
                entry = totals.setdefault(event.name, [0.0, 0])
                entry[0] += event.duration_ns
                entry[1] += 1
    rows = []  # only XLA operations: host-side events (jit dispatch and the like) are no HLO instructions
    for name, (ns, count) in totals.items():
        m = meta.get(name)
        # A loop's event spans its body's operations, which have events of their own.
        if m and name not in loops:
            rows.append({"op": name, "ms": ns / 1e6, "count": count, "op_name": m.get("op_name", ""),
                         "source": f"{m.get('source_file', '?').split('/')[-1]}:{m.get('source_line', '?')}"})
    rows.sort(key=lambda r: -r["ms"])
    return rows if top is None else rows[:top]


def _profile_groups(rows: list[dict], depth: int) -> list[dict]:
    """Total time of the profiled operations by pass and by module: ``backward`` where the op
    came from JAX's transpose of the forward (its name holds ``transpose(``), ``inserted`` where
    it has no metadata (``INSERTED``, one group ``(no metadata)``), and the first
    ``depth`` components of its Flax module path (without the primitive, jitted functions, the
    jvp, transpose and vmap wrappers, the model's own name and Flax's ``closed_call``), largest
    first."""
    totals: dict[tuple[str, str], float] = {}
    for r in rows:
        name = r["op_name"]
        stage = "inserted" if name == INSERTED else "backward" if "transpose(" in name else "forward"
        # Jitted functions (the step, jnp's helpers such as jit(_take)) are no modules, nor is the
        # last component (the primitive); the other wrappers (jvp, transpose, vmap) enclose modules.
        path = re.sub(r"\w+\(|\)", "", re.sub(r"jit\([^()]*\)", "", name))
        parts = [p for p in path.split("/")[:-1] if p and p != "closed_call" and not p[:1].isupper()]
        key = (stage, "(no metadata)" if name == INSERTED else "/".join(parts[:depth]) or "(top level)")
        totals[key] = totals.get(key, 0.0) + r["ms"]
    return [{"pass": k[0], "module": k[1], "ms": v} for k, v in sorted(totals.items(), key=lambda kv: -kv[1])]


def child(args) -> dict:
    tree = pathlib.Path(args.tree).resolve()
    sys.path.insert(0, str(tree))
    os.chdir(tree)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ds_pmnet_jax import config as config_lib
    from ds_pmnet_jax import runtime, training
    from ds_pmnet_jax.models import build_model

    cfg = config_lib.apply_overrides(config_lib.load_config(pathlib.Path(args.config)), args.override)
    if getattr(cfg.train, "reuse_heap_memory", False):  # as train.py does (older trees have no such setting)
        runtime.reuse_heap_memory()
    if hasattr(runtime, "add_xla_flags"):  # as train.py does (older trees have no such setting)
        runtime.add_xla_flags(cfg.train.xla_flags)
    runtime.enable_compilation_cache(None if args.cache else "")
    with np.load(args.batch) as f:  # written by the parent from this tree's data code, for every tree alike
        batch = {k: f[k] for k in f.files}
    model = build_model(cfg.model)
    steps_per_epoch = 100
    tx = training.make_optimizer(cfg.optim, steps_per_epoch)
    mesh = training.make_mesh()
    height, width = batch["images"].shape[2:4]
    t0 = time.perf_counter()
    state = training.create_train_state(model, tx, jax.random.key(cfg.seed), mesh, num_views=cfg.data.num_views,
                                        height=height, width=width)
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    # As train.py makes it: where the tree compiles train.xla_flags into the step itself, it
    # gets this config's (older trees have only the process-wide flags above).
    takes_flags = "xla_flags" in inspect.signature(training.make_train_step).parameters
    flags = {"xla_flags": cfg.train.xla_flags} if takes_flags else {}
    step = training.make_train_step(model, tx, cfg.loss, jax.random.key(1), mesh, **flags)
    gbatch = training.global_batch(batch, mesh)
    t0 = time.perf_counter()
    compiled = step.lower(state, gbatch).compile()
    compile_s = time.perf_counter() - t0
    state, metrics = compiled(state, gbatch)
    jax.block_until_ready(metrics)
    # The first step from the same initial state and batch: equal across runs up to float32
    # rounding when the variants compute the same function.
    first = {"loss": float(metrics["loss"]), "grad_norm": float(metrics["grad_norm"])}

    def one_step():
        nonlocal state, metrics
        state, metrics = compiled(state, gbatch)
        jax.block_until_ready(metrics)

    if args.serve:
        interleave.serve(one_step, {"init_s": init_s, "compile_s": compile_s, **first})
        return {}
    calls = [interleave.timed_once(one_step) for _ in range(args.runs)]
    times, faults = [c["wall_s"] for c in calls], [c["faults"] for c in calls]
    out = {"init_s": init_s, "compile_s": compile_s, "step_s": float(np.median(times)), "times": times,
           "faults": float(np.median(faults)), **first}
    if args.profile:
        trace_dir = pathlib.Path(args.profile_dir) / f"run{os.getpid()}"  # one trace per child
        with jax.profiler.trace(str(trace_dir)):
            for _ in range(2):
                state, metrics = compiled(state, gbatch)
            jax.block_until_ready(metrics)
        hlo = compiled.as_text()
        (trace_dir / "step.hlo.txt").write_text(hlo)  # to read a fusion's body by its name
        rows = _profile_table(str(trace_dir), hlo)
        out["profile"] = rows[:args.profile]
        out["profile_groups"] = _profile_groups(rows, args.profile_depth)
        out["profile_total_ms"] = sum(r["ms"] for r in rows)
    del jnp
    return out


def child_environment(tree: str, environ, overrides: dict[str, str]) -> dict[str, str]:
    """The environment of a child measuring ``tree``: as that tree's ``train.py`` runs, with
    transparent huge pages (``ds_pmnet_jax.huge_pages``) where the tree has them and glibc's
    defaults where it does not (an older baseline), after the run's ``env:`` assignments."""
    from ds_pmnet_jax import huge_pages  # this tree's, as main's imports

    return huge_pages.setting(dict(environ, PYTHONPATH=tree, **overrides),
                              (pathlib.Path(tree) / "ds_pmnet_jax" / "huge_pages.py").is_file())


def child_spec(tree: str, config: str, overrides: list[str], ns) -> dict:
    """The child measuring ``tree`` with ``overrides``: ``{"cmd", "env", "preexec"}``."""
    cmd = [sys.executable, __file__, "--child", "--tree", tree, "--config", config, "--runs", str(ns.runs),
           "--batch", ns.batch]
    cmd += (["--profile", str(ns.profile), "--profile-dir", ns.profile_dir, "--profile-depth", str(ns.profile_depth)]
            if ns.profile else [])
    cmd += ["--cache"] if ns.cache else []
    env_overrides = dict(o[len("env:"):].split("=", 1) for o in overrides if o.startswith("env:"))
    cmd += [f"--override={o}" for o in overrides if not o.startswith("env:")]
    env = child_environment(tree, os.environ, env_overrides)
    preexec = None
    if ns.one_core:
        # One thread on one core: each operation's time in a profile is then its own CPU work.
        # With both cores XLA:CPU runs independent operations side by side, and an operation's
        # time includes its waits while it hides work done beside it.
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
        core = min(os.sched_getaffinity(0))

        def preexec():
            os.sched_setaffinity(0, {core})
    return {"cmd": cmd, "env": env, "preexec": preexec}


def run_child(tree: str, config: str, overrides: list[str], ns) -> dict:
    spec = child_spec(tree, config, overrides, ns)
    cmd, env, preexec = spec["cmd"], spec["env"], spec["preexec"]
    for attempt in range(ns.attempts):
        busy0, usage0 = interleave.busy_jiffies(), os.times()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, preexec_fn=preexec)
        busy1, usage1 = interleave.busy_jiffies(), os.times()
        if proc.returncode:
            raise RuntimeError(f"{tree} {overrides}: the child failed\n{proc.stderr[-3000:]}")
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        ticks = os.sysconf("SC_CLK_TCK")
        own = (usage1.children_user + usage1.children_system - usage0.children_user - usage0.children_system)
        share = own / max((busy1 - busy0) / ticks, 1e-9)
        result["cpu_share"] = share
        result["discarded"] = attempt
        if share >= ns.min_cpu_share:
            return result
        print(f"  discarded a run of {tree} {overrides}: it had {share:.0%} of the machine's busy CPU time",
              file=sys.stderr)
    result["noisy"] = True
    return result


def split_overrides(variant: str) -> list[str]:
    """``--variant``'s comma-separated ``key=value`` items, where a comma inside a value (a tuple
    such as ``model.regulariser_train_depth_blocks=(4,2,4)``) does not start a new item."""
    return [item for item in re.split(r",(?=\s*(?:env:)?[A-Za-z_][\w.]*=)", variant) if item]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/synthetic_cpu.py")
    p.add_argument("--override", action="append", default=[], help="a config override for every run")
    p.add_argument("--variant", action="append", default=[],
                   help="another run of this tree with these overrides (comma-separated key=value; "
                   "env:NAME=VALUE sets an environment variable, e.g. env:DS_PMNET_HUGE_PAGES=0)")
    p.add_argument("--baseline-tree", default="", help="a checkout to measure first, as the baseline")
    p.add_argument("--runs", type=int, default=5, help="timed steps after the first (median)")
    p.add_argument("--rounds", type=int, default=1,
                   help="measure every run this many times, alternating them (the table gives the median)")
    p.add_argument("--profile", type=int, default=0, help="print the N costliest XLA operations")
    p.add_argument("--profile-depth", type=int, default=2,
                   help="with --profile, also total the time by pass and by this many module path levels")
    p.add_argument("--profile-dir", default="/tmp/ds_pmnet_step_trace")
    p.add_argument("--cache", action="store_true", help="use the persistent compilation cache")
    p.add_argument("--one-core", action="store_true",
                   help="run every measurement on one core with one XLA thread (for --profile: each "
                   "operation's time is then its CPU work)")
    p.add_argument("--attempts", type=int, default=3)
    p.add_argument("--min-cpu-share", type=float, default=0.9)
    p.add_argument("--interleave", action="store_true",
                   help="keep every run's process waiting after its compile and time single steps of each in "
                   "turn (--runs per run and round), so each speed-up is between steps taken seconds apart")
    p.add_argument("--json", default="")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--tree", default=str(ROOT), help=argparse.SUPPRESS)
    p.add_argument("--batch", default="", help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns.interleave and ns.profile:
        p.error("--profile traces whole runs: leave out --interleave")
    if ns.child:
        out = child(ns)
        if not ns.serve:
            print(json.dumps(out))
        return 0
    # Here, not at the top: the child imports the package from the tree it measures.
    import tempfile

    import numpy as np

    from ds_pmnet_jax import config as config_lib
    from ds_pmnet_jax import runtime

    config = str((ROOT / ns.config).resolve()) if not os.path.isabs(ns.config) else ns.config
    # One batch for every run, made here by this tree's scene code: an older tree may render its
    # scenes through other functions, and the comparison needs the same pixels.
    batch = _batch(config_lib.apply_overrides(config_lib.load_config(pathlib.Path(config)), ns.override))
    ns.batch = str(pathlib.Path(tempfile.mkdtemp(prefix="ds_pmnet_step_")) / "batch.npz")
    np.savez(ns.batch, **batch)
    runs = []
    if ns.baseline_tree:
        runs.append((f"baseline ({ns.baseline_tree})", ns.baseline_tree, list(ns.override)))
    runs.append(("this tree", str(ROOT), list(ns.override)))
    for v in ns.variant:
        runs.append((f"this tree, {v}", str(ROOT), list(ns.override) + split_overrides(v)))
    print(f"training step, {ns.config} {' '.join(ns.override)}; CPU: {runtime.cpu_description()}")
    # Rounds alternate the runs (A B A B ...): this VM's speed drifts by tens of percent over
    # minutes, so a ratio is taken between medians of runs made side by side.
    rounds: list[list[dict]] = [[] for _ in runs]
    try:
        for round_ in range(ns.rounds if ns.interleave else 0):
            # Every turn of single steps counts as a round: the speed-ups are then between steps
            # taken seconds apart.
            specs = {label: child_spec(tree, config, overrides, ns) for label, tree, overrides in runs}
            for spec in specs.values():
                spec["cmd"].append("--serve")
            print(f"round {round_ + 1} of {ns.rounds}:", file=sys.stderr, flush=True)
            taken = interleave.take_turns(specs, ns.runs, attempts=ns.attempts, min_cpu_share=ns.min_cpu_share)
            for i, (label, _, _) in enumerate(runs):
                ready = {k: v for k, v in taken[label]["ready"].items() if k != "ready"}
                rounds[i] += [{**ready, "label": label, "step_s": c["wall_s"], "times": [c["wall_s"]],
                               "faults": c["faults"], "cpu_share": c["cpu_share"], "discarded": c["discarded"],
                               "noisy": c["noisy"]} for c in taken[label]["calls"]]
        for round_ in range(0 if ns.interleave else ns.rounds):
            for i, (label, tree, overrides) in enumerate(runs):
                print(f"measuring {label}, round {round_ + 1} of {ns.rounds} (compiling...)", file=sys.stderr,
                      flush=True)
                r = run_child(tree, config, overrides, ns)
                r["label"] = label
                rounds[i].append(r)
    finally:
        shutil.rmtree(pathlib.Path(ns.batch).parent, ignore_errors=True)  # the batch is the runs' alone
    results = []
    for (label, _, _), rs in zip(runs, rounds):
        steps = [r["step_s"] for r in rs]
        results.append(dict(rs[0], label=label, step_s=float(np.median(steps)), round_steps=steps,
                            compile_s=float(np.median([r["compile_s"] for r in rs])),
                            init_s=float(np.median([r["init_s"] for r in rs])),
                            faults=float(np.median([r["faults"] for r in rs])),
                            discarded=sum(r["discarded"] for r in rs), noisy=any(r.get("noisy") for r in rs)))
    base = results[0]
    turns = len(base["round_steps"])
    step_head = (f"step (s, median of {turns} single steps taken in turn)" if ns.interleave
                 else f"step (s, median of {ns.runs}; of the rounds' medians)")
    speed_head = (" (median and range within the turns)" if ns.interleave
                  else " (within the rounds)" if ns.rounds > 1 else "")
    print(f"| run | state init (s) | compile (s) | {step_head} | speed-up{speed_head} | page faults per step "
          "| first loss | first grad norm | discarded |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        noisy = " (noisy)" if r.get("noisy") else ""
        several = turns > 1
        spread = f" ({min(r['round_steps']):.3f}-{max(r['round_steps']):.3f})" if several else ""
        # With rounds, also the range of the speed-ups within each round (the baseline's step of
        # that round over this run's), which this VM's drift between rounds does not move; with
        # --interleave the speed-up is their median, each between steps taken seconds apart.
        within = [b / x for b, x in zip(base["round_steps"], r["round_steps"])]
        rounds_range = f" ({min(within):.2f}-{max(within):.2f})" if several and r is not base else ""
        speed_up = float(np.median(within)) if ns.interleave else base["step_s"] / r["step_s"]
        print(f"| {r['label']} | {r['init_s']:.1f} | {r['compile_s']:.1f} | {r['step_s']:.3f}{spread}{noisy} | "
              f"{speed_up:.2f}x{rounds_range} | {r['faults']:,.0f} | {r['loss']:.6g} | "
              f"{r['grad_norm']:.6g} | {r['discarded']} |")
    for r in results:
        if "profile" in r:
            total = sum(x["ms"] for x in r["profile"])
            print(f"\n{r['label']}: the costliest XLA operations over 2 steps ({total:.0f} ms in these)")
            for x in r["profile"]:
                print(f"{x['ms']:9.1f} ms {x['count']:4d}x  {x['op'][:28]:28s} {x['source']:26s} {x['op_name'][-90:]}")
            print(f"\n{r['label']}: every profiled operation over 2 steps ({r['profile_total_ms']:.0f} ms), by pass "
                  f"and module (the first {ns.profile_depth} levels of its path)")
            for x in r["profile_groups"][:ns.profile]:
                share = x["ms"] / r["profile_total_ms"]
                print(f"{x['ms']:9.1f} ms {share:6.1%}  {x['pass']:8s} {x['module']}")
    if ns.json:
        pathlib.Path(ns.json).write_text(json.dumps({"cpu": runtime.cpu_description(), "runs": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
