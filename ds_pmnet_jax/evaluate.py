"""Evaluate a model on scenes in the MVSNet test layout: depth maps, fused clouds, metrics.

Usage (the top-level ``evaluate.py`` calls :func:`main`)::

    python evaluate.py --config configs/patchmatchnet_dtu_eval.py --checkpoint ckpt/pmnet_paper \\
        --scene ../shared/data/dtu_scan24 --out outputs/eval [--num-views 5 --height 600 --width 800] \\
        [fusion.photo_threshold=0.6 ...]
    python evaluate.py --config ... --init random --root DATA --scenes scan1,scan4 --out OUT
    python evaluate.py --config ... --checkpoint WORKDIR --root DATA --scenes scans.txt --out OUT

Per scene, into ``OUT/<scene>/``: :func:`ds_pmnet_jax.inference.infer_scene` for every view
(resumable: a view already done with the same settings, weights and input files, as its
``made_by/`` record says, is not run again; one made otherwise stops the run before anything is
computed, naming the differences, and ``--overwrite`` computes such views again), then fusion with the config's preset
(``fused.ply``), then depth metrics where ``depth_gt/`` exists (``metrics.json``, per view and
pooled over the scene's valid pixels), and ``report.json`` (failures, notes, timings, the
scene's summary row and the fingerprint of the config and weights that made it). Then
``OUT/summary.csv`` and ``OUT/summary.md``, one row per scene and a mean row, and
``OUT/eval_config.json`` (the resolved config). The summary covers this run's scenes and every
scene evaluated into ``OUT`` before with the same fingerprint (a rerun replaces a scene's row;
scenes made with another config or other weights are left out and named). Scene folders must
have distinct names (their outputs go to ``OUT/<name>``): a clash stops the run before anything
is computed (exit status 2), as do arguments or scenes that cannot be used at all (checked before
random weights are compiled). Failures are listed at the end; the exit status is 1 when no scene
produced any depth map, 3 with ``--strict`` when any view or scene failed, else 0.

The model config comes from the checkpoint's ``model_config.json`` with ``--checkpoint`` (the
config file's ``model`` section is replaced by it), from the config file with ``--init random``;
``model.*`` overrides apply to whichever is used. A shipped checkpoint (``--checkpoint
pretrained:ds_pmnet``) carries its evaluation defaults, so ``--config`` may be left out::

    python evaluate.py --checkpoint pretrained:ds_pmnet --scene SCENE --out OUT
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pathlib
import sys
import time
from typing import Any

import jax
import numpy as np

from ds_pmnet_jax import checkpoints, fusion, inference, metrics, quiet, runtime, torch_rng
from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax.data import io, layouts
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig

__all__ = ["EvalConfig", "fusion_config", "results_fingerprint", "evaluate_scene", "run", "main"]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Everything an evaluation run needs besides the data and the weights.

    Attributes:
      model: the model config (``PatchmatchNetConfig``, later ``DSPMNetConfig``).
      num_views: V, reference included.
      height, width: the network's input size (multiples of 8), or None for the native size
        centre-cropped to a multiple of 8.
      fusion: a preset name of :data:`ds_pmnet_jax.fusion.PRESETS` or a ``FusionConfig``.
      seed: the base PRNG seed (view ``id`` uses ``fold_in(key(seed), id)``).
      pictures: write the colour pictures.
      fuse: run the fusion and write ``fused.ply``.
      depth_metrics: compute depth metrics where ``depth_gt/`` exists.
      abs_thresholds: absolute error thresholds of the depth metrics, depth units (DTU: 2, 4, 8 mm).
      rel_thresholds: relative error thresholds of the depth metrics.
      error_max: full scale of the error pictures, depth units (None: 2 % of the depth range).
      skip_existing: resume (do not rerun views whose outputs exist).
      cams_dir, images_dir, num_depth: scene layout (as for ``TestFolderDataset``).
      depth_line: how the scenes' two-number cam depth lines are read: ``"auto"`` (``DEPTH_MIN
        DEPTH_MAX``; a second number not above the first is an error naming the file and both
        readings), ``"min_max"`` or ``"min_interval"`` (``DEPTH_MIN DEPTH_INTERVAL`` with
        ``num_depth`` planes, MVSNet's ``425 2.5``).
      views: reference view ids to process and fuse (empty: every view of ``pair.txt``); the
        sources of a chosen view come from the whole scene.
      draws: where PatchmatchNet's initial uniform draw comes from: ``"jax"`` (``fold_in(key(seed),
        view id)``) or ``"official_eval"``, the torch CPU stream of the official ``eval.py`` run
        (``torch_rng.OfficialEvalDraws``: ``torch.manual_seed(draw_seed)``, ``draw_offset``
        outputs for the DataLoader's base seed, then one ``torch.rand`` per view in ``pair.txt``
        order), for parity with the official fused cloud.
      draw_seed, draw_offset: of ``"official_eval"``.
    """

    model: Any = PatchmatchNetConfig()
    num_views: int = 5
    height: int | None = None
    width: int | None = None
    fusion: Any = "dtu"
    seed: int = 0
    pictures: bool = True
    fuse: bool = True
    depth_metrics: bool = True
    abs_thresholds: tuple = ()
    rel_thresholds: tuple = (0.01, 0.02, 0.05)
    error_max: float | None = None
    skip_existing: bool = True
    cams_dir: str = "cams"
    images_dir: str = "images"
    num_depth: int = 192
    depth_line: str = "auto"
    views: tuple = ()
    draws: str = "jax"
    draw_seed: int = 0
    draw_offset: int = 2

    def __post_init__(self):
        if self.num_views < 1:
            raise ValueError(f"EvalConfig.num_views must be >= 1, got {self.num_views}")
        if (self.height is None) != (self.width is None):
            raise ValueError("EvalConfig: give both height and width, or neither")
        fusion_config(self)  # validates the preset name
        io.check_depth_line(self.depth_line, "EvalConfig.depth_line")
        if self.draws not in ("jax", "official_eval"):
            raise ValueError(f"EvalConfig.draws must be 'jax' or 'official_eval', got {self.draws!r}")
        if self.draws == "official_eval" and not isinstance(self.model, PatchmatchNetConfig):
            raise ValueError("EvalConfig.draws='official_eval' reproduces PatchmatchNet's torch draws; "
                             f"the model is a {type(self.model).__name__}")


