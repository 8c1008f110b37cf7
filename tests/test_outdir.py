"""v2r.io.outdir and v2r.io.atomic: where outputs may go, checked before the work; one run per
output folder; nothing half-written or left behind (SIGTERM, SIGKILL); the umask honoured."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import CASES, LIVER, ROOT, cli_one_line_error
from v2r.io.atomic import atomic_dir
from v2r.errors import InputError
from v2r.io.outdir import claim_output, sibling_prefix, sweep_stale

CASE = CASES / "p2ilf-rigid"


def _writers(out: Path, tmp: Path) -> dict[str, list[str]]:
    """The five writing commands, each aimed at ``out`` (their inputs need not be valid:
    the output is checked first)."""
    src = tmp / "src"
    src.mkdir(exist_ok=True)
    return {"register": ["register", str(CASE), "--pipeline", "rigid", "--out", str(out)],
            "synth": ["synth", str(out), "--mesh", str(LIVER)],
            "convert-units": ["convert-units", str(CASE), str(out), "--from", "m"],
            "import p2ilreg": ["import", "p2ilreg", str(src), str(out)],
            "import rgbd": ["import", "rgbd", str(src), str(out), "--mesh", str(LIVER)]}


def _locations(tmp: Path) -> dict[str, tuple[Path, str]]:
    (tmp / "file").write_text("x")
    return {"under a file": (tmp / "file" / "out", "which is a file, not a folder"),
            "/proc": (Path("/proc/v2r-out"), "cannot create a folder in /proc"),
            "/sys": (Path("/sys/v2r-out"), "cannot create a folder in /sys"),
            "/dev/full": (Path("/dev/full"), "exists and is not a folder"),
            "too long": (tmp / ("n" * 300), "longer than this file system allows")}


@pytest.mark.parametrize("where", ["under a file", "/proc", "/sys", "/dev/full", "too long"])
def test_every_writing_command_checks_its_output_location_first(tmp_path, where):
    out, problem = _locations(tmp_path)[where]
    for name, args in _writers(out, tmp_path).items():
        line = cli_one_line_error(args)
        assert line.startswith(f"error: {out}: ") and problem in line, (name, line)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "src"]


def test_an_output_inside_the_case_is_refused(tmp_path):
    case = tmp_path / "case"
    shutil.copytree(CASE, case)
    before = {p: p.read_bytes() for p in case.rglob("*") if p.is_file()}
    for out in (case / "view0", case / "gt", case / "mine", case):
        line = cli_one_line_error(["register", str(case), "--pipeline", "rigid", "--out", str(out), "--overwrite"])
        assert str(out) in line and ("inside the input" in line or "would replace the input" in line), line
    line = cli_one_line_error(["convert-units", str(case), str(case / "mm"), "--from", "m"])
    assert "inside the input" in line
    line = cli_one_line_error(["synth", str(tmp_path), "--mesh", str(case / "preop.ply"), "--overwrite"])
    assert "would replace the input" in line
    assert {p: p.read_bytes() for p in case.rglob("*") if p.is_file()} == before


def test_a_second_run_into_a_held_folder_stops_at_once(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from v2r.io.outdir import claim; claim(sys.argv[1]); print('held', flush=True);"
                               " sys.stdin.read()", str(out)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert holder.stdout.readline().strip() == "held"
        line = cli_one_line_error(["register", str(CASE), "--pipeline", "rigid", "--out", str(out)])
        assert f"another v2r run (pid {holder.pid}) is writing it" in line, line
    finally:
        holder.communicate("")
    # the holder is gone: the lock went with it, and the folder can be written
    with claim_output(out):
        pass
    assert [p.name for p in tmp_path.iterdir()] == []  # no lock file, no empty folder left


@pytest.mark.slow
def test_sigterm_while_writing_leaves_nothing(tmp_path):
    """SIGTERM arrives while the outputs are written: one line, exit 143, no folder, no temporary."""
    out = tmp_path / "synth"
    script = (
        "import os, signal, sys\n"
        "import v2r.io.case as case\n"
        "real = case.write_case_to\n"
        "def write(folder, c, *a):\n"
        "    (folder / 'partial.txt').write_text('x')\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    real(folder, c, *a)\n"
        "case.write_case_to = write\n"
        "from v2r.cli.app import app\n"
        "app(sys.argv[1:], prog_name='v2r')\n")
    r = subprocess.run([sys.executable, "-c", script, "synth", str(out), "--mesh", str(LIVER), "--width", "64",
                        "--height", "36", "--views", "1", "--deform", "none"],
                       capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert r.returncode == 128 + signal.SIGTERM, r.stderr
    assert r.stderr.strip().splitlines() == ["error: terminated (SIGTERM); no output was left half-written"]
    assert list(tmp_path.iterdir()) == []


def test_leftovers_of_a_killed_run_are_swept_by_the_next(tmp_path):
    """SIGKILL cannot be handled: its temporary folder is removed by the next run into the
    same output, once its pid is gone; a live writer's is kept."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "out"
    stale = tmp_path / f"{sibling_prefix(out, 'tmp')}{dead.pid}-0badcafe"
    (stale / "view0").mkdir(parents=True)
    live = tmp_path / f"{sibling_prefix(out, 'tmp')}{os.getppid()}-0000beef"
    live.mkdir()
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("a")
    assert not stale.exists() and live.exists() and (out / "a.txt").read_text() == "a"
    assert sweep_stale(out) == []


