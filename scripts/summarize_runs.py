"""Before-and-after table of training workdirs, from their metrics.jsonl (Markdown on stdout).

    python scripts/summarize_runs.py runs/ablation_baseline runs/ablation_plane_indicator \\
        runs/ablation_matcher runs/ablation_full

For each workdir: the model's two sampler switches (config.json), the validation of the initial
parameters (step 0, ``val.at_start``) and of the last validated step: depth MAE and the % of
pixels within 1 % of depth; the lowest validated MAE and its step (the checkpoint kept as best);
the steps done and the wall time between the first and the last record. A workdir without both
validations is reported as such.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys


def summarize(workdir) -> dict:
    """``{"run", "propagation", "perturbation", "steps", "minutes", "before", "after"}`` of one
    workdir; ``before`` / ``after`` are validation records (or None)."""
    workdir = pathlib.Path(workdir)
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    model = json.loads((workdir / "config.json").read_text()).get("model", {})
    vals = [r for r in records if "val/mae" in r]
    times = [r["time"] for r in records if "time" in r]
    steps = max((r["step"] for r in records if "train/loss" in r), default=0)
    return {
        "run": workdir.name,
        "propagation": model.get("propagation"),
        "perturbation": model.get("perturbation"),
        "steps": steps,
        "minutes": (max(times) - min(times)) / 60 if len(times) > 1 else None,
        "before": next((r for r in vals if r["step"] == 0), None),
        "after": vals[-1] if vals and vals[-1]["step"] > 0 else None,
        "best": min((r for r in vals if r["step"] > 0), key=lambda r: r["val/mae"], default=None),
    }


def table(rows: list[dict], rel_key: str = "val/rel<0.01") -> str:
    head = ("| run | propagation | perturbation | steps | minutes | MAE before | MAE after | "
            "% within 1 % before | % within 1 % after | best MAE (step) |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        b, a = r["before"], r["after"]
        fmt = lambda rec, key, spec: "n/a" if rec is None else format(rec[key], spec)  # noqa: E731
        minutes = "n/a" if r["minutes"] is None else f"{r['minutes']:.1f}"
        best = "n/a" if r["best"] is None else f"{r['best']['val/mae']:.4f} ({r['best']['step']})"
        lines.append(f"| {r['run']} | {r['propagation']} | {r['perturbation']} | {r['steps']} | {minutes} | "
                     f"{fmt(b, 'val/mae', '.4f')} | {fmt(a, 'val/mae', '.4f')} | "
                     f"{fmt(b, rel_key, '.2f')} | {fmt(a, rel_key, '.2f')} | {best} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdirs", nargs="+")
    args = parser.parse_args(argv)
    try:
        rows = [summarize(w) for w in args.workdirs]
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
