"""v2r bench, the CPD peer and the information bounds, on the small synthetic case."""

import csv
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from v2r.evaluation.bench import find_cases, markdown, run_bench, summarize, write_tables
from v2r.evaluation.bounds import information_bounds
from v2r.cli.app import app
from v2r.evaluation.metrics import evaluate
from v2r.evaluation.peers import CPDSettings, fit_cpd
from v2r.pipeline import load_pipeline

from conftest import cli_one_line_error, tiny_pipeline


@pytest.mark.slow
def test_cpd_moves_the_posed_liver_onto_the_clouds(small_case):
    posed = small_case.gt.transform.apply(small_case.preop.vertices)
    warped = fit_cpd(small_case, small_case.gt.transform, CPDSettings(max_points=400, max_iterations=20))
    assert warped.shape == posed.shape and np.isfinite(warped).all()
    before, after = evaluate(small_case, posed), evaluate(small_case, warped)
    assert after["chamfer_obs_to_surface_mm"] < before["chamfer_obs_to_surface_mm"]
    # deterministic: same seed, same subsets
    again = fit_cpd(small_case, small_case.gt.transform, CPDSettings(max_points=400, max_iterations=20))
    np.testing.assert_array_equal(again, warped)


@pytest.mark.slow
def test_information_bounds_beat_the_rigid_pose(small_case):
    b = information_bounds(small_case)
    rigid = evaluate(small_case, small_case.gt.transform.apply(small_case.preop.vertices))
    assert 0 < b["bound_full_tre_mean_mm"] <= b["bound_normal_tre_mean_mm"] + 0.5
    assert b["bound_full_tre_mean_mm"] < rigid["tre_mean_mm"]
    assert b["bound_full_tre_unseen_mean_mm"] < rigid["tre_unseen_mean_mm"]


@pytest.mark.slow
def test_run_bench_rows_summary_and_tables(small_case_dir, tmp_path):
    cases = tmp_path / "cases"
    shutil.copytree(small_case_dir, cases / "a")
    rigid = load_pipeline("rigid")
    cpd = replace(load_pipeline("cpd"), cpd=CPDSettings(max_points=300, max_iterations=10))
    rows = run_bench(find_cases(cases), [rigid, cpd], bounds=True)
    assert [r["pipeline"] for r in rows] == ["rigid", "cpd", "bound"]
    for r in rows[:2]:
        assert r["seconds"] > 0 and r["peak_mem_mb"] > 0 and np.isfinite(r["tre_mean_mm"])
        assert 0 < r["dice"] <= 1 and r["gt_dice"] > 0.9
    summary = summarize(rows, "rigid")
    by = {s["pipeline"]: s for s in summary}
    assert by["rigid"]["tre_ratio_to_rigid"] == 1.0
    assert by["cpd"]["tre_ratio_to_rigid"] == pytest.approx(rows[1]["tre_mean_mm"] / rows[0]["tre_mean_mm"])
    assert "bound_normal_tre_mean_mm_mean" in by["bound"]
    md = markdown(summary, rows)
    assert "| cpd |" in md and "Information bounds" in md and "TRE / rigid" in md and "pose free |" in md
    assert "bound_posefree_normal_tre_mean_mm_mean" in by["bound"]
    out = write_tables(tmp_path / "out", rows, summary, "# header")
    assert (out / "bench.md").read_text().startswith("# header")
    with open(out / "bench.csv") as f:
        assert len(list(csv.DictReader(f))) == 3
    assert len(json.loads((out / "bench.json").read_text())["rows"]) == 3


@pytest.mark.slow
def test_bench_cli(small_case_dir, tmp_path):
    res = CliRunner().invoke(app, ["bench", str(small_case_dir), "--pipeline", "rigid", "--out", str(tmp_path / "b")])
    assert res.exit_code == 0, res.output
    assert "| rigid | 1 |" in res.output and (tmp_path / "b" / "bench.md").exists()
    res = CliRunner().invoke(app, ["bench", str(small_case_dir), "--pipeline", "nope", "--out", str(tmp_path / "c")])
    assert res.exit_code == 2 and "nope" in res.output and not (tmp_path / "c").exists()


def test_bench_from_the_truth_of_a_mode_that_seeds_from_its_network(small_case_dir, tmp_path):
    """--init truth cannot replace the shipped network's matches, the amortized mode's search:
    without a patient cache that holds no patient network can be found, so one line, before
    any output; with one that holds none for this preop, that pipeline's row says so, as
    ``v2r register --init`` would, and the others run from the truth."""
    line = cli_one_line_error(["bench", str(small_case_dir), "--pipeline", "amortized", "--init", "truth",
                               "--out", str(tmp_path / "refused")])
    assert "--cache" in line and not (tmp_path / "refused").exists()
    res = CliRunner().invoke(app, ["bench", str(small_case_dir), "--pipeline", "rigid", "--pipeline", "amortized",
                                   "--init", "truth", "--cache", str(tmp_path / "cache"), "--threads", "1",
                                   "--no-reports", "--quiet", "--out", str(tmp_path / "b")])
    assert res.exit_code == 2, res.output
    rows = {r["pipeline"]: r for r in json.loads((tmp_path / "b" / "bench.json").read_text())["rows"]}
    assert rows["amortized"]["status"] == "bad input" and "no patient network" in rows["amortized"]["error"]
    assert rows["rigid"]["status"] == "ok" and rows["rigid"]["rre_deg"] < 1e-6  # the truth itself
    assert "--cache" in (tmp_path / "b" / "bench.md").read_text()


