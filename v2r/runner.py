"""Running registrations: one case, or a batch in one process, under a frozen :class:`RunContext`.

``v2r register`` parses its options into a :class:`RunContext` and calls :func:`register_one`
or :func:`register_batch`; everything else is here. A single case's rigid seed runs in a
forked child while torch is imported, and that child then serves the outputs' ray casts. A
batch overlaps its cases: while case i is fitted, case i + 1 is loaded and its seed runs in
a child, and case i - 1's outputs are written in another; each case's lines print as one
block when its outputs are in, in the cases' order. Lengths in mm, times in s.

Lines go through ``echo(line, err)``: progress and warnings to stderr, summaries to stdout.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from .errors import InputError


def echo(line: str, err: bool = False) -> None:
    """One line to stderr (``err``) or stdout, flushed: a batch's blocks interleave with its children's."""
    stream = sys.stderr if err else sys.stdout
    stream.write(line + "\n")
    stream.flush()


@dataclass(frozen=True)
class RunContext:
    """What every case of a run shares. settings: the pipeline (:class:`v2r.pipeline.PipelineSettings`);
    seed: the random seed; overwrite: replace an output folder that holds more than a previous
    result; quiet: no progress lines and no summary; store: the patient cache
    (:func:`v2r.io.cache.open_store`); threads: torch threads, 0 = the free cores as each case
    starts; device: where the amortized network runs (None: the CPU, torch not imported for it);
    init: a start pose (:class:`v2r.geometry.transform.Similarity`, preop -> world, mm) in place
    of the global rigid search; notes: the run's own warnings (an unusable patient cache), added
    to every case's."""

    settings: Any
    seed: int = 0
    overwrite: bool = False
    quiet: bool = False
    store: Any = None
    threads: int = 0
    device: Any = None
    init: Any = None
    notes: tuple[str, ...] = ()


class BatchResult(NamedTuple):
    """A batch's rows (one per case: case, status, seconds, dice, tre_mean_mm, out) and its exit
    status (:func:`batch_code`)."""

    rows: list[dict]
    code: int


def register_one(case_dir: Path, out_dir: Path, ctx: RunContext, t0: float) -> tuple[dict, bool]:
    """Load, register and write one case, printing its progress, warnings and summary:
    (result.json's dict, low confidence). t0: when the command started (``time.perf_counter``),
    so that ``timings_s`` adds up to the total printed."""
    claim_outputs([case_dir], [out_dir], ctx.overwrite)
    return _register_case(case_dir, out_dir, ctx, t0)


def claim_outputs(case_dirs: list[Path], outs: list[Path], overwrite: bool) -> None:
    """Every output folder checked and held for the run (:func:`v2r.outputs.report.claim_out_dir`),
    before any work: a bad one stops the run with its one line, and nothing checks it again."""
    from .outputs.report import claim_out_dir

    for case_dir, out_dir in zip(case_dirs, outs):
        claim_out_dir(out_dir, case_dir, overwrite)


def register_batch(case_dirs: list[Path], outs: list[Path], ctx: RunContext, t0: float,
                   strict: bool = False) -> BatchResult:
    """Every case registered in turn, each to its own folder; a case that fails is its row and
    the others go on. strict: a low-confidence result makes the exit status 3."""
    import time

    claim_outputs(case_dirs, outs, ctx.overwrite)
    rows = []
    following = {}  # the next case, loaded and its seed started while this one is fitted
    behind = None  # the case before, its outputs written in a forked child beside this fit

    def settle():
        """Take in the case whose outputs are being written behind: its lines and its row."""
        nonlocal behind
        if behind is not None:
            (k, case_dir, out_dir, t, lines), done = behind
            behind = None
            rows.append(_batch_case(case_dir, out_dir, t, lines, k, len(case_dirs), ctx.quiet, done))

    try:
        for i, (case_dir, out_dir) in enumerate(zip(case_dirs, outs)):
            t = time.perf_counter()
            mine = following.pop(i, None)
            lines: list[tuple[str, bool]] = []

            def start_next(i=i) -> int:
                """The next case loaded and its seed started: 1 if that runs in a child beside."""
                if i + 1 == len(case_dirs):
                    return 0
                following[i + 1] = nxt = _load_ahead(case_dirs[i + 1], ctx.settings, ctx.seed, ctx.init, beside=True,
                                                     ours=int(behind is not None))
                return int(not isinstance(nxt, Exception) and nxt[2].forked)
            try:
                done = _register_case(case_dir, out_dir, ctx, t, loaded=mine, after_seed=start_next, lines=lines,
                                     behind=behind is not None)
            except Exception as e:  # noqa: BLE001 - the case's own row comes after the case before's
                done = e
            settle()
            if isinstance(done, Exception):
                rows.append(_batch_case(case_dir, out_dir, t, lines, i, len(case_dirs), ctx.quiet, done))
            else:
                behind = ((i, case_dir, out_dir, t, lines), done)
        settle()
    finally:  # a batch left early leaves no seed behind, and lets the outputs under way finish
        for pending in following.values():
            if not isinstance(pending, Exception):
                pending[2].cancel()
        if behind is not None:
            behind[1].wait()
    for line in batch_summary(rows, time.perf_counter() - t0):
        echo(line)
    return BatchResult(rows, batch_code([r["status"] for r in rows], strict))


