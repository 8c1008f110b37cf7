"""v2r.io.settings_check: every settings dataclass states each numeric field's range, and the
loaders and the CLI refuse what lies outside, naming the key."""

from __future__ import annotations

import dataclasses
import math
import shutil

import pytest

from conftest import ROOT, cli_one_line_error
from v2r.errors import InputError
from v2r.io.settings_check import interval, range_errors, range_problem, section_from_dict, unranged_fields


def settings_classes():
    from v2r.amortized.dataset import DataSettings, LiverSource
    from v2r.amortized.inputs import InputSettings
    from v2r.amortized.network import NetworkSettings
    from v2r.amortized.settings import AmortizedSettings
    from v2r.amortized.training import TrainSettings
    from v2r.evaluation.compare import CompareSettings
    from v2r.nonrigid.elastic import ElasticSettings
    from v2r.nonrigid.field import FieldSettings
    from v2r.importers.p2ilreg import P2ILRegSettings
    from v2r.importers.rgbd import RGBDSettings
    from v2r.nonrigid.losses import LossWeights
    from v2r.evaluation.peers import CPDSettings
    from v2r.rigid import RigidSettings
    from v2r.synth.cases import SynthSettings
    from v2r.synth.fem import FemSettings
    from v2r.synth.hyperelastic import NeoHookeanSettings
    from v2r.tto import TTOSettings

    return [RigidSettings, TTOSettings, LossWeights, FieldSettings, CPDSettings, AmortizedSettings, InputSettings,
            NetworkSettings, TrainSettings, DataSettings, LiverSource, SynthSettings, FemSettings, RGBDSettings,
            P2ILRegSettings, CompareSettings, ElasticSettings, NeoHookeanSettings]


@pytest.mark.parametrize("cls", settings_classes(), ids=lambda c: c.__name__)
def test_every_numeric_field_has_a_range_and_the_defaults_lie_in_it(cls):
    assert unranged_fields(cls) == []
    default = cls(name="x", path="x") if cls.__name__ == "LiverSource" else cls()
    assert range_errors(default) == []


def test_every_shipped_pipeline_lies_in_range():
    from v2r.pipeline import load_pipeline, research_pipelines, shipped_pipelines

    for name in shipped_pipelines() + research_pipelines():
        assert range_errors(load_pipeline(name)) == [], name


def test_intervals():
    iv = interval("(0, 1]")
    assert 1 in iv and 0.5 in iv and 0 not in iv and math.nan not in iv and True not in iv
    assert math.inf not in interval("[0, inf)") and 10**30 in interval("[0, inf)")
    assert range_problem((0.5, 2.0), "[0, 1]") == "2.0 is outside [0, 1]"
    with pytest.raises(ValueError):
        interval("0, 1")


# One test per class of bad number: zero, negative, NaN, above a bound, a bool for a number.
@pytest.mark.parametrize("section, key, value, where", [
    ("rigid", "voxel_fraction", 0.0, "(0, 0.5]"),
    ("rigid", "voxel_fraction", math.nan, "nan is outside"),
    ("rigid", "icp_trim", 1.5, "(0, 1]"),
    ("rigid", "outlier_neighbours", 0, "[1, 1000]"),
    ("rigid", "silhouette_px", 0, "[16, 4096]"),
    ("rigid", "max_samples", -5, "[1, 10000000]"),
    ("siren", "iters", -3, "[0, 100000]"),
    ("siren", "lr_field", math.nan, "nan is outside"),
    ("pose_warmup", "max_points", 0, "[16, 1000000]"),
    ("start", "candidates", 0, "[1, 16]"),
    ("elastic_icp", "data_stiffness", 0.0, "(0, inf)"),
    ("elastic_icp", "iters", -1, "[0, 1000]"),
    ("elastic_icp", "samples", 10**11, "[16, 1000000]"),  # was unbounded: numpy was asked for 2 TiB
    # in range, and each was a traceback or a run without end (the second CLI audit)
    ("pose_warmup", "max_points", 10**9, "[16, 1000000]"),  # trimesh was asked for 22 GiB
    ("rigid", "max_samples", 10**12, "[1, 10000000]"),  # PROSAC's indices: 7 TiB
    ("rigid", "icp_iterations", 10**9, "[0, 1000]"),  # no end in 60 s: ICP need not converge
    ("rigid", "polish_iterations", 10**9, "[0, 1000]"),
    ("pose_warmup", "warmup_iters", 10**9, "[0, 100000]"),
    ("siren", "iters", 10**9, "[0, 100000]"),
    ("siren.field", "hidden", 4096, "[1, 1024]"),  # with 32 layers: 5e8 parameters
    ("siren.field", "layers", 32, "[1, 16]"),
])
def test_pipeline_values_out_of_range_name_the_key(tmp_path, section, key, value, where):
    from v2r.pipeline import load_pipeline

    p = tmp_path / "bad.toml"
    text = "nan" if isinstance(value, float) and math.isnan(value) else repr(value)
    p.write_text(f'mode = "tto"\n[{section}]\n{key} = {text}\n')  # a mode that reads every one of them
    with pytest.raises(InputError) as e:
        load_pipeline(p)
    assert str(e.value).startswith(f"{p}: [{section}] {key}: ") and where in str(e.value), str(e.value)
    # the CLI prints the same line and exits 2 before any work
    line = cli_one_line_error(["register", "cases/p2ilf-rigid", "--pipeline", str(p), "--out", str(tmp_path / "o")])
    assert line == f"error: {e.value}"
    assert not (tmp_path / "o").exists()


