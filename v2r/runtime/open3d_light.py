"""Open3D, imported without the web server of its plotly viewer.

``import open3d`` always imports ``open3d.visualization.draw_plotly``, which imports dash
(with flask and werkzeug) for ``draw_plotly_server``: about 0.5 s of every cold ``v2r``
command, for a server v2r never starts. :func:`open3d_module` imports open3d with a
placeholder standing in for dash and removes it afterwards, so a later ``import dash``
gets the real package. Only ``open3d.visualization.draw_plotly_server`` is lost in such a
process (it raises); ``draw_plotly`` and the rest of open3d are untouched. Where dash is
already imported, or the placeholder upsets open3d's import (another open3d version),
open3d is imported as usual.
"""

from __future__ import annotations

import sys
import threading
import types

_lock = threading.Lock()


class _NoDashServer:
    """What ``dash.Dash`` is inside open3d after :func:`open3d_module`."""

    def __init__(self, *args, **kwargs):
        raise RuntimeError("open3d was imported by v2r without dash (v2r.runtime.open3d_light); import open3d "
                           "yourself before v2r to use draw_plotly_server")


def _placeholder() -> dict[str, types.ModuleType]:
    dash = types.ModuleType("dash")
    dash.html = types.ModuleType("dash.html")
    dash.dcc = types.ModuleType("dash.dcc")
    dash.Dash = _NoDashServer
    return {"dash": dash, "dash.html": dash.html, "dash.dcc": dash.dcc}


def open3d_module():
    """The ``open3d`` module (imported on the first call, without dash's server)."""
    if "open3d" in sys.modules:
        # the import statement, not the sys.modules entry: it waits for an import another
        # thread has under way instead of handing out a half-initialised module
        import open3d

        return open3d
    with _lock:
        if "open3d" in sys.modules or "dash" in sys.modules:
            import open3d

            return open3d
        stand_in = _placeholder()
        sys.modules.update(stand_in)
        try:
            import open3d
        except Exception:
            for name in [m for m in sys.modules if m == "open3d" or m.startswith("open3d.")]:
                del sys.modules[name]
            for name in stand_in:
                sys.modules.pop(name, None)
            import open3d
        finally:
            for name, module in stand_in.items():
                if sys.modules.get(name) is module:
                    del sys.modules[name]
        return open3d
