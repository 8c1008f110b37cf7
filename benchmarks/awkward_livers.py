"""Awkward livers: surfaces like real segmentation output, and hand-made defects (issue 31).

Real segmented livers (3D-IRCADb and the like) are marching-cubes surfaces of a CT label
volume, lightly smoothed and decimated to a few thousand vertices. They carry what hand-made
shapes do not: staircase steps from anisotropic voxels, thin lobes a few voxels thick, parts
that nearly touch, and vessel tunnels that give the surface handles (genus 1-6). Quadric
decimation of such a surface folds it into self-intersections, which is where TetGen refuses
it or corrupts the heap. This module makes such surfaces from a drawn label volume, so that
the corpus does not depend on any patient's data:

    python -m benchmarks.awkward_livers OUT_DIR [--count N]   # writes OUT_DIR/*.ply, one line each
    python -m benchmarks.awkward_livers --check OUT_DIR        # what each volume model does on them
    python -m benchmarks.awkward_livers --register OUT_DIR     # every user pipeline on a case of each
    python -m benchmarks.awkward_livers OUT_DIR --cases CASES --case-seed S   # deformed cases for v2r bench

The issue-34 bench sets are ``--count 8 --cases seg-deformed --case-seed 7000`` (livers 00-07) and
``--first 8 --count 8 --cases seg2-deformed --case-seed 7100`` (livers 08-15, which no sweep saw);
session 14 added ``--first 16 --liver-seed 200 --count 8 --cases seg3-deformed --case-seed 7300``
and ``--first 24 --liver-seed 300 --count 8 --cases seg4-deformed --case-seed 7400``, made after the
placement search was set.

Every length is in mm. The label volume uses CT-like voxels of 0.8 × 0.8 × 2.0 mm.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

VOXEL_MM = (0.8, 0.8, 2.0)
EXTENT_MM = (230.0, 190.0, 170.0)


def _grid(voxel=VOXEL_MM, extent=EXTENT_MM):
    axes = [np.arange(-e / 2, e / 2, h) for e, h in zip(extent, voxel)]
    return axes, np.meshgrid(*axes, indexing="ij")


def _ellipsoid(x, y, z, c, r):
    return ((x - c[0]) / r[0]) ** 2 + ((y - c[1]) / r[1]) ** 2 + ((z - c[2]) / r[2]) ** 2 <= 1.0


def _tube(x, y, z, p0, p1, radius):
    """Voxels within ``radius`` of the segment p0-p1 (mm)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    t = ((x - p0[0]) * d[0] + (y - p0[1]) * d[1] + (z - p0[2]) * d[2]) / float(d @ d)
    t = np.clip(t, 0.0, 1.0)
    return (x - p0[0] - t * d[0]) ** 2 + (y - p0[1] - t * d[1]) ** 2 + (z - p0[2] - t * d[2]) ** 2 <= radius**2


