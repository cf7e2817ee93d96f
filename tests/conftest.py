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
import shutil  # noqa: E402
import tempfile  # noqa: E402

import pytest  # noqa: E402

# The persistent compilation cache, which `evaluate.main` and the training subprocesses turn on,
# points at a folder of this session's own: the suite starts as cold as on a clean CI machine
# (a warm ~/.cache would hide compile time), and later tests still reuse what earlier ones
# compiled. A DS_PMNET_CACHE_DIR set by the caller is kept.
if "DS_PMNET_CACHE_DIR" not in os.environ:
    _SESSION_CACHE = tempfile.mkdtemp(prefix="ds_pmnet_test_jax_cache_")
    os.environ["DS_PMNET_CACHE_DIR"] = _SESSION_CACHE
    atexit.register(shutil.rmtree, _SESSION_CACHE, ignore_errors=True)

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
