"""A scratch working directory for tools that write beside themselves (TetGen)."""

from __future__ import annotations

import contextlib
import os
import tempfile


@contextlib.contextmanager
def scratch_cwd():
    """Run inside a temporary folder: TetGen writes ``_skipped.node/.face`` into the working
    directory when it refuses a self-intersecting surface. Not for threads: the working
    directory is the process's."""
    old = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="v2r-tetgen-") as tmp:
        os.chdir(tmp)
        try:
            yield
        finally:
            os.chdir(old)
