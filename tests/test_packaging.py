"""What a wheel ships (.ci/run builds one and registers with it from another folder)."""

from __future__ import annotations

from pathlib import Path

import pytest

from conftest import ROOT

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_subpackage_and_shipped_folder_goes_into_the_wheel():
    st = _setuptools()
    listed = set(st["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "v2r").rglob("__init__.py")}
    assert found <= listed, f"sub-packages missing from [tool.setuptools] packages: {sorted(found - listed)}"
    assert st["package-dir"] == {"v2r.pipelines": "pipelines", "v2r.training": "training"}
    for pkg, folder in st["package-dir"].items():
        patterns = st["package-data"][pkg]
        assert any((ROOT / folder).glob(patterns[0])), (pkg, patterns)


def test_shipped_folders_are_found_in_a_checkout():
    from v2r.amortized.training import DEFAULT_CONFIG
    from v2r.pipeline import PIPELINES_DIR, shipped_pipelines
    from v2r.runtime.resources import shipped_dir

    assert PIPELINES_DIR == ROOT / "pipelines" and DEFAULT_CONFIG == ROOT / "training" / "vis2reg-cpu.toml"
    assert {"tto", "rigid", "amortized", "amortized-tto"} <= set(shipped_pipelines())
    with pytest.raises(ValueError):
        shipped_dir("cases")


def test_the_training_config_reads_its_livers_from_the_data_dir(tmp_path):
    from v2r.amortized.training import DEFAULT_CONFIG, check_liver_files, load_train_config
    from v2r.errors import InputError

    raw = tomllib.loads(DEFAULT_CONFIG.read_text())
    assert all(not Path(lv["path"]).is_absolute() and ".." not in Path(lv["path"]).parts for lv in raw["livers"])
    s = load_train_config(DEFAULT_CONFIG, tmp_path)
    assert {Path(lv.path) for lv in s.livers} == {(tmp_path / lv["path"]).resolve() for lv in raw["livers"]}
    with pytest.raises(InputError, match="--data-dir"):
        check_liver_files(s)
    for lv in raw["livers"]:
        (tmp_path / lv["path"]).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / lv["path"]).write_text("")
    check_liver_files(s)
