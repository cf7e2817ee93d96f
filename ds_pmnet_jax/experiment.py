"""The experiment (training run) config: frozen dataclasses, one section per concern.

A config file in ``configs/`` returns an :class:`ExperimentConfig` from ``get_config()``;
``python train.py --config FILE --workdir DIR key=value ...`` applies dotted overrides
(``optim.learning_rate=5e-4``, ``train.num_steps=20``, ``model.propagation=fixed``) with
:func:`ds_pmnet_jax.config.load_config`, and the run writes the resolved config to
``DIR/config.json`` (:func:`ds_pmnet_jax.config.save_json`).

Units: learning rates per step; epochs count passes over the training set (``steps_per_epoch =
len(train set) // optim.batch_size``, the last incomplete batch of an epoch is dropped); step
counts are global optimiser steps; depth thresholds are in the dataset's depth units.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig

__all__ = [
    "SyntheticConfig",
    "DataConfig",
    "OptimConfig",
    "LossConfig",
    "CheckpointConfig",
    "ValConfig",
    "TrainConfig",
    "ExperimentConfig",
    "DATA_KINDS",
]

DATA_KINDS = ("synthetic", "dtu", "blendedmvs", "folder")


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Procedural scenes (``ds_pmnet_jax.data.synthetic``) generated into the workdir.

    Attributes:
      num_train_scenes, num_val_scenes: scene counts; every view of a scene is a reference, so a
        scene gives ``num_views`` samples.
      seed: generator seed; the validation scenes use ``seed + 1`` so they never repeat a
        training scene.
      height, width: rendered size (multiples of 8).
      num_views: cameras rendered per scene (at least ``DataConfig.num_views``).
      fov_x_deg, camera_distance, view_spacing_deg: the rig (``data.synthetic.SceneConfig``);
        with the image size they set how many pixels a reference pixel's epipolar segment
        spans over the depth range (``geometry.epipolar_segment_lengths``).
      exposure_jitter, noise_std, supersample: per-view exposure change, image noise and
        anti-aliasing rays (``SceneConfig``).
    """

    num_train_scenes: int = 24
    num_val_scenes: int = 2
    seed: int = 0
    height: int = 128
    width: int = 160
    num_views: int = 5
    fov_x_deg: float = 50.0
    camera_distance: float = 4.0
    view_spacing_deg: float = 5.0
    exposure_jitter: float = 0.0
    noise_std: float = 0.0
    supersample: int = 2

    def scene_config(self):
        """The generator's ``SceneConfig`` (the per-scene seed is set by ``make_dataset``)."""
        from ds_pmnet_jax.data.synthetic import SceneConfig

        return SceneConfig(height=self.height, width=self.width, num_views=self.num_views, fov_x_deg=self.fov_x_deg,
                           camera_distance=self.camera_distance, view_spacing_deg=self.view_spacing_deg,
                           exposure_jitter=self.exposure_jitter, noise_std=self.noise_std,
                           supersample=self.supersample)

    def __post_init__(self):
        if self.num_train_scenes < 1 or self.num_val_scenes < 0:
            raise ValueError(f"SyntheticConfig: need >= 1 training scene and >= 0 validation scenes, got "
                             f"{self.num_train_scenes}, {self.num_val_scenes}")
        if self.num_views < 2:
            raise ValueError(f"SyntheticConfig.num_views must be >= 2, got {self.num_views}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the samples come from. (Checks that involve two fields, e.g. height and width, are
    made when the data sets are built, so dotted overrides can be given in any order.)

    Attributes:
      kind: ``"synthetic"`` (generated into ``WORKDIR/data`` unless ``root`` is given),
        ``"dtu"`` (``DTUTrainDataset``), ``"blendedmvs"`` (``BlendedMVSDataset``) or
        ``"folder"`` (``TestFolderDataset``: the MVSNet test layout with ``depth_gt/``).
      root: the dataset root ("" for synthetic: ``WORKDIR/data``).
      train_list, val_list: scan / scene list files (one name per line). For ``folder`` an empty
        train list means every scene folder under ``root``; an empty ``val_list`` means no
        validation (except for synthetic data, which has its own validation scenes).
      val_root: root of the validation scenes when they live elsewhere ("" = ``root``).
      train_view_ids, val_view_ids: ``folder`` only: the view ids of the training and of the
        validation samples (``"0-59"``, ``"65-83"``; references and sources both, see
        ``layouts.TestFolderDataset``); "" = every view. A ``val_view_ids`` turns validation on.
      num_views: V, reference included.
      height, width: resize every view to this size (None: the native size, cropped to a
        multiple of 8).
      random_subset: draw the V-1 sources of each sample from its ``random_subset_top_k`` best
        pair.txt sources (seeded by the experiment seed and the sample index) instead of the
        best V-1.
      light_idx, val_light_idx: DTU lighting of the training / validation samples, 0..6 or
        ``"all"`` (seven samples per view).
      dtu_cams_dir, dtu_depth_source: ``DTUTrainDataset`` options.
      depth_line: how a two-number cam depth line is read, for every data set built (the layouts'
        ``depth_line``, ``io.read_cam``'s ``convention``): ``"auto"`` (``DEPTH_MIN DEPTH_MAX``; a
        second number not above the first stops with an error naming the file and both readings),
        ``"min_max"``, or ``"min_interval"`` (``DEPTH_MIN DEPTH_INTERVAL``, e.g. MVSNet's DTU
        ``Cameras``: ``425 2.5``). 3- and 4-number lines read the same under ``auto``.
      blendedmvs_masked: read BlendedMVS's ``*_masked.jpg`` images.
      use_object_mask: AND the layout's object mask (DTU ``depth_visual``) into the loss mask.
      num_workers: loader threads per batch; prefetch: batches prepared ahead.
      synthetic: the generator settings (``kind == "synthetic"``).
    """

    kind: str = "synthetic"
    root: str = ""
    train_list: str = ""
    val_list: str = ""
    val_root: str = ""
    train_view_ids: str = ""
    val_view_ids: str = ""
    num_views: int = 3
    height: Any = None
    width: Any = None
    random_subset: bool = False
    random_subset_top_k: int = 10
    light_idx: Any = 3
    val_light_idx: Any = 3
    dtu_cams_dir: str = "Cameras"
    dtu_depth_source: str = "auto"
    depth_line: str = "auto"
    blendedmvs_masked: bool = False
    use_object_mask: bool = True
    num_workers: int = 2
    prefetch: int = 2
    synthetic: SyntheticConfig = SyntheticConfig()

    def __post_init__(self):
        if self.kind not in DATA_KINDS:
            raise ValueError(f"DataConfig.kind must be one of {DATA_KINDS}, got {self.kind!r}")
        if self.num_views < 2:
            raise ValueError(f"DataConfig.num_views must be >= 2 (a reference and a source), got {self.num_views}")
        depth_lines = ("auto", "min_max", "min_interval")  # io.DEPTH_LINE_CONVENTIONS (no cv2 import here)
        if self.depth_line not in depth_lines:
            raise ValueError(f"DataConfig.depth_line must be one of {depth_lines}, got {self.depth_line!r}")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Adam with a piecewise-constant schedule, a separate initial rate for the matcher.

    Attributes:
      batch_size: the global batch (split over every device of every process).
      learning_rate: initial rate of every parameter outside the matcher.
      matcher_learning_rate: initial rate of the probabilistic matcher (the parameter subtrees
        whose top-level name starts with ``matcher_prefix``: ``matcher1`` .. ``matcher4``).
      plane_indicator_learning_rate: initial rate of the Plane Indicator (the top-level
        ``plane_indicator`` subtree); 0 gives it ``learning_rate`` without a partition of its own,
        so the optimiser state is laid out as without this field.
      epochs: the schedule's length in epochs (and the run's, unless ``train.num_steps`` is set).
      decay_epochs, decay_factor: both rates are multiplied by ``decay_factor`` at the start of
        each listed epoch (0-based: 5 means after five full epochs).
      b1, b2, adam_eps: Adam's moment decays and epsilon (``adam_eps`` was called ``eps``
        before, see ``RENAMED``).
      clip_global_norm: clip the gradient to this global norm first (0 = no clipping).
    """

    batch_size: int = 2
    learning_rate: float = 1e-3
    matcher_learning_rate: float = 1e-5
    matcher_prefix: str = "matcher"
    plane_indicator_learning_rate: float = 0.0
    epochs: int = 16
    decay_epochs: tuple = (5, 9, 13)
    decay_factor: float = 0.2
    b1: float = 0.9
    b2: float = 0.999
    adam_eps: float = 1e-8
    clip_global_norm: float = 0.0

    # Old field names still read from saved configs and overrides (ds_pmnet_jax.config).
    RENAMED: ClassVar[dict] = {"eps": "adam_eps"}

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"OptimConfig.batch_size must be >= 1, got {self.batch_size}")
        if self.epochs < 1:
            raise ValueError(f"OptimConfig.epochs must be >= 1, got {self.epochs}")
        if list(self.decay_epochs) != sorted(set(self.decay_epochs)):
            raise ValueError(f"OptimConfig.decay_epochs must be increasing, got {self.decay_epochs}")
        if self.plane_indicator_learning_rate < 0:
            raise ValueError("OptimConfig.plane_indicator_learning_rate must be >= 0 (0: learning_rate), got "
                             f"{self.plane_indicator_learning_rate}")
        if self.clip_global_norm < 0:
            raise ValueError(f"OptimConfig.clip_global_norm must be >= 0, got {self.clip_global_norm}")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """``L = lambda_depth L_depth + lambda_nll L_NLL`` (docs/design.md §7); sigma1 is the model's.

    Attributes:
      lambda_depth, lambda_nll: the weights.
      depth_units: the unit of ``L_depth``'s errors (``ds_pmnet_jax.losses``): ``"range"``
        (``(d_max - d_min) / depth_range_reference`` per sample, so the loss does not depend on
        the data's depth unit) or ``"dataset"`` (the data's unit, the paper as printed).
      depth_range_reference: how many ``L_depth`` units one sample's depth range holds; 477.5
        is DTU's training range in mm, so that DTU in mm keeps the paper's figures.
    """

    lambda_depth: float = 1.0
    lambda_nll: float = 1.0
    depth_units: str = "range"
    depth_range_reference: float = 477.5

    def __post_init__(self):
        if self.depth_units not in ("range", "dataset"):
            raise ValueError(f"LossConfig.depth_units must be 'range' or 'dataset', got {self.depth_units!r}")
        if not self.depth_range_reference > 0:
            raise ValueError(f"LossConfig.depth_range_reference must be > 0, got {self.depth_range_reference}")


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    """Orbax checkpoints under ``WORKDIR/checkpoints``.

    Attributes:
      every_steps: save every this many steps (and at the end, and on SIGTERM / Ctrl-C).
      keep: keep the latest this many checkpoints ...
      keep_best: ... plus the best one by ``best_metric`` among the validated steps.
      best_metric: a key of the validation metrics (``val/mae``, ``val/loss``, ``val/abs<2`` ...).
      best_mode: ``"min"`` or ``"max"``.
      async_save: write in a background thread (the step loop goes on meanwhile).
    """

    every_steps: int = 1000
    keep: int = 3
    keep_best: bool = True
    best_metric: str = "val/mae"
    best_mode: str = "min"
    async_save: bool = True

    def __post_init__(self):
        if self.every_steps < 1 or self.keep < 1:
            raise ValueError(f"CheckpointConfig: every_steps and keep must be >= 1, got {self.every_steps}, "
                             f"{self.keep}")
        if self.best_mode not in ("min", "max"):
            raise ValueError(f"CheckpointConfig.best_mode must be 'min' or 'max', got {self.best_mode!r}")


