"""JSON in v2r's files: bounded, strict reading, and JSON-ready values for writing.

Reading refuses, as one-line InputErrors, what Python's ``json`` would accept silently or
crash on: a duplicate key (the last would win), ``NaN`` / ``Infinity`` (not JSON), an
integer of more than ``MAX_INT_DIGITS`` digits (Python refuses more than 4300 with a
ValueError), nesting deeper than ``MAX_DEPTH`` (deeper still is a RecursionError), and a
file over ``MAX_BYTES``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import InputError

MAX_BYTES = 64 * 2**20
MAX_DEPTH = 32
MAX_INT_DIGITS = 30


class _Refused(Exception):
    pass


def _pairs(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise _Refused(f"duplicate key {k!r}")
        d[k] = v
    return d


def _int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise _Refused(f"an integer of {len(text.lstrip('-'))} digits")
    return int(text)


def _constant(name: str):
    raise _Refused(f"{name} is not a JSON number")


def _depth(x) -> int:
    """Nesting depth of a parsed JSON value, without recursion."""
    deepest, stack = 0, [(x, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (dict, list)):
            deepest = max(deepest, d)
            stack += [(c, d + 1) for c in (v.values() if isinstance(v, dict) else v)]
    return deepest


def loads(text: str, path: str | Path | None = None):
    """Parse JSON text strictly (see the module doc); InputError naming ``path``."""
    try:
        x = json.loads(text, object_pairs_hook=_pairs, parse_int=_int, parse_constant=_constant)
    except _Refused as e:
        raise InputError(path, f"not valid JSON for v2r: {e}") from None
    except RecursionError:
        raise InputError(path, f"not valid JSON for v2r: nested deeper than {MAX_DEPTH} levels") from None
    except (ValueError, TypeError) as e:  # JSONDecodeError is a ValueError
        raise InputError(path, f"not valid JSON ({e})") from None
    if _depth(x) > MAX_DEPTH:
        raise InputError(path, f"not valid JSON for v2r: nested deeper than {MAX_DEPTH} levels")
    return x


def read_regular(path: str | Path, max_bytes: int, what: str = "a v2r file") -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes``: a device (a symlink to
    /dev/zero would be read until memory runs out), a FIFO (would block forever), a socket
    or a folder is refused before any read, by the opened descriptor's own type (opened
    non-blocking, so a FIFO without a writer does not stall the open)."""
    import os
    import stat

    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise InputError(path, "missing") from None
    except OSError as e:
        raise InputError(path, f"unreadable ({e.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = "a folder" if stat.S_ISDIR(st.st_mode) else "a device, FIFO or socket"
            raise InputError(path, f"is {kind}, not a regular file")
        if st.st_size > max_bytes:
            raise InputError(path, f"is {st.st_size / 2**20:.1f} MB, more than {what} may be "
                                   f"({max_bytes / 2**20:g} MB)")
        os.set_blocking(fd, True)
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as e:
        raise InputError(path, f"unreadable ({e.strerror})") from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:  # grew while read
        raise InputError(path, f"is more than {what} may be ({max_bytes / 2**20:g} MB)")
    return data


def read_json(path: str | Path, max_bytes: int = MAX_BYTES) -> dict:
    """A JSON object from ``path`` (see :func:`loads`); InputError when missing, not a
    regular file, larger than ``max_bytes``, not UTF-8, invalid, or not an object."""
    path = Path(path)
    data = read_regular(path, max_bytes, "a v2r JSON file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(path, f"not valid JSON (not UTF-8: {e.reason} at byte {e.start})") from None
    d = loads(text, path)
    if not isinstance(d, dict):
        raise InputError(path, "expected a JSON object")
    return d


def json_safe(x):
    """NaN/inf → None (strict JSON), numpy → Python, tuples → lists, keys → strings."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_json(path: Path, d: dict) -> None:
    """``d`` as indented JSON (UTF-8) at ``path``."""
    with open(path, "w", encoding="utf-8") as f:
        json.dump(d, f, indent=2)
        f.write("\n")
