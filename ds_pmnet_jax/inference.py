"""Model-agnostic inference: one scene folder -> depth, confidence (and uncertainty) maps on disk.

:func:`make_predict_fn` turns a model config into ``predict(variables, images, K, E, depth_range,
key) -> dict``; :func:`infer_scene` runs it over every reference view of a scene in the MVSNet
test layout (``images/``, ``cams/``, ``pair.txt``, optional ``depth_gt/`` and ``masks/``; see
:class:`ds_pmnet_jax.data.layouts.TestFolderDataset`) and writes, per view ``id``::

    depth_est/{id:08d}.pfm        [H, W] float32 depth, dataset units (mm for DTU), camera z
    confidence/{id:08d}.pfm       [H, W] float32 in [0, 1]
    uncertainty/{id:08d}.pfm      [H, W] float32, when the model gives one
    cams/{id:08d}_cam.txt         K for the depth map's resolution, E world->camera, depth range
    images/{id:08d}.png           the reference image as fed to the network (uint8 RGB, [H, W, 3])
    masks/{id:08d}.png            the scene's object mask at that resolution, when it has one
    made_by/{id:08d}.json         with ``made_by`` given: the settings that made the view's maps
                                  and the SHA-256 of every input file they read (written last)
    pictures/{depth,confidence,uncertainty,flow,error}/{id:08d}.png   colour pictures (viz.py);
                                  error only where depth_gt/ holds a readable map

``cams/`` and ``images/`` make the output folder self-contained for fusion (as the official
PatchmatchNet eval.py does). Views are read by :class:`ds_pmnet_jax.data.layouts.SceneReader`,
with TestFolderDataset's functions (the same resize / centre-crop rules, the reference plus the
first ``num_views - 1`` pair.txt sources), and with failure isolation: an unreadable source view
is replaced by the next listed one (noted in the report); a view whose own image, camera or
object mask is unusable, or whose forward fails, is reported with the file and the message, and
the run goes on; a damaged ``depth_gt`` map is reported and only the GT-dependent outputs are
left out.

Resumable: a view whose network outputs (PFMs, cam, image) all exist is not run again; missing
pictures of such a view are rendered from the files on disk, without a forward. With
``made_by`` (what evaluate.py passes), a view is done only when its record says it was made with
the same settings from the same input files: one without a record is computed again, and one
made otherwise is an error (:func:`outputs_made_otherwise` finds them before anything runs).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ds_pmnet_jax import config as config_lib
from ds_pmnet_jax import program_cache, runtime, viz
from ds_pmnet_jax.data import io, layouts, resizing
from ds_pmnet_jax.data.layouts import SceneReader, ViewError
from ds_pmnet_jax.models.ds_pmnet import DSPMNet, DSPMNetConfig
from ds_pmnet_jax.models.inputs import INIT_COMPILER_OPTIONS, init_compiler_options, placeholder_inputs
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNet, PatchmatchNetConfig
from ds_pmnet_jax.runtime import known_compiler_options

__all__ = [
    "Predictor",
    "make_predict_fn",
    "init_variables",
    "ViewFailure",
    "ViewError",
    "SceneReport",
    "SceneReader",
    "infer_scene",
    "flow_picture",
    "view_output_paths",
    "weights_digest",
    "record_differences",
    "outputs_made_otherwise",
]



# ---------------------------------------------------------------------------------------------
# Model dispatch
# ---------------------------------------------------------------------------------------------


def _patchmatchnet_forward(variables, images, K, E, depth_range, key, *, model_config):
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        out = PatchmatchNet(model_config).apply(variables, images, K, E, depth_range, key=key)
    else:  # the initial uniform draw itself (e.g. torch_rng.OfficialEvalDraws)
        out = PatchmatchNet(model_config).apply(variables, images, K, E, depth_range, rand_init=key)
    return {"depth": out["depth"], "confidence": out["confidence"]}


def _ds_pmnet_forward(variables, images, K, E, depth_range, key, *, model_config):
    out = DSPMNet(model_config).apply(variables, images, K, E, depth_range, key=key)
    return {k: out[k] for k in ("depth", "confidence", "uncertainty", "flow", "mixture_confidence")}


@functools.cache
def _jit_forward(forward, options: tuple):
    """``forward`` jitted with the config static and the compile options ``options`` (sorted
    ``(name, value)`` pairs). Memoised, so every predictor with the same options shares one jit,
    and JAX's own cache then compiles once per (config, input shapes) for the whole process.
    compiler_options apply only to a top-level jit: a predictor called inside another jit (an
    export, a user's own jit) must call ``Predictor.forward`` instead."""
    return jax.jit(forward, static_argnames=("model_config",), compiler_options=dict(options) or None)


@dataclasses.dataclass(frozen=True)
class _Model:
    forward: Callable  # (variables, images, K, E, depth_range, key, *, model_config) -> dict
    outputs: tuple[str, ...]  # the maps infer_scene writes
    compiler_options: dict  # XLA:CPU options of the forward (jax.jit's compiler_options)


# One entry per model config type. The XLA options differ by model because the two forwards are
# different work: the port's is elementwise and gather work on full cost volumes, which
# YNNPACK's fusions run slowly and which the concurrency-optimised scheduler keeps live several
# volumes at a time; XLA's MLIR fusion emitters hold far more memory while they compile it than
# the classic loop emitters do, and their loops are no faster on it. DS-PMNet's forward was
# laid out (one view at a time, row windows) under XLA's defaults, and the memory-minimising
# scheduler gives it more temporaries, not fewer; but its reductions and elementwise work (the
# softmax and expectation over the hypotheses, say) run faster as XLA's own loops than as
# YNNPACK fusions, so it keeps YNNPACK for its convolutions alone.
# benchmarks/bench_vs_official.py measures both models' settings against XLA's defaults (its
# ``*_xla_defaults`` models).
_MODELS = {
    "PatchmatchNetConfig": _Model(_patchmatchnet_forward, ("depth", "confidence"),
                                  {"xla_cpu_experimental_ynn_fusion_type": "",
                                   "xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED",
                                   "xla_cpu_use_fusion_emitters": False}),
    "DSPMNetConfig": _Model(_ds_pmnet_forward, ("depth", "confidence", "uncertainty", "flow"),
                            {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"}),
}
# Each model's own XLA options, by config type name (a view of _MODELS; compile options apply
# to the jitted forward alone, not to the process).
MODEL_COMPILER_OPTIONS = {kind: model.compiler_options for kind, model in _MODELS.items()}


# File key -> the stored program jitted with its options: like JAX's own jit cache, one per
# process, so every predictor of this process that runs a program shares its executable.
STORED_RUNS: dict[str, Callable] = {}


def compile_ahead(run: Callable, args):
    """``run``'s program for ``args``, compiled through the jit a call of ``run`` goes through
    (a jit, or a ``functools.partial`` of one: its ``func`` with its keywords), so a call with
    ``args`` afterwards finds the executable in JAX's caches. Returns the ``jax.stages.Compiled``,
    or None for a plain function (a test's stand-in), which has nothing to compile."""
    jitted, kwargs = (run.func, run.keywords) if isinstance(run, functools.partial) else (run, {})
    if not hasattr(jitted, "lower"):
        return None
    return jitted.lower(*args, **kwargs).compile()


@dataclasses.dataclass(frozen=True)
class Predictor:
    """``predict(variables, images, K, E, depth_range, key) -> dict`` for one model config.

    Call with ``images [B, V, H, W, 3]`` float32 RGB in [0, 1] (view 0 the reference), ``K
    [B, V, 3, 3]``, ``E [B, V, 4, 4]``, ``depth_range [B, 2]`` and a PRNG key (PatchmatchNet also
    takes its initial uniform draw ``[B, 48, H/8, W/8]`` in place of the key). The dict always holds
    ``depth [B, H, W]`` (camera z, units of ``depth_range``) and ``confidence [B, H, W]``; the
    names in ``outputs`` beyond those may add ``uncertainty [B, H, W]`` and ``flow [B, M, h, w,
    2]`` (plane flow in pixels of its level). DS-PMNet's dict also holds ``mixture_confidence
    [B, H, W]``, the predicted ``P(|z - mu| < R2)`` at the finest level (not written to disk).

    Calling it runs ``fn``, jitted with ``compiler_options`` (the model's XLA options, see
    :data:`MODEL_COMPILER_OPTIONS`). XLA takes compile options only at the top-level jit, so to
    use the forward inside a jit or an export of your own, wrap ``forward`` and pass
    ``compiler_options`` to that outer ``jax.jit``.

    With ``program_dir`` (a folder), a call for a new input signature first looks there for
    the forward traced and lowered before (``program_cache.load_or_export``, keyed on the model
    config, the options, the signature, the JAX version and this package's source) and runs
    that, so a later process skips tracing and lowering; it computes what ``fn`` computes. After
    writing a new program it prunes the folder to ``program_max_bytes`` (the programs used least
    recently go first; None: never).

    The first call for an input signature compiles before it runs, and hands the memory the
    compiler freed back to the OS (:func:`runtime.release_freed_memory`), so the process's peak
    is the larger of the compile's and the forward's, not their sum.
    """

    model_config: Any
    outputs: tuple[str, ...]
    fn: Callable  # jitted, with compiler_options: call it at the top level (not inside a jit)
    # The same function, not jitted, to compose into a jit or an export of your own (None for a
    # predictor that is only called, such as a test's stand-in).
    forward: Callable | None = None
    compiler_options: dict = dataclasses.field(default_factory=dict, compare=False)
    # Input shapes this predictor has compiled for (to say "compiling..." before a new one). It is
    # the predictor's own record: a second predictor for the same model in one process says
    # "compiling" for a shape that jit's in-memory cache already holds (evaluate.py makes one).
    shapes_seen: set = dataclasses.field(default_factory=set, compare=False, repr=False)
    program_dir: pathlib.Path | None = None
    program_max_bytes: int | None = None
    # Input signature -> the compiled program this predictor runs for it (fn, or a stored one).
    runs: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)
    # File keys of the programs this predictor read back from program_dir (not traced here).
    programs_loaded: set = dataclasses.field(default_factory=set, compare=False, repr=False)

    def __call__(self, variables, images, K, E, depth_range, key) -> dict:
        args = (variables, images, K, E, depth_range, key)
        sig = program_cache.signature_parts(args)
        run = self.runs.get(sig)
        if run is None:
            run = self.runs[sig] = self._compiled(args)
        return run(*args)

    def _compiled(self, args) -> Callable:
        """The program for ``args``' signature, compiled (``fn``, or with ``program_dir`` the
        stored program), with the compiler's freed memory handed back before it first runs."""
        if self.program_dir is None or self.forward is None:
            run = self.fn
        else:
            file_key = program_cache.program_key(
                f"inference.{type(self.model_config).__name__}",
                {"model_config": self.model_config, "compiler_options": self.compiler_options}, args)
            if file_key not in STORED_RUNS:
                exported, loaded = program_cache.load_or_export(self.program_dir, file_key, self.forward, args,
                                                                max_bytes=self.program_max_bytes)
                if loaded:
                    self.programs_loaded.add(file_key)
                STORED_RUNS[file_key] = jax.jit(exported.call, compiler_options=self.compiler_options or None)
            run = STORED_RUNS[file_key]
        if compile_ahead(run, args) is not None:
            runtime.release_freed_memory()
        return run

    def compiles_for(self, images) -> bool:
        """Whether a call with ``images`` of this shape will compile first (and records it)."""
        shape = tuple(np.shape(images))
        new = shape not in self.shapes_seen
        self.shapes_seen.add(shape)
        return new


def make_predict_fn(model_config, compiler_options: dict | None = None, *,
                    program_dir: str | os.PathLike | None = None,
                    program_max_bytes: int | None = None) -> Predictor:
    """The jitted forward of the model that ``model_config`` describes (see :class:`Predictor`).

    Dispatches on the config type: ``PatchmatchNetConfig`` (depth, confidence) and
    ``DSPMNetConfig`` (depth, confidence, uncertainty E[sigma2], plane flow at full size).

    Args:
      model_config: the model.
      compiler_options: XLA compile options of the forward (``jax.jit``'s ``compiler_options``,
        e.g. ``{"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}``); None: the model's
        own, :data:`MODEL_COMPILER_OPTIONS` (less any this jaxlib does not know, with a
        warning); ``{}``: XLA's defaults. An option given here that this jaxlib does not know
        fails at the first call, naming it.
      program_dir: a folder of traced programs (see :class:`Predictor`), e.g.
        ``runtime.program_cache_dir()``; None traces in every process.
      program_max_bytes: the size limit of ``program_dir`` (``program_cache.prune``); None:
        ``runtime.program_cache_max_bytes()`` (``$DS_PMNET_PROGRAMS_MAX_MIB``, default 1 GiB).
    """
    kind = type(model_config).__name__
    if kind not in _MODELS:
        raise ValueError(f"no inference for model config type {kind}")
    if compiler_options is None:
        options = known_compiler_options(_MODELS[kind].compiler_options)
    else:
        options = dict(compiler_options)  # the caller's: an unknown one fails at the first call
    model = _MODELS[kind]
    jitted = _jit_forward(model.forward, tuple(sorted(options.items())))
    if program_dir is None:
        program_max_bytes = None  # nothing is stored, so no limit is read
    elif program_max_bytes is None:
        program_max_bytes = runtime.program_cache_max_bytes()
    return Predictor(model_config, model.outputs, functools.partial(jitted, model_config=model_config),
                     functools.partial(model.forward, model_config=model_config), options,
                     program_dir=None if program_dir is None else pathlib.Path(program_dir),
                     program_max_bytes=None if program_max_bytes is None else int(program_max_bytes))


def _init_model(init_key, draw_key, *, model_config):
    model = PatchmatchNet(model_config) if isinstance(model_config, PatchmatchNetConfig) else DSPMNet(model_config)
    variables = model.init(init_key, *placeholder_inputs(1, 2, 16, 16), key=draw_key)
    return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


@functools.cache
def _jit_init(top_level: bool):
    """:func:`_init_model` jitted, with ``INIT_COMPILER_OPTIONS`` where it is the top-level jit."""
    return jax.jit(_init_model, static_argnames=("model_config",),
                   compiler_options=INIT_COMPILER_OPTIONS if top_level else None)


def init_variables(model_config, key: jax.Array) -> dict:
    """Randomly initialised ``{"params", "batch_stats"}`` for ``model_config`` (``--init random``).

    The model's own initialisers (``model.init``), on a tiny 2-view 16x16 input (parameter shapes
    do not depend on the input size). ``init`` traces the forward once per config and process;
    XLA removes it and compiles the draws, with ``models.inputs.INIT_COMPILER_OPTIONS``.
    """
    if isinstance(model_config, (PatchmatchNetConfig, DSPMNetConfig)):
        init_key, draw_key = jax.random.split(key)
        return _jit_init(init_compiler_options(key) is not None)(init_key, draw_key, model_config=model_config)
    raise ValueError(f"no model for config type {type(model_config).__name__}")


# ---------------------------------------------------------------------------------------------
# Views that failed (the scene is read by layouts.SceneReader)
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ViewFailure:
    """A view that could not be (fully) processed.

    Attributes:
      view_id: the reference view id (None for a scene-level failure).
      stage: ``"load"`` (its image/camera/sources), ``"ground truth"`` (only GT outputs are
        missing), ``"inference"`` or ``"write"``.
      file: the file being read or written when it failed (the scene folder for a forward).
      message: the error message.
    """

    view_id: int | None
    stage: str
    file: str
    message: str

    def __str__(self) -> str:
        where = "scene" if self.view_id is None else f"view {self.view_id}"
        return f"{where} [{self.stage}] {self.file}: {self.message}"


# ---------------------------------------------------------------------------------------------
# Pictures and output files
# ---------------------------------------------------------------------------------------------


def flow_picture(flow: np.ndarray, columns: int | None = None) -> np.ndarray:
    """Plane-flow fields ``[M, h, w, 2]`` ``(dx, dy)`` as a grid of flow-wheel tiles.

    Tiles are row-major (field ``i`` at row ``i // columns``, column ``i % columns``; default
    ``ceil(sqrt(M))`` columns), all on the magnitude scale of the largest vector, so tiles compare;
    unused tiles are black. Returns ``uint8 [rows * h, columns * w, 3]``.
    """
    flow = np.asarray(flow, np.float64)
    if flow.ndim != 4 or flow.shape[-1] != 2:
        raise ValueError(f"flow must be [M, h, w, 2], got {flow.shape}")
    m, h, w, _ = flow.shape
    columns = columns or math.ceil(math.sqrt(m))
    rows = math.ceil(m / columns)
    max_norm = float(np.hypot(flow[..., 0], flow[..., 1]).max())
    out = np.zeros((rows * h, columns * w, 3), np.uint8)
    for i in range(m):
        r, c = divmod(i, columns)
        out[r * h : (r + 1) * h, c * w : (c + 1) * w] = viz.flow_to_color(flow[i], max_norm)
    return out


def view_output_paths(out_dir, view_id: int) -> dict[str, pathlib.Path]:
    """Where :func:`infer_scene` writes each output of ``view_id`` (keys: ``depth``,
    ``confidence``, ``uncertainty``, ``cam``, ``image``, ``mask``, ``record``, ``picture_<name>``)."""
    out = pathlib.Path(out_dir)
    name = f"{view_id:08d}"
    paths = {
        "depth": out / "depth_est" / f"{name}.pfm",
        "confidence": out / "confidence" / f"{name}.pfm",
        "uncertainty": out / "uncertainty" / f"{name}.pfm",
        "cam": out / "cams" / f"{name}_cam.txt",
        "image": out / "images" / f"{name}.png",
        "mask": out / "masks" / f"{name}.png",
        "record": out / "made_by" / f"{name}.json",
    }
    for picture in ("depth", "confidence", "uncertainty", "flow", "error"):
        paths[f"picture_{picture}"] = out / "pictures" / picture / f"{name}.png"
    return paths


def weights_digest(variables) -> str:
    """SHA-256 (hex) of a variables tree: every leaf's tree path, dtype, shape and bytes."""
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(variables)[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def _record(reader: SceneReader, sample: dict, made_by: dict) -> dict:
    """What :func:`record_differences` checks a rerun against: the settings, the pair.txt sources
    listed for the view, the views read, and the SHA-256 of each file read (relative to the scene)."""
    files = []
    for vid in (int(v) for v in sample["view_ids"]):
        files += [reader.scene_dir / reader.cams_dir / f"{vid:08d}_cam.txt", reader.image_path(vid)]
    ref = int(sample["ref_id"])
    if reader.mask_path(ref).is_file():
        files.append(reader.mask_path(ref))
    return {"settings": json.loads(json.dumps(made_by)), "listed_sources": reader.sources.get(ref, []),
            "view_ids": [int(v) for v in sample["view_ids"]],
            "inputs": {f.relative_to(reader.scene_dir).as_posix(): reader.file_digest(f) for f in dict.fromkeys(files)}}


def record_differences(reader: SceneReader, out_dir, view_id: int, made_by: dict) -> list[str] | None:
    """How the outputs of ``view_id`` in ``out_dir`` differ from what ``made_by`` would make of
    the scene's inputs now.

    Returns:
      None when the view has no readable record (outputs of an interrupted write, an older
      version, or a record damaged since);
      ``[]`` when the record matches; else one line per difference, naming the setting (dotted,
      e.g. ``model.propagation``) with its value then and now, or the input file that changed.
    """
    path = view_output_paths(out_dir, view_id)["record"]
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        # Settings recorded before a config field was renamed compare under the current names.
        then, inputs = config_lib.flatten(config_lib.upgrade(record["settings"])), dict(record["inputs"])
        listed = record["listed_sources"]
    except (OSError, ValueError, KeyError, TypeError):
        return None  # damaged by another program or a disk: like no record, the view is computed again
    now = config_lib.flatten(json.loads(json.dumps(made_by)))
    diffs = [f"{k}: {then.get(k, '(absent)')!r} then, {now.get(k, '(absent)')!r} now"
             for k in sorted(set(then) | set(now)) if then.get(k) != now.get(k)]
    if listed != reader.sources.get(view_id, []):
        diffs.append(f"pair.txt: sources {listed} then, {reader.sources.get(view_id, [])} now")
    for rel, digest in inputs.items():
        file = reader.scene_dir / rel
        if not file.is_file():
            diffs.append(f"{rel}: read then, gone now")
        elif reader.file_digest(file) != digest:
            diffs.append(f"{rel}: changed since")
    return diffs


def outputs_made_otherwise(reader: SceneReader, out_dir, made_by: dict) -> dict[str, list[int]]:
    """The done views of ``out_dir`` that ``made_by`` would not make again as they are, without
    running anything: ``{difference: [view ids]}`` (see :func:`record_differences`)."""
    found: dict[str, list[int]] = {}
    for vid in reader.view_ids:
        if not view_output_paths(out_dir, vid)["depth"].is_file():
            continue
        for line in record_differences(reader, out_dir, vid, made_by) or []:
            found.setdefault(line, []).append(vid)
    return found


def _network_files(paths: dict, outputs: tuple[str, ...], has_mask: bool) -> list[pathlib.Path]:
    keys = ["depth", "confidence", "cam", "image"] + (["uncertainty"] if "uncertainty" in outputs else [])
    return [paths[k] for k in keys] + ([paths["mask"]] if has_mask else [])


# ---------------------------------------------------------------------------------------------
# The scene loop
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SceneReport:
    """What :func:`infer_scene` did.

    Attributes:
      scene: scene name; out_dir: where its outputs are.
      inferred: views run through the network in this call (in order).
      skipped: views whose outputs already existed (no forward).
      failures: :class:`ViewFailure` per problem (a view may have a GT failure and still be done).
      notes: substitutions of unusable source views.
      seconds: wall time per inferred view (load + forward + write; the first includes compiling).
      forward_seconds: forward time per inferred view.
      pictures_rendered: views whose missing pictures were rendered from files (no forward).
    """

    scene: str
    out_dir: pathlib.Path
    inferred: list[int] = dataclasses.field(default_factory=list)
    skipped: list[int] = dataclasses.field(default_factory=list)
    failures: list[ViewFailure] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    seconds: dict[int, float] = dataclasses.field(default_factory=dict)
    forward_seconds: dict[int, float] = dataclasses.field(default_factory=dict)
    pictures_rendered: list[int] = dataclasses.field(default_factory=list)

    @property
    def num_inferred(self) -> int:
        return len(self.inferred)

    @property
    def done(self) -> list[int]:
        """Views with network outputs on disk (inferred now or before), sorted."""
        return sorted(self.inferred + self.skipped)

    @property
    def failed_views(self) -> list[int]:
        """Views without outputs (GT-only failures excluded)."""
        done = set(self.done)
        return sorted({f.view_id for f in self.failures if f.view_id is not None and f.view_id not in done})


def _reader_from(dataset_or_scene_dir, num_views, height, width) -> SceneReader:
    if isinstance(dataset_or_scene_dir, layouts.TestFolderDataset):
        ds = dataset_or_scene_dir
        if len(ds.scene_dirs) != 1:
            raise ValueError(f"infer_scene takes one scene; the dataset holds {sorted(ds.scene_dirs)}")
        if ds.random_subset_seed is not None:
            raise ValueError("infer_scene uses the best pair.txt sources; the dataset draws random subsets")
        for name, given, have in (("num_views", num_views, ds.num_views), ("height", height, ds.height),
                                  ("width", width, ds.width)):
            if given is not None and given != have:
                raise ValueError(f"{name}={given} differs from the dataset's {have}")
        return SceneReader(next(iter(ds.scene_dirs.values())), num_views=ds.num_views, height=ds.height,
                           width=ds.width, cams_dir=ds.cams_dir, images_dir=ds.images_dir,
                           num_depth=ds.num_depth, half_pixel=ds.half_pixel, multiple=ds.multiple,
                           depth_line=ds.depth_line)
    if isinstance(dataset_or_scene_dir, SceneReader):
        return dataset_or_scene_dir
    if num_views is None:
        raise ValueError("num_views is required with a scene folder")
    return SceneReader(dataset_or_scene_dir, num_views=num_views, height=height, width=width)


def _error_max(depth_range, error_max: float | None) -> float:
    return float(error_max) if error_max is not None else 0.02 * float(depth_range[1] - depth_range[0])


def _write_pictures(paths: dict, maps: dict, depth_range, sample: dict | None, error_max, only_missing: bool):
    """Colour pictures of one view; ``maps`` holds numpy ``depth``, ``confidence`` and maybe
    ``uncertainty`` / ``flow [M, h, w, 2]``; ``sample`` gives the GT for the error picture."""
    dmin, dmax = float(depth_range[0]), float(depth_range[1])
    todo = {
        "depth": lambda: viz.colorize_depth(maps["depth"], dmin, dmax),
        "confidence": lambda: viz.colorize_confidence(maps["confidence"]),
    }
    if "uncertainty" in maps:
        todo["uncertainty"] = lambda: viz.colorize_uncertainty(maps["uncertainty"])
    if "flow" in maps:
        todo["flow"] = lambda: flow_picture(maps["flow"])
    if sample is not None and sample["gt_error"] is None and sample["mask"].any():
        scale = _error_max(depth_range, error_max)
        todo["error"] = lambda: viz.colorize_error(maps["depth"] - sample["depth_gt"], scale,
                                                   valid=sample["mask"])
    written = []
    for name, make in todo.items():
        path = paths[f"picture_{name}"]
        if only_missing and path.is_file():
            continue
        rgb = make()
        io.write_atomically(path, lambda p, rgb=rgb: viz.save_png(p, rgb))
        written.append(name)
    return written


def _write_view(paths: dict, sample: dict, maps: dict, out_shape) -> None:
    """Network outputs, cam and image of one view (each file atomically)."""
    H, W = sample["images"].shape[1:3]
    h, w = out_shape
    K = np.asarray(sample["ref_K64"], np.float64)  # the cams as read, not float32-rounded
    E = np.asarray(sample["ref_E64"], np.float64)
    if (h, w) != (H, W):  # a model whose depth is coarser than its input: K for the depth map
        K = resizing.scale_intrinsics(K, w / W, h / H)
    image = sample["image_uint8"]
    if image.shape[:2] != (h, w):
        image = resizing.resize_views([image], K[None], None, h, w)[0][0]
    dmin, dmax = sample["ref_depth_range64"]
    io.write_atomically(paths["cam"], lambda p: io.write_cam(p, E, K, dmin, dmax))
    io.write_atomically(paths["image"], lambda p: io.write_image(p, image))
    if sample["object_mask"] is not None:
        m = sample["object_mask"]
        if m.shape != (h, w):
            m = resizing.resize_nearest(m, h, w)
        io.write_atomically(paths["mask"], lambda p: io.write_image(p, np.where(m, 255, 0).astype(np.uint8)))
    for name in ("uncertainty", "confidence", "depth"):  # depth last: the key file
        if name in maps:
            io.write_atomically(paths[name], lambda p, a=maps[name]: io.write_pfm(p, a))


def infer_scene(predict: Predictor, variables, dataset_or_scene_dir, *, num_views: int | None, height: int | None,
                width: int | None, key: jax.Array, out_dir, skip_existing: bool = True, progress: bool = True,
                pictures: bool = True, error_max: float | None = None,
                log: Callable[[str], None] | None = None,
                draws: Callable[[int, int, int], np.ndarray] | None = None,
                made_by: dict | None = None) -> SceneReport:
    """Run ``predict`` on every reference view of one scene and write the outputs (module doc).

    Args:
      predict: from :func:`make_predict_fn`.
      variables: the model's ``{"params", "batch_stats"}``.
      dataset_or_scene_dir: a scene folder, a one-scene ``TestFolderDataset`` (its view settings
        are used) or a :class:`SceneReader`.
      num_views, height, width: V and the input size (None: native size, centre-cropped to a
        multiple of 8); with a dataset, None or equal to its settings.
      key: base PRNG key; view ``id`` uses ``jax.random.fold_in(key, id)``, so a view's result
        does not depend on which other views run or in which order.
      out_dir: the scene's output folder.
      skip_existing: do not rerun views whose network outputs exist.
      progress: a tqdm bar over the views.
      pictures: write the colour pictures.
      error_max: the error picture's full scale, depth units (default 2 % of the depth range).
      log: receives one line per view (default: ``tqdm.write``).
      draws: PatchmatchNet only: ``draws(position, H, W)`` gives the view's initial uniform draw
        in place of the key, ``position`` being the view's index in ``pair.txt`` order (e.g.
        :class:`ds_pmnet_jax.torch_rng.OfficialEvalDraws`, the official run's torch stream).
      made_by: a JSON dict of everything besides the inputs that shapes the maps (settings,
        weights digest); each view then gets a record (module doc), and resuming checks it.

    Returns:
      :class:`SceneReport`.

    Raises:
      ValueError: an unreadable ``pair.txt``; with ``made_by`` and ``skip_existing``, a view
        whose outputs were made with other settings or from other inputs.
    """
    reader = _reader_from(dataset_or_scene_dir, num_views, height, width)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = log or tqdm.write
    report = SceneReport(reader.name, out_dir)
    variables = jax.device_put(variables)
    position = {int(ref): i for i, (ref, _) in enumerate(reader.pairs)}
    bar = tqdm(reader.view_ids, desc=reader.name, unit="view", disable=not progress)
    for vid in bar:
        paths = view_output_paths(out_dir, vid)
        has_mask = reader.mask_path(vid).is_file()
        files = _network_files(paths, predict.outputs, has_mask)
        if skip_existing and _outputs_kept(reader, out_dir, vid, paths, files, made_by, log):
            report.skipped.append(vid)
            if pictures:
                _render_missing_pictures(reader, vid, paths, predict.outputs, report, error_max)
            continue
        start = time.perf_counter()
        noted = len(report.notes)
        try:
            sample = reader.load(vid, report.notes)
        except ViewError as e:
            report.failures.append(ViewFailure(vid, "load", e.file, e.message))
            log(f"{reader.name} view {vid}: FAILED to load ({e.file}: {e.message})")
            continue
        finally:
            for note in report.notes[noted:]:  # a substituted source: said now, not only in report.json
                log(f"{reader.name} {note}")
        if sample["gt_error"] is not None:
            e = sample["gt_error"]
            report.failures.append(ViewFailure(vid, "ground truth", e.file, e.message))
        try:
            t0 = time.perf_counter()
            randomness = jax.random.fold_in(key, vid) if draws is None else \
                draws(position[vid], *sample["images"].shape[1:3])
            if predict.compiles_for(sample["images"][None]):
                v, h, w = sample["images"].shape[:3]
                log(f"{reader.name} view {vid}: compiling the model for {w}x{h} with {v} views...")
            out = predict(variables, sample["images"][None], sample["K"][None], sample["E"][None],
                          sample["depth_range"][None], randomness)
            maps = {k: np.asarray(v[0]) for k, v in out.items()}  # blocks until computed
            forward = time.perf_counter() - t0
        except Exception as e:  # a forward failure of one view must not stop the scene
            report.failures.append(ViewFailure(vid, "inference", os.fspath(reader.scene_dir),
                                               f"{type(e).__name__}: {e}"))
            log(f"{reader.name} view {vid}: FAILED in the forward ({type(e).__name__}: {e})")
            continue
        try:
            _write_view(paths, sample, maps, maps["depth"].shape)
            if made_by is not None:  # last: the record is what makes the view done
                record = _record(reader, sample, made_by)
                io.write_atomically(paths["record"], lambda p: p.write_text(json.dumps(record, indent=1) + "\n"))
            if pictures:
                _write_pictures(paths, maps, sample["depth_range"], sample, error_max, only_missing=False)
        except Exception as e:
            report.failures.append(ViewFailure(vid, "write", os.fspath(out_dir), f"{type(e).__name__}: {e}"))
            log(f"{reader.name} view {vid}: FAILED to write ({type(e).__name__}: {e})")
            continue
        total = time.perf_counter() - start
        report.inferred.append(vid)
        report.seconds[vid] = total
        report.forward_seconds[vid] = forward
        log(f"{reader.name} view {vid}: {total:.2f} s (forward {forward:.2f} s)")
    for vid, e in reader._bad.items():
        if vid not in {f.view_id for f in report.failures} and vid not in report.done:
            # A view that only failed as a source (e.g. it is not a reference in pair.txt).
            report.failures.append(ViewFailure(vid, "load", e.file, e.message))
    return report


def _outputs_kept(reader: SceneReader, out_dir: pathlib.Path, vid: int, paths: dict, files: list, made_by,
                  log) -> bool:
    """Whether a rerun keeps view ``vid``'s outputs: all ``files`` exist, none is damaged, and
    (with ``made_by``) its record says the same settings and inputs made them; each reason to
    compute it again is logged.

    Raises:
      ValueError: the record says the outputs were made otherwise.
    """
    if not all(p.is_file() for p in files):
        return False
    differences = None if made_by is None else record_differences(reader, out_dir, vid, made_by)
    if differences:
        raise ValueError(f"{out_dir}: view {vid} was made otherwise ({'; '.join(differences)}); "
                         "recompute it (skip_existing=False) or write into another folder")
    redo = [f"a damaged output, computed again: {why}"
            for f in files if f.suffix == ".pfm" and (why := io.pfm_problem(f))]
    if made_by is not None and differences is None:  # stopped before its record, or an older version
        redo.append(f"no record of what made its outputs ({paths['record']}), computed again")
    for why in redo:  # another program's or a disk's damage: recompute, never keep it
        log(f"{reader.name} view {vid}: {why}")
    return not redo

def _render_missing_pictures(reader: SceneReader, vid: int, paths: dict, outputs, report: SceneReport, error_max):
    """Missing pictures of a done view, from its files on disk (no forward); the GT is read only
    when the error picture is missing (a damaged GT is left to the metrics step to report)."""
    names = ["depth", "confidence"] + [n for n in ("uncertainty",) if n in outputs]
    want_error = reader.gt_path(vid).is_file() and not paths["picture_error"].is_file()
    if all(paths[f"picture_{n}"].is_file() for n in names) and not want_error:
        return
    try:
        maps = {n: layouts.guard(paths[n], io.read_pfm, paths[n]) for n in names}
        # Output cams are always written as DEPTH_MIN DEPTH_MAX (_write_view), whatever the scene's form.
        cam = layouts.guard(paths["cam"], io.read_cam, paths["cam"], convention="min_max")
    except ViewError as e:
        report.failures.append(ViewFailure(vid, "load", e.file, e.message))
        return
    gt = None
    if want_error:
        try:
            depth_gt = reader.depth_gt(vid)
        except ViewError:
            depth_gt = None
        if depth_gt is not None and depth_gt.shape == maps["depth"].shape:
            mask = layouts.depth_in_range(depth_gt, cam.depth_min, cam.depth_max)
            gt = {"depth_gt": depth_gt, "mask": mask, "gt_error": None}
    if _write_pictures(paths, maps, (cam.depth_min, cam.depth_max), gt, error_max, only_missing=True):
        report.pictures_rendered.append(vid)