@dataclasses.dataclass(frozen=True)
class ValConfig:
    """The validation pass and the pictures.

    Attributes:
      every_steps: validate every this many steps (and at the end); 0 = never.
      num_samples: validate on the first this many validation samples (0 = all).
      batch_size: validation batch (0 = ``optim.batch_size``); the last batch is padded.
      abs_thresholds, rel_thresholds: thresholds of ``metrics.depth_metrics`` (depth units;
        fractions of the depth).
      picture_every_steps: write depth / error / uncertainty PNGs of one fixed validation
        sample every this many steps (0 = never).
      picture_index: which validation sample.
      error_max: full scale of the error picture in depth units (0 = 2 % of the depth range).
      at_start: on a fresh start (not a resume), also validate the initial parameters at step 0,
        so the log holds the before-and-after figures of the run.
    """

    every_steps: int = 1000
    num_samples: int = 0
    batch_size: int = 0
    abs_thresholds: tuple = ()
    rel_thresholds: tuple = (0.01, 0.02, 0.05)
    picture_every_steps: int = 1000
    picture_index: int = 0
    error_max: float = 0.0
    at_start: bool = True


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The loop.

    Attributes:
      num_steps: stop after this many global steps (0 = ``optim.epochs`` epochs).
      log_every_steps: JSONL / TensorBoard / progress-bar interval.
      progress: show a tqdm bar (process 0 only).
      init_from: a checkpoint (an export or a training workdir, read by
        ``ds_pmnet_jax.checkpoints.load_variables``) whose params and batch_stats start a new
        run (fine-tuning). Ignored when the workdir already has a checkpoint (resume wins).
      compilation_cache_dir: the persistent JAX compilation cache, so a restarted run does not
        compile again: ``"default"`` (``$DS_PMNET_CACHE_DIR`` or
        ``~/.cache/ds_pmnet_jax/jax_compilation_cache``, ``runtime.enable_compilation_cache``),
        a folder, or "" (none).
      init_modules: load only these top-level modules of ``init_from`` (e.g. ``("feature",)``
        to start the PatchmatchNet port from the official feature trunk alone, as DS-PMNet is);
        empty: everything (exactly, for a checkpoint of the same model; what matches by path and
        shape, for another model).
      xla_flags: XLA options for the training process, space-separated, added to ``XLA_FLAGS``
        before JAX starts (``runtime.add_xla_flags``: one the user set in ``XLA_FLAGS`` wins, one
        this jaxlib does not know is skipped). ``train.train_and_evaluate`` also compiles them
        into its training and evaluation steps (``make_train_step``'s ``xla_flags``), so called
        where JAX already runs (a notebook) its steps compile as in ``train.py``'s process,
        where they add nothing. The default turns off XLA:CPU's YNNPACK fusions, whose
        elementwise-and-reduce kernels are slow on the gradients' small-channel volumes; ""
        keeps XLA's defaults. The computed function does not change.
      reuse_heap_memory: set glibc's malloc, first thing, so each step reuses the memory the
        step before it freed instead of faulting its temporaries in from the kernel again
        (``runtime.reuse_heap_memory``). The computed function does not change. Off by
        default: the benchmark's step ran 1.13x faster with it, but in whole ``train.py`` runs
        the step time was not clearly better and the peak RSS grew by 2 GiB, and its one arena
        slows XLA's multi-threaded compile (README, training-step benchmark).
      allow_config_change: resume a workdir whose ``config.json`` has other ``model`` or
        ``data`` settings (data loading's ``num_workers`` and ``prefetch`` aside), e.g. more
        training scenes; the checkpoint must still restore into the new model. Without it such
        a resume is an error listing the keys, and ``config.json`` is left as it was. To
        fine-tune from a workdir's weights with another model or data, start a new workdir with
        ``train.init_from=OLD_WORKDIR`` instead.
    """

    num_steps: int = 0
    log_every_steps: int = 10
    progress: bool = True
    init_from: str = ""
    compilation_cache_dir: str = "default"
    init_modules: tuple = ()
    xla_flags: str = "--xla_cpu_experimental_ynn_fusion_type="
    reuse_heap_memory: bool = False
    allow_config_change: bool = False


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """A whole training run. ``seed`` is the one base seed: the initial parameters, the per-step
    PRNG keys (``fold_in(key, step)``) and the data order all derive from it."""

    model: DSPMNetConfig = DSPMNetConfig()
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    checkpoint: CheckpointConfig = CheckpointConfig()
    val: ValConfig = ValConfig()
    train: TrainConfig = TrainConfig()
    seed: int = 0
