"""The official PatchmatchNet (PyTorch) against our two JAX models, measured here and now.

    python benchmarks/bench_vs_official.py --official-python /path/to/venv-with-torch/bin/python
    python benchmarks/bench_vs_official.py --official ~/PatchmatchNet --sizes 800x600 --runs 5 --json out.json

Three models by default, each in its own process, one after the other, on the same real inputs: the
official PatchmatchNet (paper version, commit c6d2dce, paper weights ``model_000007.ckpt``, the
eval.sh DTU settings), our PatchmatchNet port (the same paper weights, from
``../shared/reference/patchmatchnet/model_000007_weights.npz``) and our DS-PMNet (the shipped
``pretrained:ds_pmnet`` weights; its speed does not depend on them). Ours compile with each
model's XLA options, as ``evaluate.py`` does (``inference.MODEL_COMPILER_OPTIONS``); ``--models``
``patchmatchnet_xla_defaults`` and ``ds_pmnet_xla_defaults`` add rows with XLA's defaults, and
``patchmatchnet_keep_freed_memory`` one that skips ``runtime.release_freed_memory()`` after the
compile (which ``inference.Predictor`` calls before a first run). ``patchmatchnet_reuse_heap_memory``
and ``ds_pmnet_reuse_heap_memory`` add rows with glibc's malloc set as training sets it
(``runtime.reuse_heap_memory``; ``evaluate.py`` keeps glibc's defaults). Every process runs with
glibc's defaults, as ``evaluate.py`` and the official code run; ``official_huge_pages``,
``patchmatchnet_huge_pages`` and ``ds_pmnet_huge_pages`` add rows with transparent huge pages, as
``train.py`` restarts itself with them (``ds_pmnet_jax.huge_pages``; the ratios are always to the
``official`` row). ``ds_pmnet_no_ynnpack`` adds DS-PMNet compiled without YNNPACK (its
convolutions as XLA's own code, like the rest of it).

``--max-isa AVX2`` emulates a CPU without AVX-512 on one that has it: the official process runs
with ``ATEN_CPU_CAPABILITY=avx2`` and ``ONEDNN_MAX_CPU_ISA=AVX2`` (torch's own kernels and its
oneDNN convolutions; the child reports the capability torch then ran with), ours with
``--xla_cpu_max_isa=AVX2`` added to ``XLA_FLAGS`` (the code XLA generates) and the same oneDNN
cap. YNNPACK, which runs DS-PMNet's convolutions, has no such switch and keeps the CPU's own
kernels: the ``ds_pmnet_no_ynnpack`` row is DS-PMNet with every loop under the cap. It is an
emulation (another core's caches, clocks and instruction timings than an AVX2 CPU's), never a
measurement on one.

Inputs: DTU scan24 (``../shared/data/dtu_scan24``), reference view 0 with sources 1, 10, 9, 12,
batch 1, as our :class:`SceneReader` reads them: the 800x600 JPEGs as they are, resized with
``cv2.INTER_LINEAR`` for other sizes (1600x1200 is a 2x upsample; content does not change the
work). The arrays are written once to a temporary ``.npz`` and every process reads the same file;
the official one builds its ``imgs`` / ``proj_matrices`` dicts from it the way its
``datasets/dtu_yao_eval.py`` does (stage s: ``K[:2] / 2**s``, images resized with INTER_LINEAR).

The official protocol of ``../shared/reference/patchmatchnet/README.md``: ``torch.set_num_threads(2)``,
``model.eval()``, ``torch.no_grad()``, and the runtime shims that old CUDA-era code needs on a
CPU (applied here, before its import; none of its files is edited). ``--threads`` (default 2) also
pins every process to that many CPUs, so JAX gets the cores torch gets. The official code is not
part of this repository: ``--official`` is the path of a checkout of it
(``git clone https://github.com/FangjinhuaWang/PatchmatchNet && git checkout c6d2dce``, MIT), by
default the copy in ``../shared/reference/patchmatchnet/official_code_c6d2dce`` where it exists.
``--official-python`` is the interpreter with torch for that process (``pip install
'.[bench]'``, or any environment with torch, numpy and opencv).

Reported per model and size, with the ratio ours / official: the median forward of ``--runs``
timed forwards after one warm-up; the first call (model construction and weight loading, for
ours the trace and the XLA compile with the persistent compilation cache off, and the first
forward; a second table splits ours by phase); the peak RSS of the process (``ru_maxrss``). A
measurement during which other processes used the CPU (the process's CPU time below
``--min-cpu-share`` of the machine's busy time, as ``bench_train_step.py`` checks) is repeated
up to ``--attempts`` times; the discarded runs are counted. GFLOP is the model's arithmetic as
XLA counts it (:func:`model_gflop`), and GFLOP/s that over the median forward: the official's
count is the port's, the same network. ``--rounds N`` measures every model N times, the models
alternating, and prints the medians over the rounds with their ranges; each ratio is then the
median of the ratios within a round, so a drift of this VM's speed between rounds (often larger
than the differences sought) cancels out of it.

``--interleave`` compares forwards seconds apart instead of processes minutes apart: every model's
process is started in turn (each first call alone on the machine) and then waits on its stdin;
the parent asks each for one timed forward in turn, ``--runs`` times, rotating the order, and
each ratio is between the forwards of one turn (the table gives their median and range). A
forward with less than ``--min-cpu-share`` of the machine's busy time is repeated. The first
call and peak RSS are each process's own; ``--rounds`` repeats the whole with fresh processes.
The processes wait side by side, so the machine needs the sum of their memory.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import bench_patchmatchnet  # stdlib-only at import, like interleave: both work under any interpreter
import interleave

ROOT = bench_patchmatchnet.REPO_ROOT
REFERENCE = bench_patchmatchnet.SHARED / "reference" / "patchmatchnet"
DEFAULT_OFFICIAL = REFERENCE / "official_code_c6d2dce"
MODELS = ("official", "patchmatchnet", "ds_pmnet", "patchmatchnet_xla_defaults", "ds_pmnet_xla_defaults",
          "patchmatchnet_keep_freed_memory", "patchmatchnet_reuse_heap_memory", "ds_pmnet_reuse_heap_memory",
          "official_huge_pages", "patchmatchnet_huge_pages", "ds_pmnet_huge_pages", "ds_pmnet_no_ynnpack")
LABELS = {"official": "official PatchmatchNet (torch)", "patchmatchnet": "our PatchmatchNet port (JAX)",
          "ds_pmnet": "our DS-PMNet (JAX)",
          "patchmatchnet_xla_defaults": "our PatchmatchNet port (JAX), XLA's default options",
          "ds_pmnet_xla_defaults": "our DS-PMNet (JAX), XLA's default options",
          "patchmatchnet_keep_freed_memory": "our PatchmatchNet port (JAX), the compiler's freed memory kept",
          "patchmatchnet_reuse_heap_memory": "our PatchmatchNet port (JAX), freed heap memory reused",
          "ds_pmnet_reuse_heap_memory": "our DS-PMNet (JAX), freed heap memory reused",
          "official_huge_pages": "official PatchmatchNet (torch), transparent huge pages",
          "patchmatchnet_huge_pages": "our PatchmatchNet port (JAX), transparent huge pages",
          "ds_pmnet_huge_pages": "our DS-PMNet (JAX), transparent huge pages",
          "ds_pmnet_no_ynnpack": "our DS-PMNet (JAX), without YNNPACK"}
# --max-isa: each library's own cap, as every child's environment (ATen's kernels, oneDNN's) and
# as our children's XLA flag (the code XLA generates).
ISA_CAPS = {"AVX2": ({"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}, "--xla_cpu_max_isa=AVX2")}
# eval.sh's DTU settings, listed stage 1, 2, 3 as the official code takes them.
EVAL_SH_DTU = {"patchmatch_interval_scale": [0.005, 0.0125, 0.025], "propagation_range": [6, 4, 2],
               "patchmatch_iteration": [1, 2, 2], "patchmatch_num_sample": [8, 8, 16],
               "propagate_neighbors": [0, 8, 16], "evaluate_neighbors": [9, 9, 9]}


# ---------------------------------------------------------------------------------------------
# Child processes: one model, one size, printing one JSON line
# ---------------------------------------------------------------------------------------------


def _pin(threads: int) -> None:
    """Run this process on ``threads`` CPUs (before any library starts its thread pools)."""
    cpus = sorted(os.sched_getaffinity(0))
    if threads and len(cpus) > threads:
        os.sched_setaffinity(0, cpus[:threads])


def _timed(forward, runs: int) -> dict:
    """``runs`` timed calls of ``forward()`` (which returns once the result is ready)."""
    calls = [interleave.timed_once(forward) for _ in range(runs)]
    wall, cpu = [c["wall_s"] for c in calls], [c["process_cpu_s"] for c in calls]
    return {"runs_s": wall, "median_s": statistics.median(wall), "process_cpu_s": cpu,
            "median_process_cpu_s": statistics.median(cpu), "peak_rss_MiB": bench_patchmatchnet._rss_mib()}


def _official_shims(torch, np) -> None:
    """The runtime shims of the reference README, for code written for torch 1.4 on CUDA."""
    import importlib.util
    import types

    get_device = torch.Tensor.get_device  # -1 on CPU, which torch.rand(device=...) refuses
    torch.Tensor.get_device = lambda self: "cpu" if self.device.type == "cpu" else get_device(self)
    if importlib.util.find_spec("torchvision") is None:  # imported by utils.py (tensorboard helpers) only
        stub = types.ModuleType("torchvision")
        stub.utils = types.ModuleType("torchvision.utils")
        sys.modules.update({"torchvision": stub, "torchvision.utils": stub.utils})
    if not hasattr(np, "bool"):  # eval.save_mask; numpy 1.24 to 1.26 have no np.bool
        np.bool = bool


def _official_inputs(torch, np, inputs) -> tuple:
    """``(imgs, proj_matrices, depth_min, depth_max)`` as ``datasets/dtu_yao_eval.py`` and the
    DataLoader give them for batch 1."""
    import cv2

    images, K, E = inputs["images"], inputs["K"], inputs["E"]
    imgs, proj = {}, {}
    for s in range(4):
        h, w = images.shape[1] // 2**s, images.shape[2] // 2**s
        views = images if s == 0 else np.stack([cv2.resize(v, (w, h), interpolation=cv2.INTER_LINEAR) for v in images])
        imgs[f"stage_{s}"] = torch.from_numpy(np.ascontiguousarray(views.transpose(0, 3, 1, 2))[None])
        K_s = K.copy()
        K_s[:, :2] *= np.float32(0.5**s)
        P = E.copy()
        P[:, :3, :4] = np.matmul(K_s, E[:, :3, :4])
        proj[f"stage_{s}"] = torch.from_numpy(P[None])
    dmin, dmax = (torch.tensor([float(x)], dtype=torch.float64) for x in inputs["depth_range"])
    return imgs, proj, dmin, dmax


def official_child(ns) -> tuple:
    t0 = time.perf_counter()
    import numpy as np

    try:
        import torch
    except ImportError:
        raise SystemExit(f"{sys.executable} has no torch: pass --official-python, an interpreter with torch "
                         "(pip install '.[bench]')") from None
    _official_shims(torch, np)
    sys.path.insert(0, str(pathlib.Path(ns.official).resolve()))
    from models.net import PatchmatchNet  # the official checkout's models/ package

    import_s = time.perf_counter() - t0
    torch.set_num_threads(ns.threads or torch.get_num_threads())
    torch.manual_seed(0)
    with np.load(ns.inputs) as f:
        args = _official_inputs(torch, np, {k: f[k] for k in f.files})
    with torch.no_grad():
        t0 = time.perf_counter()
        model = PatchmatchNet(**EVAL_SH_DTU)
        state = torch.load(ns.official_ckpt, map_location="cpu", weights_only=False)["model"]
        model.load_state_dict({k.removeprefix("module."): v for k, v in state.items()})  # nn.DataParallel's prefix
        model.eval()
        t1 = time.perf_counter()
        model(*args)
        t2 = time.perf_counter()
        model(*args)  # the warm-up forward
    forward = torch.no_grad()(lambda: model(*args))
    return forward, {"import_s": import_s, "init_s": t1 - t0, "compile_s": 0.0, "first_forward_s": t2 - t1,
                     "first_call_s": t2 - t0, "threads": torch.get_num_threads(),
                     "version": f"torch {torch.__version__}", "isa": torch.backends.cpu.get_cpu_capability()}, None


def ours_child(ns) -> tuple:
    t0 = time.perf_counter()
    sys.path.insert(0, str(ROOT))
    import jax
    import numpy as np

    from ds_pmnet_jax import inference, runtime

    if ns.child.endswith("_reuse_heap_memory"):
        runtime.reuse_heap_memory()  # as train.py does, before JAX starts its threads
    import_s = time.perf_counter() - t0
    jax.config.update("jax_enable_compilation_cache", False)  # the first call compiles, as on a fresh machine
    with np.load(ns.inputs) as f:
        args = [jax.device_put(f[k][None]) for k in ("images", "K", "E", "depth_range")] + [jax.random.key(0)]
    t0 = time.perf_counter()
    variables, model_config = load_model("patchmatchnet" if ns.child.startswith("patchmatchnet") else "ds_pmnet")
    variables = jax.device_put(variables)
    t1 = time.perf_counter()
    # The forward as evaluate.py compiles it: with the model's XLA options (inference.MODEL_COMPILER_OPTIONS),
    # or with XLA's defaults for the *_xla_defaults rows.
    options = None
    if ns.child.endswith("_xla_defaults"):
        options = {}
    elif ns.child.endswith("_no_ynnpack"):
        options = {**inference.MODEL_COMPILER_OPTIONS[type(model_config).__name__],
                   "xla_cpu_experimental_ynn_fusion_type": ""}
    predict = inference.make_predict_fn(model_config, options)
    forward = jax.jit(predict.forward, compiler_options=predict.compiler_options or None)
    traced = forward.trace(variables, *args)
    t_trace = time.perf_counter()
    lowered = traced.lower()
    t_lower = time.perf_counter()
    compiled = lowered.compile()
    t_xla = time.perf_counter()
    if not ns.child.endswith("_keep_freed_memory"):
        runtime.release_freed_memory()  # as inference.Predictor does between a compile and the first run
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(variables, *args))
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(variables, *args))  # the warm-up forward
    info = {"import_s": import_s, "init_s": t1 - t0, "compile_s": t2 - t1, "trace_s": t_trace - t1,
            "lower_s": t_lower - t_trace, "xla_compile_s": t_xla - t_lower, "first_forward_s": t3 - t2,
            "first_call_s": t3 - t0, "threads": len(os.sched_getaffinity(0)), "version": f"JAX {jax.__version__}",
            "devices": str(jax.devices()), "isa": _xla_isa(predict.compiler_options)}
    return (lambda: jax.block_until_ready(compiled(variables, *args))), info, (
        lambda: {"gflop": model_gflop(model_config, variables, args)})


def _xla_isa(options: dict) -> str:
    """The ISA this process's XLA generates code for, and whether YNNPACK (which keeps the CPU's
    own kernels) runs part of the forward."""
    caps = [f.partition("=")[2] for f in os.environ.get("XLA_FLAGS", "").split() if f.startswith("--xla_cpu_max_isa=")]
    ynnpack = options.get("xla_cpu_experimental_ynn_fusion_type", "default") != ""
    xla = caps[-1] if caps else "the CPU's"
    return f"XLA: {xla}" + ("; YNNPACK: the CPU's" if ynnpack else "")


def run_child(ns) -> None:
    """A child's whole life: its model's first call (``official_child`` or ``ours_child``, which
    return the model's forward, the first call's figures, and a function for the figures taken
    after the timing), then either ``--runs`` timed forwards and one JSON line of figures, or
    (``--serve``) :func:`interleave.serve`'s timed forwards, one for each ``run`` on stdin."""
    forward, info, after = (official_child if ns.child.startswith("official") else ours_child)(ns)
    if ns.serve:
        interleave.serve(forward, info, after)
        return
    info.update(_timed(forward, ns.runs))
    info.update(after() if after else {})
    print(json.dumps(info))


