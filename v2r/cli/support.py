"""The CLI's contract, apart from its commands: every usage error is one line
``error: <option>: <problem>`` with exit code 2 (typer's boxed usage message is not), options
are range-checked as they are parsed (before any work), and SIGTERM ends a run the way
Ctrl-C does, so its temporary outputs are removed (:mod:`v2r.io.outdir`).
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import signal
import sys
import warnings

import typer
from typer.core import TyperGroup

from ..runtime.interrupt import Terminated, check_interrupted, clear_interrupt, interrupted, interruption_line, on_sigint, on_sigterm
from ..errors import InputError, NativeFailure, first_line
from ..io.outdir import release
from ..io.settings_check import range_problem, ranges_of

SEED_RANGE = "[0, 4294967295]"  # numpy and torch both take it
QUIET_LOGGERS = ("trimesh",)

# click's exceptions as this typer raises them (recent typers vendor click as typer._click)
_click = sys.modules[typer.BadParameter.__module__]
_NO_ARGS = getattr(_click, "NoArgsIsHelpError", ())  # click >= 8.2: called with no arguments


def usage_line(e) -> str:
    """One line for a click usage error, naming the option or argument it is about."""
    param = getattr(e, "param", None)
    if isinstance(e, _click.BadParameter) and param is not None:
        option = getattr(param, "param_type_name", "") == "option" and param.opts
        name = (max(param.opts, key=len) if option
                else getattr(param, "human_readable_name", None) or (param.name or "").upper())
        problem = "missing" if isinstance(e, _click.MissingParameter) else " ".join(e.message.split())
        return f"{name}: {problem}"
    return " ".join(e.format_message().split())


@contextlib.contextmanager
def quiet_libraries():
    """The CLI speaks for itself: Python warnings and the log records of the libraries it
    reads files with (trimesh logs a traceback for a file it cannot parse) would add lines
    to its one-line errors."""
    loggers = [logging.getLogger(name) for name in QUIET_LOGGERS]
    saved = [(lg, lg.level) for lg in loggers]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for lg in loggers:
            lg.setLevel(logging.CRITICAL + 1)
        try:
            yield
        finally:
            for lg, level in saved:
                lg.setLevel(level)


class OneLineErrors(TyperGroup):
    """The app's group: click's usage errors as one line each, exit 2; SIGTERM handled."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        clear_interrupt()
        previous = _install(signal.SIGTERM, on_sigterm)
        previous_int = _install(signal.SIGINT, on_sigint)
        code = 1
        try:
            with quiet_libraries():
                code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
            check_interrupted()  # one a library swallowed: the run did not end as asked
        except _NO_ARGS as e:
            e.show()  # the help text, as asked for by calling with no arguments
            code = e.exit_code
        except _click.ClickException as e:
            typer.echo(f"error: {usage_line(e)}", err=True)
            code = 2
        except (typer.Abort, KeyboardInterrupt):
            code = _interrupted_line(KeyboardInterrupt)
        except Terminated:
            code = _interrupted_line(Terminated)
        except NativeFailure as e:  # a crash kept in a child: its one line
            typer.echo(f"error: {first_line(e)}", err=True)
            code = 1
        except BaseException:
            # what an interruption left half-imported fails later (Open3D's "IntVector is already
            # registered"): the interruption is the cause, and the user's one line
            if interrupted() is None:
                raise
            code = _interrupted_line(interrupted())
        finally:
            release(ok=code in (0, None))  # the output folders the command claimed (v2r.io.outdir)
            _install(signal.SIGTERM, previous)
            _install(signal.SIGINT, previous_int)
        sys.exit(code if isinstance(code, int) else 0)


def _interrupted_line(kind) -> int:
    """Print the one line of an interrupted run; its exit status."""
    line, code = interruption_line(kind)
    typer.echo(line, err=True)
    return code


def _install(sig, handler):
    """signal.signal where allowed (only the main thread may), returning the previous handler."""
    try:
        return signal.signal(sig, handler)
    except (ValueError, TypeError):
        return None


def in_range(spec, parse=None):
    """A typer callback refusing an option value outside the interval ``spec`` (text, or a
    function giving it); ``parse`` converts the text first (e.g. a ``LOW-HIGH`` range)."""

    def check(value):
        if value is None:
            return value
        try:
            v = parse(value) if parse is not None else value
        except InputError as e:
            raise typer.BadParameter(e.problem) from None
        problem = range_problem(v, spec() if callable(spec) else spec)
        if problem:
            raise typer.BadParameter(problem)
        return v

    return check