def label_volume(seed: int, tunnels: int = 3, thin_mm: float = 7.0, gap_mm: float = 2.0,
                 cavities: int = 0) -> tuple[np.ndarray, tuple[float, float, float], np.ndarray]:
    """A liver-like binary label volume: a right lobe, a thin left lobe, a caudate lobe whose
    tip nearly touches the right lobe (``gap_mm``), ``tunnels`` vessel tunnels right through
    the parenchyma (each adds a handle) and ``cavities`` closed vessel cavities inside it (each
    an inner surface component). Returns (labels (X, Y, Z) bool, voxel size mm, origin mm)."""
    rng = np.random.default_rng(seed)
    axes, (x, y, z) = _grid()
    j = lambda s: rng.uniform(-s, s)  # noqa: E731 - a jitter of the drawn shape
    right = _ellipsoid(x, y, z, (25 + j(5), j(5), j(5)), (80 + j(8), 65 + j(6), 58 + j(6)))
    # the left lobe: a flat tongue a few voxels thick, bent down at its tip
    left = _ellipsoid(x, y, z, (-60 + j(5), 15 + j(5), 25 + j(3)), (62 + j(6), 40 + j(5), thin_mm))
    left |= _ellipsoid(x, y, z, (-100 + j(4), 20 + j(4), 15 + j(3)), (25, 28, thin_mm * 0.8))
    # the caudate: a small lobe below, its tip held gap_mm from the right lobe's underside
    caudate = _ellipsoid(x, y, z, (-5 + j(3), -30 + j(3), -48), (28, 18, 14))
    liver = right | left
    below = liver.copy()
    for k in range(1, max(1, int(round(gap_mm / VOXEL_MM[2]))) + 1):  # the gap: free voxels along z
        below[:, :, :-k] |= liver[:, :, k:]
    cc = np.array([-5.0, -30.0, -48.0])
    liver |= (caudate & ~below) | _tube(x, y, z, cc + (20, 0, 0), cc + (45, 10, 30), 7.0)  # fused at one end
    # vessel tunnels: straight tubes through the whole parenchyma, each a handle of the surface
    for _ in range(tunnels):
        c = np.array([j(40) + 20, j(30), j(20)])
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.5
        d /= np.linalg.norm(d)
        liver &= ~_tube(x, y, z, c - 150 * d, c + 150 * d, rng.uniform(3.0, 6.0))
    # one piece, as a segmentation's post-processing keeps it; then a free border for the surface
    from scipy import ndimage
    lab, count = ndimage.label(liver)
    if count > 1:
        liver = lab == 1 + np.argmax(np.bincount(lab.ravel())[1:])
    for _ in range(cavities):
        c = np.array([j(30) + 25, j(25), j(15)])
        liver &= ~_ellipsoid(x, y, z, c, (rng.uniform(6, 12), rng.uniform(4, 8), rng.uniform(4, 8)))
    liver[[0, -1]] = False
    liver[:, [0, -1]] = False
    liver[:, :, [0, -1]] = False
    origin = np.array([a[0] for a in axes])
    return liver, VOXEL_MM, origin


def marching_cubes(labels: np.ndarray, voxel, origin, smooth_voxels: float = 0.6):
    """The label's surface as a segmentation tool writes it: a light Gaussian on the label,
    then VTK's flying edges at 0.5. Returns (vertices (V, 3) mm, faces (F, 3))."""
    import vtk
    from scipy.ndimage import gaussian_filter
    from vtk.util import numpy_support

    field = gaussian_filter(labels.astype(np.float32), smooth_voxels)
    img = vtk.vtkImageData()
    img.SetDimensions(*labels.shape)
    img.SetSpacing(*voxel)
    img.SetOrigin(*origin)
    img.GetPointData().SetScalars(numpy_support.numpy_to_vtk(field.ravel(order="F"), deep=True))
    fe = vtk.vtkFlyingEdges3D()
    fe.SetInputData(img)
    fe.SetValue(0, 0.5)
    fe.Update()
    out = fe.GetOutput()
    v = numpy_support.vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    f = numpy_support.vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)
    return v, f


def decimate(vertices, faces, n_vertices: int = 4000, tool: str = "vtk"):
    """Quadric decimation to about ``n_vertices``, as segmentation pipelines export: VTK's
    (which leaves the odd boundary edge and sliver, as real exports have) or Open3D's."""
    if tool == "open3d":
        import open3d as o3d

        om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
        om = om.simplify_quadric_decimation(2 * n_vertices)
        om.remove_unreferenced_vertices()
        return np.asarray(om.vertices, np.float64), np.asarray(om.triangles, np.int64)
    import vtk
    from vtk.util import numpy_support

    poly = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    pts.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(vertices), deep=True))
    poly.SetPoints(pts)
    cells = vtk.vtkCellArray()
    cells.SetData(3, numpy_support.numpy_to_vtkIdTypeArray(np.ascontiguousarray(faces.ravel()), deep=True))
    poly.SetPolys(cells)
    dec = vtk.vtkQuadricDecimation()
    dec.SetInputData(poly)
    dec.SetTargetReduction(max(0.0, 1.0 - n_vertices / len(vertices)))
    dec.VolumePreservationOn()
    dec.Update()
    out = dec.GetOutput()
    v = numpy_support.vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    f = numpy_support.vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)
    return v, f


def segmented_liver(seed: int, tunnels: int = 3, n_vertices: int = 4000, tool: str = "vtk", **kw):
    """A surface like a real segmented liver (module doc): (vertices (V, 3) mm, faces (F, 3))."""
    labels, voxel, origin = label_volume(seed, tunnels, **kw)
    return decimate(*marching_cubes(labels, voxel, origin), n_vertices, tool)


