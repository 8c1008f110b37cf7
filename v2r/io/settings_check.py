"""Settings dataclasses from TOML tables: keys, types and every value's valid range.

A settings dataclass states the valid range of each numeric field in one place, beside its
fields, as a class attribute (not annotated, so not a field) mapping field names to intervals
in the usual notation (brackets closed, parentheses open; ``inf`` unbounded)::

    RANGES = {"iters": "[0, inf)", "icp_trim": "(0, 1]"}

A tuple field's range holds for each of its elements; ``None`` (an optional field left
unset) is not checked. Choices of string fields stay with the dataclass's own
``__post_init__``. :func:`range_errors` is the one check of those ranges (no torch: loading a
pipeline stays light); :func:`section_from_dict` applies it to what a pipeline or training
TOML gives, and the CLI to its options (``v2r.cli.app``), so that an error names the key.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from pathlib import Path
from typing import NamedTuple

from ..errors import InputError, first_line, missing

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, from PyPI
    import tomli as tomllib


class Interval(NamedTuple):
    """lo, hi: bounds (±inf when open-ended); lo_closed / hi_closed: bound included; text: as written."""

    lo: float
    hi: float
    lo_closed: bool
    hi_closed: bool
    text: str

    def __contains__(self, x) -> bool:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or math.isnan(x):
            return False
        above = x >= self.lo if self.lo_closed else x > self.lo
        below = x <= self.hi if self.hi_closed else x < self.hi
        return above and below


@functools.lru_cache(maxsize=None)
def interval(text: str) -> Interval:
    """Parse ``"[0, 1)"``-style interval notation (``inf`` / ``-inf`` allowed)."""
    t = text.strip()
    if len(t) < 5 or t[0] not in "[(" or t[-1] not in "])" or t.count(",") != 1:
        raise ValueError(f"not an interval: {text!r}")
    lo, hi = (float(p) for p in t[1:-1].split(","))
    if not lo <= hi:
        raise ValueError(f"empty interval: {text!r}")
    return Interval(lo, hi, t[0] == "[", t[-1] == "]", t)


def ranges_of(cls) -> dict[str, Interval]:
    """The parsed ``RANGES`` of a settings dataclass (empty when it has none)."""
    return {k: interval(v) for k, v in getattr(cls, "RANGES", {}).items()}


def range_problem(value, spec: str | Interval) -> str | None:
    """None if ``value`` (a number, or a tuple / list of numbers) lies in ``spec``, else the problem."""
    iv = interval(spec) if isinstance(spec, str) else spec
    for v in value if isinstance(value, (tuple, list)) else (value,):
        if v not in iv:
            return f"{v!r} is outside {iv.text}"
    return None


def range_errors(obj, prefix: str = "") -> list[tuple[str, str]]:
    """Every (key, problem) where a field of the settings dataclass ``obj`` (nested settings
    included, keys dotted) is outside its range."""
    out = []
    ranges = ranges_of(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = prefix + f.name
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out += range_errors(value, key + ".")
        elif f.name in ranges and value is not None:
            problem = range_problem(value, ranges[f.name])
            if problem:
                out.append((key, problem))
    return out


def check_ranges(obj, path: str | Path | None = None, section: str = "") -> None:
    """InputError naming the first field of ``obj`` outside its range (``[section] key``)."""
    errors = range_errors(obj)
    if errors:
        key, problem = errors[0]
        raise InputError(path, f"{f'[{section}] ' if section else ''}{key}: {problem}")


def unranged_fields(cls) -> list[str]:
    """Numeric fields of ``cls`` (int, float, or tuples of them) that have no range, and
    range keys that name no field: both mistakes (``tests/test_settings_check.py``)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    numeric = (int, float)
    missing = []
    for name in names:
        hint = hints[name]
        args = [a for a in typing.get_args(hint) if a is not type(None) and a is not Ellipsis]
        inner = [a for arg in args for a in (typing.get_args(arg) or (arg,))] if args else [hint]
        if any(a in numeric for a in inner) and bool not in inner and name not in ranges_of(cls):
            missing.append(name)
    missing += [k for k in ranges_of(cls) if k not in names]
    return sorted(missing)


# ---------------------------------------------------------------- from TOML tables

def read_toml(path: str | Path, what: str = "TOML file") -> dict:
    """A parsed TOML file; InputError when missing or invalid."""
    path = Path(path)
    if not path.is_file():
        raise missing(path, what)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except (OSError, UnicodeDecodeError, RecursionError, ValueError) as e:  # TOMLDecodeError is a ValueError
        raise InputError(path, f"not valid TOML ({first_line(e)})") from None


def section_from_dict(cls: type, table: dict, path: Path | None, section: str, start=None):
    """An instance of the settings dataclass ``cls`` from a TOML table, values type- and
    range-checked; keys not given keep the values of ``start`` (default: the dataclass's
    defaults). A nested settings dataclass is a sub-table ``[section.key]`` whose missing
    keys keep ``start``'s values, or that field's own default (not its class's)."""
    if not isinstance(table, dict):
        raise InputError(path, f"'{section}' must be a table [{section}]")
    hints = typing.get_type_hints(cls)
    fields_ = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in table.items():
        if key not in fields_:
            raise InputError(path, f"unknown key {key!r} in [{section}]; valid keys: {', '.join(fields_)}")
        inner = getattr(start, key) if start is not None else _field_default(fields_[key])
        kwargs[key] = _coerce(value, hints[key], path, f"{section}.{key}", inner)
    for key, value in kwargs.items():
        problem = key in ranges_of(cls) and value is not None and range_problem(value, ranges_of(cls)[key])
        if problem:
            raise InputError(path, f"[{section}] {key}: {problem}")
    try:
        return dataclasses.replace(start, **kwargs) if start is not None else cls(**kwargs)
    except (ValueError, InputError) as e:
        raise InputError(path, f"[{section}]: {e.problem if isinstance(e, InputError) else e}") from None


def _field_default(f: dataclasses.Field):
    """A dataclass field's own default (None when it has none)."""
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def _coerce(value, hint, path, where: str, start=None):
    """A TOML value as the field's type (int → float allowed, list → tuple, ``tuple[X, ...]``
    any length, table → nested settings dataclass, starting from ``start``)."""
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise InputError(path, f"'{where}' must be a table [{where}]")
        return section_from_dict(hint, value, path, where, start)
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):  # Optional[X]: TOML has no null, so an X
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(options) == 1:
            return _coerce(value, options[0], path, where, start)
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            if not isinstance(value, list) or not value:
                raise InputError(path, f"'{where}' must be a non-empty list, got {value!r}")
            return tuple(_coerce(v, args[0], path, where) for v in value)
        if not isinstance(value, list) or len(value) != len(args):
            raise InputError(path, f"'{where}' must be a list of {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, path, where) for v, a in zip(value, args))
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(path, f"'{where}' must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(path, f"'{where}' must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(path, f"'{where}' must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise InputError(path, f"'{where}' must be a string, got {value!r}")
        return value
    return value
