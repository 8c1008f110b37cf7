"""Issue 15's speed table, before and after, in one run.

    python benchmarks/speed.py [--base 054730f] [--runs 3] [--batch 10] [--out benchmarks/results/speed.md]

The *base* is a git worktree of ``--base`` (default: the commit before issue 15's work),
made in a temporary folder and removed at the end; *new* is this working tree. Both run
the same commands on the shipped deformed case in fresh processes, interleaved (base,
new, base, new, ...) so that a load change on a shared machine hits both alike; every
figure is the median of ``--runs`` (wall-clock seconds unless said otherwise):

- whole command, cold: ``v2r register cases/p2ilf-deformed --threads 2`` (new: an empty
  patient cache) and prepared (new: after ``v2r prepare``; base has no such thing, so its
  cold figure is the reference);
- the stages from ``result.json`` (rigid seed, TTO, outputs) and the rest of the process
  (start, imports, load): where the seed runs ahead in a forked child beside the imports
  (``extra.rigid_seed.ran_ahead``, :mod:`v2r.runtime.ahead`) the rest is what the seed did not hide;
- a batch of ``--batch`` cases of one patient (``v2r synth`` of the shipped liver, one per
  seed): base runs one process per case, new one process for all; seconds per case;
- the rasterizer (``benchmarks/render.py``'s scene: 3 views x 6000 points, 160 x 128,
  K = 16, forward + backward) with 1 and 2 torch threads, milliseconds;
- under contention: the same while another process keeps one core busy; new's whole
  command then picks its threads from the free cores (no ``--threads``).

It prints a Markdown table (and writes it to ``--out``) with the load average before and
after: on a shared machine compare the ratios, taken within this one run. Whole-command
rows also give the CPU seconds (user + system) of the processes: with one thread that is
the work done, which another job's load changes far less than the wall clock.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "cases" / "p2ilf-deformed"
BASE_REV = "054730f"
IMPORTS_ROW = "process start, imports, load (not hidden by the seed run ahead)"
FIT_ROW = "fit (TTO, or its pose warm-up and elastic ICP)"


def fit_seconds(timings: dict) -> float:
    """The fit's seconds from result.json's ``timings_s``: the TTO's stage, or, since the joint
    SIREN phase left the default, its pose warm-up and elastic ICP."""
    return sum(timings.get(k, 0.0) for k in ("tto", "pose_warmup", "elastic_icp"))

# Runs inside the tree under test (PYTHONPATH=tree): prints JSON {threads: [ms per step]}.
RASTER_SNIPPET = r"""
import json, sys, time, torch
sys.path.insert(0, sys.argv[1])
from benchmarks.render import K, render_step, scene
from v2r.render.points import point_spacing
case, points = scene()
spacing = point_spacing(points)
cams = [v.camera.resized(160, 128) for v in case.views]
out = {}
for threads in [int(t) for t in sys.argv[3].split(",")]:
    torch.set_num_threads(threads)
    step = render_step(points, cams, spacing)
    for _ in range(3):
        step()
    ts = []
    for _ in range(int(sys.argv[2])):
        t = time.perf_counter(); step(); ts.append(1e3 * (time.perf_counter() - t))
    out[threads] = ts