def genus(vertices, faces) -> tuple[int, int, int]:
    """(components, Euler number, genus of a closed orientable surface or -1) of a mesh."""
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=True)
    comps = len(m.split(only_watertight=False))
    chi = int(m.euler_number)
    return comps, chi, (2 * comps - chi) // 2 if m.is_watertight else -1


# ---------------------------------------------------------------- hand-made defects

def defects(vertices: np.ndarray, faces: np.ndarray, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Hand-made defects of a good surface (issue 31's list), each (vertices, faces), mm."""
    rng = np.random.default_rng(seed)
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    n = len(v)
    out = {}
    patch = f[: len(f) // 20]
    out["overlapping-patch"] = (np.concatenate([v, v + 0.3]), np.concatenate([f, patch + n]))
    fold = v.copy()
    idx = np.unique(f[len(f) // 3: len(f) // 3 + 40])
    centre = fold[idx].mean(0)
    fold[idx] = 2 * centre - fold[idx]  # a patch reflected through its centre: folded over
    out["fold"] = (fold, f)
    # a non-manifold vertex: a second surface touching the first at one vertex
    tip = v[np.argmax(v[:, 0])]
    far = v - v.mean(0)
    small = 0.1 * far + tip - 0.1 * far[np.argmin(v[:, 0])]
    out["non-manifold-vertex"] = (np.concatenate([v, small]), np.concatenate([f, f + n]))
    out["small-holes"] = (v, np.delete(f, rng.choice(len(f), 10, replace=False), 0))
    keep = np.linalg.norm(v[f].mean(1) - v[0], axis=1) > 0.25 * np.ptp(v, 0).max()
    out["large-hole"] = (v, f[keep])
    out["triangle-soup"] = (v[f.ravel()], np.arange(3 * len(f)).reshape(-1, 3))
    dup = np.concatenate([v, v[: n // 10]])
    f2 = f.copy()
    f2[f2 < n // 10] += n * (rng.random(int((f2 < n // 10).sum())) < 0.5)  # some faces use the copies
    out["duplicated-vertices"] = (dup, f2)
    deg = np.concatenate([f, np.stack([f[:200, 0], f[:200, 0], f[:200, 1]], 1),   # two corners equal
                          f[:200, [0, 1, 1]]])
    out["degenerate-faces"] = (v, deg)
    col = np.concatenate([v, np.linspace(v[0], v[1], 600)[1:-1].reshape(-1, 3)])
    ci = np.arange(n, n + 598)
    out["collinear-faces"] = (col, np.concatenate([f, np.stack([ci[:-2:3], ci[1:-1:3], ci[2::3]], 1)]))
    far_pts = v[: 100] + np.array([5000.0, 0.0, 0.0])
    out["far-unreferenced"] = (np.concatenate([v, far_pts]), f)
    span = np.ptp(v, 0)
    island = 0.08 * (v - v.mean(0)) + v.mean(0) + np.array([span[0] / 2 + 16.0, 0, 0])
    out["floating-island"] = (np.concatenate([v, island]), np.concatenate([f, f + n]))
    flip = f.copy()
    flip[::3] = flip[::3, ::-1]
    out["inconsistent-winding"] = (v, flip)
    out["two-large-components"] = (np.concatenate([v, v + np.array([1.2 * span[0], 0, 0])]),
                                   np.concatenate([f, f + n]))
    return out


def _write_ply(path: Path, v, f) -> None:
    import trimesh

    trimesh.Trimesh(v, f, process=False).export(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--first", type=int, default=0, help="index of the first liver (its seed is --liver-seed + index)")
    ap.add_argument("--liver-seed", type=int, default=100, help="the livers' seeds are this + their index")
    ap.add_argument("--cases", type=Path, help="also write 2 deformed cases a liver here (smooth and fem, "
                                                "benchmarks.bench_cases.deformed_grid), for v2r bench")
    ap.add_argument("--case-seed", type=int, default=7000, help="the first deformed case's seed")
    ap.add_argument("--check", action="store_true", help="report what the volume models do on OUT's meshes")
    ap.add_argument("--register", action="store_true", help="register a small synthetic case of each of OUT's "
                                                            "meshes with every user pipeline (a table row each)")
    a = ap.parse_args(argv)
    if a.check:
        return check(a.out)
    if a.register:
        return register_all(a.out)
    a.out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(a.first, a.first + a.count):
        tunnels = i % 7  # genus 0 to 6
        v, f = segmented_liver(seed=a.liver_seed + i, tunnels=tunnels, cavities=int(i == 5),
                               tool=("open3d", "vtk")[i % 2])
        paths.append(a.out / f"segmented-{i:02d}.ply")
        _write_ply(paths[-1], v, f)
        print(paths[-1].name, len(v), "vertices", "components/euler/genus", genus(v, f), flush=True)
    if a.cases is not None:
        write_deformed_cases(paths, a.cases, a.case_seed)
    return 0


def write_deformed_cases(meshes: list[Path], out: Path, base_seed: int) -> None:
    """Two deformed cases a mesh (mm), smooth then fem, with ``v2r synth``'s other defaults, into
    ``out/<index>-<mesh>-<deformation>``, seeds ``base_seed`` on (the bench's deformed grid)."""
    from .bench_cases import ensure_deformed
    from .livers import Liver

    for folder in ensure_deformed(2 * len(meshes), out, [Liver(p.stem, p, 1.0) for p in meshes], base_seed):
        print(folder, flush=True)


PIPELINES = ("tto", "rigid", "amortized", "amortized-tto")


def register_all(folder: Path) -> int:
    """A small synthetic case (320 x 180, seed 3) of each mesh in ``folder``, registered by
    ``python -m v2r register`` (whatever v2r is on the path) with every user pipeline, in a
    process each: a Markdown row per mesh with its pieces / Euler number / genus and, per
    pipeline, ok (the elastic model's method for tto), or the exit code and last stderr line."""
    import json
    import subprocess
    import tempfile

    import trimesh

    from v2r.io.case import save_case
    from v2r.synth.cases import SynthSettings, synthesize

    print("| mesh | pieces / Euler / genus | " + " | ".join(PIPELINES) + " |")
    print("|---|---|" + "---|" * len(PIPELINES))
    for p in sorted(folder.glob("*.ply")):
        m = trimesh.load(p, process=False)
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
        tmp = Path(tempfile.mkdtemp(prefix="v2r-awkward-"))
        try:
            save_case(synthesize(trimesh.Trimesh(v, f, process=False), 3,
                                 SynthSettings(width=320, height=180, occluders=(1, 1), max_points=3000)), tmp / "case")
        except Exception as e:  # noqa: BLE001 - a mesh synth cannot use is a row too
            print(f"| {p.stem} | {'/'.join(map(str, genus(v, f)))} | synth: {type(e).__name__}: {e} |", flush=True)
            continue
        cells = []
        for pipeline in PIPELINES:
            out = tmp / pipeline
            r = subprocess.run([sys.executable, "-m", "v2r", "register", str(tmp / "case"), "--pipeline", pipeline,
                                "--out", str(out), "--threads", "1", "--quiet"], capture_output=True, text=True)
            if r.returncode == 0:
                res = json.loads((out / "result.json").read_text())
                vm = res.get("extra", {}).get("elastic_icp", {}).get("volume_model", {})
                cells.append(f"ok{' (' + vm['method'] + ')' if vm else ''}")
            else:
                last = (r.stderr.strip().splitlines() or [""])[-1][:90].replace("|", "/")
                cells.append(f"exit {r.returncode}: {last}")
        print(f"| {p.stem} | {'/'.join(map(str, genus(v, f)))} | " + " | ".join(cells) + " |", flush=True)
    return 0


def check(folder: Path) -> int:
    """Each mesh through the elastic model and the outputs' volume mesh, in a contained child."""
    import time

    import trimesh

    from v2r.geometry import volume
    for p in sorted(folder.glob("*.ply")):
        m = trimesh.load(p, process=False)
        for name, fn in (("elastic-300", lambda v, f: volume.coarse_mesh(v, f, 300)),
                         ("outputs", volume.exact_mesh)):
            t = time.perf_counter()
            r = fn(np.asarray(m.vertices), np.asarray(m.faces))
            print(p.name, name, r.method, len(r.nodes), "nodes", f"{time.perf_counter() - t:.2f} s",
                  "; ".join(r.notes), r.why[:80], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
