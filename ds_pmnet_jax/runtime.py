"""Process-level JAX settings shared by the entry points (train, evaluate, benchmarks)."""

from __future__ import annotations

import ctypes
import functools
import math
import os
import pathlib
import subprocess
import sys
import warnings

import jax
import jax._src.xla_bridge
import numpy as np

DEFAULT_CACHE_DIR = pathlib.Path.home() / ".cache" / "ds_pmnet_jax" / "jax_compilation_cache"
# The size limit of the traced programs' folder (program_cache.prune), in MiB.
DEFAULT_PROGRAMS_MAX_MIB = 1024


def cpu_description(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> str:
    """``"AMD EPYC 7B13 (avx2, fma), 2 cores"``: the CPU model, its wide vector extensions and
    the core count, for the header of every benchmark table (speed depends on all three)."""
    name, flags = "unknown CPU", set()
    try:
        for line in pathlib.Path(cpuinfo).read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and name == "unknown CPU":
                name = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:  # not Linux
        import platform

        name = platform.processor() or name
    wide = [f for f in ("avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "avx2", "fma") if f in flags]
    return f"{name} ({', '.join(wide) or 'no AVX'}), {os.cpu_count()} cores"


def enable_compilation_cache(cache_dir: str | os.PathLike | None = None) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache, so a second run skips most compilation.

    ``cache_dir`` defaults to ``$DS_PMNET_CACHE_DIR`` or ``~/.cache/ds_pmnet_jax/...``; an empty
    string (or ``DS_PMNET_CACHE_DIR=""``) leaves the cache off. Returns the folder used.
    """
    if cache_dir is None:
        cache_dir = os.environ.get("DS_PMNET_CACHE_DIR", str(DEFAULT_CACHE_DIR))
    if not str(cache_dir):
        return None
    path = pathlib.Path(cache_dir).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def add_compilation_cache_argument(parser) -> None:
    """``--compilation-cache DIR`` on an ``argparse`` parser: its value goes to
    :func:`enable_compilation_cache` (None: the default folder; '': off)."""
    parser.add_argument("--compilation-cache", default=None, metavar="DIR",
                        help="the persistent compilation cache, with the traced forward beside it, so a second run "
                             "skips most compiling (default: $DS_PMNET_CACHE_DIR or "
                             "~/.cache/ds_pmnet_jax/jax_compilation_cache; '' turns it off)")


def program_cache_dir() -> pathlib.Path | None:
    """Where traced programs are kept (``program_cache``): ``programs/`` inside the persistent
    compilation cache that :func:`enable_compilation_cache` turned on; None while it is off."""
    cache_dir = jax.config.jax_compilation_cache_dir
    return pathlib.Path(cache_dir) / "programs" if cache_dir else None


def program_cache_max_bytes() -> int:
    """The size limit of :func:`program_cache_dir` in bytes: ``$DS_PMNET_PROGRAMS_MAX_MIB`` MiB, or
    :data:`DEFAULT_PROGRAMS_MAX_MIB`. Past it, the programs used least recently are deleted."""
    text = os.environ.get("DS_PMNET_PROGRAMS_MAX_MIB", "").strip()
    if not text:
        return DEFAULT_PROGRAMS_MAX_MIB * 2**20
    try:
        mib = float(text)
    except ValueError:
        mib = -1.0
    if not 0 <= mib < math.inf:  # NaN and inf too
        raise ValueError(f"DS_PMNET_PROGRAMS_MAX_MIB must be a size in MiB (a number >= 0), got {text!r}")
    return int(mib * 2**20)


def release_freed_memory() -> bool:
    """Hand the heap memory this process has freed back to the OS (glibc's ``malloc_trim(0)``).

    XLA's compiler frees most of what it allocates when a compile ends, but glibc keeps freed
    pages in its arenas, so the process would stay resident at its compile peak while the
    compiled forward then allocates its buffers beside it. Called between a compile and the
    first run (``inference.Predictor``). Returns False where the C library has no
    ``malloc_trim`` (not glibc), where it does nothing.
    """
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True


# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8


def reuse_heap_memory() -> bool:
    """Make glibc's malloc keep the memory a compiled program frees, so its next run reuses it.

    XLA:CPU allocates a program's temporary buffers anew for every run. By default glibc serves
    each large block with a fresh ``mmap`` and unmaps it on ``free``, so every run touches its
    temporaries for the first time again: one page fault and one page zeroed by the kernel per
    4 KiB (about 275,000 faults per ``synthetic_cpu`` training step, a DS-PMNet forward at
    800x600 about 300,000). With one arena for all threads, no ``mmap`` for large blocks
    (``M_MMAP_MAX = 0``) and no automatic trimming (``M_TRIM_THRESHOLD`` at its maximum), freed
    blocks stay in the heap and the next run takes them back without a fault.
    The computed values do not change.

    Process-wide and for the rest of the process; call it first thing, before JAX starts its
    threads. ``train.py`` does with ``train.reuse_heap_memory=True`` (off by default: see
    ``TrainConfig``); the one arena makes XLA's multi-threaded compile slower. ``evaluate.py``
    does not: there the heap's fragments raised the peak RSS
    (``benchmarks/bench_vs_official.py``'s ``*_reuse_heap_memory`` rows) and the forward ran no
    faster. Freed memory is still handed back where the code asks for it
    (:func:`release_freed_memory`). Returns False where the C library is not glibc (nothing is
    changed).
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # -1 is read as an unsigned size: the largest threshold, so the heap top is never trimmed
    # on free (the positive maximum, 2 GiB, is below a training step's freed temporaries).
    return all(mallopt(param, value) == 1
               for param, value in ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, -1)))


def _accepted_by_xla(flag: str) -> bool:
    """Whether this jaxlib's XLA knows ``flag``: an unknown flag in ``XLA_FLAGS`` aborts the
    process, so it is tried in a child process first."""
    env = dict(os.environ, XLA_FLAGS=flag, JAX_PLATFORMS="cpu")
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], env=env, capture_output=True)
    return probe.returncode == 0


@functools.cache
def _xla_takes(name: str, value) -> bool:
    """Whether this jaxlib's XLA knows the compile option ``name`` and, for an enum option, its
    ``value`` (a trivial compile with it: XLA refuses an unknown name or enum value). Cached: it
    is a fact about the installed jaxlib."""
    try:
        jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(np.float32(0)).compile()
    except Exception as e:  # noqa: BLE001 - jaxlib's error type differs between versions
        if "No such compile option" in str(e) or "is not a valid enum value" in str(e):
            return False
        raise
    return True


def known_compiler_options(options: dict) -> dict:
    """``options`` without those this jaxlib's XLA does not know (the option, or the value of an
    enum option), each dropped one named in a warning: a model's own options are tuning, so an
    older or newer jaxlib runs the model without them."""
    kept = {}
    for name, value in options.items():
        if _xla_takes(name, value):
            kept[name] = value
        else:
            warnings.warn(f"this jaxlib's XLA does not know the compile option {name!r} (or its value {value!r}); "
                          "compiling without it", stacklevel=2)
    return kept


def add_xla_flags(flags: str) -> list[str]:
    """Append space-separated XLA ``flags`` to ``$XLA_FLAGS``; returns those added.

    Must run before JAX starts its backend (the first computation, or ``jax.devices()``). A
    flag whose name the user already set in ``XLA_FLAGS`` is left to the user's value, and one
    this jaxlib does not know is skipped with a warning (XLA would abort on it).
    """
    if jax._src.xla_bridge.backends_are_initialized():  # noqa: SLF001 - no public query exists
        raise RuntimeError("add_xla_flags must run before JAX starts its backend")
    current = os.environ.get("XLA_FLAGS", "")
    set_names = _names_in_xla_flags()
    added = []
    for flag in flags.split():
        if flag.split("=")[0] in set_names:
            continue
        if not _accepted_by_xla(flag):
            warnings.warn(f"this jaxlib's XLA does not know {flag!r}; running without it", stacklevel=2)
            continue
        added.append(flag)
    if added:
        os.environ["XLA_FLAGS"] = " ".join([current] + added).strip()
    return added


def _names_in_xla_flags() -> set[str]:
    """The flag names (``--name``) that ``$XLA_FLAGS`` sets."""
    return {f.split("=")[0] for f in os.environ.get("XLA_FLAGS", "").split()}


def flags_as_compiler_options(flags: str) -> dict:
    """Space-separated XLA ``flags`` (``--name=value``; a bare ``--name`` is true) as one
    program's compile options (``jax.jit``'s ``compiler_options``): ``{name: value}``.

    It gives a jitted function the options that :func:`add_xla_flags` would give the whole
    process, where that is too late (JAX's backend already started: a notebook, the tests) or
    too wide. A flag whose name ``$XLA_FLAGS`` already sets is left out: the process-wide value
    then applies to every compile (the user's, or the same flag ``add_xla_flags`` put there),
    so a process that ran ``add_xla_flags(flags)`` first compiles the same program with or
    without these options. One this jaxlib's XLA does not know is dropped with a warning
    (:func:`known_compiler_options`).
    """
    already = _names_in_xla_flags()
    options = {}
    for flag in flags.split():
        if not flag.startswith("--"):
            raise ValueError(f"XLA flag {flag!r} in {flags!r} does not start with '--'")
        name, sep, value = flag.partition("=")
        if name not in already:
            options[name[2:]] = _option_value(value) if sep else True
    return known_compiler_options(options)


def _option_value(text: str):
    """A flag's value as XLA's compile options take it: a bool, an int or a float where the
    text is one (XLA refuses the text "true" for a bool option), else the text (enums, lists)."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text
