"""The training loop and its command line.

Usage (the top-level ``train.py`` calls :func:`main`)::

    python train.py --config configs/synthetic_cpu.py --workdir runs/synthetic [key=value ...]
    python -m ds_pmnet_jax.train --config configs/dtu.py --workdir runs/dtu data.root=/data/dtu_training

Overrides are dotted paths into :class:`ds_pmnet_jax.experiment.ExperimentConfig`
(``train.num_steps=20``, ``optim.batch_size=4``, ``model.propagation=fixed``). Running the same
command again resumes from the workdir's latest checkpoint. Several hosts: add
``--coordinator_address HOST:PORT --num_processes N --process_id I`` on every host (or set
``DS_PMNET_COORDINATOR_ADDRESS``, ``DS_PMNET_NUM_PROCESSES``, ``DS_PMNET_PROCESS_ID``; or
``--distributed_auto`` on a managed cluster); see ``ds_pmnet_jax.training``.

The workdir (written by process 0)::

    config.json                 the resolved ExperimentConfig (config.save_json)
    checkpoints/<step>/default  Orbax StandardSave of {"params", "batch_stats", "opt_state",
                                "step", "skipped", "data_step"} (+ metrics/ for validated steps);
                                checkpoints/deleted/ briefly holds steps being deleted
    metrics.jsonl               one JSON object per line: train records ("train/loss", "train/lr",
                                "steps_per_s", ...), validation records ("val/mae", ...) and
                                events ("event": "start" | "resume" | "interrupted" | "failed" |
                                "end"), each
                                with "step" (optimiser steps done)
    tensorboard/events.out.tfevents.*   the same scalars for TensorBoard
    pictures/<step>_<what>.png  depth, GT, error, uncertainty, confidence, flow of one fixed
                                validation sample
    data/                       the generated synthetic scenes (synthetic data only)

A SIGTERM or Ctrl-C ends the run at the next step boundary after saving a checkpoint (a second
Ctrl-C stops at once, and saves too); an exception in the loop (a data error, a broken
terminal) saves the last whole state before it propagates. On resume the records after the
restored step are dropped from metrics.jsonl, so it reads as one uninterrupted run. A
checkpoint that does not restore (damaged files) is moved to ``checkpoints/damaged/`` and the
step before it is used (``training.restore_latest_intact``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import signal
import sys
import threading
import time
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax import huge_pages, quiet, run_log, runtime, training, viz
from ds_pmnet_jax import metrics as metrics_lib
from ds_pmnet_jax.data import io, layouts, pipeline, synthetic
from ds_pmnet_jax.experiment import ExperimentConfig
from ds_pmnet_jax.models import build_model

__all__ = [
    "build_datasets",
    "prepare_sample",
    "write_pictures",
    "train_and_evaluate",
    "main",
]


# ---------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------


class _FirstSamples:
    """The first ``n`` samples of a dataset."""

    def __init__(self, dataset, n: int):
        self.dataset, self.n = dataset, min(int(n), len(dataset))

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < self.n:
            raise IndexError(i)
        return self.dataset[i]


def _generate_synthetic(root: pathlib.Path, cfg: ExperimentConfig, progress: bool) -> None:
    """Write ``root/train`` and ``root/val`` unless their ``scene_list.txt`` (written last) exists.

    Raises:
      ValueError: an existing set was generated with other settings (its
        ``synthetic_config.json`` differs from ``data.synthetic``): it is never reused silently.
    """
    syn = cfg.data.synthetic
    scene = syn.scene_config()
    for name, count, seed in (("train", syn.num_train_scenes, syn.seed), ("val", syn.num_val_scenes, syn.seed + 1)):
        if not count:
            continue
        folder = root / name
        if (folder / "scene_list.txt").is_file():
            _check_synthetic_set(folder, count, seed, scene)
        else:
            synthetic.make_dataset(folder, count, seed, scene, progress=progress)


def _check_synthetic_set(folder: pathlib.Path, count: int, seed: int, scene) -> None:
    meta_path = folder / "synthetic_config.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{meta_path}: cannot read the generator settings of the existing scenes ({e}); "
                         f"remove {folder} to generate it again") from e
    want = {"seed": seed, "num_scenes": count, "config": json.loads(json.dumps(dataclasses.asdict(scene)))}
    have = {k: meta.get(k) for k in want}
    # A key that an older generator did not write had its current default.
    defaults = json.loads(json.dumps(dataclasses.asdict(type(scene)())))
    have["config"] = {k: (have["config"] or {}).get(k, defaults[k]) for k in want["config"]}
    if have != want:
        diff = [k for k in ("seed", "num_scenes") if have[k] != want[k]]
        diff += [f"config.{k}" for k in want["config"] if have["config"][k] != want["config"][k]]
        raise ValueError(f"{folder} holds synthetic scenes generated with other settings ({', '.join(diff)} differ "
                         f"from data.synthetic); use another data.root or workdir, or remove {folder}")


def build_datasets(cfg: ExperimentConfig, workdir) -> tuple[Any, Any]:
    """``(train, val)`` datasets of ``cfg.data`` (``val`` None when there is no validation set).

    Synthetic data is generated into ``data.root`` (default ``WORKDIR/data``) by process 0 the
    first time; the other processes wait for it.
    """
    d = cfg.data
    if (d.height is None) != (d.width is None):
        raise ValueError("data.height and data.width: give both, or neither")
    subset_seed = cfg.seed if d.random_subset else None
    common = dict(num_views=d.num_views, height=d.height, width=d.width, random_subset_top_k=d.random_subset_top_k,
                  depth_line=d.depth_line)
    if d.kind == "synthetic":
        if d.synthetic.num_views < d.num_views:
            raise ValueError(f"data.synthetic.num_views = {d.synthetic.num_views} renders fewer views than "
                             f"data.num_views = {d.num_views}")
        root = pathlib.Path(d.root) if d.root else pathlib.Path(workdir) / "data"
        if jax.process_index() == 0:
            _generate_synthetic(root, cfg, progress=cfg.train.progress)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("ds_pmnet synthetic data")
        train = layouts.TestFolderDataset(root / "train", require_gt=True, random_subset_seed=subset_seed, **common)
        val = (layouts.TestFolderDataset(root / "val", require_gt=True, **common)
               if d.synthetic.num_val_scenes else None)
        return train, val
    if not d.root:
        raise ValueError(f"data.root must name the {d.kind} data set")
    val_root = d.val_root or d.root
    if d.kind == "dtu":
        if not d.train_list:
            raise ValueError("data.train_list must name the DTU training scan list")
        kw = dict(cams_dir=d.dtu_cams_dir, depth_source=d.dtu_depth_source, **common)
        train = layouts.DTUTrainDataset(d.root, scan_list=d.train_list, light_idx=d.light_idx,
                                        random_subset_seed=subset_seed, **kw)
        val = (layouts.DTUTrainDataset(val_root, scan_list=d.val_list, light_idx=d.val_light_idx, **kw)
               if d.val_list else None)
        return train, val
    if d.kind == "blendedmvs":
        if not d.train_list:
            raise ValueError("data.train_list must name the BlendedMVS training scene list")
        train = layouts.BlendedMVSDataset(d.root, scene_list=d.train_list, use_masked=d.blendedmvs_masked,
                                          random_subset_seed=subset_seed, **common)
        val = (layouts.BlendedMVSDataset(val_root, scene_list=d.val_list, use_masked=d.blendedmvs_masked, **common)
               if d.val_list else None)
        return train, val
    # folder
    train = layouts.TestFolderDataset(d.root, scenes=d.train_list or None, require_gt=True,
                                      random_subset_seed=subset_seed, view_ids=d.train_view_ids or None, **common)
    val = None
    if d.val_list or d.val_root or d.val_view_ids:
        val = layouts.TestFolderDataset(val_root, scenes=d.val_list or None, require_gt=True,
                                        view_ids=d.val_view_ids or None, **common)
    return train, val


def prepare_sample(sample: dict, use_object_mask: bool) -> dict:
    """The model arrays of a layout sample (:data:`training.BATCH_KEYS`); ``mask`` becomes the
    loss mask, ANDed with ``object_mask`` when asked."""
    out = {k: sample[k] for k in training.BATCH_KEYS}
    if use_object_mask:
        out["mask"] = sample["mask"] & sample["object_mask"]
    return out


# ---------------------------------------------------------------------------------------------
# Pictures and validation
# ---------------------------------------------------------------------------------------------


def write_pictures(folder, step: int, outputs: dict, sample: dict, error_max: float = 0.0) -> list[pathlib.Path]:
    """PNGs of one sample's prediction: ``{step:07d}_{image,depth,depth_gt,error,uncertainty,
    confidence,flow}.png``.

    Args:
      outputs: ``depth``, ``uncertainty``, ``confidence`` ``[H, W]`` and ``flow0 [H, W, 2]``.
      sample: ``images [V, H, W, 3]``, ``depth_gt [H, W]``, ``mask [H, W]``, ``depth_range [2]``.
      error_max: full scale of the error picture (depth units; 0 = 2 % of the depth range).
    """
    folder = pathlib.Path(folder)
    dmin, dmax = (float(v) for v in sample["depth_range"])
    valid = np.asarray(sample["mask"], bool) & (np.asarray(sample["depth_gt"]) > 0)
    error_max = error_max if error_max > 0 else 0.02 * (dmax - dmin)
    pictures = {
        "image": np.rint(np.clip(np.asarray(sample["images"][0]), 0, 1) * 255).astype(np.uint8),
        "depth": viz.colorize_depth(outputs["depth"], dmin, dmax),
        "depth_gt": viz.colorize_depth(sample["depth_gt"], dmin, dmax, valid=valid),
        "error": viz.colorize_error(np.asarray(outputs["depth"]) - sample["depth_gt"], error_max, valid=valid),
        "confidence": viz.colorize_confidence(outputs["confidence"]),
    }
    if "uncertainty" in outputs:  # DS-PMNet only
        pictures["uncertainty"] = viz.colorize_uncertainty(outputs["uncertainty"])
    if "flow0" in outputs:
        pictures["flow"] = viz.flow_to_color(outputs["flow0"])
    paths = []
    for name, rgb in pictures.items():
        path = folder / f"{step:07d}_{name}.png"
        viz.save_png(path, rgb)
        paths.append(path)
    return paths


def _pool_depth_metrics(parts: list[dict], abs_thresholds, rel_thresholds) -> dict:
    """Pixel-pooled metrics from per-batch ``depth_metrics`` results (weighted by ``num_valid``)."""
    n = sum(p["num_valid"] for p in parts)
    out = {"num_valid": n}
    keys = ["mae", "absrel"] + [f"abs<{t:g}" for t in abs_thresholds] + [f"rel<{r:g}" for r in rel_thresholds]
    for k in keys:
        out[k] = sum(p[k] * p["num_valid"] for p in parts if p["num_valid"]) / n if n else float("nan")
    squares = sum(p["rmse"] ** 2 * p["num_valid"] for p in parts if p["num_valid"])
    out["rmse"] = math.sqrt(squares / n) if n else float("nan")
    return out


def _batches(dataset, batch_size: int, cfg: ExperimentConfig, *, shuffle: bool, seed: int = 0, pad: bool = False,
             start_step: int = 0, num_epochs: int | None = None,
             num_steps: int | None = None) -> pipeline.BatchIterator:
    """This process's rows of each global batch of ``dataset``, as the model takes them."""
    return pipeline.batch_iterator(
        dataset, batch_size=batch_size, seed=seed, shuffle=shuffle, drop_last=not pad, pad=pad, start_step=start_step,
        num_epochs=num_epochs, num_steps=num_steps, prefetch=cfg.data.prefetch, num_workers=cfg.data.num_workers,
        transform=lambda s: prepare_sample(s, cfg.data.use_object_mask),
        process_index=jax.process_index(), process_count=jax.process_count())


