"""Training library: optimiser, train state, the jitted step with its non-finite guard,
data-parallel sharding (one host or many) and Orbax checkpoints.

Data parallelism: one ``jax.sharding.Mesh`` over every visible device with the axis
``"data"``. Batches are ``NamedSharding(mesh, P("data"))`` (the global batch split along its
first axis), the train state is replicated. The step is one ``jit`` over global arrays, so
every reduction in it -- the loss means, BatchNorm's batch statistics, the gradient -- is over
the whole global batch, exactly as on one device (XLA inserts the all-reduces).

Several hosts: call :func:`initialize_distributed` first thing (it wraps
``jax.distributed.initialize`` and does nothing for one process). Each process then loads only
its rows of every global batch (``data.pipeline.batch_iterator(..., process_index,
process_count)``) and :func:`global_batch` assembles the global arrays with
``jax.make_array_from_process_local_data``. Every process must see the
workdir (a shared filesystem): Orbax writes one checkpoint from all of them, and process 0
generates synthetic data there. A loopback run of two processes with one CPU device each, on
one machine (what ``scripts/two_process_loopback.sh`` does)::

    for i in 0 1; do
      JAX_NUM_CPU_DEVICES=1 python train.py --config configs/synthetic_cpu.py --workdir /tmp/two \\
          --coordinator_address 127.0.0.1:12355 --num_processes 2 --process_id $i &
    done; wait

PRNG: the per-step key is ``fold_in(step_key, state.step)``, so a resumed run draws the keys an
uninterrupted one would. Non-finite guard: when the loss or the gradient norm is not finite,
the step keeps the old params, batch_stats and optimiser state (``jnp.where`` on the flag) and
counts the skip in ``state.skipped``; the step counter still advances.

Checkpoint tree (one ``ocp.args.StandardSave`` item per step, under ``WORKDIR/checkpoints``)::

    {"params", "batch_stats", "opt_state", "step", "skipped", "data_step"}

``step`` = optimiser steps taken (skipped ones included), ``skipped`` = of those, how many were
skipped, ``data_step`` = global batches consumed (the data iterator's position).
"""

from __future__ import annotations

import math
import os
import pathlib
import shutil
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ds_pmnet_jax import runtime
from ds_pmnet_jax.losses import ds_pmnet_loss, patchmatchnet_loss
from ds_pmnet_jax.models.ds_pmnet import DSPMNetConfig
from ds_pmnet_jax.models.inputs import init_compiler_options, placeholder_inputs

__all__ = [
    "BATCH_KEYS",
    "EVAL_OUTPUTS",
    "TRASH",
    "initialize_distributed",
    "make_mesh",
    "batch_sharding",
    "replicated",
    "check_batch_size",
    "piecewise_schedule",
    "param_labels",
    "make_optimizer",
    "TrainState",
    "model_init_fn",
    "create_train_state",
    "abstract_train_state",
    "make_train_step",
    "make_eval_step",
    "global_batch",
    "gather",
    "make_checkpoint_manager",
    "empty_trash",
    "save_checkpoint",
    "restore_checkpoint",
]

# The arrays of a sample the step consumes (``mask`` is the loss mask).
BATCH_KEYS = ("images", "K", "E", "depth_range", "depth_gt", "mask")

# Where deleted checkpoint steps are moved before they are removed (see make_checkpoint_manager).
TRASH = "deleted"
DAMAGED = "damaged"  # steps that failed to restore, kept for inspection

# The outputs the validation pass reads back (pictures and metrics), besides ``flow0``.
EVAL_OUTPUTS = ("depth", "uncertainty", "confidence")


