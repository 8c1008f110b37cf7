"""Output folders: checked before the work, held by one run at a time, never inside an input.

Every command that writes a folder (``register``, ``synth``, ``convert-units``, ``import``,
...) first calls :func:`claim_output`: the location is checked (a file or a missing
permission on the way, a pseudo file system such as ``/proc`` or ``/sys``, a name longer
than the file system allows, an output that is, holds, or lies inside one of the run's
inputs), and an advisory lock (``fcntl.flock`` on ``.NAME.lock`` beside the folder, removed
afterwards) makes a second run into the same folder stop at once with one line instead of
silently replacing the first one's result. The folder is then written by
:func:`v2r.io.atomic.atomic_dir`, whose temporary siblings carry the writer's pid so that
those left by a killed run are swept by the next one.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import os
import secrets
import shutil
import stat
from pathlib import Path

from ..errors import InputError

# Locks this process holds, by resolved output path -> file descriptor.
_HELD: dict[str, int] = {}
# Room a sibling's name needs beyond the folder's name: ".NAME.tmp-<pid>-<token>".
_SIBLING_EXTRA = 32


def _key(path: Path) -> str:
    return str(Path(os.path.abspath(path)).resolve())


def sibling_prefix(path: Path, kind: str) -> str:
    """Name prefix of the hidden siblings of ``path`` (``kind``: tmp, old, lock); a long name
    is replaced by its hash so that the sibling still fits the file system's name limit."""
    name = Path(path).name
    if len(name) + _SIBLING_EXTRA > 255:
        name = "v2r-" + hashlib.sha1(name.encode("utf-8", "surrogateescape")).hexdigest()[:16]
    return f".{name}.{kind}-"


def new_sibling(path: Path, kind: str) -> Path:
    """Create the empty hidden folder ``.NAME.<kind>-<pid>-<token>`` beside ``path``; its mode
    follows the umask (``tempfile.mkdtemp`` would force 0700)."""
    path = Path(path)
    for _ in range(100):
        p = path.parent / f"{sibling_prefix(path, kind)}{os.getpid()}-{secrets.token_hex(4)}"
        try:
            os.mkdir(p, 0o777)
            return p
        except FileExistsError:
            continue
    raise InputError(path.parent, "could not create a temporary folder")  # pragma: no cover


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def sweep_stale(path: Path) -> list[Path]:
    """Remove the temporary siblings of ``path`` left by runs that were killed (their pid is
    no longer alive); returns what was removed."""
    path = Path(path)
    removed = []
    if not path.parent.is_dir():
        return removed
    for kind in ("tmp", "old"):
        prefix = sibling_prefix(path, kind)
        for p in path.parent.glob(f"{prefix}*"):
            pid = p.name[len(prefix):].split("-", 1)[0]
            if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed


# ---------------------------------------------------------------- checks

def _nearest_existing(path: Path) -> Path:
    p = path
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


def check_location(path: str | Path) -> Path:
    """InputError unless a folder can be created (or replaced) at ``path``; nothing is created.

    Refused: an existing file at ``path`` or on the way to it, a name longer than the file
    system allows, a folder where nothing can be created (no permission, read-only,
    ``/proc``, ``/sys``).
    """
    path = Path(os.path.abspath(path))
    if os.path.lexists(path) and not path.is_dir():
        raise InputError(path, "exists and is not a folder")
    return _check_creatable(path, _nearest_existing(path.parent))


def check_file_location(path: str | Path) -> Path:
    """InputError unless a file can be written (or replaced) at ``path``, whose folder must
    exist: not a folder, not on a pseudo file system, a name the file system allows, a
    folder that takes new entries (the file is written beside itself and renamed)."""
    path = Path(os.path.abspath(path))
    if path.is_dir():
        raise InputError(path, "is a folder; a file name is expected")
    if os.path.lexists(path) and not (path.exists() and stat.S_ISREG(os.stat(path).st_mode)):
        raise InputError(path, "exists and is not a regular file")
    base = _nearest_existing(path.parent)
    if base != path.parent and base.is_dir():
        raise InputError(path.parent, "output folder missing")
    return _check_creatable(path, base, "file")


