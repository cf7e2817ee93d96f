"""Evaluation metrics: depth maps against GT depth, DTU point clouds, Tanks & Temples F-score,
and summary tables (numpy + scipy).

DTU protocol (DTUeval-python, github jzhangbs/DTUeval-python ``eval.py``, reimplemented):

1. Reduce the data cloud to ``downsample_density`` (0.2 mm): visit the points in a random order
   and keep a point unless an already kept point lies within that radius (inclusive). Our
   order is ``np.random.default_rng(seed).permutation`` (DTUeval-python's is unseeded); the
   greedy selection itself is computed exactly, in parallel rounds (:func:`downsample`).
2. Keep the points with ``BB[0] - patch <= p < BB[1] + 2 * patch`` per axis (the factor 2 on
   the upper side is DTUeval-python's, kept for parity): ``data_in``.
3. Of those, keep the ones whose grid cell ``round((p - BB[0]) / Res)`` (half to even) lies
   inside ``ObsMask`` and is set: ``data_in_obs``.
4. **Accuracy**: NN distance from ``data_in_obs`` to the STL points; the mean over distances
   ``< max_dist`` (20 mm).
5. **Completeness**: NN distance from the STL points above the ground plane
   (``[x, y, z, 1] . P > 0``) to ``data_in`` (not ``data_in_obs``, as in DTUeval-python); the
   mean over distances ``< max_dist``.
6. **Overall** = (accuracy + completeness) / 2.

Nearest neighbours come from ``scipy.spatial.cKDTree`` (exact, Euclidean).
"""

from __future__ import annotations

import csv
import io as _io
import math
import os
import pathlib

import numpy as np
from scipy.io import loadmat
from scipy.spatial import cKDTree

__all__ = [
    "depth_metrics",
    "downsample",
    "load_dtu_eval_data",
    "dtu_accuracy_completeness",
    "tanks_precision_recall",
    "summary_table",
    "write_summary",
]


# ---------------------------------------------------------------------------------------------
# Depth maps
# ---------------------------------------------------------------------------------------------