# ---------------------------------------------------------------------------------------------
# Hosts, devices and shardings
# ---------------------------------------------------------------------------------------------


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, *, auto: bool = False) -> tuple[int, int]:
    """Join a multi-process JAX run, or do nothing for a single process.

    Must run before anything else touches JAX. Missing arguments fall back to the environment
    variables ``DS_PMNET_COORDINATOR_ADDRESS`` (``host:port`` of process 0),
    ``DS_PMNET_NUM_PROCESSES`` and ``DS_PMNET_PROCESS_ID``. With ``auto`` (managed clusters:
    SLURM, TPU pods, ...) ``jax.distributed.initialize()`` detects everything itself. On CPU the
    cross-process collectives use gloo.

    Returns:
      ``(process_index, process_count)``.

    Raises:
      ValueError: ``num_processes > 1`` without a coordinator address or process id.
    """
    env = os.environ
    coordinator_address = coordinator_address or env.get("DS_PMNET_COORDINATOR_ADDRESS") or None
    if num_processes is None and env.get("DS_PMNET_NUM_PROCESSES"):
        num_processes = int(env["DS_PMNET_NUM_PROCESSES"])
    if process_id is None and env.get("DS_PMNET_PROCESS_ID"):
        process_id = int(env["DS_PMNET_PROCESS_ID"])
    if auto:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize()
    elif num_processes is not None and num_processes > 1:
        if coordinator_address is None or process_id is None:
            raise ValueError(f"num_processes = {num_processes} needs a coordinator address and a process id "
                             "(--coordinator_address/--process_id, or DS_PMNET_COORDINATOR_ADDRESS/"
                             "DS_PMNET_PROCESS_ID)")
        if not 0 <= process_id < num_processes:
            raise ValueError(f"process_id {process_id} is outside 0..{num_processes - 1}")
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address, num_processes, process_id)
    return jax.process_index(), jax.process_count()


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis ``"data"`` over ``devices`` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("data",))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over the mesh."""
    return NamedSharding(mesh, P("data"))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device."""
    return NamedSharding(mesh, P())


def check_batch_size(batch_size: int, mesh: Mesh, process_count: int | None = None) -> int:
    """The per-process batch; raises ``ValueError`` unless the batch divides over devices and processes."""
    process_count = jax.process_count() if process_count is None else process_count
    devices = mesh.devices.size
    if batch_size % devices:
        raise ValueError(f"the global batch size {batch_size} must be a multiple of the device count {devices} "
                         "(set optim.batch_size, or use fewer devices, e.g. JAX_NUM_CPU_DEVICES or "
                         "CUDA_VISIBLE_DEVICES)")
    if batch_size % process_count:
        raise ValueError(f"the global batch size {batch_size} must be a multiple of the process count {process_count}")
    return batch_size // process_count


# ---------------------------------------------------------------------------------------------
# Optimiser
# ---------------------------------------------------------------------------------------------


def piecewise_schedule(init_value: float, steps_per_epoch: int, decay_epochs, factor: float) -> optax.Schedule:
    """``init_value * factor**k`` where k = how many of ``decay_epochs`` are <= the current epoch.

    The boundaries are in steps, ``epoch * steps_per_epoch``; step ``5 * steps_per_epoch`` is the
    first step of epoch 5 and already has the decayed rate.
    """
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch must be >= 1, got {steps_per_epoch}")
    boundaries = {int(e) * int(steps_per_epoch): float(factor) for e in decay_epochs}
    return optax.piecewise_constant_schedule(float(init_value), boundaries)


def param_labels(params, prefix: str = "matcher", own: tuple[str, ...] = ()):
    """The ``multi_transform`` partition: ``"matcher"`` for every leaf under a top-level subtree
    whose name starts with ``prefix``, the subtree's own name for the top-level names in ``own``
    (e.g. ``"plane_indicator"``), ``"default"`` elsewhere."""

    def label(path, _):
        head = path[0]
        name = str(getattr(head, "key", getattr(head, "name", head)))
        return name if name in own else "matcher" if name.startswith(prefix) else "default"

    return jax.tree_util.tree_map_with_path(label, params)


