"""v2r.io.cache: the patient cache (reuse, stale and corrupt entries rebuilt), v2r prepare."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import CASES
from v2r.io import cache
from v2r.cli.app import app

from conftest import tiny_pipeline

KIND = cache.Kind("test-item", 1, lambda x: {"x": x}, lambda d: d["x"])



def test_fetch_reuses_and_rebuilds_what_cannot_be_trusted(tmp_path):
    built = []

    def build():
        built.append(1)
        return np.arange(5.0)

    store = cache.Cache(tmp_path)
    with cache.use(store), cache.recording() as rec:
        a = cache.fetch(KIND, ("mesh", 1), build)
        assert rec == {"test-item": "miss"} and len(built) == 1
        cache.clear_memory()
        b = cache.fetch(KIND, ("mesh", 1), build)
        assert rec == {"test-item": "hit"} and len(built) == 1
        np.testing.assert_array_equal(a, b)
        # a second stage taking the same item from memory does not hide where it came from
        assert cache.fetch(KIND, ("mesh", 1), build) is b and rec == {"test-item": "hit"}
    with cache.use(store), cache.recording() as rec:
        assert cache.fetch(KIND, ("mesh", 1), build) is b and rec == {"test-item": "memory"}
    (path,) = tmp_path.glob("test-item-*.npz")
    # an item built in memory alone is stored when a cache that lacks it becomes active
    with cache.use(None):
        m = cache.fetch(KIND, ("mesh", 2), build)
    with cache.use(store), cache.recording() as rec:
        assert cache.fetch(KIND, ("mesh", 2), build) is m and rec == {"test-item": "memory; stored"}
    with cache.use(store), cache.recording() as rec:
        assert cache.fetch(KIND, ("mesh", 2), build) is m and rec == {"test-item": "memory"}
    (path2,) = [p for p in tmp_path.glob("test-item-*.npz") if p != path]
    cache.clear_memory()
    with cache.use(store), cache.recording() as rec:
        np.testing.assert_array_equal(cache.fetch(KIND, ("mesh", 2), build), m)
        assert rec == {"test-item": "hit"} and len(built) == 2
    path2.unlink()
    cache.clear_memory()
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind

    for damage, why in ((lambda p: p.write_bytes(p.read_bytes()[:50]), "unreadable"),
                        (lambda p: _rewrite(p, x=np.arange(5.0) + 1), "corrupt"),
                        (lambda p: _rewrite(p, meta={"version": 0}), "stale")):
        damage(path)
        cache.clear_memory()
        with cache.use(store), cache.recording() as rec:
            c = cache.fetch(KIND, ("mesh", 1), build)
        assert rec["test-item"].startswith(f"rebuilt: {why}"), rec
        np.testing.assert_array_equal(c, a)
        cache.clear_memory()
        with cache.use(store), cache.recording() as rec:
            cache.fetch(KIND, ("mesh", 1), build)
        assert rec == {"test-item": "hit"}  # the rebuilt entry is sound again
    assert len(built) == 5
    cache.clear_memory()


def _rewrite(path, x=None, meta=None):
    """Rewrite an entry with another array or other metadata, keeping the rest."""
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    m = json.loads(str(d["__meta__"]))
    m.update(meta or {})
    d["__meta__"] = np.array(json.dumps(m))
    if x is not None:
        d["x"] = x
    with open(path, "wb") as f:
        np.savez(f, **d)


def test_fetch_random_leaves_the_generator_where_building_would():
    kind = cache.Kind("test-random", 1, lambda it: {"x": it[0], "s": np.array(it[1])},
                      lambda d: (d["x"], str(d["s"])))
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    a = cache.fetch_random(kind, ("k",), r1, lambda r: r.random(4))
    b = cache.fetch_random(kind, ("k",), r2, lambda r: pytest.fail("built twice"))  # from memory
    np.testing.assert_array_equal(a, b)
    assert r1.random() == r2.random()
    cache.clear_memory()


def test_remember_builds_once_per_content_and_never_touches_the_disk(tmp_path):
    built = []
    a = np.arange(6.0)
    with cache.use(cache.Cache(tmp_path)):
        first = cache.remember("test-memo", (a,), lambda: built.append(1) or a.sum())
        again = cache.remember("test-memo", (a.copy(),), lambda: pytest.fail("built twice"))  # same content
        other = cache.remember("test-memo", (a + 1,), lambda: built.append(2) or (a + 1).sum())
    assert first == again == 15.0 and other == 21.0 and built == [1, 2]
    assert list(tmp_path.iterdir()) == []
    cache.clear_memory()


@pytest.mark.slow
def test_prepare_then_register_reuses_it_and_rebuilds_a_corrupt_entry(small_case_dir, tmp_path):
    case = tmp_path / "case"
    shutil.copytree(small_case_dir, case)
    tiny = tiny_pipeline(tmp_path)
    store = tmp_path / "cache"
    runner = CliRunner()
    cache.clear_memory()
    res = runner.invoke(app, ["prepare", str(case / "preop.ply"), "--cache", str(store), "--pipeline", str(tiny)])
    assert res.exit_code == 0, res.output
    names = {"rigid-surface", "rigid-features", "surface-samples", "elastic"}
    # the volume mesh of the outputs (deformation.npz) is prepared too
    assert {n for n in names | {"volume-mesh"} if list(store.glob(f"{n}-*.npz"))} == names | {"volume-mesh"}, \
        list(store.iterdir())

    def register(out, *extra):
        cache.clear_memory()  # a new process would start with an empty memory
        r = runner.invoke(app, ["register", str(case), "--pipeline", str(tiny), "--out", str(out), "--quiet",
                                "--threads", "1", "--cache", str(store), *extra])
        assert r.exit_code == 0, r.output
        return json.loads((out / "result.json").read_text())

    first = register(tmp_path / "a")
    # the outputs' volume mesh is reused too, and said so
    assert first["extra"]["cache"] == {"dir": str(store), "items": {n: "hit" for n in names | {"volume-mesh"}}}
    (elastic,) = store.glob("elastic-*.npz")
    elastic.write_bytes(elastic.read_bytes()[: len(elastic.read_bytes()) // 2])
    second = register(tmp_path / "b")
    items = second["extra"]["cache"]["items"]
    assert items["elastic"].startswith("rebuilt: unreadable") and items["surface-samples"] == "hit"
    # what was rebuilt is what was read: the same registration, bit for bit (one thread)
    assert (tmp_path / "a" / "warped.ply").read_bytes() == (tmp_path / "b" / "warped.ply").read_bytes()
    third = register(tmp_path / "c", "--no-cache")
    assert third["extra"]["cache"] == {"dir": None, "items": {n: "off" for n in items}}
    assert (tmp_path / "a" / "warped.ply").read_bytes() == (tmp_path / "c" / "warped.ply").read_bytes()
    cache.clear_memory()


# ---------------------------------------------------------------- an unusable cache is a warning

def _register_rigid(out, *args, env=None):
    import subprocess
    import sys

    from conftest import ROOT

    return subprocess.run([sys.executable, "-m", "v2r", "register", str(CASES / "p2ilf-rigid"), "--pipeline", "rigid",
                           "--out", str(out), "--quiet", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}, timeout=300)


@pytest.mark.slow
def test_an_unusable_cache_location_is_a_warning_and_the_run_goes_on(tmp_path):
    """The cache only saves time: a read-only HOME (no --cache), --cache under a file or on
    /proc or /sys give one warning (stderr and result.json) and a complete result. The run
    goes through ``v2r register`` once (the HOME case); the other locations give the same
    warning from the one place the command asks (``open_store``)."""
    from v2r.io.cache import open_store

    (tmp_path / "file").write_text("x")
    for where in (tmp_path / "file" / "c", Path("/proc/v2r"), Path("/sys/v2r")):
        store, warning = open_store(where)
        assert store is None and warning.startswith(f"patient cache {where}: ") \
            and warning.endswith("this run goes on without the disk cache"), warning
    out = tmp_path / "out"
    r = _register_rigid(out, env={"HOME": "/proc/self", "V2R_CACHE": ""})  # a HOME nothing can be created in
    assert r.returncode == 0, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: patient cache /proc/self") \
        and lines[0].endswith("this run goes on without the disk cache"), r.stderr
    result = json.loads((out / "result.json").read_text())
    assert lines[0].removeprefix("warning: ") in result["warnings"]


@pytest.mark.slow
def test_a_cache_entry_path_taken_by_a_folder_is_a_warning(tmp_path):
    store = tmp_path / "store"
    assert _register_rigid(tmp_path / "a", "--cache", store).returncode == 0
    entries = sorted(store.glob("*.npz"))
    assert entries
    for p in entries:
        p.unlink()
        p.mkdir()
    r = _register_rigid(tmp_path / "b", "--cache", store)
    assert r.returncode == 0, r.stderr
    assert "was built but not stored" in r.stderr and "Traceback" not in r.stderr
    assert any("not stored" in w for w in json.loads((tmp_path / "b" / "result.json").read_text())["warnings"])


def test_prepare_refuses_an_unusable_cache_before_any_work(tmp_path):
    from conftest import cli_one_line_error

    (tmp_path / "file").write_text("x")
    preop = CASES / "p2ilf-rigid" / "preop.ply"
    for where, problem in ((tmp_path / "file" / "c", "which is a file"), (Path("/proc/v2r"), "cannot create"),
                           (Path("/sys/v2r"), "cannot create"), (tmp_path / "file", "exists and is not a folder")):
        line = cli_one_line_error(["prepare", str(preop), "--cache", str(where)])
        assert line.startswith(f"error: {where}: ") and problem in line, line
    line = cli_one_line_error(["prepare", str(preop), "--seed", "-1", "--cache", str(tmp_path / "c")])
    assert line.startswith("error: --seed: ") and not (tmp_path / "c").exists()
