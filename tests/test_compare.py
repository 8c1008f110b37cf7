"""v2r compare and the notebook that shows it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from v2r.bench import find_cases
from v2r.cli import app
from v2r.compare import CompareSettings, compare, seed_source, summarise

from conftest import ROOT


@pytest.mark.slow
def test_compare_all_methods_in_process(small_case_dir, tmp_path):
    out = tmp_path / "cmp"
    r = compare(small_case_dir, out, CompareSettings(isolate=False))
    for name in ("results.json", "results.csv", "table.md", "boxplots.png", "time_vs_accuracy.png", "index.html",
                 "plotly.min.js"):
        assert (out / name).is_file(), name
    rows = r["rows"]
    index = (out / "index.html").read_text()
    for row in rows:  # every run's report, linked from the index
        assert (out / row["report"]).is_file() and f'href="{row["report"]}"' in index
    assert [row["method"] for row in rows] == ["tto", "amortized", "amortized+tto"]
    for row in rows:
        assert 0.0 <= row["dice"] <= 1.0 and row["tre_mean_mm"] >= 0 and row["rre_deg"] >= 0
        assert row["tre_seen_mean_mm"] >= 0 and row["tre_unseen_p95_mm"] >= 0
        assert row["seconds"] > 0 and row["peak_rss_mb"] > 0
    table = (out / "table.md").read_text()
    assert "| amortized+tto |" in table and "TRE unseen mean" in table and "gross" in table
    # where each seed came from: the FPFH seed for tto; on this small case the network's
    # seed is doubtful, so the amortized modes fall back to FPFH and say so
    assert [row["seed_source"] for row in rows] == ["fpfh", "fallback", "fallback"]
    assert "| seed |" in table and "| amortized | fallback |" in table and "fallback 1" in table
    assert all(row["seed_tre_mean_mm"] >= 0 for row in rows)
    assert json.loads((out / "results.json").read_text())["summary"]["tto"]["n"] == 1


@pytest.mark.slow
def test_compare_isolated_run_and_cli(small_case_dir, tmp_path):
    out = tmp_path / "iso"
    res = CliRunner().invoke(app, ["compare", str(small_case_dir.parent), "--methods", "amortized",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    row = json.loads((out / "results.json").read_text())["rows"][0]
    assert row["method"] == "amortized" and row["seconds"] > 0
    res = CliRunner().invoke(app, ["compare", str(small_case_dir), "--methods", "tto,magic", "--out",
                                   str(tmp_path / "x")])
    assert res.exit_code == 2 and "magic" in res.output and not (tmp_path / "x").exists()


def test_seed_source_names_what_the_network_contributed():
    check = {"source": "network", "checked": True, "agree": True, "disagreement": None}
    assert seed_source({}) == "fpfh"
    assert seed_source({"amortized": {"seed": check}}) == "agree"
    assert seed_source({"amortized": {"seed": {**check, "checked": False, "agree": None}}}) == "network"
    assert seed_source({"amortized": {"seed": {**check, "source": "fallback"}}}) == "fallback"
    for who in ("network", "fpfh", "unresolved"):
        assert seed_source({"amortized": {"seed": {**check, "agree": False, "disagreement": who}}}) == f"disagree→{who}"
    assert seed_source({"amortized": {"fallback": True}}) == "fallback"  # a result from before the check
    rows = [{"method": "amortized", "seed_source": "agree", "rre_deg": 150.0, "low_confidence": False},
            {"method": "amortized", "seed_source": "disagree→fpfh", "rre_deg": 2.0, "low_confidence": False},
            {"method": "amortized", "seed_source": "agree", "rre_deg": 40.0, "low_confidence": True}]
    d = summarise(rows, ["amortized"])["amortized"]
    assert d["seed_sources"] == {"agree": 2, "disagree→fpfh": 1}
    assert d["gross_failures"] == 2 and d["unflagged_gross_failures"] == 1


def test_find_cases(small_case_dir, tmp_path):
    assert find_cases(small_case_dir) == [small_case_dir]
    assert small_case_dir in find_cases(small_case_dir.parent)
    with pytest.raises(Exception, match="no case"):
        find_cases(tmp_path)


@pytest.mark.slow
def test_notebook_executes(small_case_dir, tmp_path):
    """The notebook runs top to bottom on a small case (as a plain script: no Jupyter needed)."""
    env = dict(os.environ, V2R_NB_CASES=str(small_case_dir), V2R_NB_METHODS="amortized", V2R_NB_OUT=str(tmp_path),
               V2R_NB_ISOLATE="0", MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, str(ROOT / "notebooks" / "amortized_vs_tto.py")], env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (tmp_path / "compare" / "table.md").is_file() and (tmp_path / "overlays.png").is_file()
    assert (tmp_path / "overlay_amortized.png").is_file() and "| amortized |" in res.stdout