def load_model(name: str) -> tuple:
    """``(variables, model config)`` of ``"patchmatchnet"`` (the official paper weights, from
    ``model_000007_weights.npz``) or ``"ds_pmnet"`` (the shipped ``pretrained:ds_pmnet``)."""
    import numpy as np

    from ds_pmnet_jax import checkpoints
    from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig, params_from_state_dict

    if name == "patchmatchnet":
        with np.load(REFERENCE / "model_000007_weights.npz") as f:
            return params_from_state_dict({k: f[k] for k in f.files}), PatchmatchNetConfig()
    return checkpoints.load_variables(checkpoints.resolve("pretrained:ds_pmnet"))


def model_gflop(model_config, variables, args) -> float:
    """The model's arithmetic in GFLOP: XLA's count (``cost_analysis``) of the forward as traced,
    before XLA's own rewrites, with every scan unrolled (:func:`_unrolled`; XLA counts a loop's
    body once). DS-PMNet is counted with ``regulariser_depth_blocks=(1, 1, 1)``: its inference
    blocks compute the same function with banded kernels, whose zeros would count."""
    import dataclasses

    import jax
    from jax.extend import core

    from ds_pmnet_jax import inference
    from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig

    if isinstance(model_config, DSPMNetConfig):
        model_config = dataclasses.replace(model_config, regulariser_depth_blocks=(1, 1, 1))
    forward = inference.make_predict_fn(model_config, {}).forward
    closed = _unrolled(jax.make_jaxpr(forward)(variables, *args))
    flat = jax.tree.leaves((variables, *args))
    return jax.jit(core.jaxpr_as_fun(closed)).lower(*flat).cost_analysis()["flops"] / 1e9