def fusion_config(cfg: EvalConfig) -> fusion.FusionConfig:
    """The ``FusionConfig`` that ``cfg.fusion`` names or is."""
    if isinstance(cfg.fusion, fusion.FusionConfig):
        return cfg.fusion
    if isinstance(cfg.fusion, str) and cfg.fusion in fusion.PRESETS:
        return fusion.PRESETS[cfg.fusion]
    raise ValueError(f"EvalConfig.fusion must be one of {sorted(fusion.PRESETS)} or a FusionConfig, got {cfg.fusion!r}")


def _failure_dict(f: inference.ViewFailure) -> dict:
    return dataclasses.asdict(f)


def _plain(value):
    """numpy scalars as Python ones (JSON would turn a numpy int into a float)."""
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


# EvalConfig fields that change no number of a scene's summary row (pictures, resuming): a run
# that differs from an earlier one only in them still extends the earlier run's summary.
_ROW_NEUTRAL_FIELDS = ("pictures", "error_max", "skip_existing")


def results_fingerprint(cfg: EvalConfig, variables, weights: str | None = None) -> str:
    """SHA-256 (hex) of what a scene's summary row depends on besides the scene itself.

    That is the resolved config less ``pictures``, ``error_max`` and ``skip_existing``, and the
    weights (``weights``: their :func:`ds_pmnet_jax.inference.weights_digest`, computed when
    None). Two runs with equal fingerprints make comparable rows, so a summary may hold rows of both.
    """
    # Renamed fields keep their first name here, so a rename leaves the fingerprints of earlier rows valid.
    conf = config_lib.original_names(config_lib.to_dict(cfg))
    for name in _ROW_NEUTRAL_FIELDS:
        conf.pop(name)
    digest = hashlib.sha256(json.dumps(conf, sort_keys=True, default=repr).encode())
    digest.update((weights or inference.weights_digest(variables)).encode())
    return digest.hexdigest()


# EvalConfig fields that shape a view's depth and confidence maps (with the model, the weights
# and the view's input files); fusion and metrics are computed again on every run.
_MAPS_FIELDS = ("num_views", "height", "width", "seed", "cams_dir", "images_dir", "num_depth", "depth_line", "draws")


