"""v2r.runtime.executors: v2r bench / compare on a local Ray instance give the local pool's rows."""

from __future__ import annotations

import os
import shutil

import pytest

from v2r.evaluation.bench import find_cases, run_bench
from v2r.runtime.executors import ExecutorSettings
from v2r.pipeline import load_pipeline

# Timings and memory are the machine's, not the registration's.
MACHINE = {"seconds", "peak_mem_mb", "peak_rss_mb", "rss_before_mb"}


def _same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b) > 0
    for ra, rb in zip(a, b):
        assert {k: v for k, v in ra.items() if k not in MACHINE} == {k: v for k, v in rb.items() if k not in MACHINE}


@pytest.fixture(scope="module")
def two_cases(small_case_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("ray-cases")
    for name in ("a", "b"):
        shutil.copytree(small_case_dir, root / name)
    return find_cases(root)


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance with 2 CPUs for the module (run_jobs leaves a running one up)."""
    ray = pytest.importorskip("ray", reason="Ray comes with the test extra (pip install -e '.[test]')")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 1024 * 1024, logging_level="warning")
    yield ray
    ray.shutdown()


@pytest.mark.slow  # a local Ray instance: ~5 s to start, ~25 s in all
def test_ray_rows_equal_the_local_pool_rows(two_cases, local_ray, tmp_path):
    rigid = load_pipeline("rigid")
    local = run_bench(two_cases, [rigid], workers=2, threads=1)
    ray_rows = run_bench(two_cases, [rigid], workers=2, threads=1, executor=ExecutorSettings("ray", workers=2))
    _same(local, ray_rows)
    # --cache reaches the Ray workers: they prepare the preop into that folder, with the same rows
    cached = run_bench(two_cases, [rigid], workers=2, threads=1, executor=ExecutorSettings("ray", workers=2),
                       cache_dir=tmp_path / "cache")
    _same(local, cached)
    assert any(p.name.startswith("rigid-features-") for p in (tmp_path / "cache").iterdir())
    shipped = run_bench(two_cases, [rigid], workers=2, threads=1,
                        executor=ExecutorSettings("ray", workers=2, ship_cases=True))
    _same(local, shipped)
    assert [r["case"] for r in shipped] == ["a", "b"]


@pytest.mark.slow  # a local Ray instance
def test_a_task_asking_for_more_cpus_than_a_node_has_still_runs(local_ray):
    """--threads 0 on an idle machine asks each task for its cores; a local instance of
    --workers 1 has one: Ray would wait for ever on the task. It asks for what a node has."""
    import signal

    from v2r.runtime.executors import _largest_node_cpus, run_jobs

    assert _largest_node_cpus(local_ray) == 2

    def stuck(*_):
        raise TimeoutError("the task was never scheduled")

    previous = signal.signal(signal.SIGALRM, stuck)
    signal.alarm(120)
    try:
        # a builtin: the workers import nothing of the tests
        assert run_jobs(abs, [-1, -2, 3], ExecutorSettings("ray", workers=2), cpus=64) == [1, 2, 3]
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


@pytest.mark.slow  # a local Ray instance: ~5 s to start, ~25 s in all
def test_compare_on_ray_gives_the_local_rows(two_cases, local_ray, tmp_path):
    from v2r.evaluation.compare import CompareSettings, compare

    s = CompareSettings(("amortized",), isolate=False)
    local = compare(two_cases[0].parent, tmp_path / "local", s)
    on_ray = compare(two_cases[0].parent, tmp_path / "ray", s, executor=ExecutorSettings("ray", workers=2))
    _same(local["rows"], on_ray["rows"])
    assert on_ray["executor"]["kind"] == "ray" and (tmp_path / "ray" / "table.md").is_file()


def test_executor_settings_are_checked():
    with pytest.raises(ValueError, match="local, ray"):
        ExecutorSettings("dask")
    with pytest.raises(ValueError, match="executor ray"):
        ExecutorSettings("local", address="auto")


@pytest.mark.slow
def test_a_bad_ray_address_is_one_line_within_seconds(tmp_path):
    import time

    from conftest import cli_one_line_error

    t = time.perf_counter()
    line = cli_one_line_error(["bench", str(tmp_path), "--executor", "ray", "--address", "127.0.0.1:1",
                               "--out", str(tmp_path / "b")])
    assert "--address 127.0.0.1:1: cannot reach a Ray cluster there" in line, line
    assert time.perf_counter() - t < 30 and not (tmp_path / "b").exists()


@pytest.mark.slow
def test_a_failing_case_on_ray_is_one_line_in_its_row(small_case_dir, tmp_path):
    """On Ray as locally: the broken case is a row with its one line (no remote traceback), a
    case without gt/ has its Dice, the tables are written, exit status 2."""
    import json
    import shutil
    import subprocess
    import sys

    from conftest import ROOT

    cases = tmp_path / "cases"
    shutil.copytree(small_case_dir, cases / "b")
    shutil.rmtree(cases / "b" / "gt")
    (cases / "a").mkdir(parents=True)
    (cases / "a" / "case.json").write_text("{")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "v2r", "bench", str(cases), "--pipeline", "rigid", "--executor", "ray",
                        "--workers", "1", "--out", str(out), "--no-reports"], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=600)
    assert r.returncode == 2, r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "RayTaskError" not in r.stderr
    rows = json.loads((out / "bench.json").read_text())["rows"]
    assert rows[0]["status"] == "bad input" and rows[0]["error"].startswith(str(cases / "a" / "case.json"))
    assert 0 < rows[1]["dice"] <= 1


# ---------------------------------------------------------------- workers that die natively

@pytest.mark.parametrize("workers, fresh", [(2, False), (3, False), (1, True)])
def test_a_worker_that_dies_natively_fails_its_own_job_only(monkeypatch, workers, fresh):
    """SIGKILL (the OOM killer) and SIGABRT (a corrupted heap) in a worker: that job's result
    is its failure, the pool is rebuilt for the others, nothing hangs."""
    import signal

    from crash_fixture import SIGNAL, square_unless_doomed

    from v2r.runtime.executors import run_local

    for sig in ("SIGKILL", "SIGABRT"):
        monkeypatch.setenv(SIGNAL, sig)
        signal.alarm(120)  # a lost job would hang the suite instead of failing it
        try:
            got = dict(run_local(square_unless_doomed, list(range(7)), workers, fresh=fresh,
                                 failed=lambda job, e: str(e)))
        finally:
            signal.alarm(0)
        died = f"its worker process was killed by {sig} (a native crash or out of memory)"
        assert got == {0: 0, 1: 1, 2: died, 3: 9, 4: died, 5: 25, 6: 36}, got


@pytest.fixture
def three_cases(tmp_path):
    """Cases a, b, c (copies of the shipped rigid case); b's worker will die."""
    from conftest import CASES

    for name in ("a", "b", "c"):
        shutil.copytree(CASES / "p2ilf-rigid", tmp_path / "cases" / name)
    return tmp_path / "cases"


def _invoke_with_alarm(args):
    import signal

    from typer.testing import CliRunner

    from v2r.cli.app import app

    signal.alarm(300)  # a lost worker would hang the suite instead of failing it
    try:
        return CliRunner().invoke(app, args)
    finally:
        signal.alarm(0)


@pytest.mark.slow
def test_compare_isolated_survives_a_worker_killed_by_sigabrt(three_cases, tmp_path, monkeypatch):
    """compare's default fresh process per run: the one that aborts natively (TetGen's
    "malloc(): invalid size") is its failed row; the others run; exit 1; the table is written."""
    import json

    import crash_fixture

    from v2r.evaluation import compare

    monkeypatch.setenv(crash_fixture.SIGNAL, "SIGABRT")
    monkeypatch.setattr(compare, "_run_job", crash_fixture.compare_job)  # pickled by name: the spawned worker's
    out = tmp_path / "cmp"
    res = _invoke_with_alarm(["compare", str(three_cases), "--methods", "rigid", "--out", str(out)])
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    rows = {r["case"]: r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert rows["b"]["status"] == "failed" and "killed by SIGABRT" in rows["b"]["error"], rows["b"]
    assert "error" not in rows["a"] and "error" not in rows["c"], rows
    assert "v2r compare: [2/3] b rigid error: WorkerDied: its worker process was killed by SIGABRT" in res.stderr


@pytest.mark.slow
def test_bench_workers_survives_a_worker_killed_by_sigkill(three_cases, tmp_path, monkeypatch):
    """bench --workers 2: a worker killed (the OOM killer's SIGKILL) broke the whole pool
    (BrokenProcessPool); now it is that case's failed row and the other cases run."""
    import json

    import crash_fixture

    from v2r.evaluation import bench

    monkeypatch.setenv(crash_fixture.SIGNAL, "SIGKILL")
    monkeypatch.setattr(bench, "bench_case", crash_fixture.bench_case)
    out = tmp_path / "bench"
    res = _invoke_with_alarm(["bench", str(three_cases), "--pipeline", "rigid", "--workers", "2", "--no-reports",
                              "--out", str(out)])
    assert res.exit_code == 1 and "Traceback" not in res.output, res.output
    rows = json.loads((out / "bench.json").read_text())["rows"]
    assert [r["case"] for r in rows] == ["a", "b", "c"], rows
    assert rows[1]["status"] == "failed" and "killed by SIGKILL" in rows[1]["error"], rows[1]
    assert rows[0]["status"] == rows[2]["status"] == "ok", rows