def _unrolled(closed):
    """``closed`` (a ClosedJaxpr) with every ``scan``, nested ones included, fully unrolled:
    the same function, lowered without loops."""
    from jax.extend import core

    eqns = []
    for eqn in closed.jaxpr.eqns:
        params = {k: _unrolled(v) if isinstance(v, core.ClosedJaxpr) else v for k, v in eqn.params.items()}
        if eqn.primitive.name == "scan":
            params["unroll"] = params["length"]
        eqns.append(eqn.replace(params=params))
    return closed.replace(jaxpr=closed.jaxpr.replace(eqns=eqns))


# ---------------------------------------------------------------------------------------------
# The parent: inputs, the measurements one after the other, the table
# ---------------------------------------------------------------------------------------------


def write_inputs(width: int, height: int, path: pathlib.Path) -> None:
    """DTU scan24 view 0 and its official sources at ``width`` x ``height``, as our reader gives
    them (float32 RGB in [0, 1], K for that size, E, depth range), into ``path`` (.npz)."""
    import numpy as np

    from ds_pmnet_jax.data.layouts import SceneReader

    views = bench_patchmatchnet.VIEWS
    stored = (width, height) == (800, 600)  # the JPEGs' own size: no resize at all
    reader = SceneReader(bench_patchmatchnet.SHARED / "data" / "dtu_scan24", num_views=len(views),
                         height=None if stored else height, width=None if stored else width)
    reader.sources[views[0]] = list(views[1:])
    sample = reader.load(views[0])
    if sample["images"].shape != (len(views), height, width, 3):
        raise ValueError(f"{width}x{height}: the reader gave {sample['images'].shape}")
    np.savez(path, **{k: sample[k] for k in ("images", "K", "E", "depth_range", "view_ids")})