class StageProgress:
    """Progress on stderr: one line per finished stage ``(stage, seconds)``, and a bar that
    redraws in place for a long stage reporting ``(stage, loss, fraction=...)``.
    buffer: a list that keeps the lines instead, as (line, to stderr), for a batch's case to
    print as one block when it is done (no bars then)."""

    def __init__(self, quiet: bool, buffer: list | None = None):
        self.quiet, self.buffer, self.live, self.last = quiet, buffer, False, -1

    def echo(self, line: str, summary: bool = False):
        """A line of the case's report: a summary line to stdout, anything else to stderr."""
        if self.buffer is not None:
            self.buffer.append((line, not summary))
        else:
            echo(line, err=not summary)

    def __call__(self, stage: str, value: float, fraction: float | None = None):
        from .runtime.interrupt import check_interrupted

        check_interrupted()  # between stages: an interruption a library swallowed stops the run here
        if self.quiet:
            return
        if fraction is None:
            self.close()
            self.echo(f"v2r register: {stage:<12s} {value:6.2f} s")
            return
        if self.buffer is not None:
            return
        n = int(round(24 * min(max(fraction, 0.0), 1.0)))
        line = f"v2r register: [{'#' * n}{'.' * (24 - n)}] {stage:<14s} loss {value:9.4f}"
        if sys.stderr.isatty():
            sys.stderr.write("\r" + line)
            sys.stderr.flush()
            self.live = True
        elif n != self.last:
            # A log file gets one line per 1/24 of the stage, not one per iteration.
            echo(line, err=True)
        self.last = n

    def close(self):
        if self.live:
            sys.stderr.write("\n")
            self.live = False



def batch_code(statuses, strict: bool = False) -> int:
    """The exit status of a command over many cases (register, bench, compare): 2 some case
    had bad input, 1 some case failed otherwise, 3 with --strict some result has low
    confidence, 0 every case ran. The tables and the other cases' outputs are written."""
    statuses = list(statuses)
    return 2 if "bad input" in statuses else 1 if "failed" in statuses else \
        3 if strict and "low confidence" in statuses else 0


def _batch_case(case_dir: Path, out_dir: Path, t: float, lines: list[tuple[str, bool]], i: int, n: int, quiet: bool,
                done) -> dict:
    """A batch's case, finished: its outputs taken in (``done``: the :class:`v2r.runtime.ahead.Ahead`
    writing them, or the exception that stopped the case), its lines printed as one block, its
    summary row returned."""
    import time

    end = time.perf_counter()
    try:
        if isinstance(done, Exception):
            raise done
        written = done.result()
        lines += written.lines
        result, status, end = written.result, "low confidence" if written.low else "ok", written.finished
    except InputError as e:
        result, status = None, "bad input"
        lines.append((f"error: {e}", True))
    except Exception as e:  # noqa: BLE001 - one failing case must not stop the others
        result, status = None, "failed"
        lines.append((f"error: {case_dir}: {type(e).__name__}: {e}", True))
    if not quiet:
        echo(f"v2r register: [{i + 1}/{n}] {case_dir}", err=True)
    for line, err in lines:  # progress and warnings to stderr, the summary to stdout, as for one case
        echo(line, err=err)
    return _batch_row(case_dir, out_dir, status, end - t, result)


