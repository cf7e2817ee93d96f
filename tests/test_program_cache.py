"""Traced programs kept on disk (ds_pmnet_jax.program_cache) and the predictor that runs them."""

from __future__ import annotations

import dataclasses
import os
import pathlib

import jax
import numpy as np
import pytest

from ds_pmnet_jax import inference, program_cache, runtime
from ds_pmnet_jax.models.inputs import placeholder_inputs
from ds_pmnet_jax.models.patchmatchnet import PatchmatchNetConfig


def test_source_digest_follows_every_python_file_and_nothing_else(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    digest = program_cache.source_digest.__wrapped__  # uncached: the files change under it
    before = digest(pkg)
    (pkg / "notes.txt").write_text("not code")
    assert digest(pkg) == before
    (pkg / "sub" / "b.py").write_text("y = 3\n")
    changed = digest(pkg)
    assert changed != before
    (pkg / "c.py").write_text("")
    assert digest(pkg) != changed
    # A file moved to another folder is another package.
    (pkg / "c.py").unlink()
    (pkg / "sub" / "b.py").rename(pkg / "b.py")
    assert digest(pkg) != changed


def test_program_key_follows_shapes_settings_and_source(monkeypatch):
    args = (np.zeros((1, 3, 8, 8, 3), np.float32), jax.random.key(0))
    key = program_cache.program_key("f", {"config": 1}, args)
    assert key == program_cache.program_key("f", {"config": 1}, (np.ones((1, 3, 8, 8, 3), np.float32),
                                                                   jax.random.key(5)))  # values do not count
    others = [program_cache.program_key("g", {"config": 1}, args),
              program_cache.program_key("f", {"config": 2}, args),
              program_cache.program_key("f", {"config": 1}, (np.zeros((1, 3, 8, 16, 3), np.float32), args[1])),
              program_cache.program_key("f", {"config": 1}, (args[0].astype(np.float16), args[1])),
              program_cache.program_key("f", {"config": 1}, (args[0], np.zeros(2, np.uint32)))]
    monkeypatch.setattr(program_cache, "source_digest", lambda: "an edited package")
    others.append(program_cache.program_key("f", {"config": 1}, args))
    assert len({key, *others}) == len(others) + 1


@pytest.fixture(scope="module")
def port():
    """The PatchmatchNet port, random weights, on a small 3-view input. With the session's
    persistent compilation cache on, as evaluate.py has it: each "new process" below compiles
    the same program again, which the cache makes quick."""
    runtime.enable_compilation_cache()
    cfg = PatchmatchNetConfig()
    variables = inference.init_variables(cfg, jax.random.key(0))
    images, K, E, depth_range = placeholder_inputs(1, 3, 32, 40)
    images = np.random.default_rng(0).uniform(size=images.shape).astype(np.float32)
    args = (variables, images, K, E, depth_range, jax.random.key(7))
    return cfg, args, inference.make_predict_fn(cfg)(*args)


def _assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_stored_program_computes_the_forward_and_is_read_back_not_traced(port, tmp_path, monkeypatch):
    cfg, args, direct = port
    monkeypatch.setattr(inference, "STORED_RUNS", {})
    first = inference.make_predict_fn(cfg, program_dir=tmp_path)
    _assert_same(first(*args), direct)
    files = list(tmp_path.glob("*.jaxexport"))
    assert len(files) == 1 and not first.programs_loaded
    assert not list(tmp_path.glob("*.partial"))

    # A new process: nothing in memory, and a forward that must not be traced again.
    monkeypatch.setattr(inference, "STORED_RUNS", {})

    def no_tracing(*_):
        raise AssertionError("the stored program was traced again")

    second = dataclasses.replace(inference.make_predict_fn(cfg, program_dir=tmp_path), forward=no_tracing)
    _assert_same(second(*args), direct)
    assert second.programs_loaded == {files[0].stem}

    # Another input shape is another program.
    variables, images, K, E, depth_range, key = args
    small = (variables, images[:, :, :16, :24], K, E, depth_range, key)
    first(*small)
    assert len(list(tmp_path.glob("*.jaxexport"))) == 2


def test_damaged_program_is_traced_again_and_replaced(port, tmp_path, monkeypatch):
    cfg, args, direct = port
    monkeypatch.setattr(inference, "STORED_RUNS", {})
    inference.make_predict_fn(cfg, program_dir=tmp_path)(*args)
    (path,) = tmp_path.glob("*.jaxexport")
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])  # a write cut short
    monkeypatch.setattr(inference, "STORED_RUNS", {})
    again = inference.make_predict_fn(cfg, program_dir=tmp_path)
    with pytest.warns(UserWarning, match=str(path.name)):
        out = again(*args)
    _assert_same(out, direct)
    assert not again.programs_loaded
    # Replaced by the program traced again, whole: a new process reads it back.
    jax.export.deserialize(bytearray(path.read_bytes()))
    assert path.stat().st_size == len(good)