def measure(cmd: list[str], ns, env: dict) -> dict:
    """Run ``cmd`` (a child) until a run has at least ``--min-cpu-share`` of the machine's busy
    CPU time, ``--attempts`` times at most; its figures with ``cpu_share`` and ``discarded``."""
    ticks = os.sysconf("SC_CLK_TCK")
    for attempt in range(1, ns.attempts + 1):
        jiffies, usage = interleave.busy_jiffies(), os.times()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
        machine_s = (interleave.busy_jiffies() - jiffies) / ticks
        own_s = sum(getattr(os.times(), k) - getattr(usage, k) for k in ("children_user", "children_system"))
        if proc.returncode:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        result.update(cpu_share=own_s / max(machine_s, 1e-9), discarded=attempt - 1, noisy=False)
        if result["cpu_share"] >= ns.min_cpu_share:
            break
        print(f"  discarded: other processes used the CPU (this one had {result['cpu_share']:.0%} of the "
              f"machine's busy time; attempt {attempt} of {ns.attempts})", file=sys.stderr, flush=True)
        result["noisy"] = True  # kept, and marked, when every attempt was noisy
    return result


def child_command(model: str, inputs: pathlib.Path, ns) -> list[str]:
    """The command line of ``model``'s child process for the inputs file ``inputs``."""
    official = model.startswith("official")
    cmd = [ns.official_python if official else sys.executable, __file__, "--child", model, "--inputs", str(inputs),
           "--runs", str(ns.runs), "--threads", str(ns.threads)]
    return cmd + (["--official", ns.official, "--official-ckpt", ns.official_ckpt] if official else [])