def maps_settings(cfg: EvalConfig, weights: str) -> dict:
    """The JSON dict of everything besides the inputs that shapes a view's maps: the model
    config, the weights digest ``weights`` and the :data:`_MAPS_FIELDS` (the official draws'
    seed and offset with ``draws="official_eval"``). :func:`ds_pmnet_jax.inference.infer_scene`
    records it per view, and a rerun skips a view only when it is unchanged."""
    settings = {"model": config_lib.to_dict(cfg.model), "weights_sha256": weights}
    settings.update({name: getattr(cfg, name) for name in _MAPS_FIELDS})
    if cfg.draws == "official_eval":
        settings.update(draw_seed=cfg.draw_seed, draw_offset=cfg.draw_offset)
    return json.loads(json.dumps(settings))


def _check_outputs_current(cfg: EvalConfig, scene_dirs, out: pathlib.Path, made_by: dict,
                           digests: dict | None = None) -> None:
    """Raise ``ValueError`` when a scene's folder in ``out`` holds views that ``made_by`` would
    not make as they are (other settings, weights or input files): resuming would pass them off
    as this run's. Nothing is computed or written before this check."""
    problems = []
    for scene_dir in scene_dirs:
        if not (out / scene_dir.name).is_dir():
            continue
        try:
            reader = _reader(cfg, scene_dir, digests)
        except ValueError:
            continue  # reported with the scene's other errors when the run reaches it
        found = inference.outputs_made_otherwise(reader, out / scene_dir.name, made_by)
        if found:
            views = sorted({v for vids in found.values() for v in vids})
            lines = [f"{line} ({_view_list(vids)})" for line, vids in list(found.items())[:8]]
            more = f"; and {len(found) - 8} more" if len(found) > 8 else ""
            problems.append(f"{out / scene_dir.name}: {len(views)} view(s) were made otherwise: "
                            + "; ".join(lines) + more)
    if problems:
        raise ValueError("\n".join(problems) + "\nnothing was computed: pass --overwrite to compute those views "
                         "again (or skip_existing=False), or give another --out")


def _view_list(vids: list[int]) -> str:
    shown = ", ".join(map(str, vids[:6]))
    return f"view {shown}" if len(vids) == 1 else f"views {shown}{', ...' if len(vids) > 6 else ''}"


def _reader(cfg: EvalConfig, scene_dir, digests: dict | None = None) -> inference.SceneReader:
    return inference.SceneReader(scene_dir, num_views=cfg.num_views, height=cfg.height, width=cfg.width,
                                 cams_dir=cfg.cams_dir, images_dir=cfg.images_dir, num_depth=cfg.num_depth,
                                 views=cfg.views, depth_line=cfg.depth_line, digests=digests)


def _read_outputs(out_dir: pathlib.Path, view_ids, use_mask: bool, report: inference.SceneReport):
    """Depth, confidence, image, camera (and mask) of the done views, read back from disk."""
    depths, confidences, images, cams, masks = {}, {}, {}, {}, {}
    for vid in view_ids:
        paths = inference.view_output_paths(out_dir, vid)
        try:
            depths[vid] = io.read_pfm(paths["depth"])
            confidences[vid] = io.read_pfm(paths["confidence"])
            images[vid] = io.read_image(paths["image"])
            cam = io.read_cam(paths["cam"], convention="min_max")  # our own output: always MIN MAX
            cams[vid] = (cam.intrinsic, cam.extrinsic)
            if use_mask and paths["mask"].is_file():
                masks[vid] = layouts.read_mask_png(paths["mask"])
        except (ValueError, OSError) as e:
            report.failures.append(inference.ViewFailure(vid, "fusion input", str(out_dir), str(e)))
            for table in (depths, confidences, images, cams, masks):
                table.pop(vid, None)
    return depths, confidences, images, cams, masks