def make_optimizer(optim, steps_per_epoch: int) -> optax.GradientTransformation:
    """Adam (``optim``: an ``OptimConfig``) with the piecewise schedule per partition.

    ``clip_by_global_norm`` (over all parameters) comes first when ``optim.clip_global_norm > 0``.
    The schedule counts applied updates: a skipped (non-finite) step leaves the count, like the
    rest of the optimiser state, unchanged.
    """

    def adam(lr):
        schedule = piecewise_schedule(lr, steps_per_epoch, optim.decay_epochs, optim.decay_factor)
        return optax.adam(schedule, b1=optim.b1, b2=optim.b2, eps=optim.adam_eps)

    rates = {"default": optim.learning_rate, "matcher": optim.matcher_learning_rate}
    own = ("plane_indicator",) if optim.plane_indicator_learning_rate > 0 else ()
    rates.update({name: optim.plane_indicator_learning_rate for name in own})
    tx = optax.multi_transform({label: adam(lr) for label, lr in rates.items()},
                               lambda params: param_labels(params, optim.matcher_prefix, own))
    if optim.clip_global_norm > 0:
        tx = optax.chain(optax.clip_by_global_norm(optim.clip_global_norm), tx)
    return tx


# ---------------------------------------------------------------------------------------------
# State and steps
# ---------------------------------------------------------------------------------------------


