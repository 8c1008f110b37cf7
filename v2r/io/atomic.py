"""Write a folder completely or not at all."""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

from ..errors import InputError
from ..runtime.interrupt import check_interrupted
from .outdir import check_location, hold, new_sibling, sweep_stale


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = False):
    """Yield a temporary folder beside ``path``; move it to ``path`` only if the block succeeds.

    An existing non-empty ``path`` is an error unless ``overwrite``; then it is
    replaced only once the new content is complete. On any exception (SIGTERM included,
    once the CLI turns it into one) the temporary folder is removed and ``path`` is left
    as it was; a write that fails (disk full, ...) is an InputError. The run lock of
    :mod:`v2r.io.outdir` is held meanwhile (re-entrant for the run that claimed ``path``),
    temporaries of killed runs are swept, and the new folder's mode follows the umask.
    """
    path = Path(path)
    check_location(path)
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise InputError(path, "already exists and is not empty (pass --overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    with hold(path):
        sweep_stale(path)
        tmp = new_sibling(path, "tmp")
        try:
            yield tmp
            check_interrupted()  # an interruption swallowed during the writing leaves nothing
            if path.exists():
                old = new_sibling(path, "old")
                os.replace(path, old / "x")
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
        except OSError as e:
            shutil.rmtree(tmp, ignore_errors=True)
            where = str(e.filename).replace(str(tmp), str(path)) if e.filename else path
            raise InputError(where, f"could not write ({e.strerror or e}); nothing was written") from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
