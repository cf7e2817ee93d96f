"""The synthetic testbed's table: training runs beside a constant-t prior and a per-pixel-mean prior.

    python scripts/testbed_report.py runs/testbed_full runs/testbed_baseline ...

Every workdir must have been trained on the same generated data (``WORKDIR/data``, from
``configs/synthetic_testbed.py``); the priors are fitted on the first workdir's training scenes
and scored on its validation scenes, the samples the runs validate on:

* constant t: the median over the training references' valid pixels of the normalised inverse
  depth ``t = (1/d - 1/d_max) / (1/d_min - 1/d_max)`` (each sample's own range), turned back
  into depth with each validation sample's range;
* per-pixel mean: the mean t of each pixel over the training references, likewise.

Runs: the validation of the initial parameters (step 0), the last validation, and the best
(lowest MAE) one, from ``metrics.jsonl``. ``--seeds`` groups runs whose names differ only in a
``_seed<N>`` suffix into mean +- std rows.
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


def run_records(workdir) -> dict:
    workdir = pathlib.Path(workdir)
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    vals = [r for r in records if "val/mae" in r]
    steps = max((r["step"] for r in records if "train/loss" in r), default=0)
    times = [r["time"] for r in records if "time" in r]
    cfg = json.loads((workdir / "config.json").read_text())
    model = cfg.get("model", {})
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


def seed_table(runs: list[dict]) -> str:
    groups: dict[str, list[dict]] = {}
    for r in runs:
        if r["last"] is not None:
            groups.setdefault(re.sub(r"_seed\d+$", "", r["run"]), []).append(r["last"])
    lines = ["| row | seeds | MAE | % within 1 % |", "|---|---|---|---|"]
    for name, recs in groups.items():
        mae = np.array([x["val/mae"] for x in recs])
        within = np.array([x["val/rel<0.01"] for x in recs])
        lines.append(f"| {name} | {len(recs)} | {mae.mean():.4f} ± {mae.std():.4f} | "
                     f"{within.mean():.2f} ± {within.std():.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workdirs", nargs="+")
    parser.add_argument("--seeds", action="store_true", help="also a mean +- std table over _seed<N> runs")
    args = parser.parse_args(argv)
    priors = prior_metrics(pathlib.Path(args.workdirs[0]) / "data")
    runs = [run_records(w) for w in args.workdirs]
    print(table(priors, runs))
    if args.seeds:
        print()
        print(seed_table(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
