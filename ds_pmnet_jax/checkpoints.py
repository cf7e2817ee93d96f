"""Model checkpoints on disk (Orbax): an exported model, or the latest step of a training workdir.

Two layouts are read by :func:`load_variables`; :func:`save_variables` writes the first::

    EXPORT/                           what ``python -m ds_pmnet_jax.convert`` and save_variables write
      model_config.json               config.save_json of the model config (PatchmatchNetConfig, ...)
      variables/                      an Orbax PyTree checkpoint of {"params": ..., "batch_stats": ...}

    WORKDIR/                          a training run (written by the training code)
      model_config.json               the model config, as above; or config.json whose top-level
                                      config has a ``model`` section (a train config)
      checkpoints/<step>/<item>/      an Orbax CheckpointManager directory: numbered steps, each
                                      with one PyTree item ("default" for a single StandardSave,
                                      any name under args.Composite) holding at least
                                      {"params", "batch_stats"} (and e.g. "opt_state", "step")

An export may hold ``variables.npz`` instead of ``variables/`` (one array per ``/``-joined path,
e.g. ``params/features/conv0/conv/kernel``): the form of the weights shipped in the package, and
an optional ``eval_config.json`` (an ``EvalConfig``: the evaluation defaults it was measured
with). ``pretrained:NAME`` names a shipped checkpoint (:func:`resolve`).

For a workdir the latest committed step is loaded (or ``step=N``); numbered steps may also sit
directly in WORKDIR (a CheckpointManager opened on the workdir itself), and ``model_config.json``
may sit in the checkpoints folder instead. Only ``params`` and ``batch_stats`` are restored
(partial restore), as float32 numpy arrays on the host, so optimizer state of any structure is
never rebuilt.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import jax
import numpy as np

from ds_pmnet_jax import config as config_lib

# Orbax is imported inside the functions that read or write its checkpoints: with tensorstore,
# which it loads, it stays resident for the process's life, and the npz checkpoints (the shipped
# weights, the official PatchmatchNet's) need neither.

__all__ = ["save_variables", "load_variables", "latest_step", "merge_matching", "summarize_merge", "resolve",
           "pretrained_names", "eval_defaults", "MODEL_CONFIG", "VARIABLES_DIR", "VARIABLES_NPZ", "EVAL_CONFIG",
           "PATCHMATCHNET_TO_DS_PMNET"]

MODEL_CONFIG = "model_config.json"
VARIABLES_DIR = "variables"
VARIABLES_NPZ = "variables.npz"
EVAL_CONFIG = "eval_config.json"
PRETRAINED_DIR = pathlib.Path(__file__).resolve().parent / "pretrained"
# The official PatchmatchNet weights (MIT) are converted on first use from this file, or from
# $DS_PMNET_PATCHMATCHNET_CKPT, into the user cache: the repository ships no copy of them.
_OFFICIAL_PATCHMATCHNET = pathlib.Path(__file__).resolve().parents[2] / "shared" / "reference" / "patchmatchnet" / \
    "model_000007.ckpt"
_COLLECTIONS = ("params", "batch_stats")


def _as_numpy_tree(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda a: np.asarray(a), tree)


def pretrained_names() -> list[str]:
    """The names ``pretrained:NAME`` accepts."""
    shipped = sorted(d.name for d in PRETRAINED_DIR.iterdir() if (d / MODEL_CONFIG).is_file()) \
        if PRETRAINED_DIR.is_dir() else []
    return shipped + ["patchmatchnet"]


def resolve(spec) -> pathlib.Path:
    """The folder a checkpoint argument names: a path, or ``pretrained:NAME``.

    ``pretrained:ds_pmnet`` and the other shipped names are folders of the package;
    ``pretrained:patchmatchnet`` is the official PatchmatchNet (paper version, DTU), converted
    once into ``$XDG_CACHE_HOME/ds_pmnet_jax/patchmatchnet`` (default ``~/.cache``) from
    ``$DS_PMNET_PATCHMATCHNET_CKPT`` or, in a checkout, ``../shared/reference/patchmatchnet``.

    Raises:
      ValueError: an unknown name (listing the known ones), or no official file to convert.
    """
    spec = str(spec)
    if not spec.startswith("pretrained:"):
        return pathlib.Path(spec)
    name = spec.split(":", 1)[1]
    if name == "patchmatchnet":
        import os

        cache = pathlib.Path(os.environ.get("XDG_CACHE_HOME", pathlib.Path.home() / ".cache")) / "ds_pmnet_jax"
        out = cache / "patchmatchnet"
        if not (out / EVAL_CONFIG).is_file():  # written last: its presence means a whole export
            source = pathlib.Path(os.environ.get("DS_PMNET_PATCHMATCHNET_CKPT", _OFFICIAL_PATCHMATCHNET))
            if not source.is_file():
                raise ValueError(f"pretrained:patchmatchnet: {source} not found; set DS_PMNET_PATCHMATCHNET_CKPT "
                                 "to the "
                                 "official model_000007.ckpt (github.com/FangjinhuaWang/PatchmatchNet, MIT)")
            import shutil
            import tempfile

            from ds_pmnet_jax import convert
            from ds_pmnet_jax.evaluate import EvalConfig

            print(f"pretrained:patchmatchnet: converting {source} into {out} (once)", flush=True)
            # Converted beside the target and renamed into place when complete: two processes
            # that convert at once (test workers, two evaluations) never see half an export,
            # and the one that renames second keeps the first one's.
            cache.mkdir(parents=True, exist_ok=True)
            staging = pathlib.Path(tempfile.mkdtemp(prefix=".patchmatchnet-", dir=cache))
            try:
                result = convert.convert(source, staging / "export", overwrite=True)
                # The official evaluation setting (eval.sh): 5 views, native size, the DTU fusion.
                config_lib.save_json(EvalConfig(model=config_lib.load_json(result["out"] / MODEL_CONFIG),
                                                num_views=5, fusion="dtu"), result["out"] / EVAL_CONFIG)
                if out.exists() and not (out / EVAL_CONFIG).is_file():
                    shutil.rmtree(out)  # a conversion cut short by an earlier version
                try:
                    os.rename(result["out"], out)
                except OSError:
                    if not (out / EVAL_CONFIG).is_file():
                        raise
            finally:
                shutil.rmtree(staging, ignore_errors=True)
        return out
    folder = PRETRAINED_DIR / name
    if not (folder / MODEL_CONFIG).is_file():
        raise ValueError(f"{spec}: no such pretrained checkpoint; known: "
                         f"{', '.join('pretrained:' + n for n in pretrained_names())}")
    return folder


def eval_defaults(path) -> Any | None:
    """The ``EvalConfig`` an export carries (``eval_config.json``), or None."""
    p = resolve(path) / EVAL_CONFIG
    if not p.is_file():
        return None
    try:
        return config_lib.load_json(p)
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError, ImportError, ValueError) as e:
        raise ValueError(f"{p}: cannot read the evaluation defaults ({type(e).__name__}: {e})") from e


def _npz_tree(path: pathlib.Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as f:
            flat = {k: f[k] for k in f.files}
    except Exception as e:  # zipfile / numpy errors of a damaged archive
        raise ValueError(f"{path}: cannot read the weights ({type(e).__name__}: {e})") from e
    tree: dict = {name: {} for name in _COLLECTIONS}
    for key, value in flat.items():
        parts = key.split("/")
        node = tree.setdefault(parts[0], {})
        for part in parts[1:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return {name: tree[name] for name in _COLLECTIONS}


def save_variables(path, variables: dict, model_config: Any, *, overwrite: bool = False, npz: bool = False,
                   eval_config: Any = None) -> pathlib.Path:
    """Write ``{"params", "batch_stats"}`` and the model config in the export layout.

    Args:
      path: the export folder (created).
      variables: Flax variables; only ``params`` and ``batch_stats`` (``{}`` when absent) are kept.
      model_config: a frozen config dataclass, stored with :func:`config.save_json`.
      overwrite: replace an existing export; otherwise an existing one raises.
      npz: write ``variables.npz`` (one file, float32 arrays) instead of an Orbax ``variables/``.
      eval_config: an optional ``EvalConfig`` stored as ``eval_config.json``.

    Returns:
      ``path`` as a ``pathlib.Path``.
    """
    path = pathlib.Path(path).absolute()
    if not dataclasses.is_dataclass(model_config):
        raise ValueError(f"{path}: model_config must be a config dataclass, got {type(model_config).__name__}")
    if "params" not in variables:
        raise ValueError(f"{path}: variables have no 'params' collection (keys {sorted(variables)})")
    target = path / (VARIABLES_NPZ if npz else VARIABLES_DIR)
    if target.exists() and not overwrite:
        raise ValueError(f"{path}: a checkpoint is already there (pass overwrite=True to replace it)")
    path.mkdir(parents=True, exist_ok=True)
    tree = {name: _as_numpy_tree(variables.get(name, {})) for name in _COLLECTIONS}
    if eval_config is not None:
        config_lib.save_json(eval_config, path / EVAL_CONFIG)
    if npz:
        flat = {"/".join(k): np.asarray(v, np.float32) for k, v in _flat(tree).items()}
        tmp = path / (VARIABLES_NPZ + ".tmp.npz")
        np.savez_compressed(tmp, **flat)
        tmp.replace(target)
        config_lib.save_json(model_config, path / MODEL_CONFIG)
        return path
    import orbax.checkpoint as ocp

    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(target, tree, force=overwrite)
    checkpointer.wait_until_finished()
    checkpointer.close()
    config_lib.save_json(model_config, path / MODEL_CONFIG)
    return path


def _is_pytree_item(d: pathlib.Path) -> bool:
    return d.is_dir() and (d / "_METADATA").is_file()


def _numbered_steps(d: pathlib.Path) -> bool:
    return d.is_dir() and any(c.is_dir() and c.name.isdigit() for c in d.iterdir())


def latest_step(directory) -> int | None:
    """The latest committed step of a CheckpointManager ``directory`` (None when it has none)."""
    import orbax.checkpoint as ocp

    manager = ocp.CheckpointManager(
        pathlib.Path(directory).absolute(), options=ocp.CheckpointManagerOptions(read_only=True)
    )
    try:
        return manager.latest_step()
    finally:
        manager.close()


def _locate(path: pathlib.Path, step: int | None) -> tuple[pathlib.Path, list[pathlib.Path], str]:
    """``(PyTree item folder or .npz file, folders to search for the model config, description)``."""
    if (path / VARIABLES_NPZ).is_file():
        if step is not None:
            raise ValueError(f"{path}: an exported checkpoint has no steps (got step={step})")
        return path / VARIABLES_NPZ, [path], "export"
    if (path / VARIABLES_DIR).is_dir():  # an export (a damaged one fails in the restore)
        if step is not None:
            raise ValueError(f"{path}: an exported checkpoint has no steps (got step={step})")
        return path / VARIABLES_DIR, [path], "export"
    manager_dir = path / "checkpoints" if _numbered_steps(path / "checkpoints") else path
    if not _numbered_steps(manager_dir):
        raise ValueError(
            f"{path}: not a checkpoint: expected {VARIABLES_DIR}/ (an export) or numbered step folders "
            f"in checkpoints/ (a training workdir)"
        )
    if step is None:
        step = latest_step(manager_dir)
        if step is None:
            raise ValueError(f"{manager_dir}: no committed checkpoint step")
    step_dir = manager_dir / str(int(step))
    if not step_dir.is_dir():
        raise ValueError(f"{step_dir}: no such step")
    items = sorted(d for d in step_dir.iterdir() if _is_pytree_item(d))
    if not items:
        raise ValueError(f"{step_dir}: no Orbax PyTree item in this step (corrupt or unfinished?)")
    for item in items:
        keys = _tree_keys(item)
        if all(k in keys for k in _COLLECTIONS[:1]):
            return item, [path, manager_dir], f"step {step}"
    raise ValueError(f"{step_dir}: no item holds 'params' (items {[d.name for d in items]})")


def _tree_keys(item: pathlib.Path) -> list[str]:
    import orbax.checkpoint as ocp

    try:
        meta = ocp.PyTreeCheckpointer().metadata(item).item_metadata
        return list(meta.tree.keys())
    except Exception:  # an unreadable item is reported by the restore below
        return []


def _read_model_config(folders: list[pathlib.Path]) -> Any:
    for folder in folders:
        p = folder / MODEL_CONFIG
        if p.is_file():
            try:
                return config_lib.load_json(p)
            except (json.JSONDecodeError, KeyError, TypeError, AttributeError, ImportError, ValueError) as e:
                raise ValueError(f"{p}: cannot read the model config ({type(e).__name__}: {e})") from e
        p = folder / "config.json"
        if p.is_file():
            try:
                cfg = config_lib.load_json(p)
            except (json.JSONDecodeError, KeyError, TypeError, AttributeError, ImportError, ValueError) as e:
                raise ValueError(f"{p}: cannot read the config ({type(e).__name__}: {e})") from e
            if not hasattr(cfg, "model"):
                raise ValueError(f"{p}: the config has no 'model' section")
            return cfg.model
    raise ValueError(f"{folders[0]}: no {MODEL_CONFIG} (or config.json with a model section) found")


def load_variables(path, *, step: int | None = None) -> tuple[dict, Any]:
    """Read a checkpoint in either layout of the module docstring.

    Args:
      path: an export folder, a training workdir, or ``pretrained:NAME`` (:func:`resolve`).
      step: for a workdir, the step to load (default: the latest committed one).

    Returns:
      ``(variables, model_config)``: ``{"params": ..., "batch_stats": ...}`` as numpy arrays with
      the stored dtypes, and the model config dataclass.

    Raises:
      ValueError: naming the path, when it is missing, not a checkpoint, or unreadable.
    """
    path = resolve(path).absolute()
    if not path.exists():
        raise ValueError(f"{path}: no such checkpoint")
    if not path.is_dir():
        raise ValueError(f"{path}: a checkpoint is a folder, this is a file")
    item, config_folders, what = _locate(path, step)
    model_config = _read_model_config(config_folders)
    if item.suffix == ".npz":
        return _npz_tree(item), model_config
    import orbax.checkpoint as ocp

    checkpointer = ocp.PyTreeCheckpointer()
    try:
        item_metadata = checkpointer.metadata(item).item_metadata
        if item_metadata is None:
            raise ValueError("no readable tree metadata (_METADATA)")
        meta = item_metadata.tree
        wanted = {name: meta[name] for name in _COLLECTIONS if name in meta}
        restore_args = jax.tree_util.tree_map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), wanted)
        restored = checkpointer.restore(
            item, args=ocp.args.PyTreeRestore(item=wanted, restore_args=restore_args, partial_restore=True)
        )
    except Exception as e:  # orbax/tensorstore raise many kinds of errors on damaged files
        raise ValueError(f"{item}: cannot read the Orbax checkpoint ({what}): {type(e).__name__}: {e}") from e
    finally:
        checkpointer.close()
    variables = {name: restored.get(name, {}) for name in _COLLECTIONS}
    if not jax.tree_util.tree_leaves(variables["params"]):
        raise ValueError(f"{item}: the checkpoint holds no parameters")
    return variables, model_config


# The top-level modules of the PatchmatchNet port that DS-PMNet has under another name: its
# FeatureNet is DS-PMNet's pyramid with three outputs (the same layer names, conv0..conv10,
# inner1..2, output1..3), so a DTU-trained PatchmatchNet warm-starts DS-PMNet's features.
PATCHMATCHNET_TO_DS_PMNET = {"feature": "features"}


def _flat(tree: dict) -> dict[tuple[str, ...], Any]:
    out = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        out[tuple(str(getattr(k, "key", k)) for k in path)] = leaf
    return out


def merge_matching(target: dict, source: dict, renames: dict[str, str] | None = None) -> tuple[dict, dict]:
    """Copy into ``target`` every leaf of ``source`` whose path and shape match (a warm start
    from another model).

    Args:
      target: ``{"params": ..., "batch_stats": ...}`` of the model being started (any arrays).
      source: the same collections from a checkpoint (numpy arrays).
      renames: top-level module names of ``source`` -> their name in ``target``
        (e.g. :data:`PATCHMATCHNET_TO_DS_PMNET`).

    Returns:
      ``(merged, report)``: ``merged`` has ``target``'s structure, with the matching leaves taken
      from ``source`` (cast to the target dtype); ``report`` holds the sorted ``"/"``-joined paths
      ``loaded``, ``shape_mismatch`` (``(path, source shape, target shape)``), ``not_in_source``
      (target leaves left as they were) and ``unused`` (source leaves with no place in target).
    """
    renames = renames or {}
    src = {}
    for path, leaf in _flat(source).items():
        if len(path) > 1 and path[1] in renames:
            path = (path[0], renames[path[1]]) + path[2:]
        src[path] = leaf
    report = {"loaded": [], "shape_mismatch": [], "not_in_source": [], "unused": []}
    used = set()

    def take(path, leaf):
        key = tuple(str(getattr(k, "key", k)) for k in path)
        name = "/".join(key)
        if key not in src:
            report["not_in_source"].append(name)
            return leaf
        used.add(key)
        if tuple(np.shape(src[key])) != tuple(leaf.shape):
            report["shape_mismatch"].append((name, tuple(np.shape(src[key])), tuple(leaf.shape)))
            return leaf
        report["loaded"].append(name)
        return np.asarray(src[key], dtype=np.dtype(leaf.dtype))

    merged = jax.tree_util.tree_map_with_path(take, dict(target))
    report["unused"] = ["/".join(k) for k in src if k not in used]
    for k in report:
        report[k] = sorted(report[k])
    return merged, report


def summarize_merge(report: dict, max_names: int = 12) -> str:
    """A few lines for a person: how many leaves loaded, by top-level module, and what did not."""
    def by_module(names):
        counts: dict[str, int] = {}
        for n in names:
            parts = n.split("/")
            mod = "/".join(parts[:2])
            counts[mod] = counts.get(mod, 0) + 1
        return ", ".join(f"{m} ({c})" for m, c in sorted(counts.items())) or "none"

    def listing(names):
        names = [n if isinstance(n, str) else f"{n[0]} {n[1]} -> {n[2]}" for n in names]
        more = f" ... and {len(names) - max_names} more" if len(names) > max_names else ""
        return "; ".join(names[:max_names]) + more

    lines = [f"loaded {len(report['loaded'])} arrays: {by_module(report['loaded'])}"]
    if report["shape_mismatch"]:
        mismatch = report["shape_mismatch"]
        lines.append(f"not loaded, shape differs ({len(mismatch)}): {listing(mismatch)}")
    lines.append(f"kept as initialised ({len(report['not_in_source'])}): {by_module(report['not_in_source'])}")
    if report["unused"]:
        lines.append(f"in the checkpoint but not in the model ({len(report['unused'])}): {by_module(report['unused'])}")
    return "\n".join(lines)

