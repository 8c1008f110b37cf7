"""``v2r compare``: TTO, amortized and amortized+tto on the same cases, one table and plots.

Each (case, method) runs in a fresh process by default, so its seconds and peak memory
are its own: the process imports v2r, loads the case (and the network, as a deployment
would once), and only the registration itself is timed. Metrics come from
:func:`v2r.evaluation.metrics.evaluate` on the registered mesh: ray-cast Dice, Chamfer, and with
ground truth TRE (all, seen, unseen; mean and 95th percentile) and RRE / RTE, so a wrong
pose cannot hide behind a good Dice.

Outputs (written atomically): ``results.csv`` and ``results.json`` (one row per case and
method), ``table.md`` (the summary per method and every row), ``boxplots.png`` (one box
per method and metric some case has), ``time_vs_accuracy.png``, every run's
``v2r register`` outputs under ``cases/<case>/<method>/`` and ``index.html`` linking their
``report.html``. Lengths in mm, angles in degrees.
"""

from __future__ import annotations

import dataclasses

import math
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bench import _rss_mb, cell, failed_row, find_cases, known, move_runs, report_staging, write_run_outputs
from ..errors import InputError
from ..io.jsonio import json_safe, write_json
from ..modes import compared, get as get_mode

# A registration whose rotation is this far off is a gross failure, whatever its Dice.
GROSS_RRE_DEG = 10.0

# (key, label, unit) of the figures in the summary, in order.
FIGURES = (
    ("dice", "Dice", ""), ("chamfer_sym_visible_mm", "CD sym. visible", "mm"),
    ("chamfer_obs_to_surface_mm", "CD obs→surface", "mm"),
    ("tre_mean_mm", "TRE mean", "mm"), ("tre_p95_mm", "TRE p95", "mm"),
    ("tre_seen_mean_mm", "TRE seen mean", "mm"), ("tre_seen_p95_mm", "TRE seen p95", "mm"),
    ("tre_unseen_mean_mm", "TRE unseen mean", "mm"), ("tre_unseen_p95_mm", "TRE unseen p95", "mm"),
    ("rre_deg", "RRE", "°"), ("rte_centre_mm", "RTE@centre", "mm"),
    ("seconds", "s / case", "s"), ("peak_rss_mb", "peak RSS", "MB"),
)


@dataclass(frozen=True)
class CompareSettings:
    """methods: which modes to run (of ``v2r.modes.compared()``; ``rigid`` is the FPFH rigid seed alone). seed: the registrations' seed. checkpoint: the
    amortized network ("" = the shipped one). threads: torch threads in each run. isolate:
    one fresh process per (case, method) (honest seconds and memory) or all in this one.
    cache: the patient cache (``v2r prepare``) where the amortized modes look for a case's
    patient network ("" = the default one: ``$V2R_CACHE``, else ``~/.cache/v2r``)."""

    methods: tuple[str, ...] = field(default_factory=lambda: default_methods())
    seed: int = 0
    checkpoint: str = ""
    threads: int = 1
    isolate: bool = True
    cache: str = ""

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "seed": "[0, 4294967295]", "threads": "[1, 256]"
    }

    def __post_init__(self):
        bad = [m for m in self.methods if m not in compared()]
        if bad or not self.methods:
            raise ValueError(f"unknown method {bad[0] if bad else '(none)'!r}; choose from {', '.join(compared())}")


def default_methods() -> tuple[str, ...]:
    """The modes a comparison runs when none are named (``Mode.compared == "default"``)."""
    return compared("default")


def _settings(method: str, checkpoint: str):
    """The shipped pipeline of mode ``method`` (``tto`` for TTO, from the FPFH seed)."""
    from ..pipeline import load_pipeline, pipeline_for_mode, with_overrides

    checkpoint = checkpoint if checkpoint and "amortized" in get_mode(method).sections else None
    return with_overrides(load_pipeline(pipeline_for_mode(method)), checkpoint=checkpoint)