def _validate(state, eval_step, val_ds, batch_size: int, mesh, cfg: ExperimentConfig) -> dict:
    """The validation metrics ``{"val/mae", "val/rmse", "val/absrel", "val/abs<T", "val/rel<R",
    "val/num_valid", "val/loss", "val/depth", "val/nll"}`` over ``val_ds`` (one padded epoch of
    ``batch_size``; the padding rows have weight 0 and are left out)."""
    per_batch, losses = [], []
    keys = training.BATCH_KEYS + ("weight",)
    with _batches(val_ds, batch_size, cfg, shuffle=False, pad=True, num_epochs=1) as batches:
        for local in batches:
            batch = training.global_batch(local, mesh, keys)
            outputs, parts = eval_step(state, batch)
            pred, gt, mask, weight = training.gather((outputs["depth"], batch["depth_gt"], batch["mask"],
                                                      batch["weight"]))
            real = weight > 0
            per_batch.append(metrics_lib.depth_metrics(pred[real], gt[real], mask[real],
                                                       abs_thresholds=cfg.val.abs_thresholds,
                                                       rel_thresholds=cfg.val.rel_thresholds))
            losses.append(jax.device_get(parts))
    pooled = _pool_depth_metrics(per_batch, cfg.val.abs_thresholds, cfg.val.rel_thresholds)
    out = {f"val/{k}": float(v) for k, v in pooled.items()}
    for name in ("loss", "depth", "nll"):
        if name in losses[0]:  # the PatchmatchNet loss has no NLL
            out[f"val/{name}"] = float(np.mean([float(p[name]) for p in losses]))
    return out


