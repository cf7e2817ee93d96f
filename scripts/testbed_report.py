"""The synthetic testbed's table: training runs beside a constant-t prior and a per-pixel-mean prior.

    python scripts/testbed_report.py runs/testbed_full runs/testbed_baseline ...

Every workdir must have been trained on the same generated data (``data.root`` of its
``config.json``, or ``WORKDIR/data``; from ``configs/synthetic_testbed.py``): a run on other
data is an error. The priors are fitted on the training scenes and scored on the validation
scenes, the samples the runs validate on:

* constant t: the median over the training references' valid pixels of the normalised inverse
  depth ``t = (1/d - 1/d_max) / (1/d_min - 1/d_max)`` (each sample's own range), turned back
  into depth with each validation sample's range;
* per-pixel mean: the mean t of each pixel over the training references, likewise.

Runs: the validation of the initial parameters (step 0), the last validation, and the best
(lowest MAE) one, from ``metrics.jsonl``; with ``--at-step N``, the validation at step N
stands for the last (and the best is the best up to N), so runs of several lengths are scored
at one budget. ``--seeds`` groups runs whose names differ only in a
``_seed<N>`` suffix into mean +- sd rows (sample sd, ``ddof=1``), with each row's share of
pixels within 1 % as a multiple of the per-pixel prior's, and the difference of every row from
the first group against the larger of the two rows' seed sd.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ds_pmnet_jax import geometry, metrics  # noqa: E402
from ds_pmnet_jax.data import layouts  # noqa: E402

REL = (0.01, 0.05)


def _samples(folder):
    ds = layouts.TestFolderDataset(folder, num_views=1, require_gt=True)
    return [ds[i] for i in range(len(ds))]


def prior_metrics(data_root) -> dict[str, dict]:
    """``{"constant t prior": metrics, "per-pixel-mean prior": metrics}`` pooled over the
    validation samples' valid pixels (``metrics.depth_metrics`` keys)."""
    data_root = pathlib.Path(data_root)
    train, val = _samples(data_root / "train"), _samples(data_root / "val")
    ts, valids = [], []
    for s in train:
        dmin, dmax = (float(x) for x in s["depth_range"])
        gt = s["depth_gt"].astype(np.float64)
        valid = (gt >= dmin) & (gt <= dmax)
        ts.append(np.where(valid, geometry.depth_to_t(np.where(valid, gt, dmax), dmin, dmax), 0.0))
        valids.append(valid)
    ts, valids = np.stack(ts), np.stack(valids)
    t_const = float(np.median(ts[valids]))
    count = valids.sum(0)
    t_pixel = np.where(count > 0, ts.sum(0) / np.maximum(count, 1), t_const)
    out = {}
    for name, t in ((f"constant t prior (t = {t_const:.3f})", t_const), ("per-pixel-mean prior", t_pixel)):
        preds, gts = [], []
        for s in val:
            dmin, dmax = (float(x) for x in s["depth_range"])
            gt = s["depth_gt"].astype(np.float64)
            preds.append(np.broadcast_to(geometry.t_to_depth(np.asarray(t, np.float64), dmin, dmax), gt.shape))
            gts.append(np.where((gt >= dmin) & (gt <= dmax), gt, 0.0))  # the runs' validation mask
        out[name] = metrics.depth_metrics(np.stack(preds), np.stack(gts), rel_thresholds=REL)
    return out


def read_config(workdir) -> dict:
    """A workdir's resolved config (``config.json``, as train.py writes it)."""
    return json.loads((pathlib.Path(workdir) / "config.json").read_text())


def data_root(workdir, config: dict) -> pathlib.Path:
    """The generated data a workdir trained on: its config's ``data.root``, else ``WORKDIR/data``."""
    root = config.get("data", {}).get("root") or ""
    return pathlib.Path(root) if root else pathlib.Path(workdir) / "data"


def common_data_root(configs: dict) -> pathlib.Path:
    """The one data root of the runs (``{workdir: config}``); ``ValueError`` naming the runs when
    they differ, or when one run's data was generated with other settings (its ``data.synthetic``)."""
    roots, settings = {}, {}
    for w, cfg in configs.items():
        name = pathlib.Path(w).name
        roots.setdefault(str(data_root(w, cfg).resolve()), []).append(name)
        settings.setdefault(json.dumps(cfg.get("data", {}).get("synthetic"), sort_keys=True), []).append(name)
    if len(roots) > 1 or len(settings) > 1:
        groups = roots if len(roots) > 1 else settings
        raise ValueError("the runs did not train on the same data: " + "; ".join(
            f"{', '.join(names)} on {key if groups is roots else 'data.synthetic ' + key}"
            for key, names in groups.items()))
    return pathlib.Path(next(iter(roots)))


