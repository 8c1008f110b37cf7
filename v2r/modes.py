"""Modes: what runs after the rigid seed, each one frozen :class:`Mode` record in one registry.

A mode is everything the rest of v2r asks about it: its fit, its own rigid seed (if any), what
it loads before any work, what it derives from the preop alone, the modules its fit imports,
the settings sections it reads, where its fit's summary sits in ``result.json`` ``extra``,
whether it deforms, and whether ``v2r compare`` runs it. The pipeline, the CLI, the outputs,
the benchmark and the comparison ask the registry instead of naming modes, so adding a mode
is one record (:func:`add`) plus one pipeline TOML.

The shipped modes are recorded beside their fits in :mod:`v2r.pipeline`; a lookup imports it
first, so the registry is complete whoever asks. No torch here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

from .errors import InputError

# compare: whether ``v2r compare`` runs a mode by default, only when asked, or never
COMPARED = ("default", "asked", "")


@dataclass(frozen=True)
class Mode:
    """name: as pipelines say ``mode = "..."``. fit(case, settings, seed, rigid seed,
    progress) -> :class:`v2r.pipeline.Fit`. sections: the pipeline sections it reads
    (loading refuses any other). seed(case, settings, seed) -> RigidSeed: its own rigid
    search in place of FPFH's (None: the FPFH seed, which ``--init`` may replace). per_case(case,
    settings) -> Mode: the record that runs this case where that depends on what the patient
    cache holds (the amortized modes with a patient network: the FPFH seed, which may then run
    ahead in a child like any mode's; None: this record; :func:`for_case`). load(settings):
    what it needs beyond the case, loaded before any work so that a bad file stops first.
    prepare: steps (vertices, faces, settings, seed) building its preop-only items (``v2r
    prepare``). modules: what its fit imports, imported while the seed runs in a child.
    summary: the ``extra`` key of its fit's summary (``loss_curve``, ``diverged``, ...; ""
    none); summary_line(that summary): its line in ``v2r register``'s summary. deforms: False when the fit only returns the seed's pose (no fit stage, no rigid
    metrics apart from the result's). compared: one of ``COMPARED``."""

    name: str
    fit: Callable
    sections: tuple[str, ...] = ("rigid",)
    seed: Optional[Callable] = None
    per_case: Optional[Callable] = None
    load: Optional[Callable] = None
    prepare: tuple[Callable, ...] = ()
    modules: tuple[str, ...] = ()
    summary: str = ""
    summary_line: Optional[Callable[[dict], str]] = None
    deforms: bool = True
    compared: str = ""

    def __post_init__(self):
        if self.compared not in COMPARED:
            raise ValueError(f"mode {self.name!r}: compared must be one of {COMPARED}, not {self.compared!r}")


def for_case(mode: Mode, case, settings) -> Mode:
    """The record of ``mode`` that runs ``case`` with ``settings`` (:attr:`Mode.per_case`)."""
    return mode if mode.per_case is None else mode.per_case(case, settings)


_REGISTRY: dict[str, Mode] = {}


def add(mode: Mode) -> Mode:
    """Record ``mode`` (replacing one of the same name) and return it."""
    _REGISTRY[mode.name] = mode
    return mode


def remove(name: str) -> None:
    """Forget a mode (a test's own, once it is done)."""
    _REGISTRY.pop(name, None)


def _shipped() -> dict[str, Mode]:
    from . import pipeline  # noqa: F401  (records the shipped modes beside their fits)

    return _REGISTRY


def names() -> tuple[str, ...]:
    """Every mode's name, in the order recorded."""
    return tuple(_shipped())


def get(name: str) -> Mode:
    """The record of mode ``name``; InputError (one line, naming the valid ones) otherwise."""
    modes = _shipped()
    if name not in modes:
        raise InputError(None, f"unknown mode {name!r}; valid modes: {', '.join(modes)}")
    return modes[name]


def find(name: str) -> Optional[Mode]:
    """The record of mode ``name``, or None (a result.json of a mode this process lacks)."""
    return _shipped().get(name)


def compared(which: str = "asked") -> tuple[str, ...]:
    """The modes ``v2r compare`` runs by default (``"default"``) or may be asked for (``"asked"``: all it can run)."""
    kinds = ("default",) if which == "default" else ("default", "asked")
    return tuple(n for k in kinds for n, m in _shipped().items() if m.compared == k)  # the default ones first


def fit_summary(mode: str, extra: dict | None) -> dict:
    """The summary that mode's fit left in ``extra`` (result.json's), or {}: the outputs' loss
    curve and the benchmark's divergence read it here."""
    m = find(mode)
    return (extra or {}).get(m.summary, {}) if m is not None and m.summary else {}