def depth_metrics(pred, gt, mask=None, *, abs_thresholds=(), rel_thresholds=(0.01, 0.02, 0.05),
                  delta_thresholds=()) -> dict:
    """Per-pixel depth errors over the valid pixels.

    Args:
      pred: ``[...]`` predicted depth (numpy or JAX). gt: same shape, 0 (or non-finite) = no GT.
      mask: optional bool of the same shape; only True pixels count.
      abs_thresholds: absolute error thresholds in depth units (DTU: ``(2, 4, 8)`` mm).
      rel_thresholds: relative error thresholds (``|pred - gt| / gt``).
      delta_thresholds: ratio thresholds (``max(pred / gt, gt / pred)``, e.g. 1.25).

    Returns:
      ``{"mae", "rmse", "absrel", "num_valid", "abs<T" for each T, "rel<R" for each R}``:
      valid = ``gt > 0 & finite(gt) & finite(pred) & mask``; MAE and RMSE in depth units;
      AbsRel the mean of ``|pred - gt| / gt``; ``abs<T`` / ``rel<R`` the percentage (0-100) of
      valid pixels with error strictly below the threshold; ``delta<D`` likewise for the ratio
      (a non-positive prediction counts as a miss). Everything but ``num_valid`` is
      NaN when no pixel is valid.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"depth_metrics: pred {pred.shape} and gt {gt.shape} differ in shape")
    valid = np.isfinite(gt) & (gt > 0) & np.isfinite(pred)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != gt.shape:
            raise ValueError(f"depth_metrics: mask {mask.shape} and gt {gt.shape} differ in shape")
        valid &= mask
    err = pred[valid] - gt[valid]
    abs_err = np.abs(err)
    rel_err = abs_err / gt[valid]
    n = int(valid.sum())
    nan = float("nan")
    out = {
        "mae": float(abs_err.mean()) if n else nan,
        "rmse": float(np.sqrt(np.mean(err**2))) if n else nan,
        "absrel": float(rel_err.mean()) if n else nan,
        "num_valid": n,
    }
    for t in abs_thresholds:
        out[f"abs<{t:g}"] = float(100.0 * np.mean(abs_err < t)) if n else nan
    for r in rel_thresholds:
        out[f"rel<{r:g}"] = float(100.0 * np.mean(rel_err < r)) if n else nan
    if delta_thresholds:
        p, g = pred[valid], gt[valid]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(p > 0, np.maximum(p / g, g / p), np.inf)
        for d in delta_thresholds:
            out[f"delta<{d:g}"] = float(100.0 * np.mean(ratio < d)) if n else nan
    return out


def reliability(prob, hit, num_bins: int = 10) -> dict:
    """Calibration of predicted probabilities against observed events (a reliability table).

    Args:
      prob: ``[N]`` predicted probabilities of an event, in [0, 1].
      hit: ``[N]`` bool, whether the event happened.
      num_bins: equal-width bins over [0, 1] (the last one closed).

    Returns:
      ``{"bins": [{"lo", "hi", "count", "mean_prob", "frequency"}, ...], "ece", "count"}``:
      per bin the mean predicted probability and the observed frequency (NaN for an empty
      bin), and the expected calibration error ``ECE = sum_b (n_b / N) |frequency_b -
      mean_prob_b|``.
    """
    prob = np.asarray(prob, np.float64).ravel()
    hit = np.asarray(hit, bool).ravel()
    if prob.shape != hit.shape:
        raise ValueError(f"reliability: prob {prob.shape} and hit {hit.shape} differ in shape")
    index = np.clip((prob * num_bins).astype(np.int64), 0, num_bins - 1)
    bins, ece = [], 0.0
    for b in range(num_bins):
        sel = index == b
        n = int(sel.sum())
        mean_prob = float(prob[sel].mean()) if n else float("nan")
        freq = float(hit[sel].mean()) if n else float("nan")
        if n:
            ece += n / len(prob) * abs(freq - mean_prob)
        bins.append({"lo": b / num_bins, "hi": (b + 1) / num_bins, "count": n, "mean_prob": mean_prob,
                     "frequency": freq})
    return {"bins": bins, "ece": float(ece), "count": int(len(prob))}


def fit_isotonic(prob, hit) -> tuple[np.ndarray, np.ndarray]:
    """The monotone map from predicted probability to observed frequency (isotonic regression,
    pool-adjacent-violators, the least-squares non-decreasing fit of ``hit`` on ``prob``).

    Args:
      prob: ``[N]`` predicted probabilities; hit: ``[N]`` bool outcomes.

    Returns:
      ``(knots, values)``, both ``[M]`` float64 and non-decreasing, for :func:`apply_isotonic`:
      every pooled block's lowest and highest prediction (one knot when they are equal), each
      with the block's frequency, so the map is the fit itself at the fitted predictions and
      linear between blocks.
    """
    prob = np.asarray(prob, np.float64).ravel()
    hit = np.asarray(hit, np.float64).ravel()
    if prob.shape != hit.shape or prob.size == 0:
        raise ValueError(f"fit_isotonic: prob {prob.shape} and hit {hit.shape} must be equal and non-empty")
    order = np.argsort(prob, kind="stable")
    # Ties share one block from the start, so equal predictions map to one value.
    keys, start = np.unique(prob[order], return_index=True)
    sums = np.add.reduceat(hit[order], start)
    counts = np.diff(np.append(start, prob.size)).astype(np.float64)
    lo, hi, total, n = [], [], [], []  # the blocks: lowest and highest key, sum of hits, count
    for key, y, c in zip(keys, sums, counts):
        lo.append(key)
        hi.append(key)
        total.append(y)
        n.append(c)
        while len(total) > 1 and total[-2] / n[-2] > total[-1] / n[-1]:  # a violator: pool with the block before
            hi[-2], total[-2], n[-2] = hi[-1], total[-2] + total[-1], n[-2] + n[-1]
            del lo[-1], hi[-1], total[-1], n[-1]
    knots, values = [], []
    for a, b, y, c in zip(lo, hi, total, n):
        knots += [a] if a == b else [a, b]
        values += [y / c] * (1 if a == b else 2)
    return np.asarray(knots), np.asarray(values)


def apply_isotonic(prob, knots: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Recalibrated probabilities: :func:`fit_isotonic`'s map, linear between its knots and
    constant beyond them."""
    return np.interp(np.asarray(prob, np.float64), knots, values)


# ---------------------------------------------------------------------------------------------
# DTU point clouds
# ---------------------------------------------------------------------------------------------


