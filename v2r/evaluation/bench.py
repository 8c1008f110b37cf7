"""``v2r bench``: every pipeline on every case, one table.

Per case and pipeline: Dice of the ray-cast registered mesh (and of the true deformed mesh,
which a fit should not beat), Chamfer figures, TRE (mean, 95th percentile; seen and unseen
vertices), RRE/RTE, seconds and peak memory. With ground truth, optionally the case's
information bounds (:mod:`v2r.evaluation.bounds`). Written as Markdown, CSV and JSON. Lengths in mm.

Timings are wall-clock seconds of the registration alone (the rigid seed included, loading
and outputs excluded); a rigid seed shared between pipelines is computed once and its time
counted in each. Peak memory is the largest resident set size sampled while a case runs.
"""

from __future__ import annotations

import contextlib
import csv
import json
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_dir
from ..errors import InputError, missing_folder

COLUMNS = ("dice", "gt_dice", "chamfer_obs_to_surface_mm", "chamfer_sym_visible_mm", "tre_mean_mm", "tre_p95_mm",
           "tre_seen_mean_mm", "tre_seen_p95_mm", "tre_unseen_mean_mm", "tre_unseen_p95_mm", "rre_deg", "rte_mm",
           "rte_centre_mm", "target_tre_mean_mm", "target_tre_p95_mm", "seconds", "peak_mem_mb")


# What a bench folder holds: replaced by the next bench only when it holds nothing else.
OUTPUT_NAMES = ("bench.md", "bench.csv", "tre_vs_seen.png", "index.html", "plotly.min.js", "cases")


def out_rules(cases_dir: str | Path, cases: list[Path], overwrite: bool = False) -> dict:
    """The output rules of ``v2r bench`` (:func:`v2r.io.outdir.claim`'s keywords): not the cases
    folder or a case, nor inside one; an earlier bench folder is replaced, anything else
    only with ``overwrite``."""
    from ..io.outdir import own_output

    return {"inputs": (cases_dir, *cases), "overwrite": overwrite,
            "replaceable": own_output("bench", "bench.json", OUTPUT_NAMES)}


def failed_row(base: dict, e: BaseException, seconds: float = 0.0) -> dict:
    """A run that failed, as a table row (``base``: its case and pipeline or method): its
    one-line error and its status, "bad input" (an InputError) or "failed"."""
    bad = isinstance(e, InputError)
    text = str(e) if bad else f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
    return dict(base, seconds=seconds, status="bad input" if bad else "failed",
                error=" ".join(text.split())[:300])


def find_cases(root: str | Path) -> list[Path]:
    """The case folders under ``root`` (itself if it is a case), sorted by name."""
    root = Path(root)
    if (root / "case.json").is_file():
        return [root]
    if not root.is_dir():
        raise missing_folder(root, "cases folder")
    cases = sorted(p for p in root.iterdir() if (p / "case.json").is_file())
    if not cases:
        raise InputError(root, "holds no case (no sub-folder with a case.json)")
    return cases


class PeakMemory:
    """Largest resident set size (MB) of this process while the block runs, sampled every 20 ms."""

    def __enter__(self):
        self.peak = _rss_mb()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, _rss_mb())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_mb())


def _rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@dataclass(frozen=True)
class BenchJob:
    case_dir: str
    pipelines: tuple
    seed: int
    bounds: bool
    threads: int
    init: str = "seed"
    reports_dir: str = ""
    cache_dir: str = ""


def report_path(case: str, pipeline: str) -> str:
    """Where a run's output folder (report.html and the rest) lies inside a bench or compare folder."""
    return f"cases/{case}/{pipeline}"


def write_run_outputs(reports_dir: str, case, reg, settings, seed: int, volume=None) -> str:
    """The full ``v2r register`` outputs of one run under ``reports_dir`` (its report.html
    sharing the folder's plotly.min.js; volume: its volume deformation, if built already);
    returns the report's path relative to the folder."""
    from ..outputs.report import write_outputs

    rel = report_path(case.name, settings.name)
    write_outputs(Path(reports_dir) / rel, case, reg, settings, seed, overwrite=True,
                  plotlyjs="../" * (rel.count("/") + 1) + "plotly.min.js", checked=True, volume=volume)
    return f"{rel}/report.html"


