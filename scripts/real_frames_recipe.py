"""The real-frame recipe in one command: fine-tune DS-PMNet and our PatchmatchNet port on
``dvmvs_hololens`` frames 0-59 from the official feature trunk, then score both beside the
official weights and the two priors on frames 65-83, and print what each stage cost.

    python scripts/real_frames_recipe.py --workdir runs/recipe [--seeds 0,1,2] [--steps 240]

Stages, in order, each a subprocess of the repository's own commands:

1. ``train.py --config configs/hololens_finetune.py`` (DS-PMNet) and ``train.py --config
   configs/hololens_patchmatchnet.py`` (the port), each with ``train.init_from=pretrained:patchmatchnet
   train.num_steps=STEPS seed=S``, into ``WORKDIR/{ds_pmnet,pmnet}_seed{S}``;
2. ``scripts/real_frames_report.py`` on frames 65-83 (536x360, 5 views) with every run at step
   STEPS, the official weights and the priors, into ``WORKDIR/report.log`` (the table) and ``report.json``.

A stopped recipe resumes: run the same command again. A finished training run resumes at its
last step and trains nothing more; the report is always computed again, so it never shows
figures of an earlier run. ``WORKDIR/budget.md`` gets the budget table: per stage the steps it
trained in this invocation (from the step it resumed at), its wall time and the CPU.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ds_pmnet_jax import checkpoints, runtime  # noqa: E402

SCENE = "../shared/data/dvmvs_hololens"
MODELS = (("ds_pmnet", "configs/hololens_finetune.py"), ("pmnet", "configs/hololens_patchmatchnet.py"))


def _trained_step(workdir: pathlib.Path) -> int:
    """The step a training workdir's latest checkpoint holds (0 when it has none)."""
    step = checkpoints.latest_step(workdir / "checkpoints") if (workdir / "checkpoints").is_dir() else None
    return step or 0


def _run(cmd: list[str], log: pathlib.Path) -> float:
    """Run ``cmd`` from the repository root with its output teed to ``log``; the wall seconds.
    A failing stage stops the recipe with its exit status and the log's path."""
    print("$ " + " ".join(cmd), flush=True)
    t0 = time.time()
    with open(log, "a") as f, subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                               text=True, bufsize=1) as proc:
        for line in proc.stdout:
            sys.stdout.write(line)
            f.write(line)
    if proc.returncode:
        raise SystemExit(f"{cmd[1]} failed (exit {proc.returncode}); its output is in {log}")
    return time.time() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--scene", default=SCENE)
    parser.add_argument("--seeds", default="0", help="comma-separated training seeds")
    parser.add_argument("--steps", type=int, default=240, help="training steps of every run")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    work = pathlib.Path(args.workdir).absolute()
    work.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    rows, runs = [], []
    for seed in seeds:
        for name, config in MODELS:
            run = work / f"{name}_seed{seed}"
            start = _trained_step(run)
            wall = _run([py, "train.py", "--config", config, "--workdir", str(run),
                         "train.init_from=pretrained:patchmatchnet", f"train.num_steps={args.steps}", f"seed={seed}",
                         f"data.root={args.scene}"], work / "recipe.log")
            end = _trained_step(run)
            rows.append((f"train {name}, seed {seed}", f"{start} -> {end}", end - start, wall))
            runs.append(f"{name}_seed{seed}={run}@{args.steps}")
    report = [py, "scripts/real_frames_report.py", "--scene", args.scene, "--ids", "65-83", "--prior-ids", "0-59",
              "--num-views", "5", "--json", str(work / "report.json"), "official=pretrained:patchmatchnet", *runs]
    (work / "report.log").unlink(missing_ok=True)
    wall = _run(report, work / "report.log")
    rows.append(("report (frames 65-83, 536x360, 5 views)", "-", 0, wall))
    lines = [f"CPU: {runtime.cpu_description()}", "",
             "| stage | checkpoint steps | steps trained now | wall (min) | s per step |", "|---|---|---|---|---|"]
    for stage, span, steps, seconds in rows:
        per = f"{seconds / steps:.2f}" if steps else "-"
        lines.append(f"| {stage} | {span} | {steps} | {seconds / 60:.1f} | {per} |")
    lines.append(f"| total | | {sum(r[2] for r in rows)} | {sum(r[3] for r in rows) / 60:.1f} | |")
    (work / "budget.md").write_text("\n".join(lines) + "\n")
    print("\n" + "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