def _greedy_radius_keep(points: np.ndarray, radius: float) -> np.ndarray:
    """Keep-mask of the sequential greedy prune in array order, computed in parallel rounds.

    Point ``i`` is kept iff no kept ``j < i`` lies within ``radius``. Each round decides every
    point whose earlier neighbours are all decided: killed if one of them is kept, else kept.
    For a random order the dependency chains are short, so few rounds are needed.
    """
    n = len(points)
    state = np.zeros(n, np.int8)  # 0 undecided, 1 kept, 2 removed
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")  # i < j, distance <= radius
    earlier, later = pairs[:, 0], pairs[:, 1]
    while True:
        undecided = state == 0
        if not undecided.any():
            return state == 1
        waiting = np.zeros(n, bool)
        waiting[later[state[earlier] == 0]] = True
        killed = np.zeros(n, bool)
        killed[later[state[earlier] == 1]] = True
        state[undecided & killed] = 2
        state[undecided & ~killed & ~waiting] = 1
        # Only pairs that can still decide something matter: a removed earlier point blocks nothing.
        live = (state[later] == 0) & (state[earlier] != 2)
        earlier, later = earlier[live], later[live]


def downsample(points, density: float, *, seed: int = 0, chunk_size: int = 1_000_000) -> np.ndarray:
    """DTUeval-python's density reduction: random order, then greedy radius pruning.

    Visits the points in the order ``np.random.default_rng(seed).permutation(N)`` and keeps a
    point unless a kept point lies within ``density`` (distance ``<=``). The result equals the
    sequential loop exactly; it is computed chunk by chunk (``chunk_size`` points of the visit
    order at a time, so memory stays bounded): points near an earlier chunk's kept points are
    dropped first, then the chunk's own greedy selection is made.

    Args:
      points: ``[N, 3]``. density: the radius (DTU: 0.2 mm).

    Returns:
      ``[M, 3]`` float64 kept points, in visit order.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not density > 0:
        raise ValueError(f"downsample: density must be > 0, got {density}")
    order = np.random.default_rng(seed).permutation(len(points))
    shuffled = points[order]
    kept_chunks: list[np.ndarray] = []
    for start in range(0, len(shuffled), chunk_size):
        chunk = shuffled[start:start + chunk_size]
        if kept_chunks:
            # A hair above the radius, then the inclusive test: distance == density is pruned.
            dist, _ = cKDTree(np.concatenate(kept_chunks)).query(
                chunk, k=1, distance_upper_bound=density * (1 + 1e-9), workers=-1)
            chunk = chunk[~(dist <= density)]
        kept_chunks.append(chunk[_greedy_radius_keep(chunk, density)])
    return np.concatenate(kept_chunks) if kept_chunks else np.zeros((0, 3))


def load_dtu_eval_data(scan: int, root) -> dict:
    """Read the DTU evaluation files of one scan (the official SampleSet/MVS Data layout).

    Reads ``{root}/ObsMask/ObsMask{scan}_10.mat`` (``ObsMask``, ``BB``, ``Res``),
    ``{root}/ObsMask/Plane{scan}.mat`` (``P``) and ``{root}/Points/stl/stl{scan:03}_total.ply``.

    Returns:
      ``{"stl_points" [S, 3] float64, "obs_mask" [X, Y, Z] bool, "bb" [2, 3] float32,
      "res" float, "plane" [4] float64}`` -- the keyword arguments of
      :func:`dtu_accuracy_completeness` after the data points.

    Raises:
      FileNotFoundError: a file is missing. ValueError: a file lacks a variable or has the
        wrong shape (names the file).
    """
    from ds_pmnet_jax.fusion import read_ply  # the PLY reader lives with the fusion writer

    root = pathlib.Path(root)
    obs_path = root / "ObsMask" / f"ObsMask{scan}_10.mat"
    plane_path = root / "ObsMask" / f"Plane{scan}.mat"
    stl_path = root / "Points" / "stl" / f"stl{scan:03d}_total.ply"
    for path in (obs_path, plane_path, stl_path):
        if not path.exists():
            raise FileNotFoundError(path)
    obs = loadmat(obs_path)
    for key in ("ObsMask", "BB", "Res"):
        if key not in obs:
            present = sorted(k for k in obs if not k.startswith("__"))
            raise ValueError(f"{obs_path}: no variable {key!r} (has {present})")
    obs_mask = np.asarray(obs["ObsMask"]).astype(bool)
    bb = np.asarray(obs["BB"], np.float32)
    res = np.asarray(obs["Res"], np.float64)
    if obs_mask.ndim != 3 or bb.shape != (2, 3) or res.size != 1:
        raise ValueError(f"{obs_path}: expected ObsMask [X, Y, Z], BB [2, 3] and scalar Res, "
                         f"got {obs_mask.shape}, {bb.shape}, {res.shape}")
    plane_mat = loadmat(plane_path)
    if "P" not in plane_mat or np.asarray(plane_mat["P"]).size != 4:
        raise ValueError(f"{plane_path}: expected a 4-element variable 'P'")
    stl_points, _ = read_ply(stl_path)
    return {
        "stl_points": stl_points.astype(np.float64),
        "obs_mask": obs_mask,
        "bb": bb,
        "res": float(res.reshape(())),
        "plane": np.asarray(plane_mat["P"], np.float64).reshape(4),
    }


def _nn_distance(queries: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Euclidean distance from each query to its nearest target (inf when there is no target)."""
    if len(queries) == 0:
        return np.zeros(0)
    if len(targets) == 0:
        return np.full(len(queries), np.inf)
    dist, _ = cKDTree(targets).query(queries, k=1, workers=-1)
    return dist