PATIENT_LABEL = " (patient network)"


def patient_network_held(case_dir: str | Path, cache_dir: str = "") -> bool:
    """Whether the patient cache at ``cache_dir`` ("" = the default one) holds a patient
    network for this case's preop."""
    from ..io import cache
    from ..amortized.patient_store import INDEX, _preop_parts
    from ..io.case import load_case

    store, _ = cache.open_store(cache_dir or None)
    if store is None:
        return False
    preop = load_case(case_dir).preop
    with cache.use(store):
        return cache.held(INDEX, _preop_parts(preop.vertices, preop.faces))


def run_one(case_dir: str, method: str, seed: int = 0, checkpoint: str = "", threads: int = 1,
            reports_dir: str = "", network: str = "", cache_dir: str = "") -> dict:
    """Register one case with one method; its row of the comparison (JSON-ready). With
    ``reports_dir`` the run's outputs are written there too (after the clock stops).
    network: the amortized modes' ``[amortized] network`` ("" the pipeline's; ``patient``
    reads the patient cache at ``cache_dir``, "" the default one, and the row's method says so)."""
    if network:
        from ..io import cache

        store, _ = cache.open_store(cache_dir or None)
        with cache.use(store):
            return run_one(case_dir, method + (PATIENT_LABEL if network == "patient" else ""), seed, checkpoint,
                           threads, reports_dir)
    import torch

    from ..io.case import load_case
    from .metrics import evaluate

    torch.set_num_threads(threads)
    case = load_case(case_dir)
    from .metrics import tre
    from ..pipeline import preflight, register

    settings = _settings(method.removesuffix(PATIENT_LABEL), checkpoint)
    if method.endswith(PATIENT_LABEL):
        settings = dataclasses.replace(settings, amortized=dataclasses.replace(settings.amortized, network="patient"))
    elif "amortized" in get_mode(method).sections:
        settings = dataclasses.replace(settings, amortized=dataclasses.replace(settings.amortized, network="shipped"))
    preflight(settings)  # what a mode loads beyond the case (the network) once per deployment, not per case
    rss0 = _rss_mb()
    t = time.perf_counter()
    reg = register(case, settings, seed)
    seconds = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    m = evaluate(case, reg.warped_vertices, reg.transform)
    row = {"case": Path(case_dir).name, "method": method, "seconds": seconds, "peak_rss_mb": peak,
           "rss_before_mb": rss0, "low_confidence": bool(reg.low_confidence), "threads": threads}
    for key, _, _ in FIGURES:
        if key in m:
            row[key] = m[key]
    row["gt_dice"] = m.get("gt_dice")
    row["seed_source"] = seed_source(reg.extra)
    if case.gt is not None:
        # The TRE of the mode's own rigid pose: what its deformation adds is measured against it.
        row["seed_tre_mean_mm"] = tre(reg.rigid_vertices, case.gt.deformed)["tre_mean_mm"]
    if reports_dir:
        row["report"] = write_run_outputs(reports_dir, case, reg, settings, seed)
    return row


def seed_source(extra: dict) -> str:
    """Where a registration's rigid seed came from, for a table: "fpfh" (the non-amortized
    modes), "network" (the network's seed, unchecked), "agree" (the network's, the FPFH seed
    within a few degrees), "fallback" (the FPFH seed: the network's was doubtful), or
    "disagree→network" / "disagree→fpfh" / "disagree→unresolved" (the data settled a
    disagreement, or could not; :func:`v2r.amortized.register.check_against_fpfh`)."""
    rec = (extra.get("amortized") or {}).get("seed")
    if "amortized" not in extra:
        return "fpfh"
    if not rec:  # a result written before the seed was checked
        return "fallback" if extra["amortized"].get("fallback") else "network"
    if rec.get("source") == "fallback":
        return "fallback"
    if rec.get("disagreement"):
        return f"disagree→{rec['disagreement']}"
    return "agree" if rec.get("checked") and rec.get("agree") else "network"


