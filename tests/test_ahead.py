"""v2r.runtime.ahead: a function run in a forked child gives the parent what running it here would
(its value, its patient-cache statuses and memory items, its errors); the rigid seed run
ahead is the seed run inline; a serving child answers requests as the parent would, and the
parent answers them when the child is gone; ``v2r register`` in a fresh process (where the
seed is run ahead beside torch's import and its child serves the outputs' ray casts) writes
what the in-process run writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from v2r.runtime import ahead
from v2r.io import cache
from v2r.cli.app import app
from v2r.errors import InputError

from conftest import tiny_pipeline

KIND = cache.Kind("test-ahead", 1, lambda x: {"x": x}, lambda d: d["x"])
# `v2r register` in a fresh process that sees two free cores whatever the machine's load: the seed
# then runs ahead wherever fork exists (cli._load_ahead asks v2r.runtime.threads at call time).
TWO_FREE_CORES = ("import v2r.runtime.threads as t\nt.free_cores = t.usable_cores = lambda: 2\n"
                  "from v2r.cli.app import main\nmain()")
fork_only = pytest.mark.skipif(not ahead.can_fork(), reason="os.fork is not available on this platform")


def _build_item(n: int):
    """A cache fetch (a miss) and the child's pid, as a stage run ahead would do."""
    return cache.fetch(KIND, ("ahead", n), lambda: np.arange(float(n))), os.getpid()


@fork_only
def test_the_child_hands_back_its_value_cache_statuses_and_memory_items(tmp_path):
    cache.clear_memory()
    with cache.use(cache.Cache(tmp_path)):
        with ahead.start(_build_item, 4) as early:
            assert early.forked
            early.wait()
            with cache.recording() as record:
                (item, pid) = early.result()
        assert pid != os.getpid()  # it did run elsewhere
        assert np.array_equal(item, np.arange(4.0)) and record == {"test-ahead": "miss"}
        with cache.recording() as again:  # the child's item is now this process's
            cache.fetch(KIND, ("ahead", 4), lambda: pytest.fail("built again"))
        assert again == {"test-ahead": "memory"}
        assert early.result()[1] == pid  # asked twice, computed once
    cache.clear_memory()


def _fails(path):
    raise InputError(path, "not a liver")


@fork_only
def test_an_error_in_the_child_is_raised_in_the_parent_as_it_was(tmp_path):
    with ahead.start(_fails, tmp_path / "preop.ply") as early:
        with pytest.raises(InputError) as e:
            early.result()
    assert e.value.path == tmp_path / "preop.ply" and e.value.problem == "not a liver"
    assert str(e.value) == f"{tmp_path / 'preop.ply'}: not a liver"


def test_without_a_child_the_function_runs_here_once_and_only_when_asked(tmp_path):
    calls = []
    with ahead.start(lambda: calls.append(1) or len(calls), fork=False) as early:
        early.wait()
        assert not early.forked and calls == []
        assert early.result() == 1 and early.result() == 1 and calls == [1]
    with ahead.start(lambda: calls.append(2), fork=False):
        pass  # never asked for: never run
    assert calls == [1]


@fork_only
def test_leaving_early_kills_the_child():
    with pytest.raises(RuntimeError, match="stop"):
        with ahead.start(__import__("time").sleep, 60) as early:
            pid = early.pid
            raise RuntimeError("stop")
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, 0)  # reaped: no zombie left behind


