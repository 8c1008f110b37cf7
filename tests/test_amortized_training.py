"""v2r train: a tiny two-stage run end to end, its outputs, and an exact resume."""

from __future__ import annotations

import json

import pytest
import torch

from v2r.errors import InputError

from conftest import LIVER

TINY = f"""
[train]
stage1_steps = 6
stage2_rigid_steps = 2
stage2_steps = 3
val_every = 3
checkpoint_every = 3
lr_warmup = 2
stage2_skip_doubtful = false   # a 6-step matcher has no confident seed yet
[data]
patients_per_liver = 2
val_patients_per_liver = 1
stage1_cases = 2
stage2_cases = 2
val_cases = 1
width = 320
height = 180
[network]
k = 8
match_widths = [8, 8]
dim = 16
heads = 2
transformer_layers = 1
geo_dim = 8
reg_widths = [8]
reg_dim = 16
[network.field]
hidden = 16
layers = 2
feature_dim = 8
[objective]
resolution = 96
max_points = 1500
obs_points = 800
[[livers]]
name = "p2ilf-patient2"
path = "{LIVER}"
role = "train"
"""


class Stop(Exception):
    pass


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_tiny_run_and_exact_resume(tmp_path, one_thread):
    from v2r.amortized.checkpoint import read_checkpoint
    from v2r.amortized.training import load_train_config, train

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    s = load_train_config(cfg)
    cache = tmp_path / "cache"
    seen = []
    model = train(s, tmp_path / "a", cache, progress=lambda st, k, n, info: seen.append((st, k, n)))
    assert model == tmp_path / "a" / "model.pt"
    for name in ("checkpoint.pt", "model.pt", "curves.png", "curves.csv", "train.json"):
        assert (tmp_path / "a" / name).is_file(), name
    stages = {st for st, _, _ in seen}
    assert {"cache", "stage 1", "seeds", "stage 2"} <= stages
    assert ("stage 1", 6, 6) in seen and ("stage 2", 5, 5) in seen
    d = read_checkpoint(model)
    assert d["stage"] == 3 and "optimizer" not in d
    assert d["split"]["train_patients"] == ["p2ilf-patient2-00"]
    assert d["split"]["validation_patients"] == ["p2ilf-patient2-01"]
    h = d["history"]
    assert [r["step"] for r in h if r["stage"] == 1] == [1, 2, 3, 4, 5, 6]
    assert {r["phase"] for r in h if r["stage"] == 2 and "phase" in r} == {"rigid", "joint"}
    summary = json.loads((tmp_path / "a" / "train.json").read_text())
    assert summary["torch_threads"] == 1 and summary["seconds"]["stage1"] > 0
    val = summary["validation"]  # the validation curve, both stages
    assert [r["step"] for r in val if r["stage"] == 1] == [3, 6] and all("val_precision" in r for r in val[:2])
    assert any("seed_val_loss" in r for r in val) and all(set(r) <= {"stage", "step"} | {
        k for k in r if k.startswith(("val_", "seed_val_"))} for r in val)
    # the cached cases of stage 2 hold no ground truth
    stage2 = next(cache.iterdir()) / "stage2"
    assert all(not (c / "gt").exists() for c in stage2.iterdir())

    # interrupted in stage 2, after its step-3 checkpoint ...
    def stop(st, k, n, info):
        if st == "stage 2" and k == 4:
            raise Stop

    with pytest.raises(Stop):
        train(s, tmp_path / "b", cache, progress=stop)
    with pytest.raises(InputError, match="--resume"):
        train(s, tmp_path / "b", cache)
    assert read_checkpoint(tmp_path / "b" / "checkpoint.pt")["step"] == 3
    # ... and resumed: the same network as the uninterrupted run, bit for bit
    train(s, tmp_path / "b", cache, resume=True)
    a, b = (read_checkpoint(tmp_path / x / "model.pt")["model"] for x in "ab")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    other = tmp_path / "other.toml"
    other.write_text(TINY.replace("stage1_steps = 6", "stage1_steps = 7"))
    with pytest.raises(InputError, match="other training settings"):
        train(load_train_config(other), tmp_path / "b", cache, resume=True)

    # A supervised stage 2 started from run a's network: stage 1 skipped, the matcher kept.
    sup = tmp_path / "sup.toml"
    sup.write_text(supervised_config(tmp_path / "a" / "model.pt"))
    train(load_train_config(sup), tmp_path / "c", tmp_path / "cache-sup")
    c = read_checkpoint(tmp_path / "c" / "model.pt")
    assert not [r for r in c["history"] if r["stage"] == 1]
    for k in a:
        if k.startswith(("matching_encoder.", "matcher.")):
            assert torch.equal(a[k], c["model"][k]), k
    assert any(not torch.equal(a[k], c["model"][k]) for k in a if k.startswith("field."))
    rows = [r for r in c["history"] if r["stage"] == 2 and "phase" in r]
    assert len(rows) == 5 and all(r["loss"] == pytest.approx(r["truth_mm"]) for r in rows)
    assert "seed_val_truth_mm" in c["history"][0] and all("val_truth_mm" in r for r in rows if "val_loss" in r)
    stage2 = next((tmp_path / "cache-sup").iterdir()) / "stage2"
    assert all((case / "gt").is_dir() for case in stage2.iterdir())


