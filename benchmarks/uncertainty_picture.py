"""A picture of a result's uncertainty map (issue 34): warped.ply's ``uncertainty_mm`` (the
calibrated error band, mm, :mod:`v2r.geometry.confidence`) on the registered liver, seen
from view0's camera and from behind.

    python -m v2r register cases/p2ilf-deformed --threads 1 --quiet --out OUT
    python -m benchmarks.uncertainty_picture OUT picture.png
"""

from __future__ import annotations

import sys

import numpy as np


def picture(result_dir: str, out_png: str) -> None:
    import trimesh
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    mesh = trimesh.load(f"{result_dir}/warped.ply", process=False)
    xyz, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    band = np.asarray(mesh.metadata["_ply_raw"]["vertex"]["data"]["uncertainty_mm"], dtype=np.float64)
    fig = Figure(figsize=(10, 4.6))
    FigureCanvasAgg(fig)
    lo, hi = xyz.min(0), xyz.max(0)
    # view0's camera frame: z forward, y down; elevation -90 looks along +z as the camera does
    for k, (elev, title) in enumerate([(-90, "from view0's camera"), (90, "from behind")]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        faces_3d = Poly3DCollection(xyz[faces], array=band[faces].mean(1), cmap="viridis", edgecolor="none")
        faces_3d.set_clim(band.min(), band.max())
        ax.add_collection3d(faces_3d)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo)
        ax.view_init(elev=elev, azim=-90)
        ax.set_axis_off()
        ax.set_title(title)
    fig.colorbar(faces_3d, ax=fig.axes, shrink=0.7, label="uncertainty_mm (90th-percentile error band)")
    fig.savefig(out_png, dpi=90)


if __name__ == "__main__":
    picture(sys.argv[1], sys.argv[2])
