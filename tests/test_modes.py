"""v2r.modes: a mode is one record plus one pipeline TOML. A toy mode, recorded here alone,
runs through ``v2r register``, ``v2r bench`` and ``v2r compare``; a section a mode does not
read is refused."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from v2r import modes, pipeline
from v2r.cli.app import app
from v2r.pipeline import Fit, load_pipeline, research_pipelines, shipped_pipelines

from conftest import cli_one_line_error

DELTA_MM = np.array([0.5, 0.0, 0.0])  # the toy's deformation: one small constant shift


def _toy_fit(case, settings, seed, seed_result, progress):
    """The seed's pose with a constant Δ."""
    def at(x):
        return np.broadcast_to(DELTA_MM, np.shape(x)).astype(np.float64)

    warped = seed_result.transform.apply(case.preop.vertices + DELTA_MM)
    return Fit(warped, extra={"toy": {"delta_mm": float(DELTA_MM[0]), "diverged": False}}, displacement_at=at,
               source="the toy's constant shift")


@pytest.fixture
def toy(tmp_path, monkeypatch):
    """The toy mode recorded, and its pipeline TOML the one shipped pipeline (for compare,
    which runs a mode's shipped pipeline). Returns the TOML's path."""
    modes.add(modes.Mode("toy", _toy_fit, ("rigid",), prepare=(pipeline._prepare_rigid,), summary="toy",
                         summary_line=lambda t: f"toy: constant Δ {t['delta_mm']:.1f} mm", compared="asked"))
    shipped = tmp_path / "pipelines"
    shipped.mkdir()
    toml = shipped / "toy.toml"
    toml.write_text('name = "toy"\nmode = "toy"\n\n[rigid]\nmax_samples = 20000\n')
    monkeypatch.setattr(pipeline, "PIPELINES_DIR", shipped)
    yield toml
    modes.remove("toy")


@pytest.mark.slow
def test_toy_mode_through_register_bench_and_compare(toy, small_case_dir, tmp_path):
    runner = CliRunner()
    out = tmp_path / "reg"
    res = runner.invoke(app, ["register", str(small_case_dir), "--pipeline", str(toy), "--out", str(out),
                              "--threads", "1"])
    assert res.exit_code == 0, res.output
    assert "toy: constant Δ 0.5 mm" in res.output  # its own summary line
    r = json.loads((out / "result.json").read_text())
    assert r["mode"] == "toy" and r["extra"]["toy"]["delta_mm"] == 0.5 and "toy" in r["timings_s"]
    assert set(r["settings"]) == {"name", "mode", "description", "rigid"}  # only what it reads
    assert "rigid_metrics" in r  # it deforms: its rigid pose is scored apart
    assert r["deformation"]["max_displacement_mm"] == pytest.approx(0.5)
    assert r["deformation"]["source"] == "the toy's constant shift"  # the Fit's own words, not the mode's name
    assert not (out / "loss.png").exists()  # its summary has no loss curve

    bench = tmp_path / "bench"
    res = runner.invoke(app, ["bench", str(small_case_dir), "--pipeline", str(toy), "--out", str(bench),
                              "--no-reports"])
    assert res.exit_code == 0, res.output
    row, = json.loads((bench / "bench.json").read_text())["rows"]
    assert row["pipeline"] == "toy" and row["status"] in ("ok", "low confidence") and row["diverged"] is False

    cmp = tmp_path / "cmp"
    res = runner.invoke(app, ["compare", str(small_case_dir), "--methods", "toy", "--no-isolate", "--out", str(cmp)])
    assert res.exit_code == 0, res.output
    row, = json.loads((cmp / "results.json").read_text())["rows"]
    assert row["method"] == "toy" and row["seed_source"] == "fpfh" and 0 < row["dice"] <= 1


def test_toy_mode_is_not_there_unless_recorded(tmp_path):
    assert "toy" not in modes.names()
    toml = tmp_path / "toy.toml"
    toml.write_text('mode = "toy"\n')
    assert "unknown mode 'toy'" in cli_one_line_error(["register", str(tmp_path), "--pipeline", str(toml)])