@pytest.mark.slow
def test_a_bench_row_scores_the_registration_register_gives(small_case_dir, small_case, tmp_path):
    """A bench row scores exactly the registration ``register`` returns for the case with one
    torch thread: the bench's shared seed is computed as ``register``'s first stage computes
    it (under the same one-BLAS-thread rule)."""
    from v2r.pipeline import register
    from v2r.runtime.threads import torch_threads

    cases = tmp_path / "cases"
    shutil.copytree(small_case_dir, cases / "a")
    tiny = tiny_pipeline(tmp_path)
    settings = load_pipeline(str(tiny))
    row = run_bench(find_cases(cases), [settings], threads=1)[0]
    with torch_threads(1):
        reg = register(small_case, settings, 0)
    m = evaluate(small_case, reg.warped_vertices, reg.transform)
    assert row["tre_mean_mm"] == m["tre_mean_mm"] and row["rre_deg"] == m["rre_deg"]
    # and its deformation alone, carried by the true pose (the part of the error that is not the pose's)
    gt, x = small_case.gt, np.asarray(small_case.preop.vertices)
    alone = np.linalg.norm(gt.transform.apply(x + reg.displacement_at(x)) - gt.deformed, axis=1).mean()
    assert row["tre_at_true_pose_mean_mm"] == pytest.approx(alone, abs=1e-4)  # Δ read at the vertices two ways
    assert np.isfinite(row["target_tre_at_true_pose_mean_mm"])


def _mixed_cases(small_case_dir, root, broken=True):
    """a: with gt/, b: without, c: a broken case.json (between them by name)."""
    shutil.copytree(small_case_dir, root / "a")
    shutil.copytree(small_case_dir, root / "d")
    shutil.rmtree(root / "d" / "gt")
    if broken:
        (root / "c").mkdir(parents=True)
        (root / "c" / "case.json").write_text("{")
    return root


@pytest.mark.slow
def test_bench_without_gt_and_past_a_broken_case(small_case_dir, tmp_path):
    """Cases without gt/ get Dice, Chamfer, time and confidence (gt columns n/a, no KeyError
    in summarize); a broken case is a row with its one-line error, the cases after it run,
    the tables are written, and the exit status (2: bad input) says that one failed."""
    cases = _mixed_cases(small_case_dir, tmp_path / "cases")
    out = tmp_path / "b"
    res = CliRunner().invoke(app, ["bench", str(cases), "--pipeline", "rigid", "--out", str(out), "--no-reports"])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and "KeyError" not in res.output
    rows = json.loads((out / "bench.json").read_text())["rows"]
    assert [r["case"] for r in rows] == ["a", "c", "d"] and [r["status"] for r in rows][1] == "bad input"
    assert rows[1]["error"].startswith(str(cases / "c" / "case.json")) and "\n" not in rows[1]["error"]
    assert np.isfinite(rows[0]["tre_mean_mm"]) and "tre_mean_mm" not in rows[2] and 0 < rows[2]["dice"] <= 1
    md = (out / "bench.md").read_text()
    line_c = next(ln for ln in md.splitlines() if ln.startswith("| c |"))
    line_d = next(ln for ln in md.splitlines() if ln.startswith("| d |"))
    assert "bad input: " in line_c and "case.json" in line_c
    assert line_d.count("n/a") >= 5 and "| rigid (1 failed) | 3 |" in md
    assert "error: " in res.output and "v2r bench: 2/3 c: rigid error: " in res.output


def test_bench_with_no_gt_anywhere_leaves_the_gt_columns_out(small_case_dir, tmp_path):
    cases = tmp_path / "cases"
    _mixed_cases(small_case_dir, cases, broken=False)
    shutil.rmtree(cases / "a")
    out = tmp_path / "b"
    res = CliRunner().invoke(app, ["bench", str(cases), "--pipeline", "rigid", "--out", str(out), "--bounds",
                                   "--no-reports"])
    assert res.exit_code == 0, res.output
    md = (out / "bench.md").read_text()
    assert "TRE" not in md and "RRE" not in md and "| Dice | CD obs→surf mm |" in md and "low conf." in md
    assert "| rigid | 1 |" in res.output


@pytest.mark.slow
def test_bench_holds_the_output_contract(small_case_dir, tmp_path):
    """bench refuses, before any work and in one line, to write into or over an input or a
    folder of someone else's files; its own earlier folder is replaced."""
    cases = tmp_path / "cs"
    shutil.copytree(small_case_dir, cases / "a")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    for args, problem in ((["bench", str(cases), "--out", str(cases)], "would replace the input"),
                          (["bench", str(cases / "a"), "--out", str(cases / "a")], "would replace the input"),
                          (["bench", str(cases), "--out", str(cases / "a" / "x")], "inside the input"),
                          (["bench", str(cases), "--out", str(mine)], "already exists and is not empty")):
        line = cli_one_line_error(args + ["--pipeline", "rigid"])
        assert problem in line, line
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before and (mine / "notes.txt").read_text() == "mine"
    out = tmp_path / "b"
    for _ in range(2):  # the second replaces the first's folder: its own
        res = CliRunner().invoke(app, ["bench", str(cases), "--pipeline", "rigid", "--out", str(out), "--no-reports"])
        assert res.exit_code == 0, res.output
    (out / "notes.txt").write_text("x")
    line = cli_one_line_error(["bench", str(cases), "--pipeline", "rigid", "--out", str(out)])
    assert "holds notes.txt, which v2r bench did not write" in line and (out / "notes.txt").exists()