@contextlib.contextmanager
def report_staging(out_dir: str | Path | None):
    """A temporary folder beside ``out_dir`` that collects the per-run outputs until
    :func:`write_tables` moves them in (None when ``out_dir`` is None: no reports)."""
    if out_dir is None:
        yield None
        return
    from ..io.outdir import new_sibling

    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = new_sibling(out_dir, "tmp")  # pid-named: a killed run's is swept by the next
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def bench_case(job: BenchJob) -> list[dict]:
    """Rows (one per pipeline, plus the bounds) for one case; a case that cannot be run (bad
    input, a crash of its own) gives one :func:`failed_row` per pipeline instead, so that the
    other cases go on and their tables are still written. With ``job.cache_dir`` the case runs
    with that patient cache (:func:`v2r.io.cache.open_store`): its prepared preop items and
    patient networks, as ``v2r register --cache`` would; without it, memory only."""
    from ..io import cache

    try:
        with cache.use(cache.open_store(job.cache_dir)[0] if job.cache_dir else None):
            return _bench_case(job)
    except Exception as e:  # noqa: BLE001 - one case's failure is its rows, not the benchmark's end
        return failed_rows(job, e)


def failed_rows(job: BenchJob, e: BaseException) -> list[dict]:
    """A case that could not run: one :func:`failed_row` per pipeline."""
    return [failed_row({"case": Path(job.case_dir).name, "deform": "", "pipeline": st.name}, e)
            for st in job.pipelines]


def _bench_case(job: BenchJob) -> list[dict]:
    import torch

    from ..io.case import load_case
    from .metrics import at_true_pose, evaluate, reference_metrics, target_tre
    from .. import modes
    from ..pipeline import check_init, register
    from ..rigid import rigid_seed
    from ..rigid.seed import seed_from

    torch.set_num_threads(job.threads)
    case = load_case(job.case_dir)
    synth = case.extra.get("synth", {})
    base = {"case": Path(job.case_dir).name, "deform": synth.get("deform", ""),
            "liver": synth.get("source_mesh", ""), "visible_fraction": synth.get("visible_fraction")}
    seeds: dict = {}
    rows = []
    reference = reference_metrics(case) if case.gt is not None else None
    if job.init == "truth" and case.gt is None:  # every pipeline of the case would start there
        raise InputError(case.path, "--init truth needs gt/transform.json")
    for settings in job.pipelines:
        with PeakMemory() as mem:
            # the amortized modes seed from the shipped network's matches, which --init truth cannot
            # replace (that pipeline's row says so, as `v2r register --init` would); with a patient
            # network they share the FPFH seed
            own_seed = modes.for_case(modes.get(settings.mode), case, settings).seed is not None
            if own_seed and job.init == "truth":
                try:
                    check_init(settings, case.gt.transform, case)
                except InputError as e:
                    rows.append(failed_row(dict(base, pipeline=settings.name), e))
                    continue
            if not own_seed and settings.rigid not in seeds:
                t = time.perf_counter()
                if job.init == "truth":
                    s0 = seed_from(case, case.gt.transform, settings.rigid, refine=False, seed=job.seed,
                                   method="truth")
                else:
                    s0 = rigid_seed(case, settings.rigid, job.seed)
                seeds[settings.rigid] = (s0, time.perf_counter() - t)
            shared = None if own_seed else seeds[settings.rigid]
            t = time.perf_counter()
            try:
                reg = register(case, settings, job.seed, rigid=shared)
            except Exception as e:  # noqa: BLE001 - one failing pipeline must not void the others' rows
                rows.append(failed_row(dict(base, pipeline=settings.name), e, time.perf_counter() - t))
                continue
            seconds = time.perf_counter() - t + (shared[1] if shared else 0.0)
        m = evaluate(case, reg.warped_vertices, reg.transform, reference)
        vd = target_delta = None
        if case.gt is not None and case.gt.targets is not None:
            # the targets go through the volume deformation that ``v2r warp`` uses (built once:
            # the run's outputs below are written from it too)
            from ..nonrigid.deformation import VolumeDeformation

            vd = VolumeDeformation.build(case.preop.vertices, case.preop.faces, reg.transform, reg.displacement_at)
            warped_targets = vd.warp(case.gt.targets)
            target_delta = warped_targets.displacement
            m |= target_tre(warped_targets.points, case.gt.targets_deformed)
        if case.gt is not None:
            m |= at_true_pose(case, reg.transform, reg.warped_vertices, target_delta)
        row = dict(base, pipeline=settings.name, status="ok", seconds=seconds, peak_mem_mb=mem.peak,
                   low_confidence=reg.low_confidence, diverged=bool(modes.fit_summary(reg.mode, reg.extra).get("diverged", False)))
        row |= {k: v for k, v in m.items() if not isinstance(v, list)}
        if reg.low_confidence:
            row["status"] = "low confidence"
        if job.reports_dir:
            row["report"] = write_run_outputs(job.reports_dir, case, reg, settings, job.seed, vd)
        rows.append(row)
    if job.bounds and case.gt is not None:
        from .bounds import information_bounds

        rows.append(dict(base, pipeline="bound", **information_bounds(case)))
    return rows