def _thresholded_mean(dist: np.ndarray, max_dist: float) -> float:
    inliers = dist[dist < max_dist]
    return float(inliers.mean()) if len(inliers) else float("nan")


def dtu_accuracy_completeness(data_points, stl_points, obs_mask, bb, res, plane, *, downsample_density=0.2,
                              max_dist: float = 20.0, patch: float = 60.0, seed: int = 0) -> dict:
    """DTU accuracy, completeness and overall (DTUeval-python protocol; see the module docstring).

    Args:
      data_points: ``[N, 3]`` the reconstruction, world frame, mm.
      stl_points: ``[S, 3]`` the GT structured-light points.
      obs_mask: ``[X, Y, Z]`` bool observability grid; bb: ``[2, 3]`` (min corner, max corner;
        cast to float32 as DTUeval-python does); res: grid spacing (mm); plane: ``[4]`` ``P``
        with ``[x, y, z, 1] . P > 0`` above the ground plane.
      downsample_density: the radius of :func:`downsample` (mm); ``None`` or 0 disables it.
      max_dist: distances ``>=`` this are left out of both means (mm).
      patch: margin of the bounding-box test (mm).
      seed: the visit order of the downsampling.

    Returns:
      ``{"acc", "comp", "overall"}`` in mm (NaN when no distance is below ``max_dist``) and the
      counts ``num_data``, ``num_down``, ``num_in_bb``, ``num_in_obs``, ``num_stl``,
      ``num_stl_above``, ``acc_inlier_fraction``, ``comp_inlier_fraction``.
    """
    data = np.asarray(data_points, np.float64).reshape(-1, 3)
    stl = np.asarray(stl_points, np.float64).reshape(-1, 3)
    obs_mask = np.asarray(obs_mask).astype(bool)
    bb = np.asarray(bb, np.float32).reshape(2, 3)
    plane = np.asarray(plane, np.float64).reshape(1, 4)
    res = float(np.asarray(res).reshape(()))
    down = downsample(data, downsample_density, seed=seed) if downsample_density else data

    inbound = np.all((down >= bb[:1] - patch) & (down < bb[1:] + patch * 2), axis=-1)
    data_in = down[inbound]
    grid = np.around((data_in - bb[:1]) / res).astype(np.int32)
    grid_inbound = np.all((grid >= 0) & (grid < np.asarray(obs_mask.shape)[None]), axis=-1)
    grid_in = grid[grid_inbound]
    in_obs = obs_mask[grid_in[:, 0], grid_in[:, 1], grid_in[:, 2]]
    data_in_obs = data_in[grid_inbound][in_obs]

    stl_hom = np.concatenate([stl, np.ones_like(stl[:, :1])], axis=-1)
    above = (plane * stl_hom).sum(axis=-1) > 0
    stl_above = stl[above]

    dist_d2s = _nn_distance(data_in_obs, stl)
    dist_s2d = _nn_distance(stl_above, data_in)
    acc = _thresholded_mean(dist_d2s, max_dist)
    comp = _thresholded_mean(dist_s2d, max_dist)
    return {
        "acc": acc,
        "comp": comp,
        "overall": (acc + comp) / 2.0,
        "num_data": len(data),
        "num_down": len(down),
        "num_in_bb": len(data_in),
        "num_in_obs": len(data_in_obs),
        "num_stl": len(stl),
        "num_stl_above": len(stl_above),
        "acc_inlier_fraction": float(np.mean(dist_d2s < max_dist)) if len(dist_d2s) else float("nan"),
        "comp_inlier_fraction": float(np.mean(dist_s2d < max_dist)) if len(dist_s2d) else float("nan"),
    }