def _pictures(state, eval_step, val_ds, batch_size: int, mesh, cfg, folder, step: int) -> None:
    """Pictures of validation sample ``val.picture_index`` (the last one when there are fewer)."""
    k, row = divmod(min(cfg.val.picture_index, len(val_ds) - 1), batch_size)
    with _batches(val_ds, batch_size, cfg, shuffle=False, pad=True, start_step=k, num_steps=1) as batches:
        batch = training.global_batch(next(batches), mesh, training.BATCH_KEYS + ("weight",))
    outputs, _ = eval_step(state, batch)
    outputs, sample = training.gather((outputs, batch))
    if jax.process_index() == 0:
        write_pictures(folder, step, {k: v[row] for k, v in outputs.items()}, {k: v[row] for k, v in sample.items()},
                       cfg.val.error_max)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


class _StopRequest:
    """Turns SIGTERM / SIGINT into a flag the loop checks between steps (a second SIGINT raises
    KeyboardInterrupt at once). Handlers are installed only from the main thread."""

    def __init__(self):
        self.signum = 0
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._previous[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        if self.signum and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum

    def requested(self) -> bool:
        flag = self.signum != 0
        if jax.process_count() > 1:  # stop together, or the checkpoint barrier would hang
            from jax.experimental import multihost_utils

            flag = bool(np.any(multihost_utils.process_allgather(np.asarray(flag))))
        return flag

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _init_from(state: training.TrainState, path: str, mesh, model_config, modules=()) -> training.TrainState:
    """Replace params and batch_stats by those of a checkpoint (fine-tuning).

    A checkpoint of the same model must match it exactly. A checkpoint of another model (a
    converted PatchmatchNet), or a list of ``modules`` (top-level names of this model: only
    those are taken), is a warm start: every array whose path and shape match is loaded
    (``checkpoints.merge_matching``; PatchmatchNet's ``feature`` is DS-PMNet's ``features``), the
    rest keeps its initial value, and what loaded and what did not is printed.
    """
    from ds_pmnet_jax import checkpoints

    variables, source_config = checkpoints.load_variables(path)
    target = {"params": state.params, "batch_stats": state.batch_stats}
    renames = checkpoints.PATCHMATCHNET_TO_DS_PMNET if type(source_config) is not type(model_config) else {}
    if modules or renames:
        if modules:
            variables = {c: {k: v for k, v in tree.items() if renames.get(k, k) in modules}
                         for c, tree in variables.items()}
        merged, report = checkpoints.merge_matching(target, variables, renames)
        if not report["loaded"]:
            raise ValueError(f"{path}: no array of this {type(source_config).__name__} checkpoint matches the "
                             f"{type(model_config).__name__} model by path and shape")
        print(f"warm start from {path} ({type(source_config).__name__}):\n" + checkpoints.summarize_merge(report),
              flush=True)
        variables = merged
    else:
        for name in ("params", "batch_stats"):
            ours = jax.tree_util.tree_structure(getattr(state, name))
            theirs = jax.tree_util.tree_structure(variables[name])
            if ours != theirs:
                raise ValueError(f"{path}: the checkpoint's {name} do not match the model (different model config?)")
            pairs = zip(jax.tree_util.tree_leaves(getattr(state, name)), jax.tree_util.tree_leaves(variables[name]))
            for a, b in pairs:
                if a.shape != b.shape:
                    raise ValueError(f"{path}: a {name} array is {b.shape} in the checkpoint, {a.shape} in the model")
    repl = training.replicated(mesh)
    cast = lambda new, old: jax.device_put(np.asarray(new, old.dtype), repl)  # noqa: E731
    return state.replace(params=jax.tree_util.tree_map(cast, variables["params"], state.params),
                         batch_stats=jax.tree_util.tree_map(cast, variables["batch_stats"], state.batch_stats))


class _StepMeter:
    """The loop's throughput: the first step (compilation included) on its own, then the steps
    per second of each logging interval, with pauses (validation, pictures) left out."""

    def __init__(self):
        self.first_step_s: float | None = None
        self.interval_step_s: list[float] = []  # seconds per step of each interval with steps
        self.restart()

    def restart(self) -> None:
        """Start a new interval now (after the first step, or a pause)."""
        self._start, self._steps = time.perf_counter(), 0

    def count(self) -> None:
        self._steps += 1

    def first(self, seconds: float) -> None:
        self.first_step_s = seconds
        self.restart()

    def lap(self) -> float | None:
        """Steps per second of the interval ending now (None without steps); starts the next."""
        elapsed, steps = time.perf_counter() - self._start, self._steps
        self.restart()
        if not steps:
            return None
        self.interval_step_s.append(elapsed / steps)
        return steps / elapsed

    @property
    def step_s(self) -> float | None:
        """The mean of the intervals' seconds per step."""
        return float(np.mean(self.interval_step_s)) if self.interval_step_s else None


def _mean_records(pending: list[dict]) -> dict:
    host = jax.device_get(pending)
    out = {f"train/{k}": float(np.mean([float(m[k]) for m in host])) for k in host[0]}
    out["train/skipped"] = float(host[-1]["skipped"])  # a running count, not a mean
    return out


# DataConfig fields that change how fast data loads, not what the model sees.
_LOADING_FIELDS = ("num_workers", "prefetch")


def _check_resumed_config(config: ExperimentConfig, workdir: pathlib.Path) -> None:
    """Raise ``ValueError`` when ``workdir`` holds checkpoints made under a ``config.json`` whose
    ``model`` or ``data`` sections differ from ``config`` (unless ``train.allow_config_change``):
    resuming would train other data into the old weights, or restore them into another model,
    while ``config.json`` claimed the new settings. Lists the differing keys."""
    path = workdir / "config.json"
    if not path.is_file() or not any(p.name.isdigit() for p in (workdir / "checkpoints").glob("*")):
        return  # a new run, or one that never saved a step: nothing depends on the old file
    try:
        before = config_lib.to_dict(config_lib.load_json(path))
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{path}: cannot read the config the checkpoints were made with ({e})") from e
    now = config_lib.to_dict(config)
    diffs = []
    for section in ("model", "data"):
        then_flat = config_lib.flatten(before.get(section), section)
        now_flat = config_lib.flatten(now[section], section)
        diffs += [f"{k}: {then_flat.get(k, '(absent)')!r} -> {now_flat.get(k, '(absent)')!r}"
                  for k in sorted(set(then_flat) | set(now_flat))
                  if then_flat.get(k) != now_flat.get(k) and k.split(".")[1] not in _LOADING_FIELDS]
    if not diffs:
        return
    if config.train.allow_config_change:
        print(f"{path}: resuming with changed settings (train.allow_config_change): {'; '.join(diffs)}",
              file=sys.stderr)
        return
    raise ValueError(f"{workdir} holds checkpoints trained with other settings ({'; '.join(diffs)}); config.json "
                     "is left as it was. Resume with the workdir's settings, start a new workdir (with "
                     f"train.init_from={workdir} to start from its weights), or pass train.allow_config_change=True")


def _due(every: int, step: int, total: int) -> bool:
    """Whether a job run every ``every`` steps (0: never) runs after ``step``: at its multiples,
    and after the last step."""
    return every > 0 and (step % every == 0 or step == total)


@dataclasses.dataclass
class _RunData:
    """The datasets of one run and the step counts they give."""

    train: Any
    val: Any  # None without validation
    steps_per_epoch: int
    total_steps: int
    shape_kw: dict  # num_views, height, width of a sample, for building the state


def _run_data(config: ExperimentConfig, workdir: pathlib.Path) -> _RunData:
    train_ds, val_ds = build_datasets(config, workdir)
    if val_ds is not None and config.val.num_samples:
        val_ds = _FirstSamples(val_ds, config.val.num_samples)
    steps_per_epoch = len(train_ds) // config.optim.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"the training set has {len(train_ds)} samples, fewer than one batch of "
                         f"{config.optim.batch_size}")
    views, height, width = train_ds[0]["images"].shape[:3]
    return _RunData(train_ds, val_ds, steps_per_epoch, config.train.num_steps or config.optim.epochs * steps_per_epoch,
                    dict(num_views=views, height=height, width=width))