def run_bench(case_dirs: list[Path], pipelines: list, seed: int = 0, workers: int = 1, threads: int = 1,
              bounds: bool = False, progress=None, init: str = "seed",
              reports_dir: str | Path | None = None, executor=None, cache_dir: str | Path | None = None) -> list[dict]:
    """All rows of the benchmark; ``workers`` cases run in parallel processes with ``threads``
    torch threads each, or, with ``executor`` (:class:`v2r.runtime.executors.ExecutorSettings`)
    of kind "ray", one Ray task per case asking for ``threads`` CPUs. init: "seed" (each
    pipeline's rigid seed) or "truth" (exactly the case's gt/transform.json, no refinement:
    the error of the fit alone). reports_dir: where each run's outputs go (:func:`report_staging`).
    cache_dir: the patient cache every case runs with (None: memory only, each case's preop
    prepared cold)."""
    jobs = [BenchJob(str(c), tuple(pipelines), seed, bounds, threads, init, str(reports_dir or ""),
                     str(cache_dir or "")) for c in case_dirs]
    rows: list[dict] = []
    if executor is not None and executor.kind == "ray":
        from ..runtime.executors import run_jobs

        def arrived(done, total, case_rows):
            rows.extend(case_rows)
            if progress:
                progress(done, total, rows)

        run_jobs(bench_case, jobs, executor, cpus=threads, progress=arrived, failed=failed_rows)
        return rows
    if workers <= 1:
        for i, j in enumerate(jobs):
            rows += bench_case(j)
            if progress:
                progress(i + 1, len(jobs), rows)
        return rows
    from ..runtime.executors import run_local

    by_job = {}
    for done, (i, r) in enumerate(run_local(bench_case, jobs, workers, failed=failed_rows)):
        by_job[i] = r
        rows += r
        if progress:
            progress(done + 1, len(jobs), rows)
    return [row for i in sorted(by_job) for row in by_job[i]]  # the tables in case order, however they finished


