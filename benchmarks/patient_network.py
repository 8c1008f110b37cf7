"""Issue 33's table: the patient network (trained per liver) against the shipped one and the default.

For each liver (the shipped ``cases/`` liver and the real livers of ``../shared``): the
network is trained with ``v2r prepare PREOP --train-network --minutes M`` into a patient
cache of its own, then test cases of that liver that training never saw (other seeds, and
other deformation settings: larger smooth amplitudes, FEM with more and smaller presses and a
larger fixed support) are registered as whole ``v2r register`` commands, each mode in turn
on a case (the order rotated case by case, so the machine's load falls on all alike):

- ``tto`` (the default), ``amortized`` and ``amortized-tto`` with the patient network (the
  cache holds one), and both amortized modes with the shipped network (``[amortized] network
  = "shipped"``).

Printed: per mode and network, the mean TRE, its ratio to the mode's own rigid pose (the
result's transform without its deformation) and to the default's, the median ratio of the
whole command's seconds to the default's on the same case, the network stage's median
seconds, and the results more than 10 deg off (RRE) that are not flagged low-confidence;
then the seconds per case when each mode registers all of a liver's cases in one command.
Lengths in mm.

    python -m benchmarks.patient_network --out /tmp/pn --minutes 8 --cases 4
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

# (name, synth settings overrides): deformations training never drew (it draws v2r synth's defaults)
TEST_DEFORMATIONS = (
    ("smooth-large", {"deform": "smooth", "amplitude_mm": (20.0, 28.0)}),
    ("fem-presses", {"deform": "fem", "amplitude_mm": (10.0, 25.0),
                     "fem": {"patches": (2, 3), "patch_radius": (0.07, 0.11), "fixed_fraction": (0.25, 0.35)}}),
)
RUNS = (("tto", "tto", "default"), ("amortized", "amortized", "patient"), ("amortized", "amortized-shipped", "shipped"),
        ("amortized+tto", "amortized-tto", "patient"), ("amortized+tto", "amortized-tto-shipped", "shipped"))


def livers(names: list[str]):
    """[(name, trimesh)]: ``shipped`` the cases/ liver, else a ``benchmarks.livers`` name."""
    from v2r.io.case import load_mesh

    from .livers import shared_livers

    out = []
    shared = {lv.name: lv for lv in shared_livers()} if any(n != "shipped" for n in names) else {}
    for n in names:
        out.append((n, load_mesh(REPO / "cases" / "p2ilf-deformed" / "preop.ply") if n == "shipped" else shared[n].load()))
    return out


def make_cases(name: str, mesh, out: Path, count: int) -> list[Path]:
    """``count`` test cases of this liver (kept across runs), alternating TEST_DEFORMATIONS."""
    from v2r.io.case import save_case
    from v2r.synth.cases import SynthSettings, synthesize
    from v2r.synth.fem import FemSettings

    folders = []
    for i in range(count):
        kind, over = TEST_DEFORMATIONS[i % len(TEST_DEFORMATIONS)]
        folder = out / f"{name}-{i:02d}-{kind}"
        if not (folder / "case.json").is_file():
            over = dict(over)
            if "fem" in over:
                over["fem"] = FemSettings(**over["fem"])
            case = synthesize(mesh, 90_000 + i, SynthSettings(**over), source=name)
            save_case(case, folder, overwrite=True)
        folders.append(folder)
    return folders


def _python() -> list[str]:
    return [sys.executable, "-m", "v2r"]


def train(preop: Path, cache: Path, minutes: float, log: Path) -> dict:
    """``v2r prepare --train-network`` on ``preop``: its seconds and what it printed."""
    t = time.perf_counter()
    r = subprocess.run(_python() + ["prepare", str(preop), "--pipeline", "amortized", "--cache", str(cache),
                                    "--train-network", "--minutes", str(minutes), "--workers", "2", "--quiet"],
                       capture_output=True, text=True, cwd=REPO)
    log.write_text(r.stdout + r.stderr)
    if r.returncode:
        raise SystemExit(f"prepare failed on {preop}:\n{r.stdout}{r.stderr}")
    curve = re.search(r"validation curve: (\S+)", r.stdout)
    return {"seconds": time.perf_counter() - t, "stdout": r.stdout, "curve": curve.group(1) if curve else ""}


def register(case: Path, pipeline: str, cache: Path, out: Path) -> dict:
    """One whole ``v2r register`` command: its wall seconds and result.json's figures."""
    from v2r.io.case import load_case
    from v2r.evaluation.metrics import tre
    from v2r.geometry.transform import Similarity

    t = time.perf_counter()
    r = subprocess.run(_python() + ["register", str(case), "--pipeline", pipeline, "--cache", str(cache),
                                    "--threads", "1", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, cwd=REPO)
    seconds = time.perf_counter() - t
    if r.returncode:
        return {"error": (r.stderr or r.stdout).strip().splitlines()[-1], "seconds": seconds}
    res = json.loads((out / "result.json").read_text())
    c = load_case(case)
    pose = Similarity.from_json(res["transform"])
    amortized = res.get("extra", {}).get("amortized", {})
    return {"seconds": seconds, "tre": res["gt"]["tre_mean_mm"], "rre": res["gt"]["rre_deg"],
            "pose_tre": tre(pose.apply(np.asarray(c.preop.vertices)), c.gt.deformed)["tre_mean_mm"],
            "low": bool(res["low_confidence"]), "network": amortized.get("network", {}).get("which", ""),
            "stage_s": res["timings_s"].get("patient_network", amortized.get("timings_s", {}).get("network")),
            "warnings": res["warnings"]}


def register_batch(cases: list[Path], pipeline: str, cache: Path, out: Path) -> float:
    """One ``v2r register`` command over all ``cases`` (a batch: torch, Open3D and the patient's
    items loaded once, the next case's seed and this case's outputs in children): its wall
    seconds per case."""
    t = time.perf_counter()
    r = subprocess.run(_python() + ["register", *map(str, cases), "--pipeline", pipeline, "--cache", str(cache),
                                    "--threads", "1", "--quiet", "--out", str(out), "--overwrite"],
                       capture_output=True, text=True, cwd=REPO)
    if r.returncode not in (0, 3):
        raise SystemExit(f"batch register failed:\n{r.stdout}{r.stderr}")
    return (time.perf_counter() - t) / len(cases)


BATCH_RUNS = ("tto", "amortized", "amortized-tto")


def batch_table(batch: dict) -> list[str]:
    """Seconds per case within one command, each liver's median over the repeats, and its ratio to the default's."""
    lines = ["| liver | " + " | ".join(f"{r} s/case" for r in BATCH_RUNS) + " | "
             + " | ".join(f"{r} / tto" for r in BATCH_RUNS[1:]) + " |", "|---" * (2 * len(BATCH_RUNS)) + "|"]
    for name, runs in batch.items():
        med = {r: float(np.median(runs[r])) for r in BATCH_RUNS}
        lines.append(f"| {name} | " + " | ".join(f"{med[r]:.2f}" for r in BATCH_RUNS) + " | "
                     + " | ".join(f"{med[r] / med['tto']:.3f}" for r in BATCH_RUNS[1:]) + " |")
    return lines


def shipped_pipelines(folder: Path) -> dict[str, str]:
    """The amortized pipelines with ``[amortized] network = "shipped"``, as TOML files."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {"tto": "tto", "amortized": "amortized", "amortized-tto": "amortized-tto"}
    for base in ("amortized", "amortized-tto"):
        p = folder / f"{base}-shipped.toml"
        p.write_text(f'base = "{base}"\nname = "{base}-shipped"\n\n[amortized]\nnetwork = "shipped"\n')
        out[f"{base}-shipped"] = str(p)
    return out


def table(rows: list[dict]) -> list[str]:
    """The summary table (Markdown) over every case of every liver."""
    lines = ["| mode | network | n | TRE mean (mm) | / own rigid pose | / default TRE | whole command / default (median) "
             "| network stage (median s) | RRE > 10° unflagged |", "|---|---|---|---|---|---|---|---|---|"]
    by_case = {}
    for r in rows:
        by_case.setdefault(r["case"], {})[r["run"]] = r
    default_tre = np.mean([c["tto"]["tre"] for c in by_case.values() if "tre" in c.get("tto", {})])
    for mode, run, net in RUNS:
        got = [c[run] for c in by_case.values() if "tre" in c.get(run, {})]
        if not got:
            continue
        t = np.mean([g["tre"] for g in got])
        pose = np.mean([g["pose_tre"] for g in got])
        times = [c[run]["seconds"] / c["tto"]["seconds"] for c in by_case.values()
                 if "tre" in c.get(run, {}) and "seconds" in c.get("tto", {})]
        stage = [g["stage_s"] for g in got if g.get("stage_s") is not None]
        gross = sum(1 for g in got if g["rre"] > 10 and not g["low"])
        lines.append(f"| {mode} | {net} | {len(got)} | {t:.2f} | {t / pose:.3f} | {t / default_tre:.3f} | "
                     f"{np.median(times):.3f} | {np.median(stage) if stage else float('nan'):.3f} | {gross} |")
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=8.0)
    ap.add_argument("--cases", type=int, default=4, help="test cases per liver")
    ap.add_argument("--livers", default="shipped,sofa-liver-smooth,sofa-liver2")
    ap.add_argument("--batch-repeats", type=int, default=2,
                    help="then each liver's cases in one command per mode, this many times (0: not)")
    a = ap.parse_args(argv)
    out = a.out.resolve()
    pipelines = shipped_pipelines(out / "pipelines")
    rows, trained, batch = [], {}, {}
    for name, mesh in livers(a.livers.split(",")):
        cache = out / "cache" / name
        preop = out / "livers" / name / "preop.ply"
        preop.parent.mkdir(parents=True, exist_ok=True)
        mesh.export(preop)
        cases = make_cases(name, mesh, out / "cases", a.cases)
        trained[name] = train(preop, cache, a.minutes, out / "livers" / name / "prepare.log")
        print(f"{name}: trained in {trained[name]['seconds']:.0f} s; {trained[name]['stdout'].strip()}", flush=True)
        for k, case in enumerate(cases):
            order = RUNS[k % len(RUNS):] + RUNS[:k % len(RUNS)]
            for mode, run, net in order:
                r = register(case, pipelines[run], cache, out / "runs" / name / case.name / run)
                rows.append({"liver": name, "case": case.name, "run": run, **r})
                print(json.dumps({k2: v for k2, v in rows[-1].items() if k2 != "warnings"}), flush=True)
        batch[name] = {r: [] for r in BATCH_RUNS}
        for k in range(a.batch_repeats):
            for run in BATCH_RUNS[k % len(BATCH_RUNS):] + BATCH_RUNS[:k % len(BATCH_RUNS)]:
                batch[name][run].append(register_batch(cases, pipelines[run], cache, out / "batch" / name / run))
        print(json.dumps({"liver": name, "batch_s_per_case": batch[name]}), flush=True)
    (out / "rows.json").write_text(json.dumps({"rows": rows, "trained": trained, "batch": batch}, indent=1))
    print("\n".join(table(rows)))
    if a.batch_repeats:
        print("\nPer case within one command (all of a liver's cases):")
        print("\n".join(batch_table(batch)))
    for name in trained:
        print(f"\n{name}:")
        print("\n".join(table([r for r in rows if r["liver"] == name])))


if __name__ == "__main__":
    main()