def _restore_or_start(config: ExperimentConfig, model, tx, mesh, manager, log: run_log.MetricsLog, params_key,
                      data: _RunData) -> tuple[training.TrainState, int, int | None]:
    """The run's first state: the latest intact checkpoint's, or a new one (warm-started from
    ``train.init_from``), with the event logged. Returns ``(state, data_step, resumed_from)``."""
    is_main = jax.process_index() == 0
    if manager.latest_step() is not None:
        target = training.abstract_train_state(model, tx, mesh, **data.shape_kw)
        state, data_step, resumed_from = training.restore_latest_intact(
            manager, target, log=lambda m: print(m, file=sys.stderr) if is_main else None)
        log.truncate_after(resumed_from)
        log.write({"event": "resume", "step": resumed_from, "devices": jax.device_count(),
                   "processes": jax.process_count()})
        return state, data_step, resumed_from
    state = training.create_train_state(model, tx, params_key, mesh, **data.shape_kw)
    if config.train.init_from:
        state = _init_from(state, config.train.init_from, mesh, config.model, config.train.init_modules)
    log.write({"event": "start", "step": 0, "steps_per_epoch": data.steps_per_epoch, "total_steps": data.total_steps,
               "devices": jax.device_count(), "processes": jax.process_count()})
    return state, 0, None


