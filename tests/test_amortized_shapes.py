"""v2r.amortized.shapes: the shape-augmentation generator and its split by source liver.

On the meshes shipped in the repository only (cases/ and tests/data).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from v2r.amortized.dataset import DataSettings, make_patients
from v2r.amortized.shapes import (ShapeSettings, _chamfer, align_similarity, anisotropic_scaling,
                                  check_source_split, generate_patients, interpolate_livers, morph_liver)
from v2r.amortized.training import load_train_config
from v2r.io.case import load_mesh
from v2r.errors import InputError

from conftest import LIVER, ROOT, data_file

SOFA_SCALE = 31.298904538341157  # SOFA's units to a ~200 mm liver, as in training/*.toml


@pytest.fixture(scope="module")
def livers():
    return [("patient2", load_mesh(LIVER)), ("sofa", load_mesh(data_file("sofa-liver/liver-smooth.obj"), SOFA_SCALE))]


def test_anisotropic_scaling_stays_in_its_range():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(200, 3)) * 50
    for _ in range(5):
        w = anisotropic_scaling(v, rng, (0.85, 1.2))
        a, *_ = np.linalg.lstsq(v - v.mean(0), w - w.mean(0), rcond=None)
        sv = np.linalg.svd(a, compute_uv=False)
        assert np.all(sv >= 0.85 - 1e-9) and np.all(sv <= 1.2 + 1e-9), sv
        assert np.allclose(w.mean(0), v.mean(0))


@pytest.mark.slow
def test_morphs_keep_the_faces_and_are_deterministic(livers):
    _, mesh = livers[1]
    s = ShapeSettings(fem_fraction=0.0, smooth_mm=(30.0, 30.0), scale=(1.0, 1.0))
    a, kind = morph_liver(mesh, np.random.default_rng(3), s)
    b, _ = morph_liver(mesh, np.random.default_rng(3), s)
    assert kind == "smooth" and np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, mesh.faces)
    d = np.linalg.norm(a.vertices - mesh.vertices, axis=1)
    assert 29.0 < d.max() < 31.0  # a large morph, of the amplitude asked (rigid part removed)
    f, kind = morph_liver(mesh, np.random.default_rng(3), replace(s, fem_fraction=1.0, fem_mm=(20.0, 20.0)))
    assert kind == "fem" and np.linalg.norm(f.vertices - mesh.vertices, axis=1).max() == pytest.approx(20.0, rel=0.05)


@pytest.mark.slow
def test_interpolation_goes_from_one_liver_to_the_other(livers):
    (_, a), (_, b) = livers
    m = align_similarity(b, a)
    b_on_a = np.asarray(b.vertices) @ m[:3, :3].T + m[:3, 3]
    assert np.allclose(interpolate_livers(a, b, 0.0).vertices, a.vertices, atol=1e-9)
    # t = 1 is B's shape at B's size: compared with B on A (A's size) after undoing the size
    size = float(np.cbrt(np.linalg.det(m[:3, :3])))
    c = np.asarray(a.vertices).mean(0)  # the interpolation scales about A's centroid
    gaps = [_chamfer((np.asarray(interpolate_livers(a, b, t).vertices) - c) * size**t + c, b_on_a)
            for t in (0.0, 0.5, 1.0)]
    assert gaps[2] < gaps[1] < gaps[0] and gaps[2] < 0.5 * gaps[0], gaps
    assert np.array_equal(interpolate_livers(a, b, 0.5).faces, a.faces)


@pytest.mark.slow
def test_patients_are_split_by_source_liver(livers):
    """Training patients (morphs and interpolations) never come from the validation liver;
    validation patients come from it alone."""
    s = replace(DataSettings(augment="shapes", patients_per_liver=2, val_patients_per_liver=2),
                shapes=ShapeSettings(fem_fraction=0.0, interpolations=1))
    train = [livers[0], ("patient2-copy", livers[0][1].copy())]
    ps = make_patients(train, s, [livers[1]])
    tr = [p for p in ps if not p.validation]
    va = [p for p in ps if p.validation]
    assert len(tr) == 2 * 2 + 1 and len(va) == 2
    assert any(len(p.sources) == 2 for p in tr)  # an interpolation, made from both training livers
    assert all("sofa" not in p.sources for p in tr) and all(p.sources == ("sofa",) for p in va)
    leaked = generate_patients([train[0], livers[1]], 1, s.shapes, np.random.default_rng(0))
    with pytest.raises(InputError, match="held-out liver 'sofa'"):
        check_source_split(leaked, {"sofa"})


def test_the_split_settings_are_checked(livers):
    with pytest.raises(InputError, match="role = \"val\""):
        make_patients([livers[0]], DataSettings(augment="shapes"), [])
    with pytest.raises(InputError, match="augment = \"shapes\""):
        make_patients([livers[0]], DataSettings(), [livers[1]])
    with pytest.raises(ValueError, match="augment"):
        DataSettings(augment="mixup")
    with pytest.raises(ValueError, match="scale"):
        ShapeSettings(scale=(1.2, 0.85))


def test_the_shapes_training_config_loads(tmp_path):
    s = load_train_config(ROOT / "training" / "vis2reg-shapes.toml", tmp_path)
    assert s.data.augment == "shapes" and s.data.shapes.scale == (0.85, 1.2)
    roles = {lv.name: lv.role for lv in s.livers}
    assert roles["sofa-liver2"] == "val" and roles["p2ilf-patient2"] == "test"
    bad = tmp_path / "bad.toml"
    bad.write_text('[data]\naugment = "shapes"\n[data.shapes]\nscale = [0.0, 1.0]\n')
    with pytest.raises(InputError, match="scale"):
        load_train_config(bad)