def summarize(rows: list[dict], reference: str | None = "rigid") -> list[dict]:
    """Per pipeline: mean and median of each column over the cases, and, when the
    ``reference`` pipeline ran too, the mean TRE as a ratio of the reference's on the same
    cases."""
    names = list(dict.fromkeys(r["pipeline"] for r in rows if r["pipeline"] != "bound"))
    ref = {r["case"]: r for r in rows if r["pipeline"] == reference}
    out = []
    for name in names:
        sel = [r for r in rows if r["pipeline"] == name]
        s = {"pipeline": name, "cases": len(sel), "errors": sum("error" in r for r in sel),
             "low_confidence": sum(bool(r.get("low_confidence")) for r in sel)}
        for col in COLUMNS:
            vals = np.array([r.get(col, np.nan) for r in sel], dtype=float)
            s[f"{col}_mean"] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
            s[f"{col}_median"] = float(np.nanmedian(vals)) if np.isfinite(vals).any() else float("nan")
        if ref and all(r["case"] in ref for r in sel):
            # only cases where both TREs are known: a case without gt/ has none
            ok = [r for r in sel if known(r.get("tre_mean_mm")) and known(ref[r["case"]].get("tre_mean_mm"))]
            if ok:
                a = np.mean([r["tre_mean_mm"] for r in ok])
                b = np.mean([ref[r["case"]]["tre_mean_mm"] for r in ok])
                s["tre_ratio_to_" + reference] = float(a / b) if b > 0 else float("nan")
                s["cases_better_than_" + reference] = int(sum(r["tre_mean_mm"] < ref[r["case"]]["tre_mean_mm"]
                                                              for r in ok))
                s["cases_compared_to_" + reference] = len(ok)
        mem = [r["peak_mem_mb"] for r in sel if known(r.get("peak_mem_mb"))]
        s["peak_mem_mb_max"] = float(max(mem)) if mem else float("nan")
        s["dice_above_gt"] = int(sum(known(r.get("dice")) and known(r.get("gt_dice"))
                                     and r["dice"] > r["gt_dice"] + 1e-9 for r in sel))
        out.append(s)
    b = [r for r in rows if r["pipeline"] == "bound"]
    if b:
        s = {"pipeline": "bound", "cases": len(b)}
        for k in b[0]:
            if k.startswith("bound_"):
                s[f"{k}_mean"] = float(np.mean([r.get(k, np.nan) for r in b]))
        out.append(s)
    return out


def known(x) -> bool:
    """Whether ``x`` is a finite number (not None, NaN, a missing gt figure)."""
    return isinstance(x, (int, float, np.floating)) and not isinstance(x, bool) and bool(np.isfinite(x))


# (column of a summary / row, header, digits); the ground-truth ones are left out of a bench
# whose cases have no gt/ at all, and n/a where a case has none.
_SUMMARY_COLUMNS = (("dice", "Dice", 3), ("chamfer_obs_to_surface_mm", "CD obs→surf mm", 2),
                    ("chamfer_sym_visible_mm", "CD sym vis mm", 2))
_SUMMARY_GT_COLUMNS = (("gt_dice", "gt Dice", 3), ("tre_mean_mm", "TRE mm", 2), ("tre_p95_mm", "TRE p95", 2),
                       ("tre_seen_mean_mm", "TRE seen", 2), ("tre_unseen_mean_mm", "TRE unseen", 2),
                       ("tre_unseen_p95_mm", "unseen p95", 2), ("target_tre_mean_mm", "TRE targets", 2),
                       ("rre_deg", "RRE °", 2), ("rte_centre_mm", "RTE centre mm", 2))
_ROW_GT_COLUMNS = (("gt_dice", "gt Dice", 3), ("tre_mean_mm", "TRE mm", 2), ("tre_seen_mean_mm", "seen", 2),
                   ("tre_unseen_mean_mm", "unseen", 2), ("target_tre_mean_mm", "targets", 2),
                   ("rre_deg", "RRE °", 2), ("rte_centre_mm", "RTE centre mm", 2))


def cell(x, nd=2) -> str:
    """A table's cell: the number, or n/a where it is unknown."""
    return f"{x:.{nd}f}" if known(x) else "n/a"


