"""Transparent huge pages for the memory XLA:CPU allocates, set when a process starts.

XLA:CPU allocates a program's temporary buffers anew for every run, and glibc maps each large
block afresh (``mmap``) and unmaps it on ``free``. So every run faults its temporaries in again,
one 4 KiB page at a time, and the kernel zeroes each page (the README's training-step benchmark
counts these faults). glibc 2.35 and later can ask the kernel for transparent huge pages on the
memory it maps (``madvise(MADV_HUGEPAGE)``), so that one fault brings in 2 MiB: the tunable
:data:`TUNABLE`, which glibc reads from ``$GLIBC_TUNABLES`` only when a process starts. Memory
is still unmapped on ``free`` as by default (unlike ``runtime.reuse_heap_memory``), and the
computed values do not change.

Training's entry points (``train.py``, ``python -m ds_pmnet_jax.train``) call :func:`restart`
first thing, which re-executes the process with the tunable where it is missing;
``DS_PMNET_HUGE_PAGES=0`` turns this off. Inference keeps glibc's defaults (the README's
"Page faults: transparent huge pages" says why). Standard library only, so that ``train.py``
restarts before JAX is imported.
"""

from __future__ import annotations

import os
import pathlib
import sys
import warnings

TUNABLE = "glibc.malloc.hugetlb=1"
THP_MODE_PATH = "/sys/kernel/mm/transparent_hugepage/enabled"


def transparent_huge_pages_mode(path: str | os.PathLike = THP_MODE_PATH) -> str | None:
    """The kernel's transparent-huge-page mode, ``"always"``, ``"madvise"`` or ``"never"`` (the
    bracketed word in ``path``); None where it cannot be read (not Linux)."""
    try:
        text = pathlib.Path(path).read_text()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1:end] if 0 <= start < end else None


def glibc_version() -> tuple[int, int] | None:
    """``(major, minor)`` of the C library when it is glibc, else None."""
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()  # "glibc 2.36"
        major, minor = version.split(".")[:2]
        return (int(major), int(minor)) if name == "glibc" else None
    except (AttributeError, OSError, TypeError, ValueError):  # no confstr, or not glibc
        return None


def environment(environ: dict[str, str] | None = None, *, thp_path: str | os.PathLike = THP_MODE_PATH
                ) -> dict[str, str] | None:
    """A copy of ``environ`` (default ``os.environ``) with :data:`TUNABLE` added to
    ``$GLIBC_TUNABLES``, or None where there is nothing to add: ``$DS_PMNET_HUGE_PAGES`` is
    ``0``; the C library is not glibc 2.35 or later; the kernel's mode
    (:func:`transparent_huge_pages_mode` of ``thp_path``) is neither ``always`` nor ``madvise``;
    or ``$GLIBC_TUNABLES`` already sets ``glibc.malloc.hugetlb`` (the user's value, or a restart's).
    """
    environ = dict(os.environ if environ is None else environ)
    if environ.get("DS_PMNET_HUGE_PAGES", "1").strip() == "0":
        return None
    if (glibc_version() or (0, 0)) < (2, 35) or transparent_huge_pages_mode(thp_path) not in ("always", "madvise"):
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb=" in tunables:
        return None
    environ["GLIBC_TUNABLES"] = f"{tunables}:{TUNABLE}" if tunables else TUNABLE
    return environ


def without(environ: dict[str, str]) -> dict[str, str]:
    """A copy of ``environ`` without :data:`TUNABLE` in ``$GLIBC_TUNABLES`` (for a process that
    should run with glibc's defaults, such as a benchmark's baseline)."""
    environ = dict(environ)
    kept = [t for t in environ.get("GLIBC_TUNABLES", "").split(":") if t and t != TUNABLE]
    if kept:
        environ["GLIBC_TUNABLES"] = ":".join(kept)
    else:
        environ.pop("GLIBC_TUNABLES", None)
    return environ


def setting(environ: dict[str, str], on: bool) -> dict[str, str]:
    """A copy of ``environ`` with the tunable where ``on`` (and :func:`environment` adds it),
    without it otherwise: a child process's environment, huge pages on or off."""
    plain = without(environ)
    return (environment(plain) or plain) if on else plain


def restart() -> None:
    """Re-execute this process with :func:`environment`'s tunable where it is missing.

    For a command-line entry point only (``train.py``), called first thing: the interpreter
    restarts with the same command line (``sys.orig_argv``) and the tunable, which its child
    processes inherit.
    Library code never calls it. Where nothing needs adding, or the restart fails (with a
    warning), the process goes on as it is.
    """
    environ = environment()
    if environ is None or not getattr(sys, "orig_argv", None) or not sys.executable:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], environ)
    except OSError as e:
        warnings.warn(f"could not restart with {TUNABLE} ({e}); running without huge pages", stacklevel=2)
