"""v2r.pipeline: settings from pipelines/*.toml, CLI overrides, register()."""

from dataclasses import replace

import numpy as np
import pytest

from v2r.errors import InputError
from v2r.pipeline import (PipelineSettings, load_pipeline, pipeline_for_mode, register, research_pipelines,
                          settings_from_dict, settings_to_dict, shipped_pipelines, with_overrides)
from v2r.rigid import RigidSettings, rigid_seed

from conftest import cli_one_line_error


def test_shipped_rigid_pipeline_loads():
    assert "rigid" in shipped_pipelines()
    s = load_pipeline("rigid")
    assert isinstance(s, PipelineSettings) and s.name == "rigid" and s.mode == "rigid"
    assert s.rigid.method == "prosac" and s.rigid.scale == "bounded" and s.rigid.scale_bounds == (0.8, 1.25)
    # the TOML restates defaults; a loaded pipeline equals the dataclass defaults it names
    assert s.rigid == RigidSettings()


def test_unknown_pipeline_name_lists_the_valid_ones():
    with pytest.raises(InputError) as e:
        load_pipeline("rigidd")
    msg = str(e.value)
    assert "rigidd" in msg and "rigid" in msg.replace("rigidd", "") and "\n" not in msg


def test_the_user_list_holds_the_user_pipelines_and_research_ones_are_still_found():
    assert shipped_pipelines() == ["amortized", "amortized-tto", "rigid", "tto"]
    assert {"research/vis2reg-paper", "research/no-vis", "research/tto-joint", "research/cpd"} <= set(research_pipelines())
    # by research/NAME and by the bare name a bench run or a base line used before the move
    assert load_pipeline("research/no-vis") == load_pipeline("no-vis")
    assert load_pipeline("research/no-vis").tto.weights.vis == 0.0
    assert pipeline_for_mode("cpd") == "research/cpd" and pipeline_for_mode("tto") == "tto"
    with pytest.raises(InputError, match="research/vis2reg-paper"):  # the error lists them
        load_pipeline("vis2reg")


