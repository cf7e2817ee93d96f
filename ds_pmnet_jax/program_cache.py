"""Traced programs kept on disk: a model's forward for one input signature as a serialized
``jax.export`` artifact, so a later process skips Python tracing and lowering, and, with JAX's
persistent compilation cache beside it, XLA's compilation too.

An artifact is found by a key over everything that decides the program: a name for the
function, its static arguments (the model config and the XLA options), the arguments' tree,
shapes and dtypes, the JAX and jaxlib versions, the backend, and a digest of this package's
Python source. Any edit to the package's code, a new JAX, or another config gives another key,
so a stored program never stands in for a changed one. A file that cannot be read back (a
killed write, a damaged disk) is traced again and replaced, with a warning that names it.

Because every edit and every new shape adds a file, a folder is kept under a size limit
(:func:`prune`, run after each new program is written): the programs used least recently go
first. Reading a program back marks it used (its modification time), so the ones a user runs
stay. Leftovers of killed writes (``*.partial``) older than :data:`PARTIAL_MAX_AGE_S` go too.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pathlib
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence

import jax
import jaxlib
import numpy as np

PACKAGE_DIR = pathlib.Path(__file__).resolve().parent
SUFFIX = ".jaxexport"
# A temporary file this old is a killed write's, not one another process is still writing.
PARTIAL_MAX_AGE_S = 3600.0


@functools.cache
def source_digest(package_dir: pathlib.Path = PACKAGE_DIR) -> str:
    """SHA-256 over the relative paths and bytes of every ``*.py`` file under ``package_dir``."""
    h = hashlib.sha256()
    for path in sorted(package_dir.rglob("*.py")):
        h.update(str(path.relative_to(package_dir)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def signature_parts(args: Sequence) -> tuple:
    """The arguments' tree structure and each leaf's ``(shape, dtype name)`` (PRNG keys by their
    key type), hashable: what a traced program is specialised to."""
    leaves, treedef = jax.tree_util.tree_flatten(tuple(args))
    return treedef, tuple((tuple(np.shape(x)), str(x.dtype)) for x in leaves)


def signature(args: Sequence) -> str:
    """:func:`signature_parts` as text, for the file key."""
    treedef, leaves = signature_parts(args)
    return json.dumps([str(treedef), [[list(shape), dtype] for shape, dtype in leaves]])


def program_key(name: str, static: dict, args: Sequence) -> str:
    """The file key of ``name`` traced with ``static`` settings for ``args`` (module doc)."""
    parts = {"name": name, "static": {k: repr(v) for k, v in sorted(static.items())}, "signature": signature(args),
             "jax": jax.__version__, "jaxlib": jaxlib.__version__, "backend": jax.default_backend(),
             "source": source_digest()}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:40]


def load_or_export(folder: str | os.PathLike, key: str, fn: Callable, args: Sequence, *,
                   max_bytes: int | None = None) -> tuple[jax.export.Exported, bool]:
    """The program ``fn(*args)`` stored under ``key`` in ``folder``: read back when it is
    there (and marked used), else traced, exported and written (atomically: a temporary file
    renamed), after which the folder is pruned to ``max_bytes`` (:func:`prune`; None: never).

    Returns ``(exported, loaded)``; ``loaded`` is False when the function was traced now.
    """
    folder = pathlib.Path(folder)
    path = folder / f"{key}{SUFFIX}"
    try:
        data = path.read_bytes()
    except FileNotFoundError:  # not stored yet, or pruned by another process
        data = None
    if data is not None:
        try:
            exported = jax.export.deserialize(bytearray(data))
        except Exception as e:  # noqa: BLE001 - any damage means: trace it again
            warnings.warn(f"{path}: a stored program that cannot be read back ({type(e).__name__}: {e}); "
                          "tracing the function again and replacing it", stacklevel=2)
        else:
            _mark_used(path)
            return exported, True
    exported = jax.export.export(jax.jit(fn))(*args)
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{key}.", suffix=".partial")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(exported.serialize())
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would keep a shared cache from other users
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    if max_bytes is not None:
        prune(folder, max_bytes, keep=(path.name,))
    return exported, False


def _mark_used(path: pathlib.Path) -> None:
    try:
        os.utime(path)
    except OSError:  # a read-only shared cache: its programs still run, they just age
        pass


def prune(folder: str | os.PathLike, max_bytes: int, *, keep: Sequence[str] = (),
          now: float | None = None) -> list[pathlib.Path]:
    """Delete the least recently used programs in ``folder`` (oldest modification time first)
    until the ``*.jaxexport`` files left hold at most ``max_bytes`` bytes, never those named in
    ``keep`` (file names); and every ``*.partial`` older than :data:`PARTIAL_MAX_AGE_S` seconds
    (at ``now``, default the current time). Files that another process removes meanwhile, or
    that this one may not delete, are skipped.

    Returns the paths deleted.
    """
    if max_bytes < 0:
        raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
    folder = pathlib.Path(folder)
    now = time.time() if now is None else now
    removed = []

    def stat(path):
        try:
            return path.stat()
        except FileNotFoundError:
            return None

    def remove(path) -> bool:  # whether the file is gone
        try:
            path.unlink()
        except FileNotFoundError:  # removed meanwhile by another process
            return True
        except OSError:  # another user's file in a shared cache: leave it
            return False
        removed.append(path)
        return True

    for path in folder.glob("*.partial"):
        st = stat(path)
        if st is not None and now - st.st_mtime > PARTIAL_MAX_AGE_S:
            remove(path)
    programs = [(st.st_mtime, path.name, st.st_size, path) for path in folder.glob(f"*{SUFFIX}")
                if (st := stat(path)) is not None]
    total = sum(size for _, _, size, _ in programs)
    for _, name, size, path in sorted(programs):
        if total <= max_bytes:
            break
        if name not in keep and remove(path):
            total -= size
    return removed