def run_records(workdir, at_step: int | None = None, config: dict | None = None) -> dict:
    """A run's table row: its settings, steps, minutes, and the validations at step 0, last (the
    one at ``at_step`` when given: a budget shared by runs that trained for longer) and best
    (lowest MAE up to that step). ``config``: its ``config.json`` when already read.
    ``ValueError`` when the run has no validation at ``at_step``."""
    workdir = pathlib.Path(workdir)
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    vals = [r for r in records if "val/mae" in r]
    steps = max((r["step"] for r in records if "train/loss" in r), default=0)
    times = [r["time"] for r in records if "time" in r]
    if at_step is not None:
        if not any(r["step"] == at_step for r in vals):
            raise ValueError(f"{workdir}: no validation at step {at_step} (validated at "
                             f"{sorted({r['step'] for r in vals})})")
        vals = [r for r in vals if r["step"] <= at_step]
        steps = at_step
        times = [r["time"] for r in records if "time" in r and r["step"] <= at_step]
    model = (read_config(workdir) if config is None else config).get("model", {})
    return {"run": workdir.name, "propagation": model.get("propagation"), "perturbation": model.get("perturbation"),
            "steps": steps, "minutes": (max(times) - min(times)) / 60 if len(times) > 1 else float("nan"),
            "start": next((r for r in vals if r["step"] == 0), None),
            "last": vals[-1] if vals and vals[-1]["step"] > 0 else None,
            "best": min((r for r in vals if r["step"] > 0), key=lambda r: r["val/mae"], default=None)}


def _fmt(rec, key, spec):
    return "n/a" if rec is None else format(rec[key], spec)


def table(priors: dict, runs: list[dict]) -> str:
    lines = ["| row | steps | minutes | MAE | AbsRel | % within 1 % | % within 5 % | best MAE (step) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, m in priors.items():
        lines.append(f"| {name} | – | – | {m['mae']:.4f} | {m['absrel']:.4f} | {m['rel<0.01']:.2f} | "
                     f"{m['rel<0.05']:.2f} | – |")
    for r in runs:
        last = r["last"]
        best = "n/a" if r["best"] is None else f"{r['best']['val/mae']:.4f} ({r['best']['step']})"
        lines.append(f"| {r['run']} ({r['propagation']} + {r['perturbation']}) | {r['steps']} | {r['minutes']:.1f} | "
                     f"{_fmt(last, 'val/mae', '.4f')} | {_fmt(last, 'val/absrel', '.4f')} | "
                     f"{_fmt(last, 'val/rel<0.01', '.2f')} | {_fmt(last, 'val/rel<0.05', '.2f')} | {best} |")
    if runs and runs[0]["start"] is not None:
        s = runs[0]["start"]
        lines.append(f"| initial parameters (step 0) | 0 | – | {s['val/mae']:.4f} | {s['val/absrel']:.4f} | "
                     f"{s['val/rel<0.01']:.2f} | {s['val/rel<0.05']:.2f} | – |")
    return "\n".join(lines)


SEED_KEYS = (("val/mae", "MAE", ".4f"), ("val/absrel", "AbsRel", ".4f"), ("val/rel<0.01", "% within 1 %", ".2f"),
             ("val/rel<0.05", "% within 5 %", ".2f"))


def seed_groups(runs: list[dict]) -> dict[str, dict]:
    """``{row: {"seeds": n, key: (mean, sd)}}`` of the last validations, runs grouped by name
    without their ``_seed<N>`` suffix (sd with ``ddof=1``; 0 for one seed)."""
    groups: dict[str, list[dict]] = {}
    for r in runs:
        if r["last"] is not None:
            groups.setdefault(re.sub(r"_seed\d+$", "", r["run"]), []).append(r["last"])
    out = {}
    for name, recs in groups.items():
        out[name] = {"seeds": len(recs)}
        for key, _, _ in SEED_KEYS:
            v = np.array([x[key] for x in recs], np.float64)
            out[name][key] = (float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0)
    return out


def seed_table(runs: list[dict], prior_within: float) -> str:
    """Mean +- sd per row, the within-1 % share over the per-pixel prior's (``prior_within``),
    and each row's MAE and within-1 % differences from the first row, beside the larger sd."""
    groups = seed_groups(runs)
    head = "| row | seeds | " + " | ".join(label for _, label, _ in SEED_KEYS) + " | within 1 % / prior |"
    lines = [head, "|" + "---|" * (len(SEED_KEYS) + 3)]
    for name, g in groups.items():
        cells = [f"{g[k][0]:{spec}} ± {g[k][1]:{spec}}" for k, _, spec in SEED_KEYS]
        ratio = g["val/rel<0.01"][0] / prior_within
        lines.append(f"| {name} | {g['seeds']} | " + " | ".join(cells) + f" | {ratio:.1f}x |")
    if len(groups) > 1:
        (first, ref), *others = groups.items()
        lines += ["", f"| row minus {first} | MAE (larger sd) | % within 1 % (larger sd) |", "|---|---|---|"]
        for name, g in others:
            cells = [f"{g[k][0] - ref[k][0]:+{spec}} ({max(g[k][1], ref[k][1]):{spec}})"
                     for k, spec in (("val/mae", ".4f"), ("val/rel<0.01", ".2f"))]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdirs", nargs="+")
    parser.add_argument("--seeds", action="store_true", help="also a mean +- sd table over _seed<N> runs")
    parser.add_argument("--at-step", type=int, default=None,
                        help="score every run at its validation of this step (one budget for runs of several lengths)")
    args = parser.parse_args(argv)
    try:
        configs = {w: read_config(w) for w in args.workdirs}
        root = common_data_root(configs)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    priors = prior_metrics(root)
    try:
        runs = [run_records(w, args.at_step, configs[w]) for w in args.workdirs]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(priors, runs))
    if args.seeds:
        print()
        print(seed_table(runs, priors["per-pixel-mean prior"]["rel<0.01"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