@dataclass(frozen=True)
class CompareJob:
    """One run: a case, a method and the settings of :func:`run_one`."""

    case_dir: str
    method: str
    seed: int = 0
    checkpoint: str = ""
    threads: int = 1
    reports_dir: str = ""
    network: str = ""
    cache_dir: str = ""


def _run_job(job: CompareJob) -> dict:
    """:func:`run_one`, or its failure as a row: one case does not stop the comparison."""
    t = time.perf_counter()
    try:
        return run_one(job.case_dir, job.method, job.seed, job.checkpoint, job.threads, job.reports_dir, job.network,
                       job.cache_dir)
    except Exception as e:  # noqa: BLE001 - the row says what went wrong; the other runs go on
        return _failed(job, e, time.perf_counter() - t)


def _failed(job: CompareJob, e: BaseException, seconds: float = 0.0) -> dict:
    label = job.method + (PATIENT_LABEL if job.network == "patient" else "")
    return failed_row({"case": Path(job.case_dir).name, "method": label}, e, seconds)


# What a compare folder holds: replaced by the next compare only when it holds nothing else.
OUTPUT_NAMES = ("results.csv", "table.md", "boxplots.png", "time_vs_accuracy.png", "index.html", "plotly.min.js",
                "cases")


def default_out(cases_dir: str | Path) -> Path:
    return Path(cases_dir) / "v2r-compare"


def out_rules(cases_dir: str | Path, cases: list[Path], overwrite: bool = False) -> dict:
    """The output rules of ``v2r compare`` (:func:`v2r.io.outdir.claim`'s keywords): not the
    cases folder or a case nor inside one, except the documented ``CASES_DIR/v2r-compare``;
    an earlier comparison is replaced, anything else only with ``overwrite``."""
    from ..io.outdir import own_output

    return {"inputs": (cases_dir, *cases), "overwrite": overwrite, "allowed_inside": default_out(cases_dir),
            "replaceable": own_output("compare", "results.json", OUTPUT_NAMES)}


def compare(cases_dir: str | Path, out_dir: str | Path, settings: CompareSettings = CompareSettings(),
            progress=None, overwrite: bool = False, executor=None) -> dict:
    """Run every method on every case of ``cases_dir`` and write the outputs to ``out_dir``.

    progress(done, total, row) after each run (a failed run's row has its ``error``). executor: None or a
    :class:`v2r.runtime.executors.ExecutorSettings`; of kind "ray", each run is a Ray task asking
    for ``settings.threads`` CPUs (in a fresh worker process when ``settings.isolate``).
    Returns {"rows": [...], "summary": {...}}.
    """
    from ..io.outdir import check

    cases = find_cases(cases_dir)
    out_dir = check(out_dir, **out_rules(cases_dir, cases, overwrite))
    from ..pipeline import preflight

    for m in settings.methods:  # a bad checkpoint fails now, not after the TTO runs
        if get_mode(m).load is not None:
            preflight(_settings(m, settings.checkpoint))
    with report_staging(out_dir) as staging:
        return _compare(cases_dir, cases, out_dir, settings, progress, staging, executor)


