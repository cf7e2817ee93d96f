"""Shared test fixtures.

``shared_dir`` points at ``../shared`` (relative to the repository root). A test that needs it
skips with a reason when it is absent, and fails instead when ``DS_PMNET_REQUIRE_SHARED=1``
(as ``.ci/run`` sets), so CI can never skip a real-data test silently.
"""

import importlib.util
import os
import pathlib

# Fake CPU devices for the sharding tests; set before JAX initialises its backends.
os.environ.setdefault("JAX_NUM_CPU_DEVICES", "2")

import atexit  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

# A folder of this test session's own, made by the first process (the xdist workers inherit it).
if "DS_PMNET_TEST_SESSION_DIR" not in os.environ:
    os.environ["DS_PMNET_TEST_SESSION_DIR"] = tempfile.mkdtemp(prefix="ds_pmnet_test_session_")
    atexit.register(shutil.rmtree, os.environ["DS_PMNET_TEST_SESSION_DIR"], ignore_errors=True)
SESSION_DIR = pathlib.Path(os.environ["DS_PMNET_TEST_SESSION_DIR"])

# The persistent compilation cache, which `evaluate.main`, a few tests and the evaluate.py and
# train.py subprocesses turn on, lives there: the suite starts as cold as on a clean CI machine
# (a warm ~/.cache would hide compile time), and later tests still reuse what earlier ones
# compiled. A DS_PMNET_CACHE_DIR set by the caller is kept ('' for no cache). It stays off in a
# test process until something turns it on: turned on for the whole session, it read back no
# more programs than this (the README's "Run the tests").
os.environ.setdefault("DS_PMNET_CACHE_DIR", str(SESSION_DIR / "jax_compilation_cache"))
# What each test process read back from it, added up in the summary line.
_CACHE_READS = {"programs": 0, "seconds": 0.0}


def _count_cache_read(event: str, seconds: float, **_) -> None:
    if event == "/jax/compilation_cache/compile_time_saved_sec":
        _CACHE_READS["programs"] += 1
        _CACHE_READS["seconds"] += seconds


jax.monitoring.register_event_duration_secs_listener(_count_cache_read)


def pytest_sessionfinish(session):
    if _CACHE_READS["programs"]:
        (SESSION_DIR / f"cache-reads-{os.getpid()}.json").write_text(json.dumps(_CACHE_READS))


def pytest_terminal_summary(terminalreporter):
    reads = [json.loads(p.read_text()) for p in SESSION_DIR.glob("cache-reads-*.json")]
    terminalreporter.write_line(
        f"persistent compilation cache: {sum(r['programs'] for r in reads)} programs read back by the test processes, "
        f"{sum(r['seconds'] for r in reads):.0f} s of compiling saved")


REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"


def _require_shared() -> bool:
    return os.environ.get("DS_PMNET_REQUIRE_SHARED", "") == "1"


def shared_path(*parts: str) -> pathlib.Path:
    """Path inside ../shared; skips (or fails under DS_PMNET_REQUIRE_SHARED=1) when absent."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        msg = f"{path} is absent (../shared is not beside the repository)"
        if _require_shared():
            pytest.fail(msg + " and DS_PMNET_REQUIRE_SHARED=1", pytrace=False)
        pytest.skip(msg)
    return path


@pytest.fixture
def shared_dir() -> pathlib.Path:
    return shared_path()


def script_module(name: str):
    """``scripts/<name>.py`` imported as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, REPO_ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