def _depth_metrics(cfg: EvalConfig, reader: inference.SceneReader, out_dir: pathlib.Path, view_ids,
                   report: inference.SceneReport) -> dict | None:
    """Per-view and pooled depth metrics against ``depth_gt/`` (None when the scene has no GT)."""
    per_view, preds, gts = {}, [], []
    for vid in view_ids:
        if not reader.gt_path(vid).is_file():
            continue
        try:
            gt = reader.depth_gt(vid)
            pred = io.read_pfm(inference.view_output_paths(out_dir, vid)["depth"])
            # The cam beside the depth map is written by inference as DEPTH_MIN DEPTH_MAX, whatever
            # form the scene's own cams take (cfg.depth_line applies to those, not to this).
            cam = io.read_cam(inference.view_output_paths(out_dir, vid)["cam"], convention="min_max")
        except inference.ViewError as e:
            if not any(f.view_id == vid and f.stage == "ground truth" for f in report.failures):
                report.failures.append(inference.ViewFailure(vid, "ground truth", e.file, e.message))
            continue
        except (ValueError, OSError) as e:
            report.failures.append(inference.ViewFailure(vid, "metrics", str(out_dir), str(e)))
            continue
        if gt.shape != pred.shape:
            report.failures.append(inference.ViewFailure(
                vid, "metrics", str(reader.gt_path(vid)), f"GT at {gt.shape} but the depth map is {pred.shape}"))
            continue
        gt = np.where(layouts.depth_in_range(gt, cam.depth_min, cam.depth_max), gt, 0.0).astype(np.float32)
        per_view[vid] = metrics.depth_metrics(pred, gt, abs_thresholds=cfg.abs_thresholds,
                                              rel_thresholds=cfg.rel_thresholds)
        preds.append(pred)
        gts.append(gt)
    if not preds:
        return None
    pooled = metrics.depth_metrics(np.stack(preds), np.stack(gts), abs_thresholds=cfg.abs_thresholds,
                                   rel_thresholds=cfg.rel_thresholds)
    return {"pooled": pooled, "per_view": {str(k): v for k, v in per_view.items()}}


def evaluate_scene(cfg: EvalConfig, predict: inference.Predictor, variables, scene_dir, out_dir, *,
                   key: jax.Array, progress: bool = True, log=print, fingerprint: str | None = None,
                   made_by: dict | None = None, digests: dict | None = None) -> dict:
    """Inference, fusion and metrics of one scene (see the module docstring).

    Args:
      fingerprint: :func:`results_fingerprint` of ``(cfg, variables)``, stored in ``report.json``
        with the summary row (computed here when None).
      made_by: :func:`maps_settings` of ``(cfg, variables)``, recorded per view (computed here
        when None).
      digests: the run's file-digest memo (``inference.SceneReader``), or None for a new one.

    Returns:
      ``{"row": summary row, "report": SceneReport, "cloud": FusedCloud or None,
      "metrics": dict or None}``.

    Raises:
      ValueError: the scene folder or its ``pair.txt`` is unusable.
    """
    out_dir = pathlib.Path(out_dir)
    reader = _reader(cfg, scene_dir, digests)
    draws = torch_rng.OfficialEvalDraws(cfg.draw_seed, cfg.draw_offset) if cfg.draws == "official_eval" else None
    if made_by is None:
        made_by = maps_settings(cfg, inference.weights_digest(variables))
    start = time.perf_counter()
    report = inference.infer_scene(predict, variables, reader, num_views=None, height=None, width=None, key=key,
                                   out_dir=out_dir, skip_existing=cfg.skip_existing, progress=progress,
                                   pictures=cfg.pictures, error_max=cfg.error_max, draws=draws, made_by=made_by)
    infer_s = time.perf_counter() - start
    done = report.done
    if report.inferred:
        per_view = np.asarray([report.seconds[v] for v in report.inferred])
        log(f"{reader.name}: inferred {len(report.inferred)} views in {infer_s:.1f} s "
            f"(per view: median {np.median(per_view):.2f} s, first {per_view[0]:.2f} s incl. compilation), "
            f"skipped {len(report.skipped)} done views")
    else:
        log(f"{reader.name}: no view to infer ({len(report.skipped)} done before)")

    cloud, fusion_s = None, None
    if cfg.fuse and done:
        fcfg = fusion_config(cfg)
        depths, confidences, images, cams, masks = _read_outputs(out_dir, done, fcfg.use_object_mask, report)
        start = time.perf_counter()
        try:
            chosen = set(reader.view_ids)
            pairs = [(ref, src) for ref, src in reader.pairs if int(ref) in chosen]
            cloud = fusion.fuse(depths, confidences, images, cams, pairs, fcfg,
                                masks=masks if fcfg.use_object_mask else None, progress=progress)
            fusion.write_ply(out_dir / "fused.ply", cloud.points, cloud.colors)
        except (ValueError, OSError) as e:
            report.failures.append(inference.ViewFailure(None, "fusion", str(out_dir), str(e)))
            cloud = None
        fusion_s = time.perf_counter() - start
        if cloud is not None:
            log(f"{reader.name}: fusion of {len(depths)} views in {fusion_s:.1f} s -> {len(cloud):,} points "
                f"({out_dir / 'fused.ply'})")

    scene_metrics = _depth_metrics(cfg, reader, out_dir, done, report) if cfg.depth_metrics else None
    if scene_metrics is not None:
        (out_dir / "metrics.json").write_text(json.dumps(scene_metrics, indent=2) + "\n")

    row = {"scene": reader.name, "views": len(reader.view_ids), "done": len(done),
           "failed": len(report.failed_views), "inferred": report.num_inferred,
           "infer_s": sum(report.seconds.values()) if report.seconds else None,
           "points": len(cloud) if cloud is not None else None, "fusion_s": fusion_s}
    if scene_metrics is not None:
        row.update(scene_metrics["pooled"])
    row = {k: _plain(v) for k, v in row.items()}  # ints stay ints when read back for a later summary
    if fingerprint is None:
        fingerprint = results_fingerprint(cfg, variables)
    (out_dir / "report.json").write_text(json.dumps({
        "scene": reader.name, "scene_dir": str(reader.scene_dir.resolve()), "fingerprint": fingerprint,
        "row": row, "inferred": report.inferred, "skipped": report.skipped,
        "failures": [_failure_dict(f) for f in report.failures], "notes": report.notes,
        "seconds": {str(k): v for k, v in report.seconds.items()},
        "forward_seconds": {str(k): v for k, v in report.forward_seconds.items()},
        "fusion_s": fusion_s, "points": row["points"],
        "fusion_per_view": None if cloud is None else {str(k): v for k, v in cloud.per_view.items()},
    }, indent=2, default=float) + "\n")
    return {"row": row, "report": report, "cloud": cloud, "metrics": scene_metrics}