def setting_range(cls: str, name: str, parse=None):
    """:func:`in_range` with the range of field ``name`` of the settings dataclass ``cls``
    (``"module:Class"`` under v2r), the range stated once, in its ``RANGES``."""
    return in_range(lambda: ranges_of(_named(cls))[name], parse)


def one_of(choices, parse=None, alias=None):
    """A typer callback refusing a value not among ``choices`` (a tuple, a function giving one, or ``"module:NAME"``
    of one under v2r: the list the library checks, stated once); ``parse`` turns the text
    into a tuple of values first (e.g. a comma-separated list), each of which must be one;
    ``alias`` (a function or ``"module:NAME"``) maps another spelling to its value first (a
    mode named by its pipeline)."""

    def check(value):
        if value is None:
            return value
        allowed = _named(choices) if isinstance(choices, str) else choices
        allowed = tuple(allowed() if callable(allowed) else allowed)  # a registry's list (modes:names)
        values = parse(value) if parse is not None else (value,)
        if alias is not None:
            spell = _named(alias) if isinstance(alias, str) else alias
            values = tuple(spell(v) for v in values)
        bad = [v for v in values if v not in allowed]
        if bad or not values:
            raise typer.BadParameter(f"{f'{bad[0]!r} is not one' if bad else 'give at least one'} of "
                                     f"{', '.join(allowed)}")
        return values if parse is not None else values[0]

    return check


def parsed_by(spec: str):
    """A typer callback turning the text through ``"module:NAME"`` (a function under v2r that
    raises InputError on a bad value) into its value; "" stays None, and a bad value is the
    option's one-line error."""

    def check(value):
        if not value:
            return None
        try:
            return _named(spec)(value)
        except InputError as e:
            raise typer.BadParameter(e.problem) from None

    return check


def _named(spec: str):
    """``"module:NAME"``: that name of module ``v2r.module``, imported when an option is parsed
    (not when the CLI is: ``v2r --help`` stays light)."""
    module, _, qual = spec.partition(":")
    return getattr(importlib.import_module(f"v2r.{module}"), qual)


def parse_range(text: str, cast=float) -> tuple:
    """'0.1-0.4' or '0.25' -> (low, high)."""
    try:
        parts = [cast(p) for p in text.split("-", 1)] if "-" in text.lstrip("-") else [cast(text)] * 2
    except ValueError:
        raise InputError(None, f"expected a number or a range LOW-HIGH, got {text!r}") from None
    lo, hi = parts
    if lo > hi:
        raise InputError(None, f"range {text!r} has low > high")
    return lo, hi


def parse_list(text: str) -> tuple[str, ...]:
    """'tto, rigid' -> ('tto', 'rigid'); empty items dropped."""
    return tuple(t.strip() for t in text.split(",") if t.strip())


def readable_help() -> None:
    """Help text in the usual notation: ``CASE_DIR`` for an argument (this typer writes a
    required one as ``{case_dir}``), ``INTEGER`` / ``PATH`` / ``TEXT`` for an option's value
    (``<int>``), and nothing after a flag (``<bool>``). Typer's own display methods are
    replaced where this version has them; an older or newer typer keeps its own text."""
    from typer import core

    def name(param) -> str:
        return param.metavar if param.metavar is not None else param.name.upper()

    def usage(self) -> str:
        text = name(self) if self.required else f"[{name(self)}]"
        return text + ("..." if self.nargs != 1 else "")

    def column(self) -> str:
        return name(self) + ("..." if self.metavar is None and self.nargs != 1 else "")

    def value_type(self, ctx):
        if getattr(self, "is_flag", False) or getattr(self, "count", False):
            return None
        if getattr(self, "metavar", None) is not None and isinstance(self, core.TyperOption):
            return self.metavar
        label = self.display_type(ctx).strip("<>")  # "int", "path", "list[str]", "a|b", ...
        return {"int": "INTEGER", "float": "FLOAT", "str": "TEXT", "list[str]": "TEXT"}.get(label, label.upper())

    arg, opt = core.TyperArgument, core.TyperOption
    if hasattr(arg, "_usage_display_name") and hasattr(arg, "_rich_display_name"):
        arg._usage_display_name, arg._rich_display_name = usage, column
    for cls in (arg, opt):
        if hasattr(cls, "display_type_rich"):
            cls.display_type_rich = value_type


readable_help()
