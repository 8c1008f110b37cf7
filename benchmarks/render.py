"""Timings of the differentiable renderer and the Chamfer terms (CPU).

    python benchmarks/render.py [--runs 50] [--threads 2,1] [--base REV]

Renders 3 views x 6000 points (an even sampling of the true deformed liver of a synthetic
case made from the shipped P2ILF liver, square pixels) at 160 x 128 and 320 x 256 with
K = 16 and the default splat radius, forward + backward (soft silhouette and front-most
depth) through ``render_points`` (the TTO's path: ``v2r.tto.problem.view_terms``), with
torch on each of ``--threads``. ``--base REV`` times instead, at 160 x 128, the
rasterizer of git revision REV (its ``v2r/render/points.py``, from ``git show``) against this
tree's, interleaved run by run, and checks that both give the same images and gradients
bit for bit. Then times the Chamfer one-way term (an
observed cloud of 8000 points to the 6000-point model, forward + backward) with the
KD-tree of ``v2r.nonrigid.losses`` against a brute-force ``torch.cdist``, interleaved in one run.
Prints medians (and minima) in ms: the machine may be shared, so compare ratios taken
within one run rather than figures across runs.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from v2r.geometry.camera import Camera  # noqa: E402
from v2r.io.case import load_mesh  # noqa: E402
from v2r.nonrigid.losses import chamfer_one_way  # noqa: E402
import v2r.render.points  # noqa: E402
from v2r.render.points import point_spacing, splat_radius  # noqa: E402
from v2r.synth.cases import P2ILF_CAMERA, SynthSettings, synthesize  # noqa: E402

N_POINTS = 6000
SIZES = ((160, 128), (320, 256))
K = 16


def scene():
    """A 3-view synthetic case at 320 x 256 and 6000 points on its true deformed liver (world)."""
    import trimesh

    base = Camera(1280, 1024, P2ILF_CAMERA.fx, P2ILF_CAMERA.fy, 639.5, 511.5)
    settings = SynthSettings(camera=base, width=320, height=256, occluders=(0, 0), write_image=False)
    case = synthesize(load_mesh(ROOT / "cases" / "p2ilf-rigid" / "preop.ply"), 3, settings)
    mesh = trimesh.Trimesh(case.gt.deformed, case.preop.faces, process=False)
    pts, _ = trimesh.sample.sample_surface_even(mesh, N_POINTS, seed=0)
    return case, torch.tensor(pts, dtype=torch.float32)


def timed(fn, runs: int, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def fmt(ts: list[float]) -> str:
    return f"median {1e3 * statistics.median(ts):6.1f} ms  (min {1e3 * min(ts):6.1f})"


def render_step(points, cameras, spacing, module=v2r.render.points, out=None):
    """One forward + backward of every view through ``module.render_points``; ``out``: a
    list that gets (silhouettes, depths, gradient) of each step."""
    rot = torch.tensor(np.stack([c.camera_from_world[:3, :3] for c in cameras]), dtype=points.dtype)
    tra = torch.tensor(np.stack([c.camera_from_world[:3, 3] for c in cameras]), dtype=points.dtype)
    delta = torch.zeros_like(points, requires_grad=True)

    def step():
        q = torch.einsum("bij,nj->bni", rot, points + delta) + tra[:, None]
        loss = 0.0
        images = []
        for i, cam in enumerate(cameras):
            s, d, _ = module.render_points(q[i], cam, splat_radius(q[i], cam, spacing), K)
            loss = loss + s.sum() + 1e-3 * d.sum()
            images += [s.detach(), d.detach()]
        loss.backward()
        if out is not None:
            out.append((images, delta.grad.clone()))
        delta.grad = None

    return step


def base_module(rev: str):
    """``v2r/render/points.py`` of git revision ``rev``, imported as ``v2r._render_base`` (its
    relative imports resolve to this tree's v2r)."""
    text = subprocess.run(["git", "show", f"{rev}:v2r/render/points.py"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp(prefix="v2r-render-base-")) / "render_base.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("v2r._render_base", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def compare(rev: str, case, points, spacing, runs: int, threads: int) -> None:
    """Base (``rev``) against this tree at 160 x 128, interleaved, after a bit-for-bit check."""
    torch.set_num_threads(threads)
    cams = [v.camera.resized(*SIZES[0]) for v in case.views]
    base = base_module(rev)
    got = {"base": [], "new": []}
    for name, mod in (("base", base), ("new", v2r.render.points)):
        render_step(points, cams, spacing, mod, got[name])()
    (bi, bg), (ni, ng) = got["base"][0], got["new"][0]
    same = all(torch.equal(a, b) for a, b in zip(bi + [bg], ni + [ng]))
    print(f"  base {rev} vs this tree: images and gradient {'bit-identical' if same else 'DIFFER'}")
    steps = {"base": render_step(points, cams, spacing, base), "new": render_step(points, cams, spacing)}
    for fn in steps.values():
        timed(fn, 0)
    ts = {"base": [], "new": []}
    for _ in range(runs):
        for name, fn in steps.items():
            ts[name] += timed(fn, 1, warmup=0)
    for name in ("base", "new"):
        print(f"  {SIZES[0][0]} x {SIZES[0][1]}  threads {threads}  {name:4s} {fmt(ts[name])}")
    ratio = statistics.median(ts["new"]) / statistics.median(ts["base"])
    print(f"  new / base = {ratio:.2f} (medians, interleaved)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--threads", default="2,1", help="torch thread counts to time, comma-separated")
    ap.add_argument("--base", metavar="REV", help="time REV's rasterizer against this tree's instead")
    args = ap.parse_args(argv)
    threads = [int(t) for t in args.threads.split(",")]
    case, points = scene()
    spacing = point_spacing(points)
    print(f"3 views x {len(points)} points, K = {K}, spacing {spacing:.2f} mm, torch {torch.__version__}")
    print("render_points forward + backward (silhouette + front-most depth), all 3 views:")
    if args.base:
        for t in threads:
            compare(args.base, case, points, spacing, args.runs, t)
        return
    for w, h in SIZES:
        cams = [v.camera.resized(w, h) for v in case.views]
        for t in threads:
            torch.set_num_threads(t)
            ts = timed(render_step(points, cams, spacing), args.runs)
            print(f"  {w} x {h}  threads {t}  {fmt(ts)}")
    torch.set_num_threads(max(threads))

    print("Chamfer one-way, 8000 observed -> 6000 model points, forward + backward (threads 2):")
    obs = torch.tensor(case.views[0].points[:8000], dtype=torch.float32)
    cam = case.views[0].camera
    model = (torch.tensor(cam.camera_from_world[:3, :3], dtype=torch.float32) @ points.T).T \
        + torch.tensor(cam.camera_from_world[:3, 3], dtype=torch.float32)
    model = model.requires_grad_()

    def kd():
        chamfer_one_way(obs, model).backward()

    def brute():
        torch.cdist(obs, model).pow(2).min(1).values.mean().backward()

    kd_t, bf_t = [], []
    for _ in range(2):
        kd(), brute()
    # The brute force takes about a second a run here: few runs, interleaved with the KD-tree.
    for _ in range(10):
        for _ in range(5):
            kd_t += timed(kd, 1, warmup=0)
        bf_t += timed(brute, 1, warmup=0)
    ratio = statistics.median(bf_t) / statistics.median(kd_t)
    print(f"  KD-tree     {fmt(kd_t)}")
    print(f"  brute cdist {fmt(bf_t)}")
    print(f"  brute / KD-tree = {ratio:.1f}x (medians, interleaved)")


if __name__ == "__main__":
    main()