def test_a_section_the_mode_does_not_read_is_refused(small_case_dir, tmp_path):
    toml = tmp_path / "inert.toml"
    toml.write_text('mode = "rigid"\n[pose_warmup]\nwarmup_iters = 3\n')
    line = cli_one_line_error(["register", str(small_case_dir), "--pipeline", str(toml), "--out", str(tmp_path / "o")])
    assert "section [pose_warmup] is not read by mode 'rigid'" in line and str(toml) in line


def test_every_shipped_pipeline_loads_and_round_trips():
    for name in shipped_pipelines() + research_pipelines():
        s = load_pipeline(name)
        assert set(modes.get(s.mode).sections) <= set(pipeline.ALL_SECTIONS)
        assert pipeline.settings_from_dict(pipeline.settings_to_dict(s)) == s, name


def test_compare_and_init_ask_the_registry():
    assert modes.compared("default") == ("tto", "amortized", "amortized+tto")
    assert modes.compared() == ("tto", "amortized", "amortized+tto", "rigid")
    assert [n for n in modes.names() if modes.get(n).seed is not None] == ["amortized", "amortized+tto"]


def test_a_per_case_record_decides_the_seed_and_the_fit(small_case):
    """``Mode.per_case``: the record that runs a case. Here a mode with its own seed whose
    per-case record drops it: that case takes the FPFH seed (the same as a mode without one)
    and the per-case fit."""
    from v2r.pipeline import register, seed_stage

    def own_seed(case, settings, seed):
        raise AssertionError("the per-case record has no seed of its own")

    def per_case(case, settings):
        return modes.Mode("toy2", _toy_fit, ("rigid",), summary="toy")

    def own_fit(*args):
        raise AssertionError("the per-case record has a fit of its own")

    modes.add(modes.Mode("toy2", own_fit, ("rigid",), seed=own_seed, per_case=per_case, summary="toy"))
    try:
        settings = dataclasses.replace(load_pipeline("rigid"), mode="toy2", name="toy2")
        assert modes.for_case(modes.get("toy2"), small_case, settings).seed is None
        s = seed_stage(small_case, settings, 0)
        reference = seed_stage(small_case, load_pipeline("rigid"), 0)
        assert np.array_equal(s.seed.transform.matrix(), reference.seed.transform.matrix())
        reg = register(small_case, settings, 0)
        assert reg.extra["toy"]["delta_mm"] == 0.5
    finally:
        modes.remove("toy2")


def test_a_seed_doubt_the_fit_settled_is_no_longer_the_results(small_case):
    """A fit's ``settled`` (the start's ranking deciding a near rival, ``[start]
    settle_rival_deg``) takes that reason off the result's confidence and its warning; the
    seed's own figures keep it, and the seed's other doubts stay the result's."""
    from v2r.pipeline import register
    from v2r.rigid.seed import rival_reason, seed_from

    settings = dataclasses.replace(load_pipeline("rigid"), mode="toy3", name="toy3")
    truth = seed_from(small_case, small_case.gt.transform, settings.rigid, refine=False)

    def settling(case, settings, seed, seed_result, progress):
        return dataclasses.replace(_toy_fit(case, settings, seed, seed_result, progress),
                                   settled=(rival_reason(12.0),))

    modes.add(modes.Mode("toy3", settling, ("rigid",), summary="toy"))
    try:
        for others in ((), ("silhouette Dice 0.80 < 0.90",)):
            seed = dataclasses.replace(truth, low_confidence=True, rival_deg=12.0,
                                       reasons=(*others, rival_reason(12.0)))
            reg = register(small_case, settings, 0, rigid=(seed, 0.0))
            assert reg.confidence["reasons"] == list(others) and reg.low_confidence == bool(others)
            assert reg.confidence["settled"] == [rival_reason(12.0)]
            assert reg.rigid_seed.low_confidence and rival_reason(12.0) in reg.rigid_seed.confidence()["reasons"]
            assert not any(rival_reason(12.0) in w for w in reg.warnings)
            assert any("low-confidence rigid seed" in w for w in reg.warnings) == bool(others)
    finally:
        modes.remove("toy3")