def markdown(summary: list[dict], rows: list[dict]) -> str:
    """The summary table, then the per-case table (a failed run: its one-line error)."""
    f = cell
    has_gt = any(known(s.get("tre_mean_mm_mean")) or known(s.get("gt_dice_mean")) for s in summary) \
        or any(known(r.get("tre_mean_mm")) for r in rows)
    ref = next((k for s in summary for k in s if k.startswith("tre_ratio_to_")), None)
    cols = _SUMMARY_COLUMNS + (_SUMMARY_GT_COLUMNS if has_gt else ())
    head = ["pipeline", "cases"] + [h for _, h, _ in cols] + ["s/case (median)", "peak MB", "low conf."]
    if ref:
        head += ["TRE / " + ref.removeprefix("tre_ratio_to_"), "better cases"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summary:
        if s["pipeline"] == "bound":
            continue
        cells = [s["pipeline"] + (f" ({s['errors']} failed)" if s.get("errors") else ""), str(s["cases"])]
        cells += [f(s[f"{c}_mean"], nd) for c, _, nd in cols]
        cells += [f(s["seconds_median"], 1), f(s["peak_mem_mb_max"], 0), str(s.get("low_confidence", 0))]
        if ref:
            n = s.get(ref.replace("tre_ratio_to_", "cases_compared_to_"))
            cells += [f(s.get(ref), 3),
                      f"{s[ref.replace('tre_ratio_to_', 'cases_better_than_')]}/{n}" if n else "n/a"]
        lines.append("| " + " | ".join(cells) + " |")
    b = next((s for s in summary if s["pipeline"] == "bound"), None)
    if b:
        lines += ["", f"Information bounds (mean over {b['cases']} cases; true seen displacement extrapolated "
                      "elastically at the true pose): full 3-D TRE "
                      f"{f(b.get('bound_full_tre_mean_mm_mean'))} mm (unseen {f(b.get('bound_full_tre_unseen_mean_mm_mean'))}), "
                      f"normal-only {f(b.get('bound_normal_tre_mean_mm_mean'))} mm "
                      f"(unseen {f(b.get('bound_normal_tre_unseen_mean_mm_mean'))}). With the pose fitted too, "
                      "from the seen part's own rigid fit (what a method that starts from no pose can reach): "
                      f"full 3-D {f(b.get('bound_posefree_full_tre_mean_mm_mean'))} mm "
                      f"(RRE {f(b.get('bound_posefree_full_rre_deg_mean'))}°), "
                      f"normal-only {f(b.get('bound_posefree_normal_tre_mean_mm_mean'))} mm "
                      f"(RRE {f(b.get('bound_posefree_normal_rre_deg_mean'))}°)."]
    gt_cols = _ROW_GT_COLUMNS if has_gt else ()
    head = ["case", "deform", "pipeline", "Dice", "CD sym vis mm"] + [h for _, h, _ in gt_cols] + ["s", "low conf."]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r["pipeline"] == "bound":
            if not has_gt:
                continue
            blank = [""] * len(gt_cols)
            for label, full, normal, rre in (
                    ("bound full / normal", "bound_full_tre", "bound_normal_tre", None),
                    ("bound full / normal, pose free", "bound_posefree_full_tre", "bound_posefree_normal_tre",
                     "bound_posefree")):
                cells = [r["case"], r.get("deform", ""), label, "", ""] + blank + ["", ""]
                cells[6] = f"{f(r.get(full + '_mean_mm'))} / {f(r.get(normal + '_mean_mm'))}"
                cells[8] = f"{f(r.get(full + '_unseen_mean_mm'))} / {f(r.get(normal + '_unseen_mean_mm'))}"
                if rre:
                    cells[10] = f"{f(r.get(rre + '_full_rre_deg'))} / {f(r.get(rre + '_normal_rre_deg'))}"
                lines.append("| " + " | ".join(cells) + " |")
            continue
        if "error" in r:
            cells = [r["case"], r.get("deform", ""), r["pipeline"], f"{r.get('status', 'failed')}: "
                     + r["error"].replace("|", "\\|")] + [""] * (len(head) - 4)
        else:
            cells = [r["case"], r.get("deform", ""), r["pipeline"], f(r.get("dice"), 3),
                     f(r.get("chamfer_sym_visible_mm"))] + [f(r.get(c), nd) for c, _, nd in gt_cols] \
                + [f(r["seconds"], 1), "yes" if r.get("low_confidence") else ""]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_tables(out_dir: str | Path, rows: list[dict], summary: list[dict], header: str = "",
                 overwrite: bool = True, reports: str | Path | None = None) -> Path:
    """bench.md, bench.csv (one row per case and pipeline), bench.json and tre_vs_seen.png in
    ``out_dir``; with ``reports`` (the staging folder of :func:`report_staging`) also the
    runs' outputs under ``cases/`` and ``index.html`` linking their reports."""
    from ..io.jsonio import json_safe

    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        figures = ["tre_vs_seen.png"] if plot_tre_vs_seen(rows, tmp / "tre_vs_seen.png") else []
        if reports is not None:
            move_runs(reports, tmp)
            write_bench_index(tmp / "index.html", rows, header, figures)
        (tmp / "bench.md").write_text((header + "\n\n" if header else "") + markdown(summary, rows))
        keys = list(dict.fromkeys(k for r in rows for k in r))
        with open(tmp / "bench.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in keys})
        with open(tmp / "bench.json", "w") as f:
            json.dump(json_safe({"format": "v2r-bench/1", "summary": summary, "rows": rows}), f, indent=1)
    return Path(out_dir)


def move_runs(staging: str | Path, folder: Path) -> None:
    """The runs' outputs from the staging folder into ``folder/cases``, with the one
    plotly.min.js their reports share."""
    from ..outputs.html_report import write_plotlyjs

    src = Path(staging) / "cases"
    if src.is_dir():
        shutil.move(str(src), str(folder / "cases"))
    write_plotlyjs(folder / "plotly.min.js")


def write_bench_index(path: Path, rows: list[dict], header: str, figures: list[str]) -> None:
    """index.html: one row per case and pipeline, linking its report."""
    import html

    from ..outputs.html_report import report_link, write_index

    def f(x, nd=2):
        return "" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"

    head = ["case", "pipeline", "Dice", "TRE mean mm", "TRE unseen mm", "RRE °", "seen fraction", "s", "report"]
    out = []
    for r in rows:
        if r["pipeline"] == "bound":
            continue
        out.append([html.escape(r["case"]), html.escape(r["pipeline"]), f(r.get("dice"), 3), f(r.get("tre_mean_mm")),
                    f(r.get("tre_unseen_mean_mm")), f(r.get("rre_deg")), f(r.get("seen_vertex_fraction"), 3),
                    f(r.get("seconds"), 1),
                    report_link(r["report"], "report") if r.get("report") else html.escape(r.get("error", ""))])
    intro = html.escape(header.replace("# v2r bench", "").replace("`", "").strip())
    write_index(path, "v2r bench", intro, head, out, figures, ["bench.md", "bench.csv", "bench.json"])


def plot_tre_vs_seen(rows: list[dict], path: Path) -> bool:
    """tre_vs_seen.png: per case, the mean TRE (left) and its ratio to the rigid seed's (right,
    when the rigid pipeline ran) against the fraction of the liver's vertices that some view
    sees, one colour per pipeline. Does the fit gain more where more is seen? False (and no
    file) without ground truth."""
    runs = [r for r in rows if r["pipeline"] != "bound" and r.get("tre_mean_mm") is not None
            and r.get("seen_vertex_fraction") is not None and "error" not in r]
    if not runs:
        return False
    from ..outputs.plot import agg_figure

    names = list(dict.fromkeys(r["pipeline"] for r in runs))
    rigid = {r["case"]: r["tre_mean_mm"] for r in runs if r["pipeline"] == "rigid"}
    panels = 2 if rigid and len(names) > 1 else 1
    fig, axes = agg_figure(1, panels, figsize=(6.2 * panels, 4.4))
    for i, name in enumerate(names):
        sel = [r for r in runs if r["pipeline"] == name]
        x = np.array([100 * r["seen_vertex_fraction"] for r in sel])
        axes[0, 0].scatter(x, [r["tre_mean_mm"] for r in sel], s=22, color=f"C{i}", alpha=0.75, label=name)
        if panels == 2 and name != "rigid":
            keep = [(xx, r["tre_mean_mm"] / rigid[r["case"]]) for xx, r in zip(x, sel) if rigid.get(r["case"])]
            if keep:
                xs, ys = np.array(keep).T
                axes[0, 1].scatter(xs, ys, s=22, color=f"C{i}", alpha=0.75, label=name)
    axes[0, 0].set_xlabel("seen vertices (% of the liver)")
    axes[0, 0].set_ylabel("TRE mean (mm)")
    axes[0, 0].set_title("TRE against how much of the liver is seen", fontsize=10)
    axes[0, 0].legend(fontsize=7)
    if panels == 2:
        axes[0, 1].axhline(1.0, color="0.5", lw=1, ls="--")
        axes[0, 1].set_xlabel("seen vertices (% of the liver)")
        axes[0, 1].set_ylabel("TRE / TRE of the rigid seed")
        axes[0, 1].set_title("gain over the rigid seed (below 1: better)", fontsize=10)
        axes[0, 1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True