@pytest.mark.slow
@fork_only
def test_the_seed_run_ahead_is_the_seed_run_here(small_case):
    from v2r.evaluation.metrics import seed_metrics, vertices_digest
    from v2r.pipeline import load_pipeline, seed_stage

    settings = load_pipeline("tto")
    here = seed_stage(small_case, settings, 0).seed
    cache.clear_memory()
    with ahead.start(seed_stage, small_case, settings, 0, None, True) as early:
        there, seconds, scored = early.result()
    assert early.forked and seconds > 0
    assert np.array_equal(here.transform.matrix(), there.transform.matrix())
    assert [c.rms_mm for c in here.candidates] == [c.rms_mm for c in there.candidates]
    # the child's scores of the seed's pose are the ones the outputs would compute here
    mine = seed_metrics(small_case, here.transform)
    assert scored.digest == mine.digest == vertices_digest(here.transform.apply(small_case.preop.vertices))
    assert scored.rigid == mine.rigid and scored.rigid["dice"] > 0.5
    assert (scored.reference is None) == (small_case.gt is None)
    if scored.reference is not None:
        assert np.array_equal(scored.reference["seen"], mine.reference["seen"])


@pytest.mark.slow
def test_register_in_a_fresh_process_writes_what_it_writes_in_process(small_case_dir, tmp_path, monkeypatch):
    import v2r.runtime.threads as threads

    pipeline = tiny_pipeline(tmp_path)
    args = ["register", str(small_case_dir), "--pipeline", str(pipeline), "--threads", "1", "--quiet", "--no-cache"]
    # here, no core is free: the seed runs in this process whatever this process has imported
    # (run alone, the test process has not yet imported what the fit needs, and it would fork)
    with monkeypatch.context() as m:
        m.setattr(threads, "free_cores", lambda: 0)
        res = CliRunner().invoke(app, args + ["--out", str(tmp_path / "here")])
    assert res.exit_code == 0, res.output
    p = subprocess.run([sys.executable, "-c", TWO_FREE_CORES, *args, "--out", str(tmp_path / "fresh")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    here = json.loads((tmp_path / "here" / "result.json").read_text())
    fresh = json.loads((tmp_path / "fresh" / "result.json").read_text())
    assert here["extra"]["rigid_seed"]["ran_ahead"] is False
    # in a fresh process with a second core free it is run ahead wherever fork exists
    assert fresh["extra"]["rigid_seed"]["ran_ahead"] is ahead.can_fork()
    assert fresh["transform"] == here["transform"]
    # the seed's placement check ran beside the fit in the child, and doubts the seed as here
    assert fresh["confidence"] == here["confidence"]
    assert ("placement_check" in fresh["timings_s"]) is ahead.can_fork() and "placement_check" not in here["timings_s"]
    assert "placement_check" in fresh["extra"]["rigid_seed"]["timings_s"]
    # what the seed's child fetched is recorded as if fetched here (--no-cache: all "off")
    items = fresh["extra"]["cache"]["items"]
    assert set(items) == set(here["extra"]["cache"]["items"]) and set(items.values()) == {"off"}, items
    for name in ("warped.ply", "rigid.ply", "deformation.npz", "overlay_view0.png", "loss.png"):
        assert (tmp_path / "here" / name).read_bytes() == (tmp_path / "fresh" / name).read_bytes(), name
    # the metrics the seed's child computed (the seed's pose, and the final pose's ray casts
    # where it served them) are the ones computed here
    for key in ("dice_per_view", "chamfer_obs_to_surface_mm", "chamfer_sym_visible_mm", "rigid_metrics", "gt"):
        assert fresh[key] == here[key], key
    assert fresh["extra"].get("outputs_ray_casts") == ("the seed's child" if ahead.can_fork() else None)
    assert "outputs_ray_casts" not in here["extra"]


@pytest.mark.slow
def test_a_batch_whose_next_seed_runs_beside_the_outputs_gives_each_case_its_own_result(small_case_dir, tmp_path,
                                                                                        monkeypatch):
    import shutil

    import v2r.runtime.threads

    for name in ("free_cores", "usable_cores"):  # a second core free whatever the machine's load
        monkeypatch.setattr(v2r.runtime.threads, name, lambda: 2)

    for name in ("a", "b"):
        shutil.copytree(small_case_dir, tmp_path / name)
    (tmp_path / "c").mkdir()  # not a case: its load fails while b is still being registered
    pipeline = tiny_pipeline(tmp_path)
    common = ["--pipeline", str(pipeline), "--threads", "1", "--quiet", "--no-cache"]
    res = CliRunner().invoke(app, ["register", *(str(tmp_path / n) for n in "abc"), "--out", str(tmp_path / "batch"),
                                   *common])
    assert res.exit_code == 2, res.output
    rows = [ln.split(" | ")[1] for ln in res.output.splitlines() if ln.startswith("| ")][1:]
    assert rows == ["ok", "ok", "bad input"], res.output  # c's error is c's, not b's
    single = CliRunner().invoke(app, ["register", str(tmp_path / "a"), "--out", str(tmp_path / "single"), *common])
    assert single.exit_code == 0, single.output
    ran = [json.loads((tmp_path / "batch" / n / "result.json").read_text())["extra"]["rigid_seed"]["ran_ahead"]
           for n in "ab"]
    assert ran == [False, ahead.can_fork()]  # a's seed here (torch is imported), b's beside a's fit and outputs
    for n in "ab":
        for name in ("warped.ply", "deformation.npz"):
            assert (tmp_path / "batch" / n / name).read_bytes() == (tmp_path / "single" / name).read_bytes(), (n, name)


@pytest.mark.slow
@fork_only
def test_the_volume_mesh_built_in_a_child_is_the_one_built_here_and_then_held(small_case, tmp_path):
    from v2r.nonrigid.deformation import MAX_VOLUME, MIN_RATIO, VOLUME_MESH, _volume_key, volume_mesh

    v, f, key = _volume_key(small_case.preop.vertices, small_case.preop.faces, MIN_RATIO, MAX_VOLUME)
    cache.clear_memory()
    with cache.use(cache.Cache(tmp_path)):
        assert not cache.held(VOLUME_MESH, key)
        with ahead.start(volume_mesh, v, f) as early, cache.recording() as record:
            nodes, tets = early.result()
        assert early.forked and record == {"volume-mesh": "miss"}
        assert cache.held(VOLUME_MESH, key)  # in memory, and on disk
        cache.clear_memory()
        assert cache.held(VOLUME_MESH, key)  # on disk
    cache.clear_memory()
    with cache.recording() as record:
        here_nodes, here_tets = volume_mesh(v, f)  # no cache at all: TetGen runs here
    assert record == {"volume-mesh": "off"}
    assert np.array_equal(nodes, here_nodes) and np.array_equal(tets, here_tets)
    cache.clear_memory()


def _dies_in_the_child(parent: int):
    if os.getpid() != parent:
        os._exit(9)  # as a crash or a kill would: no answer at all
    return "here"


@fork_only
def test_a_child_that_dies_without_an_answer_leaves_the_work_to_the_parent():
    with ahead.start(_dies_in_the_child, os.getpid()) as early:
        assert early.result() == "here" and not early.forked


def _breaks():
    return {}["no such key"]


@fork_only
def test_an_unexpected_error_in_the_child_carries_the_childs_traceback():
    with ahead.start(_breaks) as early:
        with pytest.raises(KeyError) as e:
            early.result()
    notes = "\n".join(getattr(e.value, "__notes__", []))
    if sys.version_info >= (3, 11):  # exception notes are 3.11's
        assert "forked child" in notes and "_breaks" in notes


def _offset(value, x):
    """A serving child's work: its pid, and what it holds plus what it was sent."""
    if x == "raise":
        raise InputError(None, "no such pose")
    return os.getpid(), value + x


@fork_only
def test_a_serving_child_answers_each_request_with_what_it_holds():
    with ahead.start(int, 40, serve=_offset) as early:
        assert early.result() == 40
        first, second = early.ask(1), None
        assert first.result()[1] == 41 and first.served == "child" and first.result()[0] != os.getpid()
        second = early.ask(2)
        assert second.result() == (first.result()[0], 42)  # the same child, still alive
        with pytest.raises(InputError, match="no such pose"):
            early.ask("raise").result()  # raised there, raised here
        assert early.ask(3).result()[1] == 43  # and it goes on serving


@fork_only
def test_requests_to_a_gone_or_absent_child_are_answered_here():
    with ahead.start(int, 40, serve=_offset) as early:
        early.wait()
        os.kill(early.pid, 9)
        asked = early.ask(5)
        assert asked.result() == (os.getpid(), 45) and asked.served == "here"
        assert early.ask(6).result() == (os.getpid(), 46)
    with ahead.start(int, 40, fork=False, serve=_offset) as early:
        assert early.ask(7).result() == (os.getpid(), 47)


@fork_only
def test_a_child_that_is_not_serving_is_reaped_once_it_answered():
    with ahead.start(os.getpid) as early:
        pid = early.result()
        assert early.pid is None
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, 0)


def _native_crash():
    os.abort()  # as glibc does on a corrupted heap


def _slow_in_the_child(parent: int) -> str:
    if os.getpid() != parent:
        import time

        time.sleep(60)
    return "here"


@pytest.mark.skipif(not ahead.can_fork(), reason="no fork: nothing runs ahead")
def test_a_child_that_crashes_in_native_code_is_one_failure_not_a_rerun_here():
    """A crash (SIGABRT) would abort this process too if the work were redone here, so it is
    one NativeFailure line; a child killed from outside (memory) still has its work redone."""
    import signal

    from v2r.errors import NativeFailure

    a = ahead.start(_native_crash)
    with pytest.raises(NativeFailure, match=r"^native crash: aborted in native code \(SIGABRT\)"):
        a.result()
    b = ahead.start(_slow_in_the_child, os.getpid())
    os.kill(b.pid, signal.SIGKILL)
    assert b.result() == "here"


@fork_only
def test_a_serving_child_computes_then_after_its_answer_and_serves_from_it():
    """``then`` runs in the child once the answer is sent: the answer is fn's value, the
    requests are served from then(value); a request served here gets the value itself."""
    with ahead.start(int, 40, serve=_offset, then=lambda v: v + 100) as early:
        assert early.result() == 40
        assert early.ask(1).result()[1] == 141
        os.kill(early.pid, 9)
        assert early.ask(2).result() == (os.getpid(), 42)
    # a then that fails leaves the child serving from the value
    with ahead.start(int, 40, serve=_offset, then=lambda v: 1 / 0) as early:
        assert early.ask(3).result()[1] == 43


def _stuck_in_the_child(parent):
    if os.getpid() != parent:
        import threading

        threading.Event().wait()  # as a deadlocked thread pool: alive, no CPU, no answer
    return "here"


def _serves_stuck(value, parent):
    return _stuck_in_the_child(parent)


@pytest.mark.slow  # ~4 s: two children left stuck for STUCK_S, one computing beyond it
@fork_only
def test_a_child_stuck_without_using_cpu_leaves_the_work_to_the_parent(monkeypatch):
    """A forked child that waits for ever (a native pool's workers left behind by the fork)
    is killed once it has used no CPU for ``STUCK_S`` seconds, and the parent does the work,
    its answer and a request alike; a child that computes is waited for however long."""
    import time

    monkeypatch.setattr(ahead, "STUCK_S", 1.0)
    monkeypatch.setattr(ahead, "POLL_S", 0.1)
    t = time.monotonic()
    with ahead.start(_stuck_in_the_child, os.getpid()) as early:
        assert early.result() == "here" and not early.forked and early.pid is None
    with ahead.start(int, 40, serve=_serves_stuck) as early:
        assert early.result() == 40
        asked = early.ask(os.getpid())
        assert asked.result() == "here" and asked.served == "here" and early.pid is None
    assert time.monotonic() - t < 30
    with ahead.start(_busy_for, 1.5) as early:  # computing longer than STUCK_S: not stuck
        assert early.result() != os.getpid() and early.forked


def _busy_for(seconds):
    import time

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass
    return os.getpid()