# ---------------------------------------------------------------------------------------------
# Tanks & Temples
# ---------------------------------------------------------------------------------------------


def tanks_precision_recall(pred_points, gt_points, tau: float) -> dict:
    """Precision, recall and F-score at distance ``tau`` (the Tanks & Temples definitions).

    precision = fraction of predicted points with a GT point closer than ``tau`` (strict);
    recall = fraction of GT points with a predicted point closer than ``tau``;
    fscore = 2PR / (P + R) (0 when P + R = 0). All three are fractions in [0, 1]. An empty
    prediction gives all zeros.

    Raises:
      ValueError: no GT points, or ``tau <= 0``.
    """
    pred = np.asarray(pred_points, np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, np.float64).reshape(-1, 3)
    if len(gt) == 0:
        raise ValueError("tanks_precision_recall: no GT points")
    if not tau > 0:
        raise ValueError(f"tanks_precision_recall: tau must be > 0, got {tau}")
    if len(pred) == 0:
        return {"precision": 0.0, "recall": 0.0, "fscore": 0.0}
    precision = float(np.mean(_nn_distance(pred, gt) < tau))
    recall = float(np.mean(_nn_distance(gt, pred) < tau))
    total = precision + recall
    fscore = 2.0 * precision * recall / total if total > 0 else 0.0
    return {"precision": precision, "recall": recall, "fscore": fscore}


# ---------------------------------------------------------------------------------------------
# Summary tables
# ---------------------------------------------------------------------------------------------


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _mean_row(rows, keys) -> dict:
    """``keys[0]`` = "mean"; every other column the mean of its finite numeric cells."""
    out = {keys[0]: "mean"}
    for key in keys[1:]:
        values = [float(r[key]) for r in rows if _is_number(r.get(key)) and math.isfinite(float(r[key]))]
        out[key] = float(np.mean(values)) if values else None
    return out


def _cell(value, fmt: str | None) -> str:
    """Text of one cell: blank for None, ints as ints, floats with ``fmt`` (None: ``repr``)."""
    if value is None:
        return ""
    if _is_number(value):
        if isinstance(value, (int, np.integer)):
            return str(int(value))
        return repr(float(value)) if fmt is None else format(float(value), fmt)
    return str(value)


def summary_table(rows: list[dict], keys) -> tuple[str, str]:
    """CSV and Markdown tables of ``rows`` with a final mean row.

    Args:
      rows: one dict per scene (e.g. ``{"scan": "scan24", "acc": 0.4, "comp": 0.3}``).
      keys: the columns in order; ``keys[0]`` labels the rows (the mean row says ``mean``).
        Missing cells are blank. The mean of a column is over its finite numeric cells.

    Returns:
      ``(csv_text, markdown_text)``; CSV numbers are written with full precision (``repr``),
      Markdown ones with 4 decimals.
    """
    keys = list(keys)
    if not keys:
        raise ValueError("summary_table: no columns")
    table = list(rows) + [_mean_row(rows, keys)]
    buf = _io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(keys)
    for row in table:
        writer.writerow([_cell(row.get(k), None) for k in keys])
    md = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in table:
        md.append("| " + " | ".join(_cell(row.get(k), ".4f") for k in keys) + " |")
    return buf.getvalue(), "\n".join(md) + "\n"


def write_summary(rows: list[dict], out_dir, keys=None) -> tuple[pathlib.Path, pathlib.Path]:
    """Write ``summary.csv`` and ``summary.md`` (:func:`summary_table`) into ``out_dir``.

    ``keys`` defaults to every key of the rows in order of first appearance.

    Returns:
      ``(csv_path, md_path)``.
    """
    if keys is None:
        keys = list(dict.fromkeys(k for row in rows for k in row))
    csv_text, md_text = summary_table(rows, keys)
    out = pathlib.Path(out_dir)
    os.makedirs(out, exist_ok=True)
    csv_path, md_path = out / "summary.csv", out / "summary.md"
    csv_path.write_text(csv_text)
    md_path.write_text(md_text)
    return csv_path, md_path