@flax.struct.dataclass
class TrainState:
    """Everything a step changes. ``step`` and ``skipped`` are int32 scalars."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    skipped: jax.Array


def model_init_fn(model, tx, num_views: int, height: int, width: int) -> Callable[[jax.Array], TrainState]:
    """``key -> TrainState`` at step 0 (pure; jit it, or ``jax.eval_shape`` it)."""

    def init(key):
        params_key, init_key = jax.random.split(key)
        variables = model.init({"params": params_key}, *placeholder_inputs(1, num_views, height, width),
                               key=init_key, train=False)
        params = variables["params"]
        return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=variables.get("batch_stats", {}),
                          opt_state=tx.init(params), skipped=jnp.zeros((), jnp.int32))

    return init


def create_train_state(model, tx, key: jax.Array, mesh: Mesh, *, num_views: int, height: int, width: int) -> TrainState:
    """A fresh, replicated train state: ``jax.jit(init, out_shardings=replicated(mesh))(key)``,
    compiled with ``models.inputs.INIT_COMPILER_OPTIONS`` (the same values, a shorter compile)
    unless it is traced inside another jit."""
    init = model_init_fn(model, tx, num_views, height, width)
    return jax.jit(init, out_shardings=replicated(mesh), compiler_options=init_compiler_options(key))(key)


def abstract_train_state(model, tx, mesh: Mesh, *, num_views: int, height: int, width: int):
    """``jax.ShapeDtypeStruct`` tree of the state, replicated on ``mesh`` (a restore target; no compile)."""
    init = model_init_fn(model, tx, num_views, height, width)
    shapes = jax.eval_shape(init, jax.random.key(0))
    sharding = replicated(mesh)
    return jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), shapes)


def _forward_and_loss(model, loss_cfg, params, batch_stats, batch, key, train: bool):
    cfg = model.config
    variables = {"params": params, "batch_stats": batch_stats}
    args = (batch["images"], batch["K"], batch["E"], batch["depth_range"])
    if train:
        outputs, updates = model.apply(variables, *args, key=key, train=True, mutable=["batch_stats"])
        new_batch_stats = updates["batch_stats"]
    else:
        outputs = model.apply(variables, *args, key=key, train=False)
        new_batch_stats = batch_stats
    if not isinstance(cfg, DSPMNetConfig):  # the PatchmatchNet port
        loss, parts = patchmatchnet_loss(outputs, batch["depth_gt"], batch["depth_range"], mask=batch["mask"],
                                         depth_units=loss_cfg.depth_units,
                                         depth_range_reference=loss_cfg.depth_range_reference)
        return loss, (parts, outputs, new_batch_stats)
    units = tuple(cfg.unit(level) for level in range(1, len(outputs["depths"]) + 1))
    loss, parts = ds_pmnet_loss(outputs, batch["depth_gt"], batch["depth_range"], units=units, sigma1=cfg.sigma1,
                                lambda_depth=loss_cfg.lambda_depth, lambda_nll=loss_cfg.lambda_nll,
                                mask=batch["mask"], depth_units=loss_cfg.depth_units,
                                depth_range_reference=loss_cfg.depth_range_reference)
    return loss, (parts, outputs, new_batch_stats)


def make_train_step(model, tx, loss_cfg, step_key: jax.Array, mesh: Mesh, *, schedule: optax.Schedule | None = None,
                    donate: bool = False, xla_flags: str | None = None):
    """The jitted ``(state, batch) -> (state, metrics)``.

    Args:
      model: a ``DSPMNet``; tx: the optimiser; loss_cfg: a ``LossConfig``.
      step_key: the base key of the per-step keys ``fold_in(step_key, state.step)``.
      mesh: the data mesh (batch split along ``"data"``, state replicated).
      schedule: the default partition's learning rate schedule, for logging ``lr``.
      donate: donate the input state's buffers (the caller must not reuse ``state``). The loop
        does not: the state is small, and keeping it means an interrupt between steps always
        finds a whole state to save.
      xla_flags: XLA flags (``train.xla_flags``) to compile into this step as its own options
        (``runtime.flags_as_compiler_options``). ``train.py`` passes its config's, which its
        process already has, so they add nothing there; where JAX already runs (a notebook, the
        tests, a benchmark that compares flags in one process) they give this step
        ``train.py``'s settings. None: none, the process's settings. Steps take them only when
        asked: with them a sharded step's gradient drifted further from the one-device step's
        than with XLA's defaults, since the float32 gradient of the feature trunk's batch
        statistics is sensitive to the order of its sums (README, "Benchmark (the training
        step on the CPU)").

    ``batch`` holds :data:`BATCH_KEYS` as global arrays ``[B, ...]``. ``metrics`` (replicated
    scalars): the loss parts of ``ds_pmnet_loss`` (``loss``, ``depth``, ``nll``, per level),
    ``grad_norm``, ``finite`` (1 when the update was applied), ``skipped`` (the running count)
    and ``lr``.
    """
    data, repl = batch_sharding(mesh), replicated(mesh)

    def step(state: TrainState, batch: dict):
        key = jax.random.fold_in(step_key, state.step)

        def loss_fn(params):
            loss, (parts, _, new_batch_stats) = _forward_and_loss(model, loss_cfg, params, state.batch_stats,
                                                                  batch, key, train=True)
            return loss, (parts, new_batch_stats)

        (loss, (parts, new_batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        grad_norm = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree_util.tree_leaves(grads)))
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        updates, new_opt_state = tx.update(grads, state.opt_state, state.params)
        new_params = optax.apply_updates(state.params, updates)

        def keep_if_bad(new, old):
            # where, not arithmetic: a NaN in the unselected branch does not leak through.
            return jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)

        skipped = state.skipped + jnp.where(finite, 0, 1).astype(jnp.int32)
        new_state = TrainState(step=state.step + 1, params=keep_if_bad(new_params, state.params),
                               batch_stats=keep_if_bad(new_batch_stats, state.batch_stats),
                               opt_state=keep_if_bad(new_opt_state, state.opt_state), skipped=skipped)
        metrics = dict(parts, grad_norm=grad_norm, finite=finite.astype(jnp.float32), skipped=skipped)
        if schedule is not None:
            metrics["lr"] = schedule(state.step - state.skipped)  # the count of applied updates
        return new_state, metrics

    return jax.jit(step, in_shardings=(repl, data), out_shardings=(repl, repl),
                   donate_argnums=(0,) if donate else (), compiler_options=_step_options(xla_flags))


def make_eval_step(model, loss_cfg, key: jax.Array, mesh: Mesh, *, xla_flags: str | None = None):
    """The jitted ``(state, batch) -> (outputs, loss parts)`` with ``train=False``.

    ``outputs``: ``depth``, ``uncertainty``, ``confidence`` ``[B, H, W]`` and ``flow0`` (the
    finest level's first plane-flow neighbour, ``[B, H, W, 2]`` pixels; the PatchmatchNet port
    has only ``depth`` and ``confidence``), batch-sharded;
    ``parts``: the loss parts over the batch, replicated. Every batch uses the same ``key``.
    ``xla_flags``: as for :func:`make_train_step`.
    """
    data, repl = batch_sharding(mesh), replicated(mesh)

    def step(state: TrainState, batch: dict):
        _, (parts, outputs, _) = _forward_and_loss(model, loss_cfg, state.params, state.batch_stats, batch, key,
                                                   train=False)
        out = {k: outputs[k] for k in EVAL_OUTPUTS if k in outputs}  # PatchmatchNet: no uncertainty
        if "flow" in outputs:
            out["flow0"] = outputs["flow"][:, 0]
        return out, parts

    return jax.jit(step, in_shardings=(repl, data), out_shardings=(data, repl),
                   compiler_options=_step_options(xla_flags))


def _step_options(xla_flags: str | None) -> dict | None:
    """``jax.jit``'s ``compiler_options`` for a step made with ``xla_flags`` (None: none)."""
    return None if xla_flags is None else runtime.flags_as_compiler_options(xla_flags) or None