def _check_scene_names(scene_dirs) -> None:
    """Raise ``ValueError`` unless every scene folder has its own usable name.

    A scene's outputs go to ``OUT/<folder name>``: a second scene of the same name would reuse
    the first one's maps and cams and overwrite its ``fused.ply`` and ``metrics.json``.
    """
    seen: dict[str, pathlib.Path] = {}
    for d in map(pathlib.Path, scene_dirs):
        if d.name in ("", ".", ".."):
            raise ValueError(f"scene folder {str(d)!r} has no name of its own to name its outputs by; "
                             "give its path from the parent folder (e.g. ../scan24)")
        if d.name in seen:
            first = seen[d.name]
            what = (f"scene folder {d} is given twice" if first.resolve() == d.resolve() else
                    f"scene folders {first} and {d} have the same name {d.name!r}")
            raise ValueError(f"{what}; outputs go to OUT/<folder name>, so the scene names of one run must "
                             "be unique (evaluate one of them into another --out, or rename a folder)")
        seen[d.name] = d


def _scene_dirs(args) -> list[pathlib.Path]:
    if args.scene:
        dirs = [pathlib.Path(s) for s in args.scene]
    else:
        root = pathlib.Path(args.root)
        if not root.is_dir():
            raise ValueError(f"{root}: not a folder")
        if args.scenes is None:
            dirs = sorted(d for d in root.iterdir() if (d / "pair.txt").is_file())
            if not dirs:
                raise ValueError(f"{root}: no scene folder (with a pair.txt) found")
        else:
            names = layouts.read_list_file(args.scenes) if pathlib.Path(args.scenes).is_file() else \
                [n for n in args.scenes.split(",") if n]
            if not names:
                raise ValueError("--scenes names no scene")
            dirs = [root / n for n in names]
    _check_scene_names(dirs)
    return dirs


def _check_some_scene_opens(cfg: EvalConfig, scene_dirs) -> None:
    """Raise ``ValueError`` naming each scene's problem when none of ``scene_dirs`` opens (not a
    folder, no readable ``pair.txt``, unknown ``views``); one bad scene among good ones is
    reported with the run's other failures instead."""
    errors = []
    for d in scene_dirs:
        try:
            _reader(cfg, d)
        except ValueError as e:
            errors.append(str(e))
    if errors and len(errors) == len(scene_dirs):
        raise ValueError("no scene to evaluate: " + "; ".join(errors))


