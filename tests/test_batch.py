"""v2r register with several cases in one process: own output folders, a failing case in
the middle is one error line and a summary row, the rest go on, and the exit status."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from v2r.cli.app import app


def _cases(small_case_dir, root):
    for name in ("a", "b", "c"):
        shutil.copytree(small_case_dir, root / name)
    (root / "b" / "view1" / "points.ply").write_bytes(b"ply\nnot really\n")  # b is broken
    return [root / n for n in ("a", "b", "c")]


@pytest.mark.slow
def test_a_failing_case_in_the_middle_does_not_stop_the_others(small_case_dir, tmp_path):
    cases = _cases(small_case_dir, tmp_path / "cases")
    res = CliRunner().invoke(app, ["register", *map(str, cases), "--pipeline", "rigid", "--out",
                                   str(tmp_path / "out")])
    assert res.exit_code == 2, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "points.ply" in errors[0] and "Traceback" not in res.output
    for name in ("a", "c"):
        r = json.loads((tmp_path / "out" / name / "result.json").read_text())
        assert r["case"].endswith(name) and r["pipeline"] == "rigid"
    assert not (tmp_path / "out" / "b").exists()  # nothing half-written for the failing case
    table = [ln for ln in res.output.splitlines() if ln.startswith("| ")]
    assert [row.split(" | ")[1] for row in table[1:]] == ["ok", "bad input", "ok"], table
    assert "registered 2 of 3 cases" in res.output


@pytest.mark.slow
def test_batch_default_outputs_and_exit_codes(small_case_dir, tmp_path):
    root = tmp_path / "cases"
    cases = _cases(small_case_dir, root)
    shutil.rmtree(cases[1])
    shutil.copytree(small_case_dir, cases[1])  # all sound now
    res = CliRunner().invoke(app, ["register", *map(str, cases), "--pipeline", "rigid", "--quiet"])
    assert res.exit_code == 0, res.output
    assert all((c / "v2r-out" / "result.json").is_file() for c in cases)
    # two cases of the same name cannot share OUT/<name>: refused before any work
    other = tmp_path / "elsewhere" / "a"
    shutil.copytree(small_case_dir, other)
    res = CliRunner().invoke(app, ["register", str(cases[0]), str(other), "--pipeline", "rigid", "--out",
                                   str(tmp_path / "o")])
    assert res.exit_code == 2 and res.output.count("error: ") == 1 and "named 'a'" in res.output
    assert not (tmp_path / "o").exists()


def test_threads_come_from_the_free_cores(monkeypatch):
    import torch

    from v2r.runtime import threads

    assert 1 <= threads.free_cores() <= threads.usable_cores() and threads.busy_cores() >= 0
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    monkeypatch.setattr(threads, "busy_cores", lambda: 3)
    assert threads.free_cores() == 1
    monkeypatch.setattr(threads, "busy_cores", lambda: 9)
    assert threads.free_cores() == 1  # never fewer than one
    monkeypatch.setattr(threads, "busy_cores", lambda: 1)
    assert threads.free_cores() == 3
    before = torch.get_num_threads()
    with threads.torch_threads(0) as n:
        assert n == 3 and torch.get_num_threads() == 3 and threads.workers() == 3
    with threads.torch_threads(2) as n:
        assert n == 2 and torch.get_num_threads() == 2 and threads.workers() == 2
    assert torch.get_num_threads() == before and threads.workers() == 1  # the caller's setting is back


def test_spread_runs_each_call_on_one_thread_in_the_callers_context(tmp_path):
    import threading

    import torch

    from v2r.io import cache
    from v2r.runtime import threads

    def probe(x):
        if x == "boom":
            raise ValueError("boom")
        return x, torch.get_num_threads(), threads.workers(), cache.active(), threading.current_thread().name

    store = cache.Cache(tmp_path)
    with cache.use(store):
        inline = threads.spread(probe, [1, 2])  # outside a torch_threads block: here, one after the other
        with threads.torch_threads(2):
            spread = threads.spread(probe, [1, 2, 3])
            assert torch.get_num_threads() == 2 and threads.workers() == 2  # the block's count is back
            with pytest.raises(ValueError, match="boom"):
                threads.spread(probe, [1, "boom"])
            single = threads.spread(probe, [4])
    main = threading.current_thread().name
    assert [r[0] for r in inline] == [1, 2] and all(r[4] == main for r in inline)
    assert [r[0] for r in spread] == [1, 2, 3]  # in the given order
    assert all(r[1:4] == (1, 1, store) for r in spread), spread  # one torch thread, one worker, the cache
    assert all(r[4].startswith("v2r-spread") for r in spread)
    assert single[0][1:3] == (2, 2) and single[0][4] == main  # one call: here, with the block's threads


@pytest.mark.slow
def test_each_case_of_a_batch_prints_as_one_block_in_order(small_case_dir, tmp_path):
    # outputs are written in a forked child while the next case is fitted; the lines still
    # come case by case, and the failing case's error inside its own block
    cases = _cases(small_case_dir, tmp_path / "cases")
    res = CliRunner().invoke(app, ["register", *map(str, cases), "--pipeline", "rigid", "--out",
                                   str(tmp_path / "out"), "--threads", "2"])
    assert res.exit_code == 2, res.output
    out = res.output.splitlines()
    heads = [k for k, ln in enumerate(out) if ln.startswith("v2r register: [")]
    assert [out[k].split("] ", 1)[1] for k in heads] == [str(c) for c in cases]
    end = [k for k, ln in enumerate(out) if ln.startswith("registered 2 of 3 cases")]
    blocks = [out[a:b] for a, b in zip(heads, heads[1:] + end)]
    for block, name in zip(blocks, "abc"):
        done = [ln for ln in block if ln.startswith("registered ")]
        errors = [ln for ln in block if ln.startswith("error: ")]
        if name == "b":
            assert not done and len(errors) == 1 and "points.ply" in errors[0], block
        else:
            assert not errors and len(done) == 1 and done[0].endswith(str(tmp_path / "out" / name)), block
            assert any(ln.startswith("v2r register: outputs") for ln in block), block
    for name in "ac":
        r = json.loads((tmp_path / "out" / name / "result.json").read_text())
        assert 1 <= r["extra"]["torch_threads"]["threads"] <= 2 and r["extra"]["torch_threads"]["children_beside"] >= 0
