"""ds_pmnet_jax.runtime: XLA options added before JAX starts, without overriding the user's; glibc's heap
settings; ds_pmnet_jax.huge_pages: the restart with transparent huge pages."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

from ds_pmnet_jax import huge_pages, runtime

PROBE = """
import json, os, warnings
from ds_pmnet_jax import runtime
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    added = runtime.add_xla_flags({flags!r})
import jax
jax.devices()  # the backend starts with the flags
print(json.dumps({{"added": added, "env": os.environ["XLA_FLAGS"], "warnings": [str(w.message) for w in caught]}}))
"""


def _probe(flags: str, user_flags: str) -> dict:
    env = dict(os.environ, XLA_FLAGS=user_flags, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", PROBE.format(flags=flags)], env=env, capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_flags_are_added_unknown_ones_skipped_and_the_users_kept():
    got = _probe("--xla_cpu_experimental_ynn_fusion_type= --xla_no_such_option_here=1 --xla_cpu_enable_fast_math=true",
                 "--xla_cpu_enable_fast_math=false")
    assert got["added"] == ["--xla_cpu_experimental_ynn_fusion_type="]
    assert got["env"] == "--xla_cpu_enable_fast_math=false --xla_cpu_experimental_ynn_fusion_type="
    assert len(got["warnings"]) == 1 and "--xla_no_such_option_here=1" in got["warnings"][0]


def test_adding_flags_after_the_backend_started_is_an_error():
    import jax

    jax.devices()
    with pytest.raises(RuntimeError, match="before JAX starts"):
        runtime.add_xla_flags("--xla_cpu_experimental_ynn_fusion_type=")


def test_flags_become_one_programs_options_with_their_types_and_the_process_flags_left_alone(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    with pytest.warns(UserWarning, match="xla_no_such_option_here"):
        got = runtime.flags_as_compiler_options(
            "--xla_cpu_experimental_ynn_fusion_type= --xla_cpu_use_fusion_emitters=False --xla_cpu_enable_fast_math "
            "--xla_cpu_parallel_codegen_split_count=4 --xla_no_such_option_here=1 --xla_cpu_enable_fast_min_max")
    # Typed as XLA takes them (it refuses the text "true" for a bool); the one $XLA_FLAGS sets is
    # left to the process-wide value, the unknown one dropped.
    assert got == {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_use_fusion_emitters": False,
                   "xla_cpu_parallel_codegen_split_count": 4, "xla_cpu_enable_fast_min_max": True}
    assert all(type(v) is type(w) for v, w in zip(got.values(), ("", False, 4, True)))
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=")
    assert runtime.flags_as_compiler_options("--xla_cpu_experimental_ynn_fusion_type=") == {}
    assert runtime.flags_as_compiler_options("") == {}
    with pytest.raises(ValueError, match="'xla_cpu_enable_fast_math' in"):
        runtime.flags_as_compiler_options("xla_cpu_enable_fast_math")


def test_the_compilation_cache_defaults_to_the_users_cache_folder_and_can_be_turned_off(tmp_path):
    """In child processes (the cache is process-wide JAX state): the default folder under $HOME,
    $DS_PMNET_CACHE_DIR, and '' for off; a compile then writes an entry into the folder."""
    code = (
        "import sys, jax, jax.numpy as jnp\n"
        "from ds_pmnet_jax import runtime\n"
        "arg = None if sys.argv[1] == 'default' else sys.argv[1]\n"
        "path = runtime.enable_compilation_cache(arg)\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
        "jax.jit(lambda x: jnp.sin(x) * 3.0)(jnp.ones(7)).block_until_ready()\n"
        "print(path)\n"
    )

    def run(arg, **env):
        full = {k: v for k, v in os.environ.items() if k != "DS_PMNET_CACHE_DIR"}
        full.update(HOME=str(tmp_path / "home"), JAX_PLATFORMS="cpu", **env)
        done = subprocess.run([sys.executable, "-c", code, arg], env=full, capture_output=True, text=True,
                              check=True)
        return done.stdout.strip().splitlines()[-1]

    default = tmp_path / "home" / ".cache" / "ds_pmnet_jax" / "jax_compilation_cache"
    assert run("default") == str(default) and any(default.iterdir())
    assert run("default", DS_PMNET_CACHE_DIR=str(tmp_path / "env")) == str(tmp_path / "env")
    assert any((tmp_path / "env").iterdir())
    assert run(str(tmp_path / "arg")) == str(tmp_path / "arg") and any((tmp_path / "arg").iterdir())
    assert run("") == "None" and run("default", DS_PMNET_CACHE_DIR="") == "None"


def test_cpu_description_names_the_model_and_the_vector_extensions(tmp_path):
    info = tmp_path / "cpuinfo"
    core = ("processor\t: {i}\nmodel name\t: AMD EPYC 7B13\n"
            "flags\t\t: fpu sse sse2 avx fma avx2 bmi2\n\n")
    info.write_text(core.format(i=0) + core.format(i=1))
    assert runtime.cpu_description(info) == f"AMD EPYC 7B13 (avx2, fma), {os.cpu_count()} cores"
    info.write_text("model name\t: Intel Xeon\nflags\t: avx512f avx512_vnni avx2 fma\n")
    assert runtime.cpu_description(info).startswith("Intel Xeon (avx512f, avx512_vnni, avx2, fma)")


RELEASE_PROBE = """
import ctypes, json
from ds_pmnet_jax import runtime

