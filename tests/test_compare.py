"""v2r compare and the notebook that shows it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from v2r.evaluation.bench import find_cases
from v2r.cli.app import app
from v2r.evaluation.compare import CompareSettings, compare, seed_source, summarise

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


NOTEBOOK = ROOT / "notebooks" / "amortized_vs_tto.py"


def _figures(nb) -> int:
    """How many figures (PNG outputs) an executed notebook shows."""
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def _notebook_env(case_dir, out) -> dict:
    return {"V2R_NB_CASES": str(case_dir), "V2R_NB_METHODS": "amortized", "V2R_NB_OUT": str(out),
            "PYTHONPATH": str(ROOT)}


@pytest.mark.slow
def test_the_notebook_runs_as_a_script(small_case_dir, tmp_path):
    """`python notebooks/amortized_vs_tto.py` as the README says, its runs isolated (the default):
    it ends (a script whose compare spawned workers would import it again would not)."""
    env = dict(os.environ, MPLBACKEND="Agg", **_notebook_env(small_case_dir, tmp_path))
    env.pop("V2R_NB_ISOLATE", None)
    res = subprocess.run([sys.executable, str(NOTEBOOK)], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "freeze_support" not in res.stderr
    assert (tmp_path / "compare" / "table.md").is_file() and (tmp_path / "overlays.png").is_file()
    assert (tmp_path / "overlay_amortized.png").is_file() and "| amortized |" in res.stdout
    assert json.loads((tmp_path / "compare" / "results.json").read_text())["isolated"] is True


@pytest.mark.slow
def test_the_shipped_ipynb_executes_in_a_kernel_and_shows_its_figures(small_case_dir, tmp_path, monkeypatch):
    """The .ipynb executed as Jupyter does (nbclient, an IPython kernel with its inline backend):
    no error, and the figures are in its outputs (a backend switched to Agg would leave none)."""
    import nbclient
    import nbformat

    for k, v in _notebook_env(small_case_dir, tmp_path).items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("V2R_NB_ISOLATE", "0")  # the figures are the point here; the script test isolates
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's own (inline) backend
    nb = nbformat.read(NOTEBOOK.with_suffix(".ipynb"), as_version=4)
    for c in nb.cells:
        if c.cell_type == "code":
            c.outputs = []
    nbclient.NotebookClient(nb, kernel_name="python3", timeout=600,
                            resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    assert _figures(nb) >= 3, _figures(nb)  # box plots, time vs accuracy, overlays
    assert (tmp_path / "overlays.png").is_file()


def test_the_shipped_ipynb_is_the_jupytext_source_executed():
    """notebooks/amortized_vs_tto.ipynb holds the .py's cells, with their outputs and figures."""
    import jupytext
    import nbformat

    src = jupytext.read(NOTEBOOK)
    shipped = nbformat.read(NOTEBOOK.with_suffix(".ipynb"), as_version=4)
    assert [(c.cell_type, c.source) for c in shipped.cells] == [(c.cell_type, c.source) for c in src.cells]
    assert _figures(shipped) >= 3 and all(c.outputs for c in shipped.cells if c.cell_type == "code")


@pytest.mark.slow
def test_compare_one_case_into_its_default_folder(small_case_dir, tmp_path):
    """``v2r compare CASE`` writes the documented CASE/v2r-compare (its runs staged inside
    the case are not refused as "inside the input"), and replaces it the next time."""
    import shutil

    case = tmp_path / "case"
    shutil.copytree(small_case_dir, case)
    for _ in range(2):
        res = CliRunner().invoke(app, ["compare", str(case), "--methods", "rigid", "--no-isolate"])
        assert res.exit_code == 0, res.output
    out = case / "v2r-compare"
    assert (out / "table.md").is_file() and (out / "cases" / "case" / "rigid" / "report.html").is_file()
    assert sorted(p.name for p in case.iterdir() if p.name.startswith(".")) == []  # no temporaries left


def test_compare_without_gt_and_past_a_broken_case(small_case_dir, tmp_path):
    """No gt/: Dice, Chamfer, time and confidence, and no "0 gross errors" it cannot know; a
    broken case is a row with its one-line error, the rest run, exit status 2."""
    import shutil

    cases = tmp_path / "cases"
    shutil.copytree(small_case_dir, cases / "b")
    shutil.rmtree(cases / "b" / "gt")
    (cases / "a").mkdir()
    (cases / "a" / "case.json").write_text("[]")
    out = tmp_path / "cmp"
    res = CliRunner().invoke(app, ["compare", str(cases), "--methods", "rigid", "--no-isolate", "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    r = json.loads((out / "results.json").read_text())
    a, b = r["rows"]
    assert a["case"] == "a" and a["status"] == "bad input" and a["error"].startswith(str(cases / "a" / "case.json"))
    assert b["case"] == "b" and 0 < b["dice"] <= 1 and "rre_deg" not in b
    s = r["summary"]["rigid"]
    assert s["gross_failures"] is None and s["failed"] == 1 and s["rre_known"] == 0
    table = (out / "table.md").read_text()
    head = next(ln for ln in table.splitlines() if ln.startswith("| method |"))
    assert "gross" not in head and "RRE" not in head and "TRE" not in head and "| Dice |" in head
    assert "no TRE, RRE or gross-error count" in table
    assert "| a | rigid | bad input: " in table
    # a mix: the gross count is over the cases whose RRE is known
    d = summarise([{"method": "m", "rre_deg": 20.0}, {"method": "m"}], ["m"])["m"]
    assert d["gross_failures"] == 1 and d["rre_known"] == 1


def test_compare_holds_the_output_contract(small_case_dir, tmp_path):
    import shutil

    from conftest import cli_one_line_error

    cases = tmp_path / "cs"
    shutil.copytree(small_case_dir, cases / "a")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    for out, problem in ((cases, "would replace the input"), (cases / "a", "the input"),
                         (cases / "a" / "v2r-compare", "inside the input"),
                         (tmp_path / "mine", "already exists and is not empty")):
        line = cli_one_line_error(["compare", str(cases), "--methods", "rigid", "--out", str(out)])
        assert problem in line, line
    assert (tmp_path / "mine" / "notes.txt").read_text() == "mine" and sorted(p.name for p in cases.iterdir()) == ["a"]
