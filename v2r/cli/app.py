"""The ``v2r`` command line: parse, call the library, print. Bad input exits 2 with one line."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Optional

import typer

from .support import SEED_RANGE, OneLineErrors, in_range, one_of, parse_list, parse_range, parsed_by, setting_range
from ..errors import InputError, first_line
from ..io.outdir import claim
from ..runner import batch_code

# Options are range-checked as they are parsed: a setting's range is its dataclass's
# (``RANGES``); a usage error is one line, exit 2 (OneLineErrors).
app = typer.Typer(cls=OneLineErrors, add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="v2r: visibility-aware 3D-2D registration of a preoperative liver to laparoscopic views (mm).")

# --threads means the same in every command that has it (v2r.runtime.threads.thread_count)
AUTO_THREADS = "0 = the cores no other process keeps busy"


def _version(value: bool):
    if value:
        from importlib.metadata import version

        typer.echo(f"v2r {version('v2r')}")
        raise typer.Exit()


@app.callback()
def _app(version: bool = typer.Option(False, "--version", is_eager=True, callback=_version,
                                      help="print v2r's version and exit")):
    pass  # the app's own options; its help is the Typer's


def main() -> None:
    """The app, then a fast exit (the console script's, after :mod:`v2r.cli.console` has set up the signals).

    Everything the command writes is complete when the app returns (outputs are moved into
    place atomically, the summary is printed), so the interpreter's teardown is skipped:
    unloading torch, open3d and trimesh took ~1.3 s of every ``v2r register``. The atexit
    handlers still run (Ray's shutdown, multiprocessing's joins, logging's flush).
    """
    import atexit

    try:
        app(prog_name="v2r")
        code = 0
    except SystemExit as e:
        if isinstance(e.code, int) or e.code is None:
            code = e.code or 0
        else:  # what the interpreter would do with a message
            print(e.code, file=sys.stderr)
            code = 1
    atexit._run_exitfuncs()  # noqa: SLF001 - the handlers os._exit would skip
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _fail(msg: str, code: int = 2):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def cli_errors(fn):
    """Turn InputError into a one-line message and exit code 2 (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as e:
            _fail(str(e))

    return wrapper


@app.command()
@cli_errors
def check(case_dir: Path = typer.Argument(..., help="case folder (docs/case-format.md)")):
    """Validate a case and print a short summary."""
    from ..io.case import load_case
    from ..outputs.summary import describe_case

    case = load_case(case_dir)
    for line in describe_case(case):
        typer.echo(line)
    for w in case.warnings:
        typer.echo(f"warning: {w}", err=True)
    typer.echo("ok")


@app.command()
@cli_errors
def synth(
    out_dir: Path = typer.Argument(..., help="folder to write the case to"),
    mesh: Path = typer.Option(..., help="preop liver mesh (PLY/OBJ/STL/OFF, mm)"),
    mesh_scale: float = typer.Option(1.0, callback=in_range("(0, inf)"),
                                     help="multiply the mesh's coordinates first (for meshes in other units)"),
    seed: int = typer.Option(0, callback=in_range(SEED_RANGE), help="random seed: same seed, same case"),
    views: int = typer.Option(3, callback=setting_range("synth.cases:SynthSettings", "views"), help="number of views F"),
    deform: str = typer.Option("smooth", help="deformation: none | smooth (RBF pushes and a bending) | "
                                              "fem (linear elasticity: instruments pressing or lifting, "
                                              "pneumoperitoneum pressure, posterior side held) | "
                                              "neohookean (finite strain: indenters pressed in or lifted out, "
                                              "posterior side held)",
                                              callback=one_of("synth.cases:DEFORMATIONS")),
    # LOW-HIGH options arrive parsed, as (low, high) tuples
    amplitude: Optional[str] = typer.Option(None, callback=setting_range("synth.cases:SynthSettings", "amplitude_mm",
                                                                         parse_range),
                                            help="maximum displacement, mm (value or LOW-HIGH; "
                                                 "default 5-20 for smooth, 5-30 for fem); for neohookean "
                                                 "the deepest indentation (default 10-40)"),
    visible_fraction: str = typer.Option("0.1-0.4", callback=setting_range("synth.cases:SynthSettings", "visible_fraction",
                                                                           parse_range),
                                         help="fraction of the surface seen (value or LOW-HIGH)"),
    width: int = typer.Option(960, callback=setting_range("synth.cases:SynthSettings", "width"),
                              help="image width, px (intrinsics scaled from the camera)"),
    height: int = typer.Option(540, callback=setting_range("synth.cases:SynthSettings", "height"), help="image height, px"),
    camera: Optional[Path] = typer.Option(None, help="camera.json with the intrinsics to use "
                                                     "(default: the P2ILF laparoscope, 1920 x 1080)"),
    occluders: str = typer.Option("0-2", callback=setting_range("synth.cases:SynthSettings", "occluders",
                                                                lambda t: parse_range(t, int)),
                                  help="number of instruments (value or LOW-HIGH)"),
    noise: bool = typer.Option(True, help="monocular-style depth noise, bias and outliers"),
    scale: float = typer.Option(1.0, callback=setting_range("synth.cases:SynthSettings", "scale"),
                                help="true scale of the similarity transform"),
    max_points: int = typer.Option(8000, callback=setting_range("synth.cases:SynthSettings", "max_points"),
                                   help="points kept per view"),
    depth: bool = typer.Option(False, help="also write depth.npy"),
    image: bool = typer.Option(True, help="write a shaded image.png"),
    ignore: bool = typer.Option(True, help="write ignore.png where instruments hide the liver"),
    overwrite: bool = typer.Option(False, help="replace OUT_DIR if it exists"),
):
    """Write a synthetic case with ground truth (gt/) from a real liver mesh."""
    from ..io.case import load_mesh, read_camera, save_case
    from ..io.decoding import MAX_PIXELS
    from ..io.plausibility import camera_warnings, check_synth_mesh_size
    from ..synth.cases import SynthSettings, synthesize

    if width * height > MAX_PIXELS:  # each in its range, together past what check reads (and rendering's memory)
        _fail(f"--width, --height: {width} x {height} px is {width * height:,} pixels, more than a v2r camera may "
              f"have ({MAX_PIXELS:,})")
    claim(out_dir, inputs=(mesh, camera), overwrite=overwrite)
    m = load_mesh(mesh, mesh_scale, metres_advice=f"pass --mesh-scale {mesh_scale * 1000:g}")
    check_synth_mesh_size(mesh, m, mesh_scale)
    kw, notes = {}, []
    if camera is not None:
        kw["camera"] = read_camera(camera)
        notes = camera_warnings(camera, kw["camera"])
    s = SynthSettings(views=views, deform=deform, amplitude_mm=amplitude, visible_fraction=visible_fraction,
                      width=width, height=height, occluders=occluders, noise=noise, scale=scale, max_points=max_points,
                      write_depth=depth, write_image=image, write_ignore=ignore, **kw)
    try:
        case = synthesize(m, seed, s, source=mesh.name)
    except ValueError as e:  # the mesh cannot carry the drawn deformation, targets or views
        raise InputError(mesh, f"cannot synthesize a case from this mesh: {first_line(e)}") from None
    save_case(case, out_dir, overwrite=overwrite)
    for w in (*m.metadata.get("warnings", ()), *notes, *case.warnings):
        typer.echo(f"warning: {w}", err=True)
    typer.echo(f"wrote {out_dir}: {case.notes}")


@app.command("convert-units")
@cli_errors
def convert_units(
    case_dir: Path = typer.Argument(..., help="case whose lengths are not in mm"),
    out_dir: Path = typer.Argument(..., help="where to write the case in mm"),
    from_units: str = typer.Option(..., "--from", callback=one_of("io.units:UNIT_MM"), help="the case's unit: m or cm"),
    overwrite: bool = typer.Option(False, help="replace OUT_DIR if it exists"),
):
    """Rewrite a case given in metres (or cm) in millimetres."""
    from ..io.case import UNIT_SCALE, load_case, save_case

    claim(out_dir, inputs=(case_dir,), overwrite=overwrite)
    case = load_case(case_dir, from_units=from_units)
    save_case(case, out_dir, overwrite=overwrite)
    typer.echo(f"wrote {out_dir} in mm (lengths x {UNIT_SCALE[from_units]:g})")


@app.command()
@cli_errors
def register(
    case_dirs: list[Path] = typer.Argument(..., help="case folder(s) (docs/case-format.md); several (or a shell "
                                                     "glob) run in this one process, each to its own output folder"),
    pipeline: Optional[str] = typer.Option(None, help="a shipped pipeline (tto, rigid, amortized, amortized-tto; "
                                                      "research/NAME) or a path to a .toml (default: the shipped "
                                                      "pipeline of --mode, else tto)"),
    mode: Optional[str] = typer.Option(None, help="a mode (v2r.modes; a wrong one lists them): the shipped "
                                                  "pipeline of that mode (with --pipeline: must be that "
                                                  "pipeline's mode)", callback=one_of("modes:names", alias="pipeline:mode_named")),
    checkpoint: Optional[Path] = typer.Option(None, help="amortized modes: the network checkpoint (default: the "
                                                         "pipeline's, else the shipped one)"),
    seed: int = typer.Option(0, callback=in_range(SEED_RANGE),
                             help="random seed: same case, pipeline and seed, same result"),
    out: Optional[Path] = typer.Option(None, help="output folder (default CASE_DIR/v2r-out; with several cases, "
                                                  "OUT/<case folder name>)"),
    quiet: bool = typer.Option(False, help="no progress lines and no summary (warnings still go to stderr)"),
    strict: bool = typer.Option(False, help="exit with code 3 when a registration has low confidence"),
    scale: Optional[str] = typer.Option(None, help="bounded | fixed: override the pipeline's scale mode",
                                        callback=one_of("rigid.seed:SCALES")),
    overwrite: bool = typer.Option(False, help="replace OUT_DIR even if it holds something other than a "
                                                "previous result"),
    threads: int = typer.Option(0, callback=in_range("[0, 256]"),
                                help=f"torch threads ({AUTO_THREADS}, chosen as each "
                                     "case starts; in a batch, less the children of ours beside each fit); with 1 the "
                                     "result is bit-identical run to run"),
    init: Optional[Path] = typer.Option(None, help="start from this pose instead of the global rigid search: a "
                                                   "JSON similarity preop -> world in gt/transform.json's schema, "
                                                   "or a result.json (e.g. the previous frame's); the fit "
                                                   "starts from it as given, the rigid pipeline refines it "
                                                   "by ICP"),
    cache: Optional[Path] = typer.Option(None, help="patient cache folder (default $V2R_CACHE, else "
                                                    "~/.cache/v2r; see `v2r prepare`)"),
    no_cache: bool = typer.Option(False, "--no-cache", help="neither read nor write the patient cache"),
    device: str = typer.Option("cpu", help="auto | cpu | cuda: where the amortized network runs (the TTO runs "
                                           "on the CPU for now; see v2r/runtime/device.py)", callback=one_of("runtime.device:DEVICES")),
):
    """Register the preop liver to each case's views and write result.json, meshes and overlays.

    Exit status: 0 every case registered; 1 a case failed with an unexpected error; 2 bad
    input (an option, or a case's files: its `error:` line names the file); 3 with
    --strict, every case registered but some with low confidence.
    """
    import time

    from .. import modes
    from ..runtime.device import resolve_device
    from ..pipeline import load_pipeline, pipeline_for_mode, preflight, with_overrides

    t0 = time.perf_counter()
    settings = load_pipeline(pipeline if pipeline is not None else pipeline_for_mode(mode) if mode else "tto")
    if mode is not None and settings.mode != mode:
        raise InputError(None, f"pipeline {settings.name!r} has mode {settings.mode!r}, not --mode {mode!r}")
    settings = with_overrides(settings, scale=scale, checkpoint=checkpoint)
    # CPU needs no torch to name it: left as None, torch is imported while the seed runs
    dev = None if device == "cpu" else resolve_device(device)
    preflight(settings)
    start = None
    if init is not None:
        from ..geometry.transform import read_transform

        start = read_transform(init)
    if dev is not None and dev.type != "cpu" and "pose_warmup" in modes.get(settings.mode).sections:
        typer.echo(f"warning: --device {device}: the TTO still runs on the CPU (only the network moves)", err=True)
    from ..io.cache import open_store
    from ..runner import RunContext, out_dirs, register_batch, register_one

    outs = out_dirs(case_dirs, out)
    store, cache_warning = open_store(cache, no_cache)  # unusable: a warning, and memory only
    ctx = RunContext(settings=settings, seed=seed, overwrite=overwrite, quiet=quiet, store=store, threads=threads,
                     device=dev, init=start, notes=(*settings.notes, *((cache_warning,) if cache_warning else ())))
    if len(case_dirs) == 1:
        result, low = register_one(case_dirs[0], outs[0], ctx, t0)
        code = 3 if strict and low else 0
    else:
        code = register_batch(case_dirs, outs, ctx, t0, strict).code
    if code:
        raise typer.Exit(code)


@app.command()
@cli_errors
def prepare(
    preop: Path = typer.Argument(..., help="preop liver mesh (PLY/OBJ/STL/OFF, mm), e.g. CASE_DIR/preop.ply"),
    cache: Optional[Path] = typer.Option(None, help="patient cache folder (default $V2R_CACHE, else ~/.cache/v2r), "
                                                    "as `v2r register --cache`"),
    out: Optional[Path] = typer.Option(None, hidden=True, help="deprecated: --cache"),
    pipeline: Optional[str] = typer.Option(None, help="the pipeline that will register against it (default tto)"),
    seed: int = typer.Option(0, callback=in_range(SEED_RANGE),
                             help="the seed the registrations will use (the samples depend on it); with "
                                  "--train-network also the training's"),
    train_network: bool = typer.Option(False, "--train-network",
                                       help="also train this patient's network for --mode amortized / "
                                            "amortized+tto on simulations of this liver (CPU; resumable)"),
    minutes: float = typer.Option(30.0, callback=in_range("(0, 1440]"),
                                  help="--train-network: the training's budget, as a count of simulated cases "
                                       "and steps for about this long on 2 cores (the same seed gives the same "
                                       "network); a run that overruns it twice over stops, keeping its best"),
    steps: Optional[int] = typer.Option(None, callback=in_range("[0, 10000000]"),
                                        help="--train-network: this many steps instead of --minutes' count"),
    workers: int = typer.Option(2, callback=in_range("[1, 64]"),
                                help="--train-network: processes simulating cases side by side"),
    quiet: bool = typer.Option(False, help="no progress lines"),
):
    """Prepare a patient once: everything that depends only on the preop mesh, into the cache
    (with --train-network, this liver's own network too)."""
    import time

    import numpy as np

    from ..io import cache as patient_cache
    from ..io.case import load_mesh
    from ..io.plausibility import check_preop_size
    from ..pipeline import load_pipeline, prepare as run

    if out is not None:
        typer.echo("warning: prepare --out is deprecated; it is --cache, as in register", err=True)
    folder = cache if cache is not None else out
    root = folder if folder is not None else patient_cache.default_root()
    why = patient_cache.unusable(root)  # filling the cache is this command's whole work
    if why:
        raise InputError(root, why)
    settings = load_pipeline(pipeline or "tto")
    for note in settings.notes:
        typer.echo(f"warning: {note}", err=True)
    mesh = load_mesh(preop)
    check_preop_size(preop, mesh)
    store = patient_cache.Cache(root)
    t = time.perf_counter()
    with patient_cache.use(store):
        items = run(np.asarray(mesh.vertices), np.asarray(mesh.faces), settings, seed)
    for w in patient_cache.not_stored(items):
        typer.echo(f"warning: {w}", err=True)
    typer.echo(f"prepared {preop} for pipeline {settings.name}, seed {seed}, in {time.perf_counter() - t:.1f} s "
               f"-> {store.root}")
    for name, status in items.items():
        typer.echo(f"  {name}: {status}")
    if train_network:
        _train_patient_network(mesh, store, minutes, steps, workers, seed, quiet)


def _train_patient_network(mesh, store, minutes: float, steps: int | None, workers: int, seed: int,
                           quiet: bool) -> None:
    """``v2r prepare --train-network``: train (or find, or resume) the patient network, then
    say where it and its validation curve are."""
    import dataclasses
    import time

    import numpy as np

    from ..io import cache as patient_cache
    from ..amortized.patient_store import train_into_cache, training_warnings
    from ..amortized.patient_settings import PatientTrainSettings, budget_for_minutes

    s = budget_for_minutes(minutes, PatientTrainSettings(seed=seed))
    if steps is not None:
        s = dataclasses.replace(s, steps=steps)
    bars = _StageBars(quiet)
    t = time.perf_counter()
    with patient_cache.use(store):
        try:
            r = train_into_cache(np.asarray(mesh.vertices), np.asarray(mesh.faces), s, workers,
                                 deadline_s=2.0 * 60.0 * minutes if steps is None else None, progress=bars)
        finally:
            bars.close()
    m = r.network.meta
    took = (f"in {time.perf_counter() - t:.1f} s" if r.record is not None
            else f"trained earlier ({m['simulate_s'] + m['train_s']:.0f} s)")
    typer.echo(f"patient network ({r.status}): {m['steps_done']} steps on {s.cases} simulated cases {took}; "
               f"validation on {s.val_cases} fresh cases of this liver: "
               f"mean vertex error {m['best_val_mm']:.2f} mm (step {m['best_step']}; "
               f"{m['seed_val_mm']:.2f} mm at the seed)")
    for w in training_warnings(m, s.steps):
        typer.echo(f"warning: {w}", err=True)
    if r.folder is not None:
        typer.echo(f"  validation curve: {r.folder / 'curve.png'} ({r.folder / 'curve.csv'})")


@app.command()
@cli_errors
def warp(
    result_dir: Path = typer.Argument(..., help="a v2r register output folder (holds deformation.npz)"),
    input_path: Path = typer.Argument(..., metavar="INPUT", help="geometry in the preop frame, mm: mesh or cloud "
                                      "(.ply .obj .stl .off .vtk .vtu .vtp .xyz), landmarks .csv (x,y,z[,label]) "
                                      "or .json"),
    out: Optional[Path] = typer.Option(None, help="output file, same format (default "
                                                  "RESULT_DIR/<stem>_warped<suffix>)"),
    overwrite: bool = typer.Option(False, help="replace OUT if it exists"),
):
    """Map preop geometry (tumour, vessels, landmarks) through the registration: rigid part and deformation."""
    from ..outputs.warp import warp_file

    r = warp_file(result_dir, input_path, out, overwrite)
    if r.warning:
        typer.echo(f"warning: {r.warning}", err=True)
    typer.echo(f"warped {r.n_points} points of {input_path} -> {r.out} (world frame, mm)")
    if r.confidence_line():
        typer.echo(f"  {r.confidence_line()}")


class _StageBars:
    """One progress bar per training stage, its label showing the running loss. Where
    stderr is not a terminal (a run under nohup, a log file) a bar prints nothing until its
    stage ends, so a plain line is printed instead: at the first and last step of a stage, at
    each validation, and at most every ``LINE_EVERY_S`` seconds otherwise."""

    SHOWN = ("loss", "phase", "val_loss", "val_precision", "val_truth_mm", "kept", "case")
    LINE_EVERY_S = 30.0

    def __init__(self, quiet: bool, lines: bool | None = None):
        self.quiet, self.stage, self.bar, self.done = quiet, None, None, 0
        self.lines = (not sys.stderr.isatty()) if lines is None else lines
        self.last_line = float("-inf")

    def __call__(self, stage: str, step: int, total: int, info: dict):
        import time

        if self.quiet:
            return
        parts = "  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in info.items()
                          if k in self.SHOWN)
        if self.lines:
            now = time.monotonic()
            if (stage != self.stage or step == total or any(k.startswith("val_") for k in info)
                    or now - self.last_line >= self.LINE_EVERY_S):
                self.stage, self.last_line = stage, now
                typer.echo(f"{stage:<11s} {step}/{total}  {parts}".rstrip(), err=True)
            return
        if stage != self.stage:
            self.close()
            self.stage, self.done = stage, step - 1
            self.bar = typer.progressbar(length=total, label=f"{stage:<11s}", file=sys.stderr,
                                         show_pos=True, item_show_func=lambda s: s)
            self.bar.__enter__()
        self.bar.current_item = parts  # what item_show_func prints beside the bar
        self.bar.update(step - self.done)
        self.done = step

    def close(self):
        if self.bar is not None:
            self.bar.__exit__(None, None, None)
            self.bar = None


@app.command()
@cli_errors
def train(
    out_dir: Path = typer.Argument(Path("runs/vis2reg-cpu"), help="run folder: checkpoint.pt, model.pt, "
                                                                  "curves.png, curves.csv, train.json"),
    config: Optional[Path] = typer.Option(None, help="training config TOML (default: training/vis2reg-cpu.toml, "
                                                     "the shipped checkpoint's)"),
    data_dir: Optional[Path] = typer.Option(None, help="folder the config's relative liver paths are read from "
                                                       "(the shipped config's: ../shared/data of the repository); "
                                                       "default: the config's folder"),
    cache: Optional[Path] = typer.Option(None, help="where the synthetic training cases are cached "
                                                    "(default OUT_DIR/cache)"),
    resume: bool = typer.Option(False, help="continue the run in OUT_DIR from its checkpoint.pt"),
    threads: int = typer.Option(0, callback=in_range("[0, 256]"), help=f"torch threads ({AUTO_THREADS}; 1: "
                                                                      "bit-reproducible)"),
    quiet: bool = typer.Option(False, help="no progress bars"),
):
    """Train the amortized network: stage 1 (matcher, supervised), stage 2 (field, self-supervised)."""
    import time

    import torch

    from ..amortized.training import DEFAULT_CONFIG, check_training_liver, load_train_config, train as run
    from ..runtime.threads import thread_count

    torch.set_num_threads(thread_count(threads))
    settings = load_train_config(config or DEFAULT_CONFIG, data_dir)
    check_training_liver(settings, config or DEFAULT_CONFIG)  # here, where the file is still known
    claim(out_dir, overwrite=True)  # the location, and one run at a time (train() has its own resume rules)
    bars = _StageBars(quiet)
    t0 = time.perf_counter()
    try:
        model = run(settings, out_dir, cache, resume, bars)
    finally:
        bars.close()
    typer.echo(f"trained {model} in {(time.perf_counter() - t0) / 60:.1f} min (curves: {out_dir / 'curves.png'})")


@app.command()
@cli_errors
def compare(
    cases_dir: Path = typer.Argument(..., help="a folder of cases (sub-folders with case.json), or one case"),
    out: Optional[Path] = typer.Option(None, help="output folder (default CASES_DIR/v2r-compare)"),
    # arrives parsed, as a tuple of modes (a mode may be named by its pipeline: amortized-tto)
    methods: Optional[str] = typer.Option(None, help="comma-separated modes, each run with its shipped pipeline "
                                                     "(or named by it: amortized-tto); default: the modes compared "
                                                     "by default (a wrong one lists those it can run)",
                                          callback=one_of("modes:compared", parse_list, alias="pipeline:mode_named")),
    checkpoint: Optional[Path] = typer.Option(None, help="the amortized network (default: the shipped one)"),
    seed: int = typer.Option(0, callback=setting_range("evaluation.compare:CompareSettings", "seed"), help="the registrations' seed"),
    threads: int = typer.Option(0, callback=in_range("[0, 256]"), help=f"torch threads per run ({AUTO_THREADS})"),
    isolate: bool = typer.Option(True, help="one fresh process per case and method (its own seconds and peak "
                                            "memory); --no-isolate runs all in this process"),
    overwrite: bool = typer.Option(False, help="replace OUT even if it holds something other than a previous "
                                               "comparison"),
    executor: str = typer.Option("local", help="local (fresh processes here) | ray (one Ray task per run)",
                                 callback=one_of("runtime.executors:EXECUTORS")),
    address: Optional[str] = typer.Option(None, help="--executor ray: the cluster (auto, HOST:6379, "
                                                     "ray://HOST:10001); default a local instance"),
    workers: int = typer.Option(1, help="--executor ray without --address: CPUs of the local instance",
                                callback=in_range("[1, 256]")),
    ship_cases: bool = typer.Option(False, help="--executor ray: send the case files through Ray's object store "
                                                "(no shared folder needed)"),
    quiet: bool = typer.Option(False, help="no progress lines"),
    cache: Optional[Path] = typer.Option(None, help="the patient cache (`v2r prepare`) where the amortized modes "
                                                    "look for a case's patient network, as `v2r register --cache` "
                                                    "(default $V2R_CACHE, else ~/.cache/v2r)"),
):
    """Run TTO, amortized and amortized+tto on the same cases: table (Markdown, CSV, JSON) and plots.

    Cases without gt/ get Dice, Chamfer, time and confidence (TRE, RRE and gross errors n/a).
    A run that fails is a row with its error, and the others go on. Exit status as `v2r
    bench`'s: 0 all ran; 1 some run failed; 2 some case had bad input (or an option did:
    then nothing ran).
    """
    from ..evaluation.bench import find_cases
    from ..evaluation.compare import CompareSettings, compare as run, default_methods, default_out, out_rules
    from ..runtime.threads import thread_count

    try:
        s = CompareSettings(methods or default_methods(), seed, str(checkpoint) if checkpoint else "", thread_count(threads), isolate,
                            str(cache) if cache is not None else "")
    except ValueError as e:
        raise InputError(None, str(e)) from None
    if cache is not None:
        from ..io.cache import open_store

        if (warning := open_store(cache)[1]) is not None:  # unusable: no patient network is found there
            typer.echo(f"warning: {warning}", err=True)
    ex = _executor(executor, address, workers, ship_cases)
    out_dir = out if out is not None else default_out(cases_dir)
    claim(out_dir, **out_rules(cases_dir, find_cases(cases_dir), overwrite))  # before any work; held meanwhile
    def progress(done, total, row):
        if not quiet or "error" in row:  # --quiet keeps a failed run's line
            typer.echo(f"v2r compare: [{done}/{total}] {row['case']} {row['method']}"
                       + (f" error: {row['error']}" if "error" in row else ""), err=True)

    result = run(cases_dir, out_dir, s, progress, overwrite, ex)
    typer.echo((out_dir / "table.md").read_text())
    typer.echo(f"wrote {out_dir}: table.md, results.csv, results.json, boxplots.png, time_vs_accuracy.png, "
               "index.html, cases/")
    code = batch_code(r.get("status", "ok") for r in result["rows"])
    if code:
        raise typer.Exit(code)


@app.command()
@cli_errors
def bench(
    cases_dir: Path = typer.Argument(..., help="a folder of cases (or one case)"),
    pipeline: list[str] = typer.Option(["tto", "rigid"], help="pipelines to run (repeat the option); a shipped "
                                                              "name (research/NAME too) or a .toml path"),
    out: Path = typer.Option(Path("bench-out"), help="folder for bench.md, bench.csv, bench.json"),
    seed: int = typer.Option(0, callback=in_range(SEED_RANGE), help="random seed of every registration"),
    workers: int = typer.Option(1, callback=in_range("[1, 256]"), help="cases run in parallel processes"),
    threads: int = typer.Option(0, callback=in_range("[0, 256]"), help=f"torch threads per process ({AUTO_THREADS}, "
                                                                       "shared among --workers)"),
    bounds: bool = typer.Option(False, help="add the information bounds of cases with ground truth"),
    limit: int = typer.Option(0, callback=in_range("[0, inf)"), help="only the first N cases (0 = all)"),
    init: str = typer.Option("seed", help="seed | truth: start every pipeline from its rigid seed, or exactly "
                                          "at gt/transform.json (the error of the fit alone; the 'rigid' row is "
                                          "then the true pose)", callback=one_of(("seed", "truth"))),
    reports: bool = typer.Option(True, help="also write every run's outputs (report.html, ...) under "
                                            "OUT/cases/ and an index.html linking them"),
    executor: str = typer.Option("local", help="local (a process pool of --workers) | ray (one Ray task per case, "
                                               "--threads CPUs each)", callback=one_of("runtime.executors:EXECUTORS")),
    address: Optional[str] = typer.Option(None, help="--executor ray: the cluster (auto, HOST:6379, "
                                                     "ray://HOST:10001); default a local instance of --workers CPUs"),
    ship_cases: bool = typer.Option(False, help="--executor ray: send the case files through Ray's object store "
                                                "(no shared folder needed)"),
    overwrite: bool = typer.Option(False, help="replace OUT even if it holds something other than a previous "
                                               "bench"),
    strict: bool = typer.Option(False, help="exit with code 3 when a registration has low confidence"),
    quiet: bool = typer.Option(False, help="no progress lines"),
    cache: Optional[Path] = typer.Option(None, help="a patient cache folder (`v2r prepare`) every case runs with, "
                                                    "as `v2r register --cache`: the amortized modes run a case's "
                                                    "patient network where it holds one (then --init truth "
                                                    "replaces their FPFH seed too). Default: no disk cache, each "
                                                    "case's preop prepared cold"),
):
    """Run pipelines on cases and write a table: Dice, Chamfer, TRE (seen/unseen), RRE/RTE, s/case, memory.

    Cases without gt/ get Dice, Chamfer, time and confidence (the gt columns n/a). A case
    that fails is a row with its error, and the others go on. Exit status as `v2r register`'s
    for several cases: 0 all ran; 1 some case failed; 2 some case had bad input (or an
    option did: then nothing ran); 3 with --strict, some result has low confidence.
    """
    from ..evaluation.bench import find_cases, markdown, out_rules, report_staging, run_bench, summarize, write_tables
    from ..pipeline import load_pipeline
    from ..runtime.threads import thread_count

    threads = thread_count(threads, workers)

    ex = _executor(executor, address, workers, ship_cases)
    settings = [load_pipeline(p) for p in pipeline]
    for note in dict.fromkeys(n for st in settings for n in st.notes):
        typer.echo(f"warning: {note}", err=True)
    if cache is not None:
        from ..io.cache import open_store

        store, warning = open_store(cache)  # unusable: a warning, and memory only
        if warning:
            typer.echo(f"warning: {warning}", err=True)
        cache = None if store is None else store.root
    if init == "truth" and cache is None:
        from .. import modes

        own = [st.name for st in settings if modes.get(st.mode).seed is not None]
        if own:
            # only a patient network makes such a mode seed by FPFH, and without a cache none is found
            raise InputError(None, f"--init truth: pipeline {own[0]!r} seeds itself from its network; "
                                   "bench it from its own seed, or give --cache with this liver's patient network")
    cases = find_cases(cases_dir)[: limit or None]
    claim(out, **out_rules(cases_dir, cases, overwrite))  # before any work; held while it runs

    def progress(done, total, rows):
        last = [r for r in rows if r["pipeline"] != "bound"][-len(settings):]
        if quiet and not any("error" in r for r in last):  # --quiet keeps a failed case's line
            return
        typer.echo(f"v2r bench: {done}/{total} {last[0]['case']}: " + ", ".join(_bench_progress(r) for r in last),
                   err=True)

    with report_staging(out if reports else None) as staging:
        rows = run_bench(cases, settings, seed, workers, threads, bounds, progress, init=init, reports_dir=staging,
                         executor=ex, cache_dir=cache)
        summary = summarize(rows, "rigid" if "rigid" in [s.name for s in settings] else None)
        header = (f"# v2r bench\n\n`v2r bench {cases_dir} " + " ".join(f"--pipeline {p}" for p in pipeline)
                  + f" --seed {seed} --workers {workers} --threads {threads}" + (" --bounds" if bounds else "")
                  + (f" --limit {limit}" if limit else "") + (f" --init {init}" if init != "seed" else "")
                  + (f" --executor {executor}" if executor != "local" else "")
                  + (f" --cache {cache}" if cache is not None else "")
                  + f"`: {len(cases)} cases. Lengths in mm.")
        write_tables(out, rows, summary, header, reports=staging)
    typer.echo(markdown(summary, [])[: markdown(summary, []).find("\n\n| case")])
    typer.echo(f"wrote {out}/bench.md, bench.csv, bench.json" + (", index.html, cases/" if reports else ""))
    code = batch_code((r.get("status", "ok") for r in rows if r["pipeline"] != "bound"), strict)
    if code:
        raise typer.Exit(code)


def _bench_progress(r: dict) -> str:
    if "error" in r:
        return f"{r['pipeline']} error: {r['error']}"
    tre = r.get("tre_mean_mm")
    return (f"{r['pipeline']} " + (f"TRE {tre:.2f} mm " if tre is not None else f"Dice {r.get('dice', float('nan')):.3f} ")
            + f"{r['seconds']:.1f} s")


def _executor(kind: str, address: str | None, workers: int, ship_cases: bool):
    """--executor / --address / --ship-cases as ExecutorSettings, checked before any work."""
    from ..runtime.executors import ExecutorSettings, check_available

    try:
        ex = ExecutorSettings(kind, address, workers, ship_cases)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    check_available(ex)
    return ex


# `import` is a Python keyword, so the group is a sub-app registered under that name.
import_app = typer.Typer(no_args_is_help=True, help="Import real data as v2r cases: OUT_DIR/<case>/ per group of "
                                                    "views, plus OUT_DIR/import.json (docs/importers.md).")
app.add_typer(import_app, name="import")


# Both importers: the preop mesh's CT frame, where the default pipeline holds the liver's back.
PREOP_FRAME = typer.Option("", callback=parsed_by("io.case:parse_posterior"),
                           help="the preop mesh's frame where it keeps its CT frame: lps | ras, or the posterior "
                                "direction x,y,z; recorded in case.json (preop_frame), where the default pipeline "
                                "holds the liver's back (default: unknown)")


@import_app.command("p2ilreg")
@cli_errors
def import_p2ilreg(
    src: Path = typer.Argument(..., help="P2I-LReg root (folders 01 ... 21) or one patient folder"),
    out_dir: Path = typer.Argument(..., help="folder to write the cases to"),
    part: str = typer.Option("real", help="real | syn (synthetic frames, with ground truth)",
                             callback=one_of("importers.p2ilreg:PARTS")),
    split: str = typer.Option("test", help="train | test | all (frames of test_<part>.txt, ...)",
                              callback=one_of("importers.p2ilreg:SPLITS")),
    views: int = typer.Option(3, callback=setting_range("importers.p2ilreg:P2ILRegSettings", "views"),
                              help="consecutive frames per case (F); 1 = one view per case"),
    patients: str = typer.Option("", help="comma-separated patient folders, e.g. 01,05 (default: all)"),
    syn_axes: str = typer.Option("auto", help="camera axes of syn/camPose.yml and syn clouds: auto | blender | opencv",
                                 callback=one_of("importers.p2ilreg:AXES")),
    max_points: Optional[int] = typer.Option(None, callback=setting_range("importers.p2ilreg:P2ILRegSettings", "max_points"),
                                             help="keep at most this many points per view (default: all)"),
    min_cloud_in_mask: float = typer.Option(0.5, callback=setting_range("importers.p2ilreg:P2ILRegSettings", "min_cloud_in_mask"),
                                            help="least fraction of a cloud that must project onto its mask "
                                                 "(0 = no check)"),
    preop_frame: str = PREOP_FRAME,
    overwrite: bool = typer.Option(False, help="replace OUT_DIR if it exists"),
):
    """Import the P2I-LReg dataset (Self-P2IR): real keyframes, or synthetic frames with ground truth."""
    from ..importers.p2ilreg import P2ILRegSettings, import_p2ilreg as run

    s = P2ILRegSettings(part=part, split=split, views=views, syn_axes=syn_axes, max_points=max_points,
                        min_cloud_in_mask=min_cloud_in_mask,
                        patients=tuple(p for p in patients.split(",") if p.strip()),
                        preop_posterior=preop_frame)
    claim(out_dir, inputs=(src,), overwrite=overwrite)
    typer.echo(run(src, out_dir, s, overwrite).summary())


@import_app.command("rgbd")
@cli_errors
def import_rgbd(
    src: Path = typer.Argument(..., help="folder of <stem>_depth.png|.npy|.exr, <stem>_mask.png, <stem>_rgb.png "
                                         "and intrinsics.json|.yml"),
    out_dir: Path = typer.Argument(..., help="folder to write the cases to"),
    mesh: Path = typer.Option(..., help="preop liver mesh (PLY/OBJ/STL/OFF)"),
    mesh_units: str = typer.Option("mm", callback=one_of("io.units:UNIT_MM"), help="unit of the mesh file: mm | cm | m"),
    depth_scale: float = typer.Option(1.0, callback=setting_range("importers.rgbd:RGBDSettings", "depth_scale"),
                                      help="mm per unit of the depth files (1000 for metres, 0.1 for 0.1 mm)"),
    views: int = typer.Option(3, callback=setting_range("importers.rgbd:RGBDSettings", "views"),
                              help="consecutive frames per case (F); 1 = one view per case"),
    intrinsics: Optional[Path] = typer.Option(None, help="intrinsics file (default: SRC/intrinsics.json|.yml|.yaml)"),
    undistort: bool = typer.Option(True, help="undistort to the ideal pinhole camera when the intrinsics have "
                                              "distortion coefficients"),
    max_points: Optional[int] = typer.Option(None, callback=setting_range("importers.rgbd:RGBDSettings", "max_points"),
                                             help="keep at most this many points per view (default: all)"),
    depth: bool = typer.Option(False, help="also write depth.npy (mm) per view"),
    preop_frame: str = PREOP_FRAME,
    overwrite: bool = typer.Option(False, help="replace OUT_DIR if it exists"),
):
    """Import a plain RGB-D capture: depth back-projected inside each mask, grouped into F-view cases."""
    from ..importers.rgbd import RGBDSettings, import_rgbd as run

    s = RGBDSettings(views=views, depth_scale=depth_scale, mesh_units=mesh_units, undistort=undistort,
                     max_points=max_points, write_depth=depth,
                     preop_posterior=preop_frame)
    claim(out_dir, inputs=(src, mesh, intrinsics), overwrite=overwrite)
    typer.echo(run(src, out_dir, mesh, s, intrinsics, overwrite).summary())