def test_settings_that_exhaust_memory_or_time_or_crash_are_refused(tmp_path):
    """Each in range (or of a range since tightened): a PROSAC retry of max_samples x
    retry_budget samples, CPD's N x M matrices at its old bound of 100000 points (over 4 GB and
    90 s at 24000 x 4000 already) or its iterations, a kNN graph of more neighbours than points,
    field features the fit never gives, rescue turns each worth 6 warm-ups a candidate."""
    from v2r.pipeline import load_pipeline

    p = tmp_path / "p.toml"
    for text, problem in (('base = "rigid"\n[rigid]\nmax_samples = 5000000\nretry_budget = 4.0\n',
                           "[rigid]: max_samples x retry_budget = 2e+07 PROSAC samples on a retry; keep it <= 1e+07"),
                          ('base = "research/cpd"\n[cpd]\nmax_points = 100000\n',
                           "[cpd] max_points: 100000 is outside [3, 10000]"),
                          ('base = "research/cpd"\n[cpd]\nmax_iterations = 1000000000\n',
                           "[cpd] max_iterations: 1000000000 is outside [1, 10000]"),
                          # two tracebacks: a kNN graph of more neighbours than points, and
                          # features the fit never gives its field
                          ('base = "research/tto-joint"\n[pose_warmup]\nmax_points = 16\n[siren]\nknn = 64\n',
                           "[siren]: knn = 64 needs max_points > 64, got 16"),
                          ('base = "tto"\n[start]\nrescue_turns_deg = [%s]\n' % ", ".join(["5.0"] * 17),
                           "[start]: rescue_turns_deg lists 17 turns; at most 16"),
                          ('base = "research/tto-joint"\n[siren.field]\nfeature_dim = 8\n',
                           "[siren.field] feature_dim = 8: the per-case fit gives its field no per-point features")):
        p.write_text(text)
        with pytest.raises(InputError) as e:
            load_pipeline(p)
        assert str(e.value).startswith(f"{p}: {problem}"), str(e.value)
    p.write_text('base = "rigid"\n[rigid]\nmax_samples = 2500000\nretry_budget = 4.0\n')
    assert load_pipeline(p).rigid.max_samples == 2500000


def test_nested_tables_and_training_configs_are_range_checked(tmp_path):
    from v2r.amortized.training import load_train_config
    from v2r.pipeline import load_pipeline

    p = tmp_path / "w.toml"
    p.write_text('mode = "tto"\n[pose_warmup.weights]\nsil = -1\n')
    with pytest.raises(InputError, match=r"\[pose_warmup.weights\] sil: -1.0 is outside \[0, inf\)"):
        load_pipeline(p)
    t = tmp_path / "t.toml"
    t.write_text("[network.field]\nhidden = 0\n")
    with pytest.raises(InputError, match=r"\[network.field\] hidden: 0 is outside"):
        load_train_config(t)
    t.write_text("[data]\nshape_mm = [8.0, -1.0]\n")
    with pytest.raises(InputError, match=r"\[data\] shape_mm: -1.0 is outside"):
        load_train_config(t)


def test_section_from_dict_keeps_the_start_and_checks_only_types_and_ranges():
    from v2r.rigid import RigidSettings

    s = section_from_dict(RigidSettings, {"icp_trim": 0.8}, None, "rigid", RigidSettings(refine=2))
    assert s.icp_trim == 0.8 and s.refine == 2
    with pytest.raises(InputError, match="must be a number"):
        section_from_dict(RigidSettings, {"icp_trim": True}, None, "rigid")
    assert dataclasses.replace(s) == s


@pytest.mark.parametrize("args, line", [
    (["register", "cases/p2ilf-rigid", "--threads", "-1"], "error: --threads: -1 is outside [0, 256]"),
    (["register", "cases/p2ilf-rigid", "--seed", "abc"], "error: --seed: "),
    (["register", "cases/p2ilf-rigid", "--seed", "-1"], "error: --seed: -1 is outside [0, 4294967295]"),
    (["synth", "o", "--mesh", "m.ply", "--views", "0"], "error: --views: 0 is outside [1, 100]"),
    (["synth", "o", "--mesh", "m.ply", "--max-points", "0"], "error: --max-points: 0 is outside [1, inf)"),
    (["synth", "o", "--mesh", "m.ply", "--scale", "0"], "error: --scale: 0.0 is outside (0, 10]"),
    (["synth", "o", "--mesh", "m.ply", "--scale", "-1"], "error: --scale: -1.0 is outside (0, 10]"),
    (["synth", "o", "--mesh", "m.ply", "--mesh-scale", "-1"], "error: --mesh-scale: -1.0 is outside (0, inf)"),
    (["synth", "o", "--mesh", "m.ply", "--visible-fraction", "nan"], "error: --visible-fraction: nan is outside (0, 1]"),
    (["synth", "o", "--mesh", "m.ply", "--amplitude", "5-2"], "error: --amplitude: range '5-2' has low > high"),
    (["synth", "o"], "error: --mesh: missing"),
    (["register"], "error: CASE_DIRS: missing"),
    (["register", "cases/p2ilf-rigid", "--frob"], "error: No such option: --frob"),
    (["bench", "cases", "--workers", "0"], "error: --workers: 0 is outside [1, 256]"),
    (["import", "rgbd", "a", "b", "--mesh", "m.ply", "--depth-scale", "0"], "error: --depth-scale: 0.0 is outside (0, inf)"),
])
def test_usage_errors_are_one_line_naming_the_option(tmp_path, monkeypatch, args, line):
    """No usage box: every option is range-checked as it is parsed, before any work."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "cases").mkdir()
    shutil.copytree(ROOT / "cases" / "p2ilf-rigid", tmp_path / "cases" / "p2ilf-rigid")
    got = cli_one_line_error(args)
    assert got.startswith(line), got
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cases"]