def _earlier_rows(out: pathlib.Path, fingerprint: str, skip) -> tuple[list[dict], list[str]]:
    """Rows of the scenes evaluated into ``out`` before, read back from ``OUT/<name>/report.json``.

    Returns:
      ``(rows, stale)``: the rows, by scene name, of every sub-folder not in ``skip`` whose report
      carries ``fingerprint``; and the names of those whose report does not (another config or
      other weights, an older report without a row, or an unreadable one).
    """
    rows, stale = [], []
    for d in sorted(p for p in out.iterdir() if p.is_dir() and p.name not in skip):
        path = d / "report.json"
        if not path.is_file():
            continue
        try:
            report = json.loads(path.read_text())
        except (OSError, ValueError):
            report = None
        row = report.get("row") if isinstance(report, dict) else None
        if isinstance(row, dict) and row.get("scene") == d.name and report.get("fingerprint") == fingerprint:
            rows.append(row)
        else:
            stale.append(d.name)
    return rows, stale


def run(cfg: EvalConfig, variables, scene_dirs, out, *, progress: bool = True, log=print) -> dict:
    """Evaluate every scene into ``out``; returns ``{"rows", "results", "errors", "stale"}``.

    ``rows`` are the summary's: this run's scenes in order, then those evaluated into ``out``
    before with the same :func:`results_fingerprint`, by name (a scene of this run replaces its
    old row). ``stale`` names the earlier scenes left out (another fingerprint). A scene that
    cannot be opened at all is listed in ``errors`` (``(scene_dir, message)``).

    Raises:
      ValueError: two scene folders with the same name, or (with ``skip_existing``) a scene
        folder in ``out`` holding views made with other settings, weights or input files: both
        before anything is written or compiled.
    """
    scene_dirs = [pathlib.Path(d) for d in scene_dirs]
    _check_scene_names(scene_dirs)
    out = pathlib.Path(out)
    weights = inference.weights_digest(variables)
    made_by = maps_settings(cfg, weights)
    digests: dict = {}  # each input file hashed once in this run (SceneReader)
    if cfg.skip_existing:
        _check_outputs_current(cfg, scene_dirs, out, made_by, digests)
    out.mkdir(parents=True, exist_ok=True)
    config_lib.save_json(cfg, out / "eval_config.json")
    fingerprint = results_fingerprint(cfg, variables, weights)
    # The traced forward is kept beside the persistent compilation cache (when it is on), so a
    # later run skips tracing and lowering as the cache lets it skip compiling.
    predict = inference.make_predict_fn(cfg.model, program_dir=runtime.program_cache_dir())
    key = jax.random.key(cfg.seed)
    rows, results, errors = [], {}, []
    for scene_dir in scene_dirs:
        try:
            result = evaluate_scene(cfg, predict, variables, scene_dir, out / scene_dir.name, key=key,
                                    progress=progress, log=log, fingerprint=fingerprint, made_by=made_by,
                                    digests=digests)
        except ValueError as e:
            errors.append((str(scene_dir), str(e)))
            log(f"{scene_dir.name}: FAILED ({e})")
            continue
        rows.append(result["row"])
        results[scene_dir.name] = result
    earlier, stale = _earlier_rows(out, fingerprint, skip=set(results))
    if stale:
        log(f"summary: left out {', '.join(stale)} (evaluated into {out} with another config or other weights, "
            "or by a version whose report.json has no row; rerun them like this run to include them)")
    rows += earlier
    if rows:
        keys = list(dict.fromkeys(k for r in rows for k in r))
        csv_path, md_path = metrics.write_summary(rows, out, keys)
        before = f" (with {len(earlier)} scene(s) evaluated before)" if earlier else ""
        log(f"summary: {csv_path}, {md_path}{before}")
        log(md_path.read_text())
    return {"rows": rows, "results": results, "errors": errors, "stale": stale}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="evaluate.py", description=__doc__.split("\n")[0])
    p.add_argument("--config", help="config file whose get_config() returns an EvalConfig (default: the "
                                    "evaluation defaults a shipped checkpoint carries)")
    weights = p.add_mutually_exclusive_group(required=True)
    weights.add_argument("--checkpoint", help="an export (convert.py), a training workdir, or pretrained:NAME "
                                              "(ds_pmnet, patchmatchnet)")
    weights.add_argument("--init", choices=["random"], help="random weights (seeded by the config's seed)")
    p.add_argument("--step", type=int, default=None, help="workdir step to load (default: the latest)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--scene", action="append", help="a scene folder (repeatable)")
    where.add_argument("--root", help="a folder of scene folders")
    p.add_argument("--scenes", help="with --root: comma-separated names or a list file (default: all)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--num-views", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--views", default=None, help="comma-separated reference view ids (default: all)")
    p.add_argument("--overwrite", action="store_true",
                   help="compute every view again, replacing outputs in --out (default: resume, skipping the views "
                        "done with the same settings, weights and inputs; outputs made otherwise stop the run)")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 3 when any view or scene failed (default: 0 unless nothing was processed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    runtime.add_compilation_cache_argument(p)
    p.add_argument("overrides", nargs="*", help="config overrides, dotted.path=value")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    quiet.silence_unactionable_warnings()
    runtime.enable_compilation_cache(args.compilation_cache)
    if args.scenes is not None and args.root is None:
        print("error: --scenes needs --root", file=sys.stderr)
        return 2
    try:
        io.check_output_folder(args.out, "--out")
        scene_dirs = _scene_dirs(args)  # first: a name clash must stop the run before any loading
        if args.config is None:
            cfg = checkpoints.eval_defaults(args.checkpoint) if args.checkpoint is not None else None
            if cfg is None:
                raise ValueError("--config is required unless --checkpoint carries evaluation defaults "
                                 f"(pretrained:NAME; known: {', '.join(checkpoints.pretrained_names())})")
        else:
            cfg = config_lib.load_config(args.config)
        if not isinstance(cfg, EvalConfig):
            raise ValueError(f"{args.config}: get_config() must return an EvalConfig, got {type(cfg).__name__}")
        if args.checkpoint is not None:
            variables, model_config = checkpoints.load_variables(args.checkpoint, step=args.step)
            if model_config != cfg.model:
                print(f"note: using the checkpoint's model config {model_config} instead of the config file's")
            cfg = dataclasses.replace(cfg, model=model_config)
        cfg = config_lib.apply_overrides(cfg, args.overrides)
        cli = {k: v for k, v in (("num_views", args.num_views), ("height", args.height), ("width", args.width))
               if v is not None}
        if args.views is not None:
            try:
                cli["views"] = tuple(int(v) for v in args.views.split(",") if v.strip())
            except ValueError:
                raise ValueError(f"--views: expected comma-separated integers, got {args.views!r}") from None
        if args.overwrite:
            cli["skip_existing"] = False
        cfg = dataclasses.replace(cfg, **cli)
        _check_some_scene_opens(cfg, scene_dirs)  # before random init compiles the model
        if args.init == "random":
            variables = inference.init_variables(cfg.model, jax.random.key(cfg.seed))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    try:
        result = run(cfg, variables, scene_dirs, args.out, progress=not args.no_progress)
    except ValueError as e:  # raised before anything was computed or written (see run)
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Every view's files are written atomically, so what is on disk is whole and a rerun skips it.
        done = sum(1 for d in scene_dirs for _ in (pathlib.Path(args.out) / d.name / "depth_est").glob("*.pfm"))
        print(f"\ninterrupted: {done} depth maps on disk in {args.out}; run the same command again to resume",
              file=sys.stderr)
        return 130
    failures = [(name, f) for name, r in result["results"].items() for f in r["report"].failures]
    if failures or result["errors"]:
        print(f"\n{len(failures) + len(result['errors'])} problem(s):")
        for scene, message in result["errors"]:
            print(f"  {scene}: {message}")
        for name, f in failures:
            print(f"  {name}: {f}")
    done = sum(len(r["report"].done) for r in result["results"].values())
    print(f"done: {done} depth maps from {len(result['results'])} scene(s) in {time.perf_counter() - start:.1f} s; "
          f"outputs in {args.out}")
    if done == 0:
        print("error: nothing could be processed", file=sys.stderr)
        return 1
    if args.strict and (failures or result["errors"]):
        print(f"error: --strict: {len(failures) + len(result['errors'])} problem(s) (listed above)", file=sys.stderr)
        return 3
    return 0
