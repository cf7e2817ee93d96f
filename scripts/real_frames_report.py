"""Depth accuracy on held-out real frames, beside a constant prior and a per-pixel-mean prior.

    python scripts/real_frames_report.py --scene ../shared/data/dvmvs_hololens --ids 65-83 \\
        --prior-ids 0-59 --num-views 5 official=ckpt/pmnet_paper ds_pmnet=runs/hololens_full

Each ``NAME=CHECKPOINT`` is an export (``python -m ds_pmnet_jax.convert``) or a training workdir
(its latest checkpoint; ``NAME=WORKDIR@STEP`` for another step), of either model. Every model
sees the same references (``--ids``), with sources from the same ids only (a training run on
other frames never saw them), at the native size unless ``--height/--width`` are given, and the
same PRNG key. The priors use only the GT of the ``--prior-ids`` frames (the training frames):
the constant is their median valid depth, the per-pixel mean their mean valid depth per pixel.

Printed: one Markdown row per model and prior, the means over the reference views of AbsRel,
delta < 1.25 and the % of pixels within 5 % (and 1 %) of the GT, with the CPU in the header.
``--json FILE`` also writes the per-view figures.

Calibration: for each DS-PMNet model, the reliability table of the mixture's predicted
``P(|z - mu| < R2)`` at the finest level against how often the GT fell there (10 bins, ECE).
``--calibrate-on 0-59`` also fits a monotone map from predicted to observed
(``metrics.fit_isotonic``) on those frames' pixels and scores the mapped probabilities on
``--ids``: held-out frames, so the second table says what a recalibration fitted on training
frames is worth.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ds_pmnet_jax import checkpoints, inference, metrics, quiet, runtime  # noqa: E402
from ds_pmnet_jax.data import layouts  # noqa: E402

METRIC_ARGS = dict(rel_thresholds=(0.01, 0.05), delta_thresholds=(1.25,))
COLUMNS = (("absrel", "AbsRel", ".4f"), ("delta<1.25", "δ<1.25 %", ".1f"), ("rel<0.05", "% within 5 %", ".1f"),
           ("rel<0.01", "% within 1 %", ".1f"))


def _dataset(scene, ids, num_views, height, width):
    return layouts.TestFolderDataset(scene, num_views=num_views, height=height, width=width, view_ids=ids,
                                     require_gt=True)


def prior_maps(scene, prior_ids, height=None, width=None):
    """``(constant, per_pixel)``: the median valid GT depth of the prior frames, and their mean
    valid GT depth per pixel (the constant where no prior frame has GT)."""
    ds = _dataset(scene, prior_ids, 1, height, width)
    depths = np.stack([ds[i]["depth_gt"] for i in range(len(ds))]).astype(np.float64)
    valid = depths > 0
    constant = float(np.median(depths[valid]))
    count = valid.sum(0)
    per_pixel = np.where(count > 0, np.where(valid, depths, 0).sum(0) / np.maximum(count, 1), constant)
    return constant, per_pixel


def evaluate_model(checkpoint: str, scene, ids, num_views, height=None, width=None, seed=0, refs=None):
    """``(rows, calibration)``: per-view metrics, and for DS-PMNet the pixels' predicted
    ``P(|z - mu| < R2)`` with whether the GT fell there (``(prob, hit)``; None otherwise).
    ``refs``: only these reference ids (their sources still come from ``ids``)."""
    path, _, step = checkpoint.partition("@")
    variables, model_config = checkpoints.load_variables(path, step=int(step) if step else None)
    # Traced and compiled once per shape: kept beside the persistent compilation cache when it is on.
    predict = inference.make_predict_fn(model_config, program_dir=runtime.program_cache_dir())
    ds = _dataset(scene, ids, num_views, height, width)
    rows, probs, hits = [], [], []
    for i, (_, ref) in enumerate(ds.items()):
        if refs is not None and ref not in refs:
            continue
        s = ds[i]
        batch = [np.asarray(s[k])[None] for k in ("images", "K", "E", "depth_range")]
        out = predict(variables, *batch, jax.random.key(seed))
        depth = np.asarray(out["depth"][0], np.float64)
        rows.append({"ref_id": int(s["ref_id"]), **metrics.depth_metrics(depth, s["depth_gt"], **METRIC_ARGS)})
        if "mixture_confidence" in out:
            p, h = calibration_samples(model_config, depth, np.asarray(out["mixture_confidence"][0]), s)
            probs.append(p)
            hits.append(h)
    calibration = (np.concatenate(probs), np.concatenate(hits)) if probs else None
    return rows, calibration


def calibration_samples(model_config, depth, prob, sample):
    """Valid GT pixels of one view: the predicted ``P(|z - mu| < R2)`` and whether
    ``|z_gt| < R2``, with ``z_gt = (t(gt) - t(depth)) / delta_4`` in the finest level's z units."""
    from ds_pmnet_jax import geometry

    dmin, dmax = (float(x) for x in sample["depth_range"])
    gt = np.asarray(sample["depth_gt"], np.float64)
    valid = (gt >= dmin) & (gt <= dmax)
    z = (geometry.depth_to_t(gt[valid], dmin, dmax) - geometry.depth_to_t(depth[valid], dmin, dmax))
    z /= model_config.unit(4)
    return prob[valid].astype(np.float64), np.abs(z) < model_config.visibility_radius