def _check_creatable(path: Path, base: Path, what: str = "folder") -> Path:
    if not base.is_dir():
        raise InputError(path, f"is under {base}, which is a file, not a folder")
    try:
        name_max = os.pathconf(base, "PC_NAME_MAX")
        path_max = os.pathconf(base, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    for part in path.relative_to(base).parts:
        if len(os.fsencode(part)) > name_max:
            raise InputError(path, f"a name of {len(os.fsencode(part))} bytes is longer than this file system "
                                   f"allows ({name_max})")
    if len(os.fsencode(str(path))) + _SIBLING_EXTRA > path_max:
        raise InputError(path, f"the path is longer than this file system allows ({path_max} bytes)")
    probe = base / f".v2r-probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        os.mkdir(probe)
        os.rmdir(probe)
    except OSError as e:
        raise InputError(path, f"cannot create a {what} in {base} ({e.strerror})") from None
    return path


def check_not_an_input(path: str | Path, inputs=(), allowed: str | Path | None = None) -> None:
    """InputError when the output ``path`` is, holds, or lies inside one of the ``inputs``
    (folders read by the run), except exactly ``allowed`` (a documented default such as
    ``CASE_DIR/v2r-out``)."""
    o = Path(_key(path))
    if allowed is not None and o == Path(_key(allowed)):
        return
    for inp in inputs:
        if inp is None:
            continue
        c = Path(_key(inp))
        if o == c or o in c.parents:
            raise InputError(path, f"the output folder would replace the input {inp}; choose another output folder")
        if c in o.parents:
            raise InputError(path, f"is inside the input {inp}; write outputs outside it")


def check_replaceable(path: str | Path, overwrite: bool, replaceable=None, hint: str = "--overwrite") -> None:
    """InputError when ``path`` is a non-empty folder that may not be replaced: without
    ``overwrite``, only a folder for which ``replaceable(path)`` is true (e.g. a previous
    result; :func:`own_output`). ``replaceable`` may instead return a text: why not."""
    path = Path(path)
    if not (path.is_dir() and any(path.iterdir())) or overwrite:
        return
    verdict = replaceable(path) if replaceable else False
    if verdict is True:
        return
    problem = verdict if isinstance(verdict, str) and verdict else "already exists and is not empty"
    raise InputError(path, f"{problem} (pass {hint} to replace it)")


def own_output(command: str, manifest: str, names=(), patterns=()):
    """A ``replaceable`` test for :func:`check_replaceable`: a folder is ``command``'s own
    earlier output when it holds its ``manifest`` (result.json, bench.json, ...) and nothing
    but the ``names`` and ``patterns`` (globs) that command writes. Anything else there is
    someone's file (``v2r warp``'s tumour_warped.ply in a result folder, the user's notes)
    that replacing the folder would delete, so the answer is then why not."""
    import fnmatch

    def test(path: Path) -> bool | str:
        path = Path(path)
        if not (path / manifest).is_file():
            return False
        foreign = sorted(p.name for p in path.iterdir() if p.name != manifest and p.name not in names
                         and not any(fnmatch.fnmatchcase(p.name, g) for g in patterns))
        if not foreign:
            return True
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        return f"holds {shown}, which v2r {command} did not write; move it away first"
    return test


# ---------------------------------------------------------------- the lock

def _lock_path(path: Path) -> Path:
    return path.parent / sibling_prefix(path, "lock").rstrip("-")


def _lock(path: Path) -> int:
    """Take the run lock of output ``path`` (non-blocking); InputError when another run holds it."""
    key = _key(path)
    if key in _HELD:
        raise InputError(path, "another v2r run in this process is writing it")
    lock = _lock_path(Path(key))
    for _ in range(5):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise InputError(path, f"another v2r run{f' (pid {holder})' if holder.isdigit() else ''} is writing "
                                       "it; wait for it to finish or choose another output folder") from None
            raise InputError(path, f"cannot lock it ({e.strerror})") from None
        # The file may have been removed by the previous holder between our open and lock.
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
            _HELD[key] = fd
            return fd
        os.close(fd)
    raise InputError(path, "cannot lock it (the lock file keeps changing)")  # pragma: no cover


def _unlock(path: Path) -> None:
    key = _key(path)
    fd = _HELD.pop(key, None)
    if fd is None:
        return
    lock = _lock_path(Path(key))
    with contextlib.suppress(OSError):
        os.unlink(lock)  # while still holding it: a waiting run then locks a fresh file
    os.close(fd)


def held(path: str | Path) -> bool:
    """Whether this process holds the run lock of output ``path``."""
    return _key(path) in _HELD


@contextlib.contextmanager
def hold(path: str | Path):
    """The run lock of ``path`` for the block, unless this process already holds it."""
    path = Path(os.path.abspath(path))
    if held(path):
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    _lock(path)
    try:
        yield
    finally:
        _unlock(path)


# Claims made with claim(), by resolved path -> the folders created on the way to it.
_CLAIMS: dict[str, list[Path]] = {}


def check(path: str | Path, inputs=(), overwrite: bool = False, replaceable=None,
          allowed_inside: str | Path | None = None) -> Path:
    """Every rule of an output folder, nothing created or held (:func:`claim` takes it):
    :func:`check_location`, :func:`check_not_an_input`, :func:`check_replaceable`."""
    path = check_location(path)
    check_not_an_input(path, inputs, allowed_inside)
    check_replaceable(path, overwrite, replaceable)
    return path


def claim(path: str | Path, inputs=(), overwrite: bool = False, replaceable=None,
          allowed_inside: str | Path | None = None) -> Path:
    """Check the output folder ``path`` and hold its run lock until :func:`release`.

    inputs: folders or files the run reads (the case, an import's source, a mesh): the
    output may not be, hold or lie inside one, except exactly ``allowed_inside``.
    overwrite / replaceable: see :func:`check_replaceable`. The parent folders are created
    (and removed again by a failed run's release); stale temporaries of killed runs are
    swept. Returns the absolute path.
    """
    path = check(path, inputs, overwrite, replaceable, allowed_inside)
    created = []
    p = path.parent
    while not os.path.lexists(p):
        created.append(p)
        p = p.parent
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(path, f"cannot create its parent folder ({e.strerror})") from None
    try:
        _lock(path)
    except BaseException:
        _remove_empty(created)
        raise
    _CLAIMS[_key(path)] = created
    sweep_stale(path)
    return path


def _remove_empty(folders: list[Path]) -> None:
    for d in folders:  # innermost first
        with contextlib.suppress(OSError):
            d.rmdir()


def release(path: str | Path | None = None, ok: bool = True) -> None:
    """Release the claim on ``path`` (every claim when None); after a failed run (``ok``
    false) the folders the claim created on the way are removed if still empty."""
    keys = list(_CLAIMS) if path is None else [_key(path)]
    for key in keys:
        created = _CLAIMS.pop(key, None)
        if created is None:
            continue
        _unlock(Path(key))
        if not ok:
            _remove_empty(created)


@contextlib.contextmanager
def claim_output(path: str | Path, inputs=(), overwrite: bool = False, replaceable=None,
                 allowed_inside: str | Path | None = None):
    """:func:`claim` for the block, released when it ends (see there)."""
    path = claim(path, inputs, overwrite, replaceable, allowed_inside)
    ok = False
    try:
        yield path
        ok = True
    finally:
        release(path, ok)