def interleaved(models: list[str], size: str, inputs: pathlib.Path, rnd: int, ns, env: dict) -> list[dict]:
    """One round of ``--interleave`` (:func:`interleave.take_turns`): every model's child started
    in turn, then ``--runs`` single forwards of each, the models taking turns.

    Returns one result per model and forward, with ``round`` ``rnd * runs + i`` for the i-th
    forward: :func:`combine_rounds` then takes each ratio between forwards of the same turn. The
    first call and peak RSS are the process's (the same in each of its results)."""
    children = {LABELS[m]: {"cmd": child_command(m, inputs, ns) + ["--serve"],
                            "env": child_environment(m, env, ns.max_isa), "cwd": ROOT} for m in models}
    print(f"{size}, round {rnd + 1} of {ns.rounds}:", file=sys.stderr, flush=True)
    taken = interleave.take_turns(children, ns.runs, attempts=ns.attempts, min_cpu_share=ns.min_cpu_share)
    results = []
    for model in models:
        t = taken[LABELS[model]]
        info = {k: v for k, v in t["ready"].items() if k != "ready"}
        runs = [c["wall_s"] for c in t["calls"]]
        results += [{**info, **t["final"], "median_s": c["wall_s"], "runs_s": runs, "cpu_share": c["cpu_share"],
                     "discarded": c["discarded"], "noisy": c["noisy"], "model": model, "size": size,
                     "round": rnd * ns.runs + i} for i, c in enumerate(t["calls"])]
    return results