print(json.dumps(out))
"""


def env_for(tree: Path, cache: Path | None = None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), MPLBACKEND="Agg")
    env.pop("V2R_PREWARM", None)
    if cache is not None:
        env["V2R_CACHE"] = str(cache)
    return env


# CPU seconds (user + system) of the last command run by timed(): with one thread, the
# work done, which another job's load changes far less than the wall clock.
LAST_CPU = [0.0]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(cmd: list[str], env: dict, cwd: Path) -> float:
    c, t = _children_cpu(), time.perf_counter()
    r = subprocess.run(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if r.returncode != 0:
        raise SystemExit(f"failed ({r.returncode}): {' '.join(cmd)}\n{r.stderr[-2000:]}")
    LAST_CPU[0] = _children_cpu() - c
    return time.perf_counter() - t


def register(tree: Path, out: Path, cache: Path | None, *extra: str) -> tuple[float, dict]:
    """One ``v2r register`` of the shipped case: (wall seconds, result.json timings)."""
    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "v2r", "register", str(CASE), "--out", str(out), "--quiet", *extra]
    wall = timed(cmd, env_for(tree, cache), tree)
    return wall, json.loads((out / "result.json").read_text())["timings_s"]


class Burner:
    """Another process keeping one core busy while the block runs."""

    def __enter__(self):
        self.p = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.5)
        return self

    def __exit__(self, *exc):
        self.p.kill()
        self.p.wait()


def raster(tree: Path, runs: int, threads: str = "1,2") -> dict:
    r = subprocess.run([sys.executable, "-c", RASTER_SNIPPET, str(tree), str(runs), threads], env=env_for(tree),
                       cwd=tree, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, check=True)
    return {int(k): v for k, v in json.loads(r.stdout.strip().splitlines()[-1]).items()}


def make_batch(n: int, folder: Path) -> list[Path]:
    """``n`` synthetic cases of the shipped liver (one patient), like the shipped case."""
    cases = []
    for k in range(n):
        out = folder / f"case{k:02d}"
        subprocess.run([sys.executable, "-m", "v2r", "synth", str(out), "--mesh", str(CASE / "preop.ply"),
                        "--seed", str(100 + k), "--width", "960", "--height", "540"],
                       env=env_for(ROOT), cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        cases.append(out)
    return cases


def med(xs):
    return statistics.median(xs) if xs else float("nan")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=BASE_REV, help="git revision of the 'before' column")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--raster-runs", type=int, default=30, help="0: no rasterizer rows (a base whose benchmarks/render.py does not run)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the whole-command rows (the issue: 2)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "speed.md")
    args = ap.parse_args(argv)

    # A kill (timeout) still removes the base worktree: SIGTERM -> SystemExit -> finally.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    tmp = Path(tempfile.mkdtemp(prefix="v2r-speed-"))
    base = tmp / "base"
    subprocess.run(["git", "worktree", "add", "--detach", str(base), args.base], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    trees = {"base": base, "new": ROOT}
    load0 = os.getloadavg()
    rows: dict[str, dict[str, list[float]]] = {}

    cpu: dict[str, dict[str, list[float]]] = {}

    def add(what, version, value, with_cpu=False):
        rows.setdefault(what, {}).setdefault(version, []).append(value)
        if with_cpu:
            cpu.setdefault(what, {}).setdefault(version, []).append(LAST_CPU[0])

    try:
        print(f"base {args.base} at {base}; load average {load0[0]:.2f}", file=sys.stderr)
        for run in range(args.runs):
            for version, tree in trees.items():
                cache = tmp / f"cache-{version}-{run}"  # empty: cold
                wall, t = register(tree, tmp / f"out-{version}", cache, "--threads", str(args.threads))
                add(f"whole command, cold, {args.threads} thread(s)", version, wall, True)
                add("rigid seed", version, t["rigid_seed"])
                add(FIT_ROW, version, fit_seconds(t))
                add("outputs (ray-cast Dice, overlays, plots)", version, t["outputs"])
                add(IMPORTS_ROW, version, wall - t["rigid_seed"] - fit_seconds(t) - t["outputs"])
                if args.threads != 1:
                    wall1, t1 = register(tree, tmp / f"out-{version}", tmp / f"cache1-{version}-{run}",
                                         "--threads", "1")
                    add("whole command, cold, 1 thread", version, wall1, True)
                    add(f"{FIT_ROW}, 1 thread", version, fit_seconds(t1))
                for name, extra in (("--pipeline rigid", ("--pipeline", "rigid")),
                                    ("--mode amortized", ("--mode", "amortized"))):
                    wall_m, _ = register(tree, tmp / f"out-{version}", tmp / f"cachem-{version}-{run}",
                                         "--threads", str(args.threads), *extra)
                    add(f"{name}, whole command, cold", version, wall_m, True)
                if version == "new":
                    # the cache the cold runs filled: the patient is now prepared
                    wall, _ = register(tree, tmp / "out-new", cache, "--threads", str(args.threads))
                    add(f"whole command, prepared, {args.threads} thread(s)", "new", wall, True)
                print(f"run {run + 1}/{args.runs} {version}: cold {rows[f'whole command, cold, {args.threads} thread(s)'][version][-1]:.1f} s",
                      file=sys.stderr, flush=True)
        for table in (rows, cpu):
            table[f"whole command, prepared, {args.threads} thread(s)"]["base"] = \
                table[f"whole command, cold, {args.threads} thread(s)"]["base"]

        cases = make_batch(args.batch, tmp / "batch")
        for version, tree in trees.items():
            if version == "base":
                total, total_cpu = 0.0, 0.0
                for c in cases:
                    total += timed([sys.executable, "-m", "v2r", "register", str(c), "--out", str(tmp / "b" / c.name),
                                    "--quiet", "--threads", str(args.threads)], env_for(tree), tree)
                    total_cpu += LAST_CPU[0]
                LAST_CPU[0] = total_cpu
            else:
                cache = tmp / "cache-batch"
                timed([sys.executable, "-m", "v2r", "prepare", str(cases[0] / "preop.ply"), "--out", str(cache)],
                      env_for(tree), tree)
                total = timed([sys.executable, "-m", "v2r", "register", *map(str, cases), "--out", str(tmp / "n"),
                               "--quiet", "--threads", str(args.threads), "--cache", str(cache)], env_for(tree), tree)
            LAST_CPU[0] /= len(cases)
            add(f"batch of {args.batch} cases of one patient, per case", version, total / len(cases), True)
            print(f"batch {version}: {total:.1f} s", file=sys.stderr)

        for _ in range(2 if args.raster_runs > 0 else 0):
            for version, tree in trees.items():
                r = raster(tree, args.raster_runs // 2)
                for threads, ts in r.items():
                    rows.setdefault(f"rasterizer, {threads} thread{'s' * (threads > 1)} (ms)", {}).setdefault(
                        version, []).extend(ts)
        with Burner():
            for version, tree in trees.items() if args.raster_runs > 0 else ():
                r = raster(tree, args.raster_runs, "1,2")
                for threads, ts in r.items():
                    rows.setdefault(f"rasterizer, {threads} thread{'s' * (threads > 1)}, another process busy (ms)",
                                    {}).setdefault(version, []).extend(ts)
            for version, tree in trees.items():
                extra = ("--threads", "2") if version == "base" else ()
                wall, _ = register(tree, tmp / f"out-{version}", tmp / f"cache-{version}-0", *extra)
                add("whole command, another process busy (base: 2 threads; new: threads from free cores, prepared)",
                    version, wall, True)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, check=False,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        shutil.rmtree(tmp, ignore_errors=True)

    load1 = os.getloadavg()
    lines = [f"`python benchmarks/speed.py --base {args.base} --runs {args.runs} --batch {args.batch} "
             f"--threads {args.threads}`: "
             f"medians ({args.runs} runs of each command, {args.raster_runs} rasterizer steps), base = {args.base}, "
             f"new = this tree; {os.cpu_count()} cores; load average {load0[0]:.2f} before, {load1[0]:.2f} after "
             "(a shared machine: compare the ratios). Seconds unless said otherwise.", "",
             "| what | base | new | base / new | base CPU s | new CPU s | CPU base / new |", "|---|---|---|---|---|---|---|"]
    for what, by in rows.items():
        b, n = med(by.get("base", [])), med(by.get("new", []))
        cells = f"| {what} | {b:.2f} | {n:.2f} | {b / n:.2f} |"
        if what in cpu:
            cb, cn = med(cpu[what].get("base", [])), med(cpu[what].get("new", []))
            cells += f" {cb:.2f} | {cn:.2f} | {cb / cn:.2f} |"
        else:
            cells += " | | |"
        lines.append(cells)
    text = "\n".join(lines) + "\n"
    print(text, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("# Speed, before and after (issue 15)\n\n" + text)


if __name__ == "__main__":
    main()
