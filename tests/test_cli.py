"""The CLI's vocabulary (v2r/cli/app.py, v2r/cli/support.py): the same names and defaults in every
command, `v2r --version`, readable help."""

from __future__ import annotations

from importlib.metadata import version

import pytest
import typer
from typer.testing import CliRunner

from v2r.cli.app import app

from conftest import CASES, cli_one_line_error

# the commands that print progress as they go
PROGRESS = {"register", "train", "compare", "bench"}


def _commands(group=None, prefix=()):
    group = group or typer.main.get_command(app)
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, prefix + (name,))
        else:
            yield prefix + (name,), cmd


def test_version():
    res = CliRunner().invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"v2r {version('v2r')}"


def test_threads_default_to_auto_and_quiet_exists_wherever_progress_is_printed():
    seen = set()
    for path, cmd in _commands():
        params = {p.name: p for p in cmd.params}
        if "threads" in params:
            assert params["threads"].default == 0, path
            seen.add(path[-1])
        if path[-1] in PROGRESS:
            assert "quiet" in params, path
    assert {"register", "train", "compare", "bench"} <= seen


def test_thread_count_is_the_request_or_the_free_cores_shared():
    from v2r.runtime.threads import free_cores, thread_count

    assert thread_count(1) == 1 and thread_count(1, share=8) == 1 and thread_count(3) == 3
    assert thread_count(0, share=10_000) == 1
    assert 1 <= thread_count(0) <= max(free_cores(), 1)


@pytest.mark.parametrize("path", [p for p, _ in _commands()], ids=" ".join)
def test_help_is_readable(path):
    res = CliRunner().invoke(app, [*path, "--help"], terminal_width=200)
    assert res.exit_code == 0, res.output
    usage = next(ln for ln in res.output.splitlines() if "Usage:" in ln)
    assert "{" not in usage and "<bool>" not in res.output and "<int>" not in res.output, res.output
    assert "[OPTIONS]" in usage


def test_prepare_names_the_cache_folder_cache_and_keeps_out_as_a_deprecated_alias(tmp_path):
    import trimesh

    preop = tmp_path / "preop.ply"  # a liver-sized sphere: prepared in a fraction of the liver's time
    trimesh.creation.icosphere(subdivisions=3, radius=70.0).export(preop)
    runner = CliRunner()
    res = runner.invoke(app, ["prepare", str(preop), "--pipeline", "rigid", "--cache", str(tmp_path / "a")])
    assert res.exit_code == 0 and "deprecated" not in res.output, res.output
    assert any((tmp_path / "a").rglob("*")) and str(tmp_path / "a") in res.output
    res = runner.invoke(app, ["prepare", str(preop), "--pipeline", "rigid", "--out", str(tmp_path / "b")])
    assert res.exit_code == 0 and "prepare --out is deprecated" in res.output, res.output
    assert f"-> {tmp_path / 'b'}" in res.output  # the store it used


def test_a_mode_may_be_named_by_its_pipeline(tmp_path):
    from v2r.pipeline import mode_named

    assert mode_named("amortized-tto") == "amortized+tto" and mode_named("amortized+tto") == "amortized+tto"
    assert mode_named("rigid") == "rigid" and mode_named("bogus") == "bogus"
    # compare: amortized-tto is accepted, an unknown method still refused by name
    line = cli_one_line_error(["compare", str(CASES), "--out", str(tmp_path / "c"),
                               "--methods", "amortized-tto,bogus"])
    assert "'bogus'" in line and "amortized-tto" not in line.split("choose from")[0]
    # register: --mode in either spelling is checked against the pipeline's mode
    line = cli_one_line_error(["register", str(CASES / "p2ilf-rigid"), "--pipeline", "rigid",
                               "--mode", "amortized-tto", "--out", str(tmp_path / "r")])
    assert "not --mode 'amortized+tto'" in line