def test_a_base_path_is_read_relative_to_the_file_not_the_working_directory(tmp_path, monkeypatch):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "parent.toml").write_text('mode = "rigid"\n[rigid]\nmax_samples = 1234\n')
    (tmp_path / "sub" / "child.toml").write_text('base = "parent.toml"\n[rigid]\nscale = "fixed"\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    s = load_pipeline(tmp_path / "sub" / "child.toml")
    assert s.rigid.max_samples == 1234 and s.rigid.scale == "fixed"


def test_toml_file_values_and_unknown_keys(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('mode = "rigid"\n[rigid]\nscale = "fixed"\nmax_samples = 1000\nfeature_radius_voxels = 6\n')
    s = load_pipeline(p)
    assert s.name == "mine" and s.rigid.scale == "fixed" and s.rigid.max_samples == 1000
    assert s.rigid.feature_radius_voxels == 6.0 and isinstance(s.rigid.feature_radius_voxels, float)
    assert s.rigid.normal_radius_voxels == RigidSettings().normal_radius_voxels
    bad = tmp_path / "bad.toml"
    bad.write_text('[rigid]\nvoxel_fracton = 0.02\n')
    with pytest.raises(InputError) as e:
        load_pipeline(bad)
    assert "voxel_fracton" in str(e.value) and "voxel_fraction" in str(e.value) and "\n" not in str(e.value)
    bad.write_text('[rigd]\n')
    with pytest.raises(InputError, match="rigd.*rigid"):
        load_pipeline(bad)
    bad.write_text('[rigid]\nmax_samples = "many"\n')
    with pytest.raises(InputError, match="integer"):
        load_pipeline(bad)
    bad.write_text('[rigid]\nscale = "free"\n')
    with pytest.raises(InputError, match="bounded, fixed"):
        load_pipeline(bad)
    bad.write_text('mode = "magic"\n')
    with pytest.raises(InputError, match="valid modes: rigid"):
        load_pipeline(bad)
    bad.write_text('[rigid\n')
    with pytest.raises(InputError, match="TOML"):
        load_pipeline(bad)


def test_settings_round_trip_and_overrides():
    s = load_pipeline("rigid")
    d = settings_to_dict(s)
    assert d["rigid"]["scale_bounds"] == [0.8, 1.25]
    assert settings_from_dict(d) == s
    f = with_overrides(s, scale="fixed")
    assert f.rigid.scale == "fixed" and f.rigid.bounds == (1.0, 1.0) and s.rigid.scale == "bounded"
    with pytest.raises(InputError, match="bounded, fixed"):
        with_overrides(s, scale="loose")


def test_register_rigid_pipeline(small_case):
    stages = []
    s = replace(load_pipeline("rigid"), rigid=replace(RigidSettings(), max_samples=20000))
    r = register(small_case, s, seed=0, progress=lambda stage, sec: stages.append((stage, sec)))
    v = len(small_case.preop.vertices)
    assert r.mode == "rigid" and r.pipeline == "rigid"
    assert r.rigid_vertices.shape == (v, 3) and r.warped_vertices.shape == (v, 3)
    np.testing.assert_array_equal(r.warped_vertices, r.rigid_vertices)
    np.testing.assert_allclose(r.rigid_vertices, r.transform.apply(small_case.preop.vertices))
    assert [st for st, _ in stages] == ["rigid seed"] and stages[0][1] > 0
    assert set(r.confidence) >= {"inlier_ratio", "rms_mm", "silhouette_dice", "low_confidence"}
    assert "rigid_seed" in r.timings and r.extra["rigid_seed"]["matches"] > 0


def test_a_seed_whose_placement_check_is_due_is_checked_once_the_fit_is_done(small_case):
    from v2r.pipeline import Seeded
    from v2r.rigid.seed import placement_check

    s = load_pipeline("tto")
    s = replace(s, elastic_icp=replace(s.elastic_icp, iters=1), tto=replace(s.tto, warmup_iters=2))
    here = register(small_case, s, seed=0)
    assert "placement_check" not in here.timings and not here.rigid_seed.check_due  # checked in the seed's stage
    due = rigid_seed(small_case, s.rigid, 0, check=False)
    stages, asked = [], []

    def checked(rs):
        asked.append([st for st, _ in stages])
        return placement_check(small_case, rs, s.rigid, 0)
    later = register(small_case, s, seed=0, rigid=Seeded(due, 1.0), checked=checked,
                     progress=lambda st, sec, fraction=None: fraction is None and stages.append((st, sec)))
    assert asked == [["rigid seed", "pose warm-up", "elastic ICP"]]  # after the fit, not before
    assert stages[-1][0] == "placement check" and "placement_check" in later.timings
    assert later.confidence == here.confidence and not later.rigid_seed.check_due
    np.testing.assert_array_equal(later.warped_vertices, here.warped_vertices)
    # without ``checked`` the registration runs the check itself
    alone = register(small_case, s, seed=0, rigid=Seeded(due, 1.0))
    assert alone.confidence == here.confidence and "placement_check" in alone.timings


def test_cli_unknown_pipeline_and_key_exit_2(small_case_dir, tmp_path):
    line = cli_one_line_error(["register", str(small_case_dir), "--pipeline", "nope", "--out", str(tmp_path / "o")])
    assert "nope" in line and "rigid" in line
    bad = tmp_path / "bad.toml"
    bad.write_text('[rigid]\nfoo = 1\n')
    line = cli_one_line_error(["register", str(small_case_dir), "--pipeline", str(bad), "--out", str(tmp_path / "o")])
    assert "'foo'" in line and "scale_bounds" in line
    line = cli_one_line_error(["register", str(small_case_dir), "--scale", "loose", "--out", str(tmp_path / "o")])
    assert "bounded" in line
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- stage sections (issue 32)

@pytest.mark.parametrize("text, says", [
    ('[tto]\nwarmup_iters = 3\n', "unknown key 'tto' ([tto] is now one section per stage: [start], [pose_warmup]"),
    ('[pose_warmup]\nlr_field = 1e-4\n', "unknown key 'lr_field' in [pose_warmup]; it belongs in [siren]"),
    ('[start]\nwarmup_iters = 3\n', "unknown key 'warmup_iters' in [start]; it belongs in [pose_warmup]"),
    ('[pose_warmup.weights]\nsmooth = 0.1\n', "unknown key 'smooth' in [pose_warmup.weights]; it belongs in [siren.weights]"),
    ('[siren]\nlr_field = 1e-4\n', "[siren] iters = 0: the SIREN phase would not run"),
    ('[elastic_icp]\niters = 0\nobs_points = 100\n', "[elastic_icp] iters = 0 turns elastic ICP off"),
])
def test_a_key_of_a_stage_that_does_not_run_or_of_another_stage_is_one_line(tmp_path, text, says):
    p = tmp_path / "p.toml"
    p.write_text('base = "tto"\n' + text)
    with pytest.raises(InputError) as e:
        load_pipeline(p)
    assert says in str(e.value) and str(e.value).startswith(f"{p}: ") and "\n" not in str(e.value), str(e.value)


def test_the_amortized_pose_ranking_is_a_warm_up_and_takes_only_its_keys(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text('base = "amortized"\n[pose_ranking]\niters = 5\n')
    with pytest.raises(InputError, match=r"unknown key 'iters' in \[pose_ranking\] \(a rigid warm-up"):
        load_pipeline(p)
    s = load_pipeline("amortized").pose_ranking
    assert s.iters == 0 and (s.weights.deform, s.weights.smooth, s.weights.topo) == (0.0, 0.0, 0.0)
    # its data terms come from one place, the default's [pose_warmup]; amortized.toml shortens it
    from v2r.tto.settings import STAGES

    warmup = load_pipeline("tto").tto
    assert s.warmup_iters == 10 != warmup.warmup_iters
    assert all(getattr(s, k) == getattr(warmup, k) for k in STAGES["pose_warmup"] if k != "warmup_iters")


def test_the_siren_phase_runs_exactly_when_a_pipeline_has_its_section(tmp_path):
    assert load_pipeline("tto").tto.iters == 0 and "siren" not in settings_to_dict(load_pipeline("tto"))
    joint = load_pipeline("research/tto-joint")
    assert joint.tto.iters == 110 and settings_to_dict(joint)["siren"]["iters"] == 110
    p = tmp_path / "p.toml"
    p.write_text('base = "tto"\n[siren]\niters = 7\n[siren.weights]\nsmooth = 0.2\n')
    s = load_pipeline(p).tto
    assert s.iters == 7 and s.weights.smooth == 0.2
    # without it, no deformation prior weighs an initial displacement in the warm-up
    w = load_pipeline("tto").tto.weights
    assert (w.deform, w.smooth, w.topo) == (0.0, 0.0, 0.0)


def test_no_shipped_pipeline_has_an_inert_key():
    """Every section a shipped pipeline file gives is read by its mode and belongs to a stage
    that runs: the loader refuses the others, so each loads; result.json's settings name only
    the stages that run."""
    from v2r import modes
    from v2r.io.settings_check import read_toml
    from v2r.pipeline import _shipped_files

    for name, path in _shipped_files().items():
        s = load_pipeline(name)
        data = read_toml(path, "pipeline")
        read = modes.get(s.mode).sections
        assert all(k in read for k in data if isinstance(data[k], dict)), name
        assert "siren" not in data or s.tto.iters > 0, name
        assert "elastic_icp" not in data or s.elastic_icp.iters > 0, name
        assert set(settings_to_dict(s)) - {"name", "mode", "description"} <= set(read), name


def test_a_pipeline_that_states_no_mode_runs_rigid_and_says_so(tmp_path):
    """An empty pipeline file (or one with a name alone) ran the rigid seed in silence, while
    `v2r register` without --pipeline runs tto."""
    for text in ("", 'name = "mine"\n'):
        p = tmp_path / "p.toml"
        p.write_text(text)
        s = load_pipeline(p)
        assert s.mode == "rigid" and s.description == "the rigid seed alone (no mode given)"
        assert s.notes == (f'{p} states no mode (nor a base): it runs mode "rigid", the rigid seed alone; '
                           'write mode = "rigid" (or another) to say so',)
        assert "notes" not in settings_to_dict(s)
        (tmp_path / "q.toml").write_text('base = "p.toml"\n[rigid]\nrefine = 2\n')  # inherited with the mode
        assert load_pipeline(tmp_path / "q.toml").notes == s.notes
    for text in ('mode = "rigid"\n', 'base = "rigid"\n', 'base = "p.toml"\nmode = "tto"\n'):
        (tmp_path / "q.toml").write_text(text)
        assert load_pipeline(tmp_path / "q.toml").notes == ()
    assert all(load_pipeline(n).notes == () for n in shipped_pipelines() + research_pipelines())


@pytest.mark.slow
def test_register_warns_of_a_pipeline_without_a_mode(small_case_dir, tmp_path):
    import json

    from typer.testing import CliRunner

    from v2r.cli.app import app

    p = tmp_path / "p.toml"
    p.write_text("")
    r = CliRunner().invoke(app, ["register", str(small_case_dir), "--pipeline", str(p), "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert f"warning: {p} states no mode" in r.stderr, r.stderr
    assert any("states no mode" in w for w in json.loads((tmp_path / "o" / "result.json").read_text())["warnings"])