def calibration_table(table: dict) -> str:
    lines = ["| predicted P | pixels | mean predicted | observed |", "|---|---|---|---|"]
    for b in table["bins"]:
        mp = "–" if not b["count"] else f"{b['mean_prob']:.3f}"
        fr = "–" if not b["count"] else f"{b['frequency']:.3f}"
        lines.append(f"| {b['lo']:.1f}–{b['hi']:.1f} | {b['count']} | {mp} | {fr} |")
    lines.append(f"\nexpected calibration error (ECE): {table['ece']:.4f} over {table['count']} pixels")
    return "\n".join(lines)


def evaluate_prior(prediction, scene, ids, height=None, width=None) -> list[dict]:
    ds = _dataset(scene, ids, 1, height, width)
    rows = []
    for i in range(len(ds)):
        s = ds[i]
        pred = np.broadcast_to(np.asarray(prediction, np.float64), s["depth_gt"].shape)
        rows.append({"ref_id": int(s["ref_id"]), **metrics.depth_metrics(pred, s["depth_gt"], **METRIC_ARGS)})
    return rows


def mean_row(rows: list[dict]) -> dict:
    return {key: float(np.mean([r[key] for r in rows])) for key, _, _ in COLUMNS}


def table(results: dict[str, list[dict]]) -> str:
    lines = ["| model | " + " | ".join(title for _, title, _ in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for name, rows in results.items():
        m = mean_row(rows)
        lines.append(f"| {name} | " + " | ".join(format(m[k], spec) for k, _, spec in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="*", help="NAME=CHECKPOINT[@STEP]")
    parser.add_argument("--scene", required=True)
    parser.add_argument("--ids", required=True, help="reference (and source) ids, e.g. 65-83")
    parser.add_argument("--prior-ids", default="", help="the frames the priors are fitted on, e.g. 0-59")
    parser.add_argument("--num-views", type=int, default=5)
    parser.add_argument("--height", type=int, default=None)
    parser.add_argument("--width", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default="")
    runtime.add_compilation_cache_argument(parser)
    parser.add_argument("--calibration-png", default="",
                        help="reliability diagram of the first DS-PMNet model's P(|z - mu| < R2) (PNG)")
    parser.add_argument("--calibrate-on", default="",
                        help="frames (e.g. 0-59, sources from the same ids) to fit a monotone recalibration of "
                             "each DS-PMNet model's P(|z - mu| < R2) on; it is then scored on --ids")
    args = parser.parse_args(argv)
    quiet.silence_unactionable_warnings()
    runtime.enable_compilation_cache(args.compilation_cache)
    results: dict[str, list[dict]] = {}
    calibration: dict[str, dict] = {}
    if args.prior_ids:
        constant, per_pixel = prior_maps(args.scene, args.prior_ids, args.height, args.width)
        results[f"constant prior ({constant:.0f})"] = evaluate_prior(constant, args.scene, args.ids, args.height,
                                                                     args.width)
        results["per-pixel-mean prior"] = evaluate_prior(per_pixel, args.scene, args.ids, args.height, args.width)
    for spec in args.models:
        name, sep, checkpoint = spec.partition("=")
        if not sep:
            parser.error(f"{spec!r}: give NAME=CHECKPOINT")
        t0 = time.time()
        print(f"{name}: compiling and running {checkpoint} ...", file=sys.stderr, flush=True)
        results[name], cal = evaluate_model(checkpoint, args.scene, args.ids, args.num_views, args.height,
                                            args.width, args.seed)
        if cal is not None and name not in calibration:
            calibration[name] = metrics.reliability(*cal)
            if args.calibrate_on:
                _, fit = evaluate_model(checkpoint, args.scene, args.calibrate_on, args.num_views, args.height,
                                        args.width, args.seed)
                knots, values = metrics.fit_isotonic(*fit)
                calibration[f"{name}, recalibrated on {args.calibrate_on}"] = metrics.reliability(
                    metrics.apply_isotonic(cal[0], knots, values), cal[1])
        print(f"{name}: {len(results[name])} views in {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    size = f"{args.height}x{args.width}" if args.height else "native size"
    print(f"{pathlib.Path(args.scene).name}, references {args.ids} (sources from the same ids), {args.num_views} "
          f"views, {size}, seed {args.seed}; CPU: {runtime.cpu_description()}\n")
    print(table(results))
    for name, rel in calibration.items():
        print(f"\n{name}: calibration of the predicted P(|z - mu| < R2) (finest level, z units)\n")
        print(calibration_table(rel))
    if args.calibration_png and calibration:
        from ds_pmnet_jax import viz

        viz.save_png(args.calibration_png, viz.reliability_diagram(next(iter(calibration.values()))))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps({"views": results, "calibration": calibration}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