def out_dirs(case_dirs: list[Path], out: Path | None) -> list[Path]:
    """Each case's output folder: CASE/v2r-out, or --out for one case, or OUT/<case name> for several."""
    from .outputs.report import default_out_dir

    if len(case_dirs) == 1:
        return [out if out is not None else default_out_dir(case_dirs[0])]
    if out is None:
        return [default_out_dir(c) for c in case_dirs]
    names = [Path(c).resolve().name for c in case_dirs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(out, f"several cases are named {twice[0]!r}: their outputs would share "
                              f"{out / twice[0]} (give each its default CASE/v2r-out by leaving out --out)")
    return [out / n for n in names]


def _load_ahead(case_dir: Path, settings, seed: int, init, beside: bool = False, ours: int = 0,
                serve: bool = False):
    """A case loaded and its rigid seed started (:func:`v2r.pipeline.seed_ahead`; ``beside``:
    a batch's next case, beside the fit of the case before; ``ours``: children of this process
    running now, e.g. the outputs of the case before that, which the free cores count as busy;
    ``serve``: the seed's child then serves the outputs' ray casts, :func:`v2r.outputs.report.figures`):
    (seconds, case, the seed's Ahead), or the load's error, kept for the case's own turn."""
    import time

    from .io.case import load_case
    from .pipeline import seed_ahead
    from .runtime.threads import free_cores, usable_cores

    t = time.perf_counter()
    try:
        case = load_case(case_dir)
    except Exception as e:  # noqa: BLE001 - the error belongs to that case, not to this one
        return e
    cores = min(free_cores() + ours, usable_cores())
    return time.perf_counter() - t, case, seed_ahead(case, settings, seed, init, cores=cores, beside=beside,
                                                     serve=_figures_of(case) if serve else None,
                                                     imports=_output_modules())


def _output_modules() -> tuple[str, ...]:
    from .outputs.report import MODULES

    return MODULES


def _figures_of(case):
    """What a seed's child serves: :func:`v2r.outputs.report.figures` of ``case`` at a pose, reusing
    the reference figures the child scored with the seed, and those seed metrics (None when
    the seed was not scored: served here, or a mode that does not deform)."""
    def serve(seeded, warped, transform):
        from .outputs.report import figures

        return (*figures(case, warped, transform, seeded.metrics), seeded.metrics)
    return serve


def _register_case(case_dir: Path, out_dir: Path, ctx: RunContext, t0: float, loaded=None, after_seed=None,
                  lines=None, behind: bool = False):
    """Load, register and write one case; prints its progress, warnings and summary, and
    returns (result dict, low confidence).

    In a batch (``lines`` given) the case's lines go there instead of the terminal, and its
    outputs are written in a forked child (:mod:`v2r.runtime.ahead`) while the next case is fitted:
    it returns the child's :class:`v2r.runtime.ahead.Ahead`, whose result is a :class:`_Written`
    (its memory items of the patient cache taken in by ``result()``). loaded: :func:`_load_ahead`'s answer for this case;
    after_seed: called once this case's seed is in, before its fit (the batch starts the
    next case's seed there); behind: the case before still writes its outputs beside this one.
    """
    import dataclasses
    import time

    from .runtime import ahead
    from .io import cache as patient_cache
    from .runtime.device import use as on_device
    from .pipeline import ask_checked, import_fit, register as run
    from .runtime.threads import torch_threads

    settings, threads = ctx.settings, ctx.threads
    progress = StageProgress(ctx.quiet, lines)
    with patient_cache.use(ctx.store):
        if loaded is None:  # the seed runs in a forked child while torch is imported here
            loaded = _load_ahead(case_dir, settings, ctx.seed, ctx.init, serve=lines is None)
        if isinstance(loaded, Exception):
            raise loaded
        seconds, case, early = loaded
        # before the case's load: the settings, the network's preflight, the output checks
        setup = time.perf_counter() - t0 - seconds if lines is None else None
        progress("load", seconds)
        with early:  # a single case's seed child lives on to serve the outputs' ray casts
            t = time.perf_counter()
            import_fit(settings, case, _output_modules())
            early.wait()  # before the free cores are counted: the child would be one
            waited = time.perf_counter() - t
            beside = int(behind) + (after_seed() if after_seed is not None else 0)
            # what runs beside in our own children holds a core each: a pool wider than what is
            # left waits at every parallel op (README, Threads)
            fit_threads = max(threads - beside, 1) if threads else 0
            with torch_threads(fit_threads) as n_threads, on_device(ctx.device):
                reg = run(case, settings, ctx.seed, progress, rigid=early.result, init=ctx.init,
                          checked=ask_checked(early) if early.serve is not None else None)
            reg = dataclasses.replace(reg, timings=_run_timings(reg.timings, setup, seconds, waited, early.forked))
            stored = patient_cache.not_stored(reg.extra.get("cache", {}).get("items", {}))
            if ctx.notes or stored:
                reg = dataclasses.replace(reg, warnings=(*reg.warnings, *ctx.notes, *stored))
            reg.extra["device"] = str(ctx.device or "cpu")
            if "rigid_seed" in reg.extra:
                reg.extra["rigid_seed"]["ran_ahead"] = early.forked
            reg.extra["torch_threads"] = {"threads": n_threads, "chosen": "--threads" if threads else "free cores",
                                          "children_beside": beside}
            # the seed's child scored its pose for the outputs (an amortized mode never asked for it)
            scored = early.result().metrics if early.done else None
            if lines is None:
                serving = early if early.done and early.serve is not None else None
                written = _write_case(case_dir, out_dir, case, reg, ctx, t0, progress, True, scored, serving)
                return written.result, written.low
    # the child writes what a single case would; its statuses of the patient cache come back
    return ahead.start(_write_case, case_dir, out_dir, case, reg, ctx, t0, StageProgress(ctx.quiet, []), False,
                       scored, fork=True)


def _run_timings(stages: dict, setup: float | None, load: float, waited: float, forked: bool) -> dict:
    """result.json's ``timings_s``: the registration's stages with the run's own parts around
    them, so that they add up to the total ``v2r register`` prints. setup: the start before
    the load (None in a batch, whose cases share it); waited: the fit's imports and the wait for
    the seed. A seed forked beside the imports ran inside that wait: only the part of it beyond
    the seed's own seconds is counted, as ``imports``."""
    imports = max(waited - stages.get("rigid_seed", 0.0), 0.0) if forked else waited
    head = ({} if setup is None else {"start": max(setup, 0.0)}) | {"load": load}
    rigid = {k: v for k, v in stages.items() if k == "rigid_seed"}
    return {**head, **rigid, "imports": imports, **{k: v for k, v in stages.items() if k != "rigid_seed"}}


class _Written(NamedTuple):
    """A case's outputs written: result.json's dict, its low confidence, the lines its progress
    buffered (a batch's), and when it finished (``time.perf_counter``, the same clock in a
    forked child)."""

    result: dict
    low: bool
    lines: list
    finished: float


def _write_case(case_dir, out_dir, case, reg, ctx: RunContext, t0, progress, fork, seed_metrics=None,
                figures_from=None) -> _Written:
    """The outputs of a registered case and the lines that end its report (seed_metrics: the
    seed's pose scored in its child; figures_from: that child, serving the ray casts;
    :func:`v2r.outputs.report.write_outputs`)."""
    import time

    from .io import cache as patient_cache
    from .outputs.report import summary_lines, write_outputs

    with patient_cache.use(ctx.store):
        result = write_outputs(out_dir, case, reg, ctx.settings, ctx.seed, overwrite=ctx.overwrite, progress=progress,
                               fork=fork, seed_metrics=seed_metrics, figures_from=figures_from, checked=True)
    progress.close()
    for w in reg.warnings:
        progress.echo(f"warning: {w}")
    if not progress.quiet:
        for line in summary_lines(result, out_dir, time.perf_counter() - t0):
            progress.echo(line, summary=True)
    return _Written(result, reg.low_confidence, progress.buffer or [], time.perf_counter())


def _batch_row(case_dir: Path, out_dir: Path, status: str, seconds: float, result: dict | None = None) -> dict:
    gt = (result or {}).get("gt") or {}
    return {"case": str(case_dir), "status": status, "seconds": seconds,
            "dice": (result or {}).get("dice"), "tre_mean_mm": gt.get("tre_mean_mm"),
            "out": str(out_dir) if result is not None else ""}


def batch_summary(rows: list[dict], seconds: float) -> list[str]:
    """The table printed after several cases: one row per case, failures included."""

    def f(x, nd=3):
        return "" if x is None else f"{x:.{nd}f}"

    ok = sum(r["status"] in ("ok", "low confidence") for r in rows)
    lines = [f"registered {ok} of {len(rows)} cases in {seconds:.1f} s "
             f"({seconds / max(len(rows), 1):.1f} s per case)",
             "| case | status | s | Dice | TRE mm | output |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['status']} | {r['seconds']:.1f} | {f(r['dice'])} | "
                     f"{f(r['tre_mean_mm'], 2)} | {r['out']} |")
    return lines
