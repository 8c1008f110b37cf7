"""Livers at full resolution: what a preop's vertex count costs (prepare, register, training).

Segmentation tools export a liver at the label volume's resolution, 50-250 k vertices, and
not every user decimates it. This benchmark makes such surfaces without any patient's data:
the shipped liver (4 k vertices) and its Loop subdivisions (16 k, 64 k: the same shape,
smooth), and a marching-cubes surface of a drawn label volume with vessel tunnels, not
decimated (``benchmarks.awkward_livers``: ~118 k vertices, genus > 0). Each gets a synthetic
case (``v2r synth --seed 5 --deform smooth``), then, as separate commands in TREE (a checkout
of v2r, run from its folder so that its own package is imported):

    v2r prepare PREOP --cache C                        # cold: the preop-only items
    v2r register CASE --threads 1 --cache C --quiet    # the default, warm

and, in this process, the patient network's simulations (``--simulate``: 6 training cases, 3
smooth and 3 FEM, of the current tree). Prints one row per liver. Lengths in mm, times in s.

    python -m benchmarks.large_livers OUT [--tree TREE] [--simulate]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

LIVER = Path(__file__).resolve().parents[1] / "cases" / "p2ilf-deformed" / "preop.ply"


def livers(out: Path) -> dict[str, Path]:
    """The preops (written once into OUT/livers): name -> PLY path."""
    import trimesh

    from benchmarks.awkward_livers import label_volume, marching_cubes

    folder = out / "livers"
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"shipped-4k": LIVER}
    m = trimesh.load(LIVER, process=False)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    for name in ("loop-16k", "loop-64k"):
        v, f = trimesh.remesh.subdivide_loop(v, f, 1)
        paths[name] = folder / f"{name}.ply"
        if not paths[name].is_file():
            trimesh.Trimesh(v, f, process=False).export(paths[name])
    paths["segmented-raw"] = folder / "segmented-raw.ply"
    if not paths["segmented-raw"].is_file():
        trimesh.Trimesh(*marching_cubes(*label_volume(0)), process=False).export(paths["segmented-raw"])
    return paths


def _run(tree: Path, *args: str) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "v2r", *args], cwd=tree, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def measure(out: Path, tree: Path, name: str, preop: Path) -> dict:
    case, cache, result = out / "cases" / name, out / "cache" / name, out / "runs" / name
    if not case.is_dir():
        _run(tree, "synth", str(case), "--mesh", str(preop), "--seed", "5", "--deform", "smooth")
    subprocess.run(["rm", "-rf", str(cache), str(result)], check=True)
    prepare = _run(tree, "prepare", str(case / "preop.ply"), "--cache", str(cache))
    register = _run(tree, "register", str(case), "--threads", "1", "--cache", str(cache), "--quiet", "--out", str(result))
    r = json.loads((result / "result.json").read_text())
    with np.load(result / "deformation.npz") as z:
        nodes, tets, vertices = len(z["nodes"]), len(z["tets"]), int(z["faces"].max()) + 1
    size = sum(p.stat().st_size for p in result.iterdir()) / 2**20
    return {"liver": name, "vertices": vertices, "prepare_s": prepare, "register_s": register, "outputs_s": r["timings_s"]["outputs"],
            "nodes": nodes, "tets": tets, "out_mb": size, "tre_mm": r["gt"]["tre_mean_mm"]}


def simulate(preop: Path) -> float:
    """Seconds for 6 of the patient network's training cases (3 smooth, 3 FEM), one process."""
    from v2r.amortized.patient_settings import PatientTrainSettings
    from v2r.amortized.patient_training import simulated_cases
    from v2r.io.case import load_mesh

    m = load_mesh(preop)
    t = time.perf_counter()
    simulated_cases(np.asarray(m.vertices), np.asarray(m.faces), PatientTrainSettings(), "train", 6, None, 1)
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--simulate", action="store_true")
    a = ap.parse_args(argv)
    print("| liver | vertices | prepare (s) | register (s) | outputs (s) | volume nodes / tets | outputs (MB) "
          "| TRE (mm) |" + (" 6 training cases (s) |" if a.simulate else ""))
    print("|---|---|---|---|---|---|---|---|" + ("---|" if a.simulate else ""))
    for name, preop in livers(a.out).items():
        row = measure(a.out, a.tree.resolve(), name, preop)
        sim = f" {simulate(preop):.1f} |" if a.simulate else ""
        print(f"| {name} | {row['vertices']} | {row['prepare_s']:.1f} | {row['register_s']:.1f} | {row['outputs_s']:.2f} "
              f"| {row['nodes']} / {row['tets']} | {row['out_mb']:.0f} | {row['tre_mm']:.3f} |{sim}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