def supervised_config(init) -> str:
    return (TINY.replace("stage1_steps = 6", f'stage1_steps = 0\ninit = "{init}"\nstage2_supervised = 1.0\n'
                                             "stage2_self_supervised = 0.0\nstage2_jitter_deg = 2.0\nstage2_jitter_mm = 2.0")
            .replace("[data]\n", "[data]\nstage2_gt = true\n"))


def test_supervised_stage2_settings_are_checked(tmp_path):
    from v2r.amortized.dataset import DataSettings, Patient, case_specs
    from v2r.amortized.training import load_train_config, train

    cfg = tmp_path / "no-gt.toml"
    cfg.write_text(supervised_config("x.pt").replace("stage2_gt = true", "stage2_gt = false"))
    with pytest.raises(InputError, match="stage2_gt"):
        load_train_config(cfg)
    cfg.write_text(supervised_config("missing.pt"))
    with pytest.raises(InputError, match="missing"):
        train(load_train_config(cfg), tmp_path / "run", tmp_path / "cache")
    cfg.write_text(supervised_config("shipped"))
    with pytest.raises(InputError, match="network settings differ"):  # the tiny network is not the shipped one
        train(load_train_config(cfg), tmp_path / "run", tmp_path / "cache")
    assert not (tmp_path / "run" / "checkpoint.pt").exists()

    # stage2_fem: that fraction of the stage-2 cases biomechanical; 0 keeps the smooth-only cases as they were
    patients = [Patient(f"p{i}", "p", None, False) for i in range(20)]
    smooth = case_specs(patients, DataSettings(stage2_cases=5))["stage2"]
    assert {c.deform for c in smooth} == {"smooth"}
    mixed = case_specs(patients, DataSettings(stage2_cases=5, stage2_fem=0.5))["stage2"]
    fem = sum(c.deform == "fem" for c in mixed)
    assert 30 <= fem <= 70 and [c.seed for c in mixed] == [c.seed for c in smooth]


def test_split_refuses_a_test_liver_in_training(tmp_path):
    from v2r.amortized.training import load_train_config, prepare_data

    cfg = tmp_path / "leak.toml"
    cfg.write_text(TINY + f'\n[[livers]]\nname = "copy"\npath = "{LIVER}"\nrole = "test"\n')
    with pytest.raises(InputError, match="same mesh"):
        prepare_data(load_train_config(cfg), tmp_path / "cache")


def test_the_supervised_training_config_loads(tmp_path):
    from pathlib import Path

    from v2r.amortized.training import load_train_config

    s = load_train_config(Path(__file__).resolve().parents[1] / "training" / "vis2reg-supervised.toml", tmp_path)
    assert s.init == "shipped" and s.stage1_steps == 0 and s.stage2_supervised > 0 and s.data.stage2_gt
    assert s.data.augment == "shapes" and 0 < s.data.stage2_fem < 1
    assert {lv.name: lv.role for lv in s.livers}["p2ilf-patient2"] == "test"


def test_settings_added_later_keep_old_caches_and_checkpoints_valid():
    """A cache or a checkpoint written before stage2_fem / stage2_supervised & co. existed:
    its key is unchanged, and its settings, filled with the defaults, equal the config's."""
    import hashlib
    from dataclasses import asdict

    from v2r.amortized.dataset import DataSettings, cache_key
    from v2r.amortized.inputs import InputSettings
    from v2r.amortized.training import TrainSettings, _with_defaults

    livers, radii = [("a", "0" * 40)], (1.0, 2.0)
    old = {k: v for k, v in asdict(DataSettings()).items() if k not in ("stage2_fem", "stage2_gt")}
    before = hashlib.sha1(json.dumps({"livers": livers, "data": old, "inputs": asdict(InputSettings()),
                                      "radii": radii, "format": 1}, sort_keys=True, default=list).encode())
    assert cache_key(livers, DataSettings(), InputSettings(), radii) == before.hexdigest()[:12]
    assert cache_key(livers, DataSettings(stage2_gt=True), InputSettings(), radii) != before.hexdigest()[:12]

    now = TrainSettings(stage1_steps=7).to_dict()
    saved = json.loads(json.dumps(now))
    for k in ("stage2_supervised", "stage2_self_supervised", "stage2_jitter_deg", "stage2_jitter_mm", "init"):
        del saved[k]
    del saved["data"]["stage2_fem"]
    assert _with_defaults(saved, TrainSettings().to_dict()) == now
    saved["stage1_steps"] = 8
    assert _with_defaults(saved, TrainSettings().to_dict()) != now



def test_training_progress_prints_lines_where_stderr_is_not_a_terminal(capsys):
    """Under nohup or into a log file a progress bar shows nothing until its stage ends:
    plain lines at each stage's first and last step and at each validation instead."""
    from v2r.cli.app import _StageBars

    bars = _StageBars(quiet=False, lines=True)
    for k in range(1, 4):
        bars("cache", k, 3, {})
    for k in range(1, 11):
        bars("stage 2", k, 10, {"loss": 9.0 + k / 10} | ({"val_truth_mm": 14.2} if k == 5 else {}))
    lines = capsys.readouterr().err.splitlines()
    assert [ln.split()[-1] if ln.startswith("cache") else ln.split()[2] for ln in lines] == [
        "1/3", "3/3", "1/10", "5/10", "10/10"]
    assert "val_truth_mm 14.2" in lines[3] and "loss 10" in lines[4]
    _StageBars(quiet=True, lines=True)("cache", 1, 1, {})
    assert capsys.readouterr().err == ""
