"""Imports done ahead in a background thread, while work that does not need them runs.

Two imports are slow and needed late: ``torch._dynamo`` (about a second, pulled in by the
first ``torch.optim`` optimizer the TTO builds, even though nothing is compiled) and
``matplotlib.pyplot`` (the loss plot). ``v2r register`` starts them as the case loads; the
rigid seed's numpy and Open3D work and the TTO's torch ops overlap them, and the stage
that needs one waits for it (:func:`wait`). Nothing else changes: an import has no effect
on the numbers. ``V2R_PREWARM=0`` turns it off. An import that fails in the background
is left to fail again, with its message, where it is really needed.
"""

from __future__ import annotations

import importlib
import os
import sys
import threading

_DONE: dict[str, threading.Event] = {}


def start(*modules: str) -> None:
    """Import ``modules`` in order in one daemon thread (those not yet imported)."""
    if os.environ.get("V2R_PREWARM", "1") == "0":
        return
    todo = [m for m in modules if m not in sys.modules and m not in _DONE]
    if not todo:
        return
    for m in todo:
        _DONE[m] = threading.Event()

    def run():
        for m in todo:
            try:
                importlib.import_module(m)
            except Exception:  # noqa: BLE001 - the real import, later, reports it
                pass
            finally:
                _DONE[m].set()

    threading.Thread(target=run, name="v2r-prewarm", daemon=True).start()


def wait(*modules: str) -> None:
    """Block until the background imports of ``modules`` (all started ones if none) end."""
    for m in modules or tuple(_DONE):
        event = _DONE.get(m)
        if event is not None:
            event.wait()