def rss_mib():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024

libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
start = rss_mib()
blocks = [libc.malloc(64 * 1024) for _ in range(4096)]  # 256 MiB of heap chunks, below mmap's threshold
for b in blocks:
    ctypes.memset(b, 1, 64 * 1024)
fence = libc.malloc(64 * 1024)  # live above them, so free() cannot shrink the heap by itself
for b in blocks:
    libc.free(b)
held = rss_mib()
released = runtime.release_freed_memory()
print(json.dumps({"start": start, "held": held, "after": rss_mib(), "released": released}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim and /proc are Linux's")
def test_release_freed_memory_hands_freed_heap_pages_back_to_the_os():
    out = subprocess.run([sys.executable, "-c", RELEASE_PROBE], env=huge_pages.without(os.environ), capture_output=True,
                         text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["released"]
    assert got["held"] - got["start"] > 200, got  # freed, but still resident
    assert got["held"] - got["after"] > 200, got  # handed back


# Touches a block the size of a program's temporaries 3 times (allocated, touched, freed) on
# another thread, as XLA's runs allocate, and lists the page faults of each touch.
TOUCH_BLOCKS = """
import ctypes, resource, threading
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
size = 256 * 2**20
faults = []

def run():
    for _ in range(3):
        b = libc.malloc(size)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        ctypes.memset(b, 1, size)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        libc.free(b)

t = threading.Thread(target=run)
t.start()
t.join()
"""

REUSE_PROBE = """
import json, sys
from ds_pmnet_jax import runtime
applied = runtime.reuse_heap_memory() if sys.argv[1] == "reuse" else None
""" + TOUCH_BLOCKS + """
print(json.dumps({"applied": applied, "faults": faults, "released": runtime.release_freed_memory()}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt and page-fault counts are Linux's")
def test_reused_heap_memory_is_touched_again_without_page_faults():
    def probe(mode):
        # glibc's defaults, whatever GLIBC_TUNABLES this session was started with.
        out = subprocess.run([sys.executable, "-c", REUSE_PROBE, mode], env=huge_pages.without(os.environ),
                             capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    pages = 256 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    default, reuse = probe("default"), probe("reuse")
    # glibc's defaults: each 256 MiB block is a fresh mapping, every page of it faulted in anew.
    assert min(default["faults"]) > 0.9 * pages, default
    # Reused: the first touch faults the pages in once, the next blocks take them back.
    assert reuse["applied"] is True
    assert reuse["faults"][0] > 0.9 * pages, reuse
    assert max(reuse["faults"][1:]) < 0.01 * pages, reuse


HUGE_PAGES_PROBE = """
import json, os, sys
from ds_pmnet_jax import huge_pages
if sys.argv[1] == "restart":
    huge_pages.restart()  # re-executes this same command line with the tunable
""" + TOUCH_BLOCKS + """
print(json.dumps({"faults": faults, "tunables": os.environ.get("GLIBC_TUNABLES"), "argv": sys.argv[1:]}))
"""


def _huge_pages_probe(mode: str, env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", HUGE_PAGES_PROBE, mode, "kept"], env=env, capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_huge_pages_environment_adds_the_tunable_once_and_keeps_the_users_choices(tmp_path):
    modes = {}
    for name, text in (("madvise", "always [madvise] never\n"), ("always", "[always] madvise never\n"),
                       ("never", "always madvise [never]\n")):
        modes[name] = tmp_path / name
        modes[name].write_text(text)
    assert [huge_pages.transparent_huge_pages_mode(p) for p in modes.values()] == ["madvise", "always", "never"]
    assert huge_pages.transparent_huge_pages_mode(tmp_path / "missing") is None
    version = os.confstr("CS_GNU_LIBC_VERSION") if hasattr(os, "confstr") else ""
    if not version.startswith("glibc") or tuple(int(v) for v in version.split()[1].split(".")[:2]) < (2, 35):
        assert huge_pages.environment({}, thp_path=modes["madvise"]) is None  # nothing glibc would read
        return
    add = huge_pages.environment
    assert add({"A": "1"}, thp_path=modes["madvise"]) == {"A": "1", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    assert add({}, thp_path=modes["always"])["GLIBC_TUNABLES"] == "glibc.malloc.hugetlb=1"
    both = add({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, thp_path=modes["madvise"])["GLIBC_TUNABLES"]
    assert both == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert huge_pages.without({"GLIBC_TUNABLES": both}) == {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}
    assert huge_pages.without({"GLIBC_TUNABLES": huge_pages.TUNABLE, "B": "2"}) == {"B": "2"}
    assert huge_pages.setting({"GLIBC_TUNABLES": both}, on=False) == {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}
    assert add({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, thp_path=modes["madvise"]) is None  # the user's
    assert add({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, thp_path=modes["madvise"]) is None  # set already
    assert add({"DS_PMNET_HUGE_PAGES": "0"}, thp_path=modes["madvise"]) is None
    assert add({}, thp_path=modes["never"]) is None and add({}, thp_path=tmp_path / "missing") is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's tunables and page-fault counts are Linux's")
def test_a_restart_with_huge_pages_faults_a_large_block_in_by_2_mib():
    """The restart re-executes the same command line with the tunable; a 256 MiB block touched on
    a thread then takes at most a few hundred faults, where glibc's defaults take one per page."""
    plain_env = huge_pages.without(dict(os.environ, DS_PMNET_HUGE_PAGES="1"))
    if huge_pages.environment(plain_env) is None:  # this machine's glibc or kernel has no such pages
        assert huge_pages.transparent_huge_pages_mode() not in ("always", "madvise") or \
            (huge_pages.glibc_version() or (0, 0)) < (2, 35)
        got = _huge_pages_probe("restart", plain_env)
        assert got["tunables"] is None and got["argv"] == ["restart", "kept"]
        return
    pages = 256 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    plain = _huge_pages_probe("plain", plain_env)
    restarted = _huge_pages_probe("restart", plain_env)
    off = _huge_pages_probe("restart", dict(plain_env, DS_PMNET_HUGE_PAGES="0"))
    assert min(plain["faults"]) > 0.9 * pages and plain["tunables"] is None, plain
    assert restarted["tunables"] == huge_pages.TUNABLE and restarted["argv"] == ["restart", "kept"], restarted
    assert max(restarted["faults"]) < 0.01 * pages, restarted
    assert off["tunables"] is None and min(off["faults"]) > 0.9 * pages, off


def test_train_py_restarts_once_with_huge_pages(tmp_path):
    """``train.py`` re-executes itself once with the tunable, and not with
    ``DS_PMNET_HUGE_PAGES=0``: a ``sitecustomize`` on the path records ``$GLIBC_TUNABLES`` at
    every interpreter start (``--help`` then exits)."""
    (tmp_path / "sitecustomize.py").write_text(
        "import os\nwith open(os.environ['STARTS_LOG'], 'a') as f:\n"
        "    f.write(repr(os.environ.get('GLIBC_TUNABLES')) + '\\n')\n")
    log = tmp_path / "starts.txt"
    root = pathlib.Path(__file__).resolve().parents[1]
    env = huge_pages.without(dict(os.environ, DS_PMNET_HUGE_PAGES="1", STARTS_LOG=str(log),
                                  PYTHONPATH=os.pathsep.join([str(tmp_path), str(root)])))
    out = subprocess.run([sys.executable, "train.py", "--help"], env=env, cwd=root, capture_output=True, text=True)
    assert out.returncode == 0 and "usage" in out.stdout, out.stderr[-2000:]
    starts = log.read_text().splitlines()
    expected = ["None"] if huge_pages.environment(env) is None else ["None", repr(huge_pages.TUNABLE)]
    assert starts == expected, starts
    subprocess.run([sys.executable, "train.py", "--help"], env=dict(env, DS_PMNET_HUGE_PAGES="0"), cwd=root,
                   capture_output=True, check=True)
    assert log.read_text().splitlines()[len(starts):] == ["None"]  # turned off: no restart