def _compare(cases_dir, cases, out_dir: Path, settings: CompareSettings, progress, staging: Path,
             executor=None) -> dict:
    from ..io.atomic import atomic_dir

    jobs = [CompareJob(str(c), m, settings.seed, settings.checkpoint, settings.threads, str(staging))
            for c in cases for m in settings.methods]
    # both networks where the patient cache holds a patient network for a case's preop
    amortized = [m for m in settings.methods if "amortized" in get_mode(m).sections]
    held = {str(c) for c in cases if amortized and patient_network_held(c, settings.cache)}
    jobs += [CompareJob(str(c), m, settings.seed, settings.checkpoint, settings.threads, str(staging), "patient",
                        settings.cache)
             for c in cases if str(c) in held for m in amortized]
    labels = tuple(settings.methods) + tuple(m + PATIENT_LABEL for m in amortized if held)
    rows = []
    if executor is not None and executor.kind == "ray":
        from ..runtime.executors import run_jobs

        rows = run_jobs(_run_job, jobs, executor, cpus=settings.threads, fresh_process=settings.isolate,
                        progress=progress and (lambda k, n, row: progress(k, n, row)), failed=_failed)
    elif settings.isolate:
        import multiprocessing as mp

        from ..runtime.executors import run_local

        # A fresh interpreter per run: its peak memory and timings are its own, and its native crash
        # is its own failed row
        for k, (_, row) in enumerate(run_local(_run_job, jobs, failed=_failed, fresh=True,
                                               context=mp.get_context("spawn"))):
            rows.append(row)
            if progress:
                progress(k + 1, len(jobs), rows[-1])
    else:
        for k, job in enumerate(jobs):
            rows.append(_run_job(job))
            if progress:
                progress(k + 1, len(jobs), rows[-1])
    summary = summarise(rows, labels)
    result = {"format": "v2r-compare/1", "cases_dir": str(cases_dir), "settings": settings.__dict__,
              "executor": dataclasses.asdict(executor) if executor is not None else {"kind": "local"},
              "isolated": settings.isolate, "rows": rows, "summary": summary}
    with atomic_dir(out_dir, overwrite=True) as tmp:
        write_json(tmp / "results.json", json_safe(result))
        write_csv(rows, tmp / "results.csv")
        (tmp / "table.md").write_text(markdown_table(summary, rows, settings))
        plot_boxes(rows, labels, tmp / "boxplots.png")
        plot_time_accuracy(rows, labels, tmp / "time_vs_accuracy.png")
        move_runs(staging, tmp)
        write_compare_index(tmp / "index.html", rows, settings)
    return result


def write_compare_index(path: Path, rows: list[dict], settings: CompareSettings) -> None:
    """index.html: one row per case and method, linking its report, beside the tables and plots."""
    import html

    from ..outputs.html_report import report_link, write_index

    head = ["case", "method", "seed", "Dice", "CD vis (mm)", "TRE mean (mm)", "TRE unseen (mm)", "RRE (°)", "s",
            "report"]
    out = [[html.escape(r["case"]), html.escape(r["method"]), html.escape(r.get("seed_source", "n/a")),
            cell(r.get("dice"), 3),
            cell(r.get("chamfer_sym_visible_mm")), cell(r.get("tre_mean_mm")), cell(r.get("tre_unseen_mean_mm")),
            cell(r.get("rre_deg")), cell(r.get("seconds")), report_link(r["report"], "report") if r.get("report")
            else html.escape(r.get("error", ""))]
           for r in rows]
    write_index(path, "v2r compare", f"methods {html.escape(', '.join(settings.methods))}, seed {settings.seed}, "
                f"torch threads {settings.threads}. Lengths in mm.", head, out,
                ["boxplots.png", "time_vs_accuracy.png"], ["table.md", "results.csv", "results.json"])