def child_environment(model: str, environ: dict, max_isa: str | None = None) -> dict:
    """A model's process environment: glibc's defaults, as ``evaluate.py`` and the official code
    run; the ``*_huge_pages`` rows with transparent huge pages, as ``train.py`` restarts itself
    (``ds_pmnet_jax.huge_pages``). ``max_isa`` (a key of :data:`ISA_CAPS`) caps the instruction
    set of torch's and oneDNN's kernels and of the code XLA generates."""
    from ds_pmnet_jax import huge_pages  # standard library only: no JAX in this parent

    env = huge_pages.setting(environ, model.endswith("_huge_pages"))
    if max_isa:
        libraries, xla_flag = ISA_CAPS[max_isa]
        env.update(libraries)
        if not model.startswith("official"):
            env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {xla_flag}".strip()
    return env


ROUND_KEYS = ("median_s", "first_call_s", "peak_rss_MiB")


def combine_rounds(results: list[dict]) -> list[dict]:
    """One row per size and model from the rounds of :func:`main` (``first_round`` holds the
    first round's figures): each of :data:`ROUND_KEYS` the median over the rounds, with
    ``<key>_range`` (the lowest and highest round), and
    ``<key>_ratio`` the median over the rounds of the ratio to the official model's figure in
    the same round (None for the official rows, or without an official row), with
    ``<key>_ratio_range``. Ratios within a round compare processes run minutes apart, so this
    VM's drift from one hour to the next cancels out of them; the discarded runs add up."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["size"], r["model"]), []).append(r)
    official = {(r["size"], r["round"]): r for r in results if r["model"] == "official"}
    rows = []
    for (size, model), runs in groups.items():
        row = dict(runs[0], discarded=sum(r["discarded"] for r in runs), noisy=any(r["noisy"] for r in runs),
                   rounds=len(runs), first_round=runs[0])
        for key in ROUND_KEYS:
            values = [r[key] for r in runs]
            row[key], row[f"{key}_range"] = statistics.median(values), (min(values), max(values))
            ratios = [r[key] / official[size, r["round"]][key] for r in runs
                      if model != "official" and (size, r["round"]) in official]
            row[f"{key}_ratio"] = statistics.median(ratios) if ratios else None
            row[f"{key}_ratio_range"] = (min(ratios), max(ratios)) if ratios else None
        row["cpu_share"] = min(r["cpu_share"] for r in runs)
        rows.append(row)
    return rows


def table(results: list[dict], ns, cpu: str) -> str:
    """The printed table of :func:`combine_rounds`' rows."""

    def cell(r, key, fmt):
        lo, hi = r[key + "_range"]
        spread = f" ({lo:{fmt}}-{hi:{fmt}})" if f"{lo:{fmt}}" != f"{hi:{fmt}}" else ""
        ratio = r[f"{key}_ratio"]  # ratios to the official as run
        text = f"{ratio:.2f}" if ratio is not None else ""
        if ratio is not None and f"{r[key + '_ratio_range'][0]:.2f}" != f"{r[key + '_ratio_range'][1]:.2f}":
            text += f" ({r[key + '_ratio_range'][0]:.2f}-{r[key + '_ratio_range'][1]:.2f})"
        return f"{r[key]:{fmt}}{spread} | {text}"

    def flops(r):  # the official's arithmetic is our port's: the same network
        gflop = ports.get(r["size"]) if r["model"].startswith("official") else r.get("gflop")
        return f"{gflop:.1f} | {gflop / r['median_s']:.1f}" if gflop else " | "

    ports = {r["size"]: r["gflop"] for r in results if r["model"].startswith("patchmatchnet") and r.get("gflop")}
    versions = {r["model"]: r["version"] for r in results}
    isas = {r["model"]: r.get("isa", "?") for r in results}
    lines = [f"DTU scan24, view 0 (sources 1, 10, 9, 12), batch 1; CPU: {cpu}",
             f"{ns.threads or 'default'} threads; {versions.get('official', '')} ({ns.official}, c6d2dce, "
             f"model_000007.ckpt, eval.sh DTU settings), ours {versions.get('ds_pmnet', versions.get('patchmatchnet'))}"
             + (f"; interleaved: {ns.runs} single forwards of each model after one warm-up, the models taking "
                f"turns, in {ns.rounds} round(s) of fresh processes: forward and ratio the medians over the "
                "forwards (lowest-highest), each ratio between the forwards of one turn" if ns.interleave else
                f"; forward: median of {ns.runs} after one warm-up"
                + (f"; {ns.rounds} rounds, the models alternating: medians over the rounds (lowest-highest), "
                   "ratios within each round" if ns.rounds > 1 else "")),
             "instruction sets" + (f" (--max-isa {ns.max_isa})" if ns.max_isa else "") + ": "
             + "; ".join(f"{LABELS[m]}: {isa}" for m, isa in isas.items()),
             "",
             "| input | model | forward median (s) | ours / official | first call (s) | ours / official "
             "| peak RSS (MiB) | ours / official | GFLOP | GFLOP/s | CPU share | discarded |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        noisy = " (noisy)" if r["noisy"] else ""
        lines.append(f"| {r['size']} | {LABELS[r['model']]} | {cell(r, 'median_s', '.3f')}{noisy} | "
                     f"{cell(r, 'first_call_s', '.2f')} | {cell(r, 'peak_rss_MiB', '.0f')} | "
                     f"{flops(r)} | {r['cpu_share']:.0%} | {r['discarded']} |")
    phased = [r for r in results if "trace_s" in r]
    if phased:
        lines += ["", "Our first calls by phase (s): weights loaded, Python tracing, lowering to StableHLO, the XLA "
                  "compile, and the first forward (after the release of the compiler's freed memory)"
                  + ("; the first round's, so the first call here may differ from the median above." if ns.rounds > 1
                     else "."), "",
                  "| input | model | weights | trace | lower | XLA compile | first forward | first call |",
                  "|---|---|---|---|---|---|---|---|"]
        firsts = [r.get("first_round", r) for r in phased]  # one round's phases, which add up to its first call
        lines += [f"| {r['size']} | {LABELS[r['model']]} | {r['init_s']:.2f} | {r['trace_s']:.2f} | "
                  f"{r['lower_s']:.2f} | {r['xla_compile_s']:.2f} | {r['first_forward_s']:.2f} | "
                  f"{r['first_call_s']:.2f} |" for r in firsts]
    discarded = sum(r["discarded"] for r in results)
    lines += ["", "first call: model construction and weight loading, compile (ours: trace + XLA compile, no "
              "persistent cache; torch has none) and the first forward. peak RSS: the process's ru_maxrss. "
              "GFLOP: XLA's count of the model's arithmetic (bench_vs_official.model_gflop; the official's is "
              "the port's, the same network). CPU share: the process's CPU time over the machine's busy time"
              + (" (the lowest of the forwards)." if ns.interleave else " (the lowest of the rounds)."
                 if ns.rounds > 1 else "."),
              f"{discarded} noisy {'forward' if ns.interleave else 'run'}(s) discarded (min CPU share "
              f"{ns.min_cpu_share:g}, {ns.attempts} attempts)."]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="800x600,1600x1200", help="WIDTHxHEIGHT list (multiples of 8)")
    p.add_argument("--runs", type=int, default=5, help="timed forwards after one warm-up (median)")
    p.add_argument("--official", default=str(DEFAULT_OFFICIAL) if DEFAULT_OFFICIAL.is_dir() else None,
                   help="a checkout of github.com/FangjinhuaWang/PatchmatchNet at c6d2dce "
                   "(default: the copy in ../shared/reference/patchmatchnet where there is one)")
    p.add_argument("--official-ckpt", default=None, help="the paper weights (default: checkpoints/model_000007.ckpt "
                   "of the checkout, else ../shared/reference/patchmatchnet/model_000007.ckpt)")
    p.add_argument("--official-python", default=sys.executable, help="the interpreter, with torch, for the "
                   "official model's process (default: this one)")
    p.add_argument("--models", default=",".join(MODELS[:3]), help="which of " + ", ".join(MODELS))
    p.add_argument("--threads", type=int, default=2, help="torch threads and CPUs per process (0: the defaults)")
    p.add_argument("--rounds", type=int, default=1, help="measure every model this many times, the models "
                   "alternating (the table gives the medians over the rounds with their ranges, and the ratios "
                   "within each round)")
    p.add_argument("--attempts", type=int, default=3, help="tries per measurement when runs are noisy")
    p.add_argument("--min-cpu-share", type=float, default=0.9, help="repeat a run whose process had less than "
                   "this share of the machine's busy CPU time (0 accepts every run)")
    p.add_argument("--interleave", action="store_true", help="keep every model's process waiting after its "
                   "first call and time single forwards of each in turn, so each ratio is between forwards run "
                   "seconds apart (--runs forwards per model and round)")
    p.add_argument("--max-isa", choices=sorted(ISA_CAPS), default=None, help="emulate a CPU with at most this "
                   "instruction set: torch's, oneDNN's and XLA's own caps (YNNPACK has none; see the docstring)")
    p.add_argument("--json", default=None, help="also write the figures here")
    p.add_argument("--child", choices=MODELS, help=argparse.SUPPRESS)
    p.add_argument("--inputs", help=argparse.SUPPRESS)
    p.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns.child:
        _pin(ns.threads)
        run_child(ns)
        return 0

    models = [m for m in MODELS if m in ns.models.split(",")]
    if any(m.startswith("official") for m in models):
        if not ns.official or not (pathlib.Path(ns.official) / "models" / "net.py").is_file():
            p.error(f"--official {ns.official}: not a PatchmatchNet checkout (git clone "
                    "https://github.com/FangjinhuaWang/PatchmatchNet; git checkout c6d2dce)")
        if ns.official_ckpt is None:
            own = pathlib.Path(ns.official) / "checkpoints" / "model_000007.ckpt"
            ns.official_ckpt = str(own if own.is_file() else REFERENCE / "model_000007.ckpt")
    sys.path.insert(0, str(ROOT))
    from ds_pmnet_jax import runtime  # here: a child for the official model may run without JAX

    cpu = runtime.cpu_description()
    env = dict(os.environ, JAX_PLATFORMS="cpu")  # a CPU comparison, also on a machine with a GPU
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_vs_official_") as tmp:
        for size in ns.sizes.split(","):
            width, height = (int(x) for x in size.split("x"))
            inputs = pathlib.Path(tmp) / f"inputs_{size}.npz"
            write_inputs(width, height, inputs)
            for rnd in range(ns.rounds):
                if ns.interleave:
                    results += interleaved(models, size, inputs, rnd, ns, env)
                    continue
                for model in models:
                    print(f"{size}: {LABELS[model]}, round {rnd + 1} of {ns.rounds}...", file=sys.stderr, flush=True)
                    r = measure(child_command(model, inputs, ns), ns, child_environment(model, env, ns.max_isa))
                    r.update(model=model, size=size, round=rnd)
                    results.append(r)
    rows = combine_rounds(results)
    text = table(rows, ns, cpu)
    print(text)
    if ns.json:
        pathlib.Path(ns.json).write_text(json.dumps({"cpu": cpu, "table": text, "results": results,
                                                      "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
