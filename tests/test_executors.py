"""v2r.executors: v2r bench / compare on a local Ray instance give the local pool's rows."""

from __future__ import annotations

import os
import shutil

import pytest

from v2r.bench import find_cases, run_bench
from v2r.executors import ExecutorSettings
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
def test_ray_rows_equal_the_local_pool_rows(two_cases, local_ray):
    rigid = load_pipeline("rigid")
    local = run_bench(two_cases, [rigid], workers=2, threads=1)
    ray_rows = run_bench(two_cases, [rigid], workers=2, threads=1, executor=ExecutorSettings("ray", workers=2))
    _same(local, ray_rows)
    shipped = run_bench(two_cases, [rigid], workers=2, threads=1,
                        executor=ExecutorSettings("ray", workers=2, ship_cases=True))
    _same(local, shipped)
    assert [r["case"] for r in shipped] == ["a", "b"]


@pytest.mark.slow  # a local Ray instance: ~5 s to start, ~25 s in all
def test_compare_on_ray_gives_the_local_rows(two_cases, local_ray, tmp_path):
    from v2r.compare import CompareSettings, compare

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