def _train_record(pending: list[dict], meter: _StepMeter, step: int, steps_per_epoch: int, batch_size: int) -> dict:
    """The log record of the steps in ``pending``: their mean metrics and the interval's rate."""
    record = _mean_records(pending)
    rate = meter.lap()
    if rate is not None:
        record["steps_per_s"] = rate
        record["samples_per_s"] = rate * batch_size
    record.update(step=step, epoch=step / steps_per_epoch, time=time.time())
    return record


def train_and_evaluate(config: ExperimentConfig, workdir) -> dict:
    """Train (or resume) ``config`` in ``workdir``; see the module docstring for what it writes.

    Returns:
      A summary: ``step`` (steps done), ``skipped``, ``interrupted`` (a signal ended it),
      ``signal`` (its number, 0 if none), ``resumed_from`` (the restored step or None),
      ``train`` (the last logged train record),
      ``val`` (the last validation metrics, or None), ``first_val`` (those of the initial
      parameters, when ``val.at_start`` ran them), ``best_step``, ``first_step_s`` (the first
      step of this launch, compile included) and ``step_s`` (mean seconds per later step).
    """
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    cache = config.train.compilation_cache_dir
    runtime.enable_compilation_cache(None if cache == "default" else cache)
    is_main = jax.process_index() == 0
    _check_resumed_config(config, workdir)
    data = _run_data(config, workdir)
    mesh = training.make_mesh()
    batch_size, total = config.optim.batch_size, data.total_steps
    training.check_batch_size(batch_size, mesh)

    model = build_model(config.model)
    tx = training.make_optimizer(config.optim, data.steps_per_epoch)
    schedule = training.piecewise_schedule(config.optim.learning_rate, data.steps_per_epoch,
                                           config.optim.decay_epochs, config.optim.decay_factor)
    params_key, step_key, eval_key = (jax.random.fold_in(jax.random.key(config.seed), i) for i in range(3))
    manager = training.make_checkpoint_manager(workdir / "checkpoints", config.checkpoint)
    log = run_log.MetricsLog(workdir, enabled=is_main)
    state, data_step, resumed_from = _restore_or_start(config, model, tx, mesh, manager, log, params_key, data)
    if is_main:  # only now: the run goes on with this config (checked, restored or initialised)
        config_lib.save_json(config, workdir / "config.json")

    train_step = training.make_train_step(model, tx, config.loss, step_key, mesh, schedule=schedule, donate=False,
                                          xla_flags=config.train.xla_flags)
    eval_step, val_bs = None, config.val.batch_size or batch_size
    if data.val is not None and (config.val.every_steps or config.val.picture_every_steps):
        training.check_batch_size(val_bs, mesh)
        eval_step = training.make_eval_step(model, config.loss, eval_key, mesh, xla_flags=config.train.xla_flags)
    first_val = None
    if eval_step is not None and config.val.every_steps and config.val.at_start and resumed_from is None:
        first_val = _validate(state, eval_step, data.val, val_bs, mesh, config)
        log.write(dict(first_val, step=0, time=time.time()))

    step = int(jax.device_get(state.step))
    bar = tqdm(total=total, initial=step, desc="train", unit="step", dynamic_ncols=True,
               disable=not (is_main and config.train.progress))
    stop, meter = _StopRequest(), _StepMeter()
    pending: list[dict] = []
    last_train, last_val = None, None
    interrupted = failed = False
    iterator = _batches(data.train, batch_size, config, shuffle=True, seed=config.seed,
                        start_step=data_step) if step < total else None
    if is_main and step < total:
        tqdm.write("train: compiling the training step (the first step includes it)...", file=sys.stderr)
    try:
        while step < total:
            batch = training.global_batch(next(iterator), mesh)
            t0 = time.perf_counter()  # after the data: first_step_s is compile + one step
            state, m = train_step(state, batch)
            step, data_step = step + 1, data_step + 1
            meter.count()
            pending.append(m)
            if meter.first_step_s is None:
                jax.block_until_ready(m)
                meter.first(time.perf_counter() - t0)
                if is_main:
                    tqdm.write(f"train: compiled, and ran the first step, in {meter.first_step_s:.1f} s",
                               file=sys.stderr)
            bar.update(1)
            if _due(max(config.train.log_every_steps, 1), step, total):
                last_train = _train_record(pending, meter, step, data.steps_per_epoch, batch_size)
                pending = []
                log.write(last_train)
                bar.set_postfix(loss=f"{last_train['train/loss']:.4g}",
                                samples_s=f"{last_train.get('samples_per_s', float('nan')):.3g}")
            validated = eval_step is not None and _due(config.val.every_steps, step, total)
            if validated:
                last_val = _validate(state, eval_step, data.val, val_bs, mesh, config)
                log.write(dict(last_val, step=step, time=time.time()))
                training.save_checkpoint(manager, state, data_step,
                                         metrics={k: v for k, v in last_val.items() if math.isfinite(v)})
                meter.restart()  # keep validation out of the throughput
            if eval_step is not None and _due(config.val.picture_every_steps, step, total):
                _pictures(state, eval_step, data.val, val_bs, mesh, config, workdir / "pictures", step)
                meter.restart()
            if not validated and (_due(config.checkpoint.every_steps, step, total) or step == total):
                training.save_checkpoint(manager, state, data_step)
            if stop.requested():
                interrupted = True
                break
    except KeyboardInterrupt:
        interrupted = True
    except Exception:
        # E.g. a data error: the state of the last step is still whole, keep it. (Not with several
        # processes: the others would wait for this one in the save's barrier.)
        failed = jax.process_count() == 1
        raise
    finally:
        if iterator is not None:
            iterator.close()
        stop.restore()
        if interrupted or failed:
            # Checkpoint first: writing to a broken terminal (the bar) must not cost the state.
            step = int(jax.device_get(state.step))
            try:
                training.save_checkpoint(manager, state, step)
            except Exception as e:  # noqa: BLE001 - report, and let the original error surface
                print(f"could not save a checkpoint at step {step}: {e}", file=sys.stderr)
            log.write({"event": "interrupted" if interrupted else "failed", "step": step, "signal": stop.signum})
        manager.wait_until_finished()
        best = manager.best_step()
        manager.close()
        training.empty_trash(workdir / "checkpoints")
        try:
            bar.close()
        except OSError:
            pass
    if not interrupted:
        log.write({"event": "end", "step": step})
    log.close()
    return {"step": step, "skipped": int(jax.device_get(state.skipped)), "interrupted": interrupted,
            "signal": stop.signum, "resumed_from": resumed_from, "train": last_train, "val": last_val,
            "first_val": first_val, "best_step": best, "first_step_s": meter.first_step_s, "step_s": meter.step_s}


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    """CLI; see the module docstring. Exit status 0 when done, 128 + signal when interrupted."""
    parser = argparse.ArgumentParser(description="Train DS-PMNet (resumes from WORKDIR's latest checkpoint).")
    parser.add_argument("--config", required=True, help="a config file with get_config(), e.g. configs/dtu.py")
    parser.add_argument("--workdir", required=True, help="checkpoints, logs, pictures and config.json go here")
    parser.add_argument("overrides", nargs="*", help="dotted.path=value config overrides")
    parser.add_argument("--coordinator_address", default=None, help="HOST:PORT of process 0 (multi-host)")
    parser.add_argument("--num_processes", type=int, default=None)
    parser.add_argument("--process_id", type=int, default=None)
    parser.add_argument("--distributed_auto", action="store_true",
                        help="jax.distributed.initialize() with cluster auto-detection (SLURM, TPU pods, ...)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    quiet.silence_unactionable_warnings()
    try:
        io.check_output_folder(args.workdir, "--workdir")
        overrides = list(args.overrides) + (["train.progress=False"] if args.no_progress else [])
        cfg = config_lib.load_config(args.config, overrides)
        if isinstance(cfg, ExperimentConfig):
            if cfg.train.reuse_heap_memory:
                runtime.reuse_heap_memory()  # before JAX starts its threads
            runtime.add_xla_flags(cfg.train.xla_flags)  # before anything starts JAX's backend
        training.initialize_distributed(args.coordinator_address, args.num_processes, args.process_id,
                                        auto=args.distributed_auto)
    except ValueError as e:
        parser.error(str(e))
    if not isinstance(cfg, ExperimentConfig):
        parser.error(f"{args.config}: get_config() must return an ExperimentConfig, got {type(cfg).__name__}")
    try:
        summary = train_and_evaluate(cfg, args.workdir)
    except ValueError as e:  # bad data or config: the message names the file; no traceback needed
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    if jax.process_index() == 0:
        short = {k: summary[k] for k in ("step", "skipped", "interrupted", "resumed_from", "best_step",
                                          "first_step_s", "step_s")}
        print(json.dumps(short), file=sys.stderr)
    if summary["interrupted"]:
        return 128 + (summary.get("signal") or signal.SIGINT)
    return 0


if __name__ == "__main__":
    huge_pages.restart()  # glibc reads the tunable at process start
    sys.exit(main())