def summarise(rows: list[dict], methods) -> dict:
    """Per method: n, the mean and median of every figure over cases, and gross failures
    (RRE > GROSS_RRE_DEG)."""
    out = {}
    for m in methods:
        rs = [r for r in rows if r["method"] == m]
        d = {"n": len(rs)}
        for key, _, _ in FIGURES:
            v = np.array([r.get(key, np.nan) for r in rs], dtype=float)
            v = v[np.isfinite(v)]
            d[key] = {"mean": float(v.mean()) if len(v) else float("nan"),
                      "median": float(np.median(v)) if len(v) else float("nan")}
        d["failed"] = sum("error" in r for r in rs)
        # a gross failure is known only where the RRE is (cases with gt/): None when none is
        scored = [r for r in rs if known(r.get("rre_deg"))]
        d["rre_known"] = len(scored)
        d["gross_failures"] = sum(r["rre_deg"] > GROSS_RRE_DEG for r in scored) if scored else None
        d["low_confidence"] = int(sum(bool(r.get("low_confidence")) for r in rs))
        d["unflagged_gross_failures"] = sum(r["rre_deg"] > GROSS_RRE_DEG and not r.get("low_confidence")
                                            for r in scored) if scored else None
        d["seed_sources"] = {k: sum(r.get("seed_source") == k for r in rs)
                             for k in sorted({r.get("seed_source") for r in rs if r.get("seed_source")})}
        v = np.array([r.get("seed_tre_mean_mm", np.nan) for r in rs], dtype=float)
        d["seed_tre_mean_mm"] = {"mean": float(np.nanmean(v)) if np.isfinite(v).any() else float("nan"),
                                 "median": float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan")}
        out[m] = d
    return out


def write_csv(rows: list[dict], path: Path) -> None:
    keys = ["case", "method"] + sorted({k for r in rows for k in r} - {"case", "method"})
    with open(path, "w") as f:
        f.write(",".join(keys) + "\n")
        for r in rows:
            f.write(",".join("" if r.get(k) is None else str(r.get(k)) for k in keys) + "\n")


# Figures that need ground truth: left out of a table with no gt/ in any case.
GT_FIGURES = ("tre_mean_mm", "tre_p95_mm", "tre_seen_mean_mm", "tre_seen_p95_mm", "tre_unseen_mean_mm",
              "tre_unseen_p95_mm", "rre_deg", "rte_centre_mm")


def _count(n, known: int, of: int) -> str:
    """A count known over ``known`` of ``of`` runs: n/a (none known), or "n of known" when partial."""
    return "n/a" if n is None else str(n) if known == of else f"{n} of {known}"


def markdown_table(summary: dict, rows: list[dict], settings: CompareSettings) -> str:
    """The summary (mean over cases, median in brackets) and every row, as Markdown."""
    has_gt = any(known(r.get(k)) for r in rows for k in GT_FIGURES)
    figures = [f for f in FIGURES if has_gt or f[0] not in GT_FIGURES]
    head = (["method", "n", "failed", "low conf."] + (["gross (RRE > 10°)", "unflagged gross"] if has_gt else [])
            + [f"{lab}{' (' + u + ')' if u else ''}" for _, lab, u in figures]
            + (["seed's TRE mean (mm)"] if has_gt else []) + ["seeds"])
    lines = [f"Mean over cases [median]; {'one process per run' if settings.isolate else 'one process for all runs'}"
             f", torch threads {settings.threads}, seed {settings.seed}. Dice is ray-cast; CD = Chamfer; "
             + ("TRE per vertex against gt/ (seen: vertices some view sees inside its mask); n/a: no gt/."
                if has_gt else "no case has gt/: no TRE, RRE or gross-error count."), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, d in summary.items():
        cells = [m, str(d["n"]), str(d.get("failed", 0)), str(d["low_confidence"])]
        if has_gt:
            ok = d["n"] - d.get("failed", 0)
            cells += [_count(d["gross_failures"], d.get("rre_known", ok), ok),
                      _count(d["unflagged_gross_failures"], d.get("rre_known", ok), ok)]
        for key, _, _ in figures:
            digits = 3 if key == "dice" else 0 if key == "peak_rss_mb" else 2
            cells.append(f"{cell(d[key]['mean'], digits)} [{cell(d[key]['median'], digits)}]")
        st = d["seed_tre_mean_mm"]
        cells += ([f"{cell(st['mean'])} [{cell(st['median'])}]"] if has_gt else []) + \
            [", ".join(f"{k} {n}" for k, n in d["seed_sources"].items()) or "n/a"]
        lines.append("| " + " | ".join(cells) + " |")
    row_head = ["case", "method", "seed", "low conf.", "Dice", "CD vis (mm)"] + \
        (["TRE mean (mm)", "TRE p95 (mm)", "TRE unseen (mm)", "seed's TRE (mm)", "RRE (°)"] if has_gt else []) + \
        ["s", "peak MB"]
    lines += ["", "Per case (seed: where the rigid seed came from, `v2r.evaluation.compare.seed_source`; low conf.: "
              "the result is flagged low-confidence):", "",
              "| " + " | ".join(row_head) + " |", "|" + "---|" * len(row_head)]
    for r in rows:
        if "error" in r:
            cells = [r["case"], r["method"], f"{r.get('status', 'failed')}: " + r["error"].replace("|", "\\|")]
            cells += [""] * (len(row_head) - len(cells))
        else:
            cells = [r["case"], r["method"], r.get("seed_source", "n/a"), "yes" if r.get("low_confidence") else "no",
                     cell(r.get("dice"), 3), cell(r.get("chamfer_sym_visible_mm"))]
            if has_gt:
                cells += [cell(r.get(k)) for k in ("tre_mean_mm", "tre_p95_mm", "tre_unseen_mean_mm",
                                                   "seed_tre_mean_mm", "rre_deg")]
            cells += [cell(r.get("seconds")), cell(r.get("peak_rss_mb"), 0)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_boxes(rows: list[dict], methods, path: Path) -> list[str]:
    """boxplots.png: one panel per figure that some row has, one box per method. Returns the
    keys of the panels drawn."""
    from ..outputs.plot import agg_figure

    # Only the figures some case has: without ground truth there is no TRE or RRE to draw.
    keys = [f for f in FIGURES if f[0] not in ("chamfer_obs_to_surface_mm", "rte_centre_mm", "tre_seen_p95_mm",
                                               "tre_unseen_p95_mm")
            and any(r.get(f[0]) is not None and np.isfinite(r[f[0]]) for r in rows)]
    cols = min(5, max(len(keys), 1))
    n_rows = math.ceil(len(keys) / cols)
    fig, axes = agg_figure(n_rows, cols, figsize=(3.2 * cols, 3.0 * n_rows))
    for ax, (key, label, unit) in zip(axes.flat, keys):
        data = [[r[key] for r in rows if r["method"] == m and r.get(key) is not None and np.isfinite(r[key])]
                for m in methods]
        if any(data):
            ax.boxplot([d if d else [np.nan] for d in data], showmeans=True)
            ax.set_xticks(range(1, len(methods) + 1), methods, rotation=20, fontsize=8)
        ax.set_title(f"{label}{' (' + unit + ')' if unit else ''}", fontsize=9)
        if key in ("seconds", "rre_deg"):
            ax.set_yscale("log")
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return [k for k, _, _ in keys]


def plot_time_accuracy(rows: list[dict], methods, path: Path) -> None:
    """Seconds per case against TRE mean (or Dice without ground truth), one colour per method."""
    from ..outputs.plot import agg_figure

    key = "tre_mean_mm" if any(r.get("tre_mean_mm") is not None for r in rows) else "dice"
    fig, axes = agg_figure(figsize=(6, 4.2))
    ax = axes[0, 0]
    for i, m in enumerate(methods):
        pts = [(r["seconds"], r[key]) for r in rows if r["method"] == m and r.get(key) is not None]
        if not pts:
            continue
        x, y = np.array(pts).T
        ax.scatter(x, y, color=f"C{i}", alpha=0.5, s=18, label=m)
        ax.scatter([np.median(x)], [np.median(y)], color=f"C{i}", s=120, marker="*", edgecolor="k")
    ax.set_xscale("log")
    ax.set_xlabel("seconds per case (log)")
    ax.set_ylabel("TRE mean (mm)" if key == "tre_mean_mm" else "Dice")
    ax.set_title("time vs accuracy (stars: medians)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
