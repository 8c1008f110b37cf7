"""The console script ``v2r`` (and ``python -m v2r``): SIGTERM and Ctrl-C handled from its
first statement.

Importing the CLI takes ~0.2 s (typer) before the app installs its own handlers, and a
signal in that window killed the process with no line (SIGTERM: exit 143, silent). The
handlers are the app's own (:mod:`v2r.runtime.interrupt`), installed here before any heavy import;
nothing is written before the app runs, so the one line is all there is to do.
"""

from __future__ import annotations

import os
import signal
import sys

from ..runtime.interrupt import Terminated, check_interrupted, interruption_line, on_sigint, on_sigterm


def main() -> None:
    try:
        signal.signal(signal.SIGTERM, on_sigterm)
        signal.signal(signal.SIGINT, on_sigint)
        from .app import main as run

        check_interrupted()  # one an import swallowed (trimesh guards imports with `except BaseException`)
        run()  # exits
    except (Terminated, KeyboardInterrupt) as e:
        for sig in (signal.SIGTERM, signal.SIGINT):  # a second signal does not cut the line
            signal.signal(sig, signal.SIG_IGN)
        line, code = interruption_line(Terminated if isinstance(e, Terminated) else KeyboardInterrupt)
        print(line, file=sys.stderr, flush=True)
        os._exit(code)