# ---------------------------------------------------------------------------------------------
# Per-process batches
# ---------------------------------------------------------------------------------------------


def global_batch(local: dict, mesh: Mesh, keys=BATCH_KEYS) -> dict:
    """Global ``[B, ...]`` arrays sharded along ``"data"`` from this process's ``[B/P, ...]`` slice."""
    sharding = batch_sharding(mesh)
    out = {}
    for k in keys:
        a = np.asarray(local[k])
        out[k] = jax.make_array_from_process_local_data(sharding, a, (a.shape[0] * jax.process_count(),) + a.shape[1:])
    return out


def gather(tree) -> Any:
    """Numpy copies of (possibly multi-process sharded) global arrays, on every process."""
    return jax.tree_util.tree_map(lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), tree)


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------


def make_checkpoint_manager(directory, ckpt) -> ocp.CheckpointManager:
    """An Orbax manager keeping the latest ``ckpt.keep`` steps, plus (``ckpt.keep_best``) the best
    validated step by ``metrics[ckpt.best_metric]`` (``ckpt``: a ``CheckpointConfig``).

    Saves are atomic (written to a temporary folder, renamed when complete), and so are
    deletions: a step that leaves the kept set is renamed into ``directory/deleted/`` (Orbax's
    ``todelete_subdir``) and removed from there later (:func:`empty_trash`), because Orbax's
    in-place deletion, killed half-way, leaves a numbered folder that looks committed but does
    not restore. So a killed run leaves only complete steps behind.
    """
    policies = [ocp.checkpoint_managers.LatestN(n=ckpt.keep)]
    best_fn = None
    if ckpt.keep_best:
        worst = math.inf if ckpt.best_mode == "min" else -math.inf

        def best_fn(metrics):
            value = float(metrics.get(ckpt.best_metric, worst))
            return value if math.isfinite(value) else worst

        policies.append(ocp.checkpoint_managers.BestN(get_metric_fn=best_fn, reverse=ckpt.best_mode == "min", n=1,
                                                      keep_checkpoints_without_metrics=False))
    options = ocp.CheckpointManagerOptions(
        best_fn=best_fn,
        best_mode=ckpt.best_mode,
        preservation_policy=ocp.checkpoint_managers.AnyPreservationPolicy(policies),
        enable_async_checkpointing=ckpt.async_save,
        save_interval_steps=1,  # the loop decides when to save
        cleanup_tmp_directories=True,
        todelete_subdir=TRASH,
    )
    directory = pathlib.Path(directory).absolute()
    empty_trash(directory)
    return ocp.CheckpointManager(directory, options=options)


def empty_trash(directory) -> None:
    """Remove the steps Orbax has moved to ``directory/deleted`` (process 0; never a committed step)."""
    trash = pathlib.Path(directory) / TRASH
    if jax.process_index() == 0 and trash.is_dir():
        for entry in trash.iterdir():
            shutil.rmtree(entry, ignore_errors=True)


