"""open3d imported without dash's server (v2r.runtime.open3d_light): open3d works, dash is not
imported with it, and a later ``import dash`` still gets the real package."""

import subprocess
import sys

SCRIPT = r"""
import sys
from v2r.runtime.open3d_light import open3d_module
import numpy as np
o3d = open3d_module()
assert "dash" not in sys.modules and "flask" not in sys.modules, sorted(m for m in sys.modules if "dash" in m)
scene = o3d.t.geometry.RaycastingScene()
scene.add_triangles(o3d.core.Tensor(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)),
                    o3d.core.Tensor(np.array([[0, 1, 2]], np.uint32)))
d = scene.compute_distance(o3d.core.Tensor(np.array([[0.2, 0.2, 2.0]], np.float32))).numpy()
assert abs(float(d[0]) - 2.0) < 1e-5, d
assert open3d_module() is o3d
try:
    o3d.visualization.draw_plotly_server([])
except RuntimeError as e:
    assert "v2r" in str(e)
else:
    raise AssertionError("draw_plotly_server ran without dash")
import dash
assert hasattr(dash, "Dash") and dash.__file__, dash
print("ok")
"""


def test_open3d_without_dash_and_the_real_dash_afterwards():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
