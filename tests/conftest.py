"""Shared fixtures. Small synthetic cases are made once per session from the shipped liver."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CASES = ROOT / "cases"
DATA = Path(__file__).resolve().parent / "data"  # third-party files the tests need (README.md there)
LIVER = CASES / "p2ilf-rigid" / "preop.ply"


def cli_one_line_error(args) -> str:
    """Run the CLI with ``args``; assert exit code 2 and a single ``error: ...`` line, no
    traceback; return that line."""
    from typer.testing import CliRunner

    from v2r.cli.app import app

    res = CliRunner().invoke(app, args)
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert "Traceback" not in res.output
    return lines[0]


def refused(res) -> str:
    """A CliRunner result (stderr apart) that must be a refusal of bad input: exit code 2, one
    ``error: ...`` line on stderr, no traceback; returns that line."""
    err = res.stderr.strip()
    assert res.exit_code == 2 and len(err.splitlines()) == 1 and err.startswith("error: "), res.output
    assert "Traceback" not in res.output
    return err


def nothing_written(out: Path, folder: Path) -> bool:
    """Whether a refused command left neither its output ``out`` nor a hidden temporary beside
    it in ``folder``."""
    return not out.exists() and not [q for q in folder.iterdir() if q.name.startswith(".")]


# The tests' one tiny pipeline: the default's stages (start, the rigid warm-up, elastic ICP; its
# `iters = 0` kept, so no SIREN phase), shrunk so that a fit takes a second or two: few samples,
# a coarse working resolution, a short warm-up.
TINY_TTO = dict(max_points=800, obs_points=300, resolution=64, warmup_iters=5)
# The TTO's joint SIREN phase on top, for the tests of that phase alone (the default never runs it;
# `research/tto-joint` and the fit's own tests do), at the finer sampling its assertions were set on.
SIREN_PHASE = dict(max_points=1500, obs_points=800, resolution=96, warmup_iters=10, iters=40, elastic_vertices=600,
                   patience=1000)


def small_tto(settings, **kw):
    """A pipeline's TTO settings (:class:`v2r.tto.TTOSettings`) shrunk for a test (TINY_TTO, then kw)."""
    from dataclasses import replace

    return replace(settings, **(TINY_TTO | kw))


def tiny_pipeline(folder: Path, **tto_keys) -> Path:
    """``folder/tiny.toml``: the default pipeline (``base = "tto"``) with TINY_TTO, then
    ``tto_keys``, each key in its stage's section (v2r.tto.settings.STAGES; ``iters`` makes a
    ``[siren]``)."""
    from v2r.tto.settings import STAGES

    keys = TINY_TTO | tto_keys
    text = 'name = "tiny"\nbase = "tto"\n'
    for stage, names in STAGES.items():
        mine = {k: v for k, v in keys.items() if k in names}
        if mine:
            text += f"\n[{stage}]\n" + "".join(f"{k} = {v!r}\n" for k, v in mine.items())
    path = Path(folder) / "tiny.toml"
    path.write_text(text)
    return path


def data_file(rel: str) -> Path:
    """A file shipped under tests/data (licence and SOURCE.txt beside it)."""
    p = DATA / rel
    assert p.is_file(), f"{p} is missing from the repository"
    return p



@pytest.fixture(scope="session")
def liver_mesh():
    from v2r.io.case import load_mesh

    return load_mesh(LIVER)


@pytest.fixture(scope="session")
def small_settings():
    from v2r.synth.cases import SynthSettings

    return SynthSettings(width=320, height=180, occluders=(1, 1), max_points=3000)


@pytest.fixture(scope="session")
def small_case_dir(tmp_path_factory, liver_mesh, small_settings):
    """A deformed 320 x 180 synthetic case on disk (do not modify; copy it first)."""
    from v2r.io.case import save_case
    from v2r.synth.cases import synthesize

    out = tmp_path_factory.mktemp("cases") / "small"
    save_case(synthesize(liver_mesh, 11, small_settings, source="p2ilf"), out)
    return out


@pytest.fixture(scope="session")
def small_case(small_case_dir):
    from v2r.io.case import load_case

    return load_case(small_case_dir)


@pytest.fixture(autouse=True, scope="session")
def _headless():
    os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True, scope="session")
def _patient_cache_in_tmp(tmp_path_factory):
    """The CLI's default patient cache (~/.cache/v2r) goes to a temporary folder in tests."""
    os.environ["V2R_CACHE"] = str(tmp_path_factory.mktemp("v2r-cache"))


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """One torch thread: deterministic, and on a small shared machine faster than several."""
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tto_result_dir(small_case_dir, tmp_path_factory):
    """``v2r register`` with the tiny pipeline on the small case: its output folder (do not modify)."""
    from typer.testing import CliRunner

    from v2r.cli.app import app

    root = tmp_path_factory.mktemp("tto-result")
    toml = tiny_pipeline(root)
    out = root / "out"
    res = CliRunner().invoke(app, ["register", str(small_case_dir), "--pipeline", str(toml), "--out", str(out),
                                   "--threads", "1", "--quiet"])
    assert res.exit_code == 0, res.output
    return out


def artifact_dir() -> Path:
    """Where tests keep what a person may want to look at (screenshots): $V2R_TEST_ARTIFACTS,
    else tmp/test-artifacts in the repository (ignored by git)."""
    d = Path(os.environ.get("V2R_TEST_ARTIFACTS") or ROOT / "tmp" / "test-artifacts")
    d.mkdir(parents=True, exist_ok=True)
    return d


def pytest_sessionfinish(session, exitstatus):
    """Free what v2r keeps of Open3D's memory before the interpreter's teardown
    (:func:`v2r.render.raycast.release_memo`): a one-process run (``-n 0``) otherwise ended
    with exit status 1, every test passed."""
    import gc
    import sys

    raycast = sys.modules.get("v2r.render.raycast")
    if raycast is not None:
        raycast.release_memo()
    gc.collect()