def _checkpoint_payload(state: TrainState, data_step: int) -> dict:
    """The tree a checkpoint holds: the train state's arrays and the data position."""
    return {"params": state.params, "batch_stats": state.batch_stats, "opt_state": state.opt_state,
            "step": state.step, "skipped": state.skipped, "data_step": np.asarray(data_step, np.int64)}


def save_checkpoint(manager: ocp.CheckpointManager, state: TrainState, data_step: int, *,
                    metrics: dict | None = None, force: bool = True) -> bool:
    """Save ``state`` (and the data position) at ``int(state.step)``; returns whether it saved.

    A step that is already saved is left as it is (False). ``metrics`` (finite floats) rank the
    step for the keep-best policy.
    """
    step = int(jax.device_get(state.step))
    if step in manager.all_steps():
        return False
    empty_trash(manager.directory)
    return manager.save(step, args=ocp.args.StandardSave(_checkpoint_payload(state, data_step)), metrics=metrics,
                        force=force)


def restore_latest_intact(manager: ocp.CheckpointManager, target, *,
                          log: Callable[[str], None] = print) -> tuple[TrainState, int, int] | None:
    """Restore the newest step that restores, moving damaged newer ones aside.

    A step that fails to restore (files cut short or lost by a disk, another program or a copy)
    is renamed into ``directory/damaged/<step>`` (``<step>-2``, ... when an earlier damaged copy
    of the same step is there; process 0), never deleted, and the next older
    step is tried; each is reported through ``log``. A later save of the same step number then
    finds the name free.

    Returns:
      ``(state, data_step, step)``, or None when the directory holds no step at all.

    Raises:
      ValueError: there are steps but none restores (every one has been moved aside), naming
        the directory and each step's error.
    """
    steps = sorted(manager.all_steps(), reverse=True)
    errors = []
    for step in steps:
        try:
            state, data_step = restore_checkpoint(manager, target, step)
        except Exception as e:  # noqa: BLE001 - Orbax and TensorStore raise many kinds here
            reason = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
            errors.append(f"step {step}: {reason}")
            damaged = _free_name(pathlib.Path(manager.directory) / DAMAGED / str(step))
            if jax.process_index() == 0:
                damaged.parent.mkdir(parents=True, exist_ok=True)
                (pathlib.Path(manager.directory) / str(step)).rename(damaged)
            log(f"{manager.directory}: checkpoint step {step} does not restore ({reason}); moved it to {damaged}")
            continue
        if errors:
            manager.reload()
        return state, data_step, step
    if errors:
        manager.reload()
        raise ValueError(f"{manager.directory}: no checkpoint restores (moved to {DAMAGED}/): " + "; ".join(errors))
    return None


def _free_name(path: pathlib.Path) -> pathlib.Path:
    """``path``, or ``path-2``, ``path-3``, ... : the first that does not exist."""
    k, free = 1, path
    while free.exists():
        k += 1
        free = path.with_name(f"{path.name}-{k}")
    return free


def restore_checkpoint(manager: ocp.CheckpointManager, target, step: int | None = None) -> tuple[TrainState, int]:
    """Restore ``step`` (default: the latest) onto ``target``'s structure and shardings.

    ``target`` is a ``TrainState`` of arrays or ``jax.ShapeDtypeStruct`` (see
    :func:`abstract_train_state`); its shardings decide where the arrays land, so a checkpoint
    written with one device count restores onto any other.

    Returns:
      ``(state, data_step)``.
    """
    step = manager.latest_step() if step is None else step
    if step is None:
        raise ValueError(f"{manager.directory}: no checkpoint to restore")

    def abstract(x):
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)

    tree = {k: jax.tree_util.tree_map(abstract, v) for k, v in _checkpoint_payload(target, 0).items()
            if k != "data_step"}
    tree["data_step"] = np.zeros((), np.int64)
    restored = manager.restore(step, args=ocp.args.StandardRestore(tree))
    state = TrainState(step=restored["step"], params=restored["params"], batch_stats=restored["batch_stats"],
                       opt_state=restored["opt_state"], skipped=restored["skipped"])
    return state, int(restored["data_step"])