@pytest.mark.parametrize("umask, mode", [(0o022, 0o755), (0o077, 0o700), (0o002, 0o775)])
def test_output_folders_follow_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        with atomic_dir(tmp_path / "out") as tmp:
            (tmp / "sub").mkdir()
            (tmp / "f.txt").write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "out").stat().st_mode & 0o777 == mode
    assert (tmp_path / "out" / "sub").stat().st_mode & 0o777 == mode
    assert (tmp_path / "out" / "f.txt").stat().st_mode & 0o777 == mode & 0o666


def test_a_failed_write_is_one_input_error_and_leaves_nothing(tmp_path, monkeypatch):
    def full(*a, **k):
        raise OSError(28, "No space left on device", str(tmp_path / "x"))

    with pytest.raises(InputError, match="No space left on device"):
        with atomic_dir(tmp_path / "out") as tmp:
            (tmp / "a").write_text("a")
            full()
    assert [p.name for p in tmp_path.iterdir()] == []


def test_a_claimed_folder_created_for_a_failed_run_is_removed(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with pytest.raises(RuntimeError):
        with claim_output(out):
            raise RuntimeError("the run failed")
    assert list(tmp_path.iterdir()) == []
    # a successful run keeps what it wrote
    r = json.dumps({"ok": True})
    with claim_output(out) as o:
        with atomic_dir(o) as tmp:
            (tmp / "r.json").write_text(r)
    assert (out / "r.json").read_text() == r and sorted(p.name for p in out.parent.iterdir()) == ["out"]


@pytest.mark.slow
def test_register_keeps_what_warp_added_to_its_result_folder(tmp_path):
    """`v2r warp RESULT tumour.ply` writes RESULT/tumour_warped.ply; the next register into
    RESULT refuses in one line instead of deleting it, and replaces it with --overwrite."""
    out = tmp_path / "out"
    args = ["register", str(CASE), "--pipeline", "rigid", "--out", str(out), "--quiet", "--no-cache"]
    from typer.testing import CliRunner

    from v2r.cli.app import app

    assert CliRunner().invoke(app, args).exit_code == 0
    assert CliRunner().invoke(app, args).exit_code == 0  # its own result: replaced
    (out / "tumour_warped.ply").write_text("the user's")
    line = cli_one_line_error(args)
    assert line == (f"error: {out}: holds tumour_warped.ply, which v2r register did not write; move it away first "
                    "(pass --overwrite to replace it)"), line
    assert (out / "tumour_warped.ply").read_text() == "the user's"
    assert CliRunner().invoke(app, args + ["--overwrite"]).exit_code == 0
    assert not (out / "tumour_warped.ply").exists() and (out / "result.json").is_file()


_SIGNAL_DURING_IMPORT = (
    "import importlib.abc, os, signal, sys\n"
    # one core: the seed runs here, not in a forked child, whatever the machine's load, so the
    # import the signal interrupts is this process's own (a child's would take it alone)
    "os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})\n"
    "name, sig = sys.argv[1], getattr(signal, sys.argv[2])\n"
    "class Hook(importlib.abc.MetaPathFinder):\n"
    "    def find_spec(self, n, path, target=None):\n"
    "        if n == name:\n"
    "            sys.meta_path.remove(self)\n"
    "            os.kill(os.getpid(), sig)\n"
    "sys.meta_path.insert(0, Hook())\n"
    "from v2r.cli.app import main\n"
    "sys.argv = ['v2r'] + sys.argv[3:]\n"
    "main()\n")


@pytest.mark.slow
@pytest.mark.parametrize("module, sig, code, line", [
    # trimesh imports scipy.spatial under `except BaseException`: the handler's exception is
    # swallowed there (a SIGTERM 0.6-1 s after the start was ignored and the run completed)
    ("scipy.spatial", "SIGTERM", 143, "error: terminated (SIGTERM); no output was left half-written"),
    # Ctrl-C inside Open3D's own import: its re-import later fails ("IntVector is already registered")
    ("open3d.visualization.draw_plotly", "SIGINT", 130, "error: interrupted; no output was left half-written"),
])
def test_a_signal_swallowed_by_a_library_still_stops_the_run(tmp_path, module, sig, code, line):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-c", _SIGNAL_DURING_IMPORT, module, sig, "register", str(CASE), "--out",
                        str(out), "--quiet", "--no-cache"], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert r.returncode == code and (r.stdout + r.stderr).strip().splitlines() == [line], r.stdout + r.stderr
    assert list(tmp_path.iterdir()) == []