def test_a_new_signature_is_compiled_then_the_freed_memory_released_then_run(port, monkeypatch):
    """The first call for an input signature compiles (or loads from the persistent cache), hands
    the compiler's freed memory back, and runs the executable it compiled: nothing compiles after
    the release, and a second call neither compiles nor releases."""
    cfg, args, _ = port
    variables, images, K, E, depth_range, key = args
    args = (variables, images[:, :, :24, :32], K, E, depth_range, key)  # a shape no other test compiles
    order = []

    def on_event(name, *_, **__):
        if name in ("/jax/core/compile/backend_compile_duration", "/jax/compilation_cache/cache_retrieval_time_sec"):
            order.append("compile")

    predict = inference.make_predict_fn(cfg)
    # Before the run: the predictor records a signature's run only after compiling and releasing.
    monkeypatch.setattr(runtime, "release_freed_memory",
                        lambda: order.append("release" if not predict.runs else "release after a run") or True)
    jax.monitoring.register_event_duration_secs_listener(on_event)
    try:
        first = predict(*args)
        assert order and set(order[:-1]) == {"compile"} and order[-1] == "release", order
        second = predict(*args)
        assert order[-1] == "release" and order.count("release") == 1, order
    finally:
        jax.monitoring.unregister_event_duration_listener(on_event)
    assert first["depth"].shape == (1, 24, 32) and np.isfinite(np.asarray(first["depth"])).all()
    _assert_same(first, second)


def test_prune_deletes_the_least_recently_used_programs_until_under_the_limit(tmp_path):
    def program(name, size, mtime):
        path = tmp_path / f"{name}{program_cache.SUFFIX}"
        path.write_bytes(b"x" * size)
        os.utime(path, (mtime, mtime))
        return path

    now = 1e6
    a, b, c, d = program("a", 100, now - 30), program("b", 200, now - 10), program("c", 300, now - 20), \
        program("d", 400, now - 40)
    killed, writing = tmp_path / ".k.1.partial", tmp_path / ".k.2.partial"
    for path, age in ((killed, program_cache.PARTIAL_MAX_AGE_S + 1), (writing, 5.0)):
        path.write_bytes(b"y" * 50)
        os.utime(path, (now - age, now - age))
    # 1000 bytes over a 750 limit: d is the oldest but kept, then a (-> 900) and c (-> 600) go.
    removed = program_cache.prune(tmp_path, 750, keep=(d.name,), now=now)
    assert set(removed) == {a, c, killed}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([b.name, d.name, writing.name])
    # Under the limit: nothing goes; a limit of 0 leaves only what is kept.
    assert program_cache.prune(tmp_path, 600, now=now) == []
    assert program_cache.prune(tmp_path, 0, keep=(b.name,), now=now) == [d]
    with pytest.raises(ValueError, match="max_bytes"):
        program_cache.prune(tmp_path, -1)


def test_program_cache_limit_comes_from_the_environment(monkeypatch):
    monkeypatch.delenv("DS_PMNET_PROGRAMS_MAX_MIB", raising=False)
    assert runtime.program_cache_max_bytes() == runtime.DEFAULT_PROGRAMS_MAX_MIB * 2**20
    monkeypatch.setenv("DS_PMNET_PROGRAMS_MAX_MIB", "2.5")
    assert runtime.program_cache_max_bytes() == int(2.5 * 2**20)
    for bad in ("lots", "-1", "nan", "inf"):
        monkeypatch.setenv("DS_PMNET_PROGRAMS_MAX_MIB", bad)
        with pytest.raises(ValueError, match="DS_PMNET_PROGRAMS_MAX_MIB"):
            runtime.program_cache_max_bytes()
    # Without a program folder the limit is not read (a bad value cannot stop a plain forward).
    assert inference.make_predict_fn(PatchmatchNetConfig()).program_max_bytes is None


def test_a_full_program_folder_keeps_the_programs_used_last(port, tmp_path, monkeypatch):
    """A predictor prunes its folder after writing a program: with room for one program, the
    new one stays and the older goes; reading a program back marks it used."""
    cfg, args, direct = port
    variables, images, K, E, depth_range, key = args
    small = (variables, images[:, :, :16, :24], K, E, depth_range, key)
    monkeypatch.setattr(inference, "STORED_RUNS", {})
    inference.make_predict_fn(cfg, program_dir=tmp_path)(*args)
    (full,) = tmp_path.glob(f"*{program_cache.SUFFIX}")
    os.utime(full, (1.0, 1.0))  # long unused, until read back:
    monkeypatch.setattr(inference, "STORED_RUNS", {})
    _assert_same(inference.make_predict_fn(cfg, program_dir=tmp_path)(*args), direct)
    assert full.stat().st_mtime > 1.0
    monkeypatch.setattr(inference, "STORED_RUNS", {})
    limited = inference.make_predict_fn(cfg, program_dir=tmp_path, program_max_bytes=full.stat().st_size)
    out = limited(*small)
    (kept,) = tmp_path.glob(f"*{program_cache.SUFFIX}")
    assert kept != full and not full.exists()
    assert np.asarray(out["depth"]).shape == (1, 16, 24)  # the program just written ran


def test_prune_leaves_a_program_it_may_not_delete_and_goes_on(tmp_path, monkeypatch):
    """In a cache shared between users a program may be another user's: pruning skips it, does
    not count it as freed, and deletes the next least recently used one instead."""
    paths = []
    for i, size in enumerate((300, 300, 300)):
        path = tmp_path / f"p{i}{program_cache.SUFFIX}"
        path.write_bytes(b"x" * size)
        os.utime(path, (100.0 + i, 100.0 + i))
        paths.append(path)
    unlink = pathlib.Path.unlink

    def guarded(self, *a, **k):
        if self == paths[0]:
            raise PermissionError(13, "Permission denied", str(self))
        return unlink(self, *a, **k)

    monkeypatch.setattr(pathlib.Path, "unlink", guarded)
    # 900 bytes over a 600 limit: p0 (the oldest) cannot go, so p1 goes and 600 are left.
    assert program_cache.prune(tmp_path, 600, now=200.0) == [paths[1]]
    assert paths[0].exists() and paths[2].exists()