def _catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler for ``sig`` installed (Linux: SigCgt)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("SigCgt:")), 16)
    return bool(mask >> (sig - 1) & 1)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the signal mask from /proc")
@pytest.mark.parametrize("sig, code, line", [
    (signal.SIGTERM, 143, "error: terminated (SIGTERM); no output was left half-written"),
    (signal.SIGINT, 130, "error: interrupted; no output was left half-written"),
])
def test_a_signal_while_the_cli_is_imported_is_one_line(tmp_path, sig, code, line):
    """SIGTERM 0.1-0.3 s after `v2r register` starts, while typer and the CLI were imported,
    killed it with exit 143 and no line (Ctrl-C then: a KeyboardInterrupt traceback). The
    handler is the console script's first statement: the signal is sent the moment it is
    there (-X importtime shows it came while the CLI was imported), and gives the one line,
    the status, and nothing on disk."""
    import time

    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "v2r", "register", str(CASE), "--out", str(out),
                          "--no-cache"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    start = time.monotonic()
    # Python catches SIGINT itself from its start: for it, wait for the console's SIGTERM handler
    while not _catches(p.pid, signal.SIGTERM) and p.poll() is None and time.monotonic() - start < 30:
        time.sleep(0.002)
    p.send_signal(sig)
    stdout, stderr = p.communicate(timeout=120)
    imported = [ln.split("|")[-1].strip() for ln in stderr.splitlines() if ln.startswith("import time:")]
    said = [ln for ln in (stdout + stderr).splitlines() if ln.strip() and not ln.startswith("import time:")]
    assert p.returncode == code and said == [line], (p.returncode, "\n".join(said))
    # it came before the app's own handlers could be there (typer and v2r.cli.support imported)
    assert "v2r.cli.console" in imported and "v2r.cli.support" not in imported, [m for m in imported if "v2r" in m]
    assert list(tmp_path.iterdir()) == []
