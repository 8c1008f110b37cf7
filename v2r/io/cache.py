"""The patient cache: what depends only on the preop mesh, computed once per content hash.

In per-patient planning one preop liver is registered to many cases (frames, views,
operations). Everything a stage derives from the preop alone (and from the settings that
shape it) is an *item* of a :class:`Kind`: the TTO's surface samples, the rigid seed's
model surface and FPFH, the elastic model (TetGen mesh, stiffness). :func:`fetch` returns
an item from, in order, this process's memory, the active on-disk :class:`Cache`, or by
building it (and then storing it in both).

On disk an item is one ``<kind>-<key>.npz`` whose ``key`` hashes the item's inputs (the
mesh's bytes, the settings' repr, the seed or random state) with :data:`FORMAT` and the
kind's own version; the file holds a ``__meta__`` record with those and a SHA-256 digest
of the arrays. An entry that fails to read, or whose format, version, key or digest does
not match, is rebuilt and rewritten, never trusted. Entries are written to a temporary
file in the same folder and renamed into place, so a reader never sees half an entry.

Which cache is active is a context (:func:`use`): ``v2r register`` and ``v2r prepare`` use
``~/.cache/v2r`` (``V2R_CACHE`` overrides it; ``--no-cache`` turns the disk off); the
library alone keeps items in memory only. :func:`recording` collects what each fetch did
(``memory``, ``hit``, ``miss``, ``rebuilt: <why>``, ``off``), which ``register`` writes to
``result.json`` (``extra.cache``).
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import io
import json
import os
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

# Bump when the file layout changes: every older entry is then rebuilt.
FORMAT = 1
MEMORY_ITEMS = 16


@dataclass(frozen=True)
class Kind:
    """A kind of item: its file-name prefix, its version (bump when the item's content or
    the code that builds it changes), and how it becomes arrays and back."""

    name: str
    version: int
    encode: Callable[[Any], dict[str, np.ndarray]]
    decode: Callable[[dict[str, np.ndarray]], Any]


def default_root() -> Path:
    """``$V2R_CACHE``, else ``~/.cache/v2r``."""
    env = os.environ.get("V2R_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "v2r"


def content_key(*parts) -> str:
    """A hex digest of ``parts``: numpy arrays by dtype, shape and bytes; anything else by repr."""
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"array {a.dtype.str} {a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(f"repr {p!r}".encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name} {a.dtype.str} {a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class Cache:
    """An on-disk store of items under ``root`` (one ``.npz`` per item)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, kind: Kind, key: str) -> Path:
        return self.root / f"{kind.name}-{key}.npz"

    def read(self, kind: Kind, key: str) -> tuple[dict[str, np.ndarray] | None, str]:
        """(arrays, "hit"), or (None, "miss") without an entry, or (None, "rebuilt: <why>")
        for an entry that cannot be trusted."""
        path = self.path(kind, key)
        if not path.is_file():
            return None, "miss"
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            meta = json.loads(str(arrays.pop("__meta__")))
        except Exception as e:  # noqa: BLE001 - a truncated or foreign file is simply not an entry
            return None, f"rebuilt: unreadable ({type(e).__name__})"
        expected = {"format": FORMAT, "kind": kind.name, "version": kind.version, "key": key}
        for k, v in expected.items():
            if meta.get(k) != v:
                return None, f"rebuilt: stale ({k} {meta.get(k)!r} != {v!r})"
        if meta.get("digest") != _digest(arrays):
            return None, "rebuilt: corrupt (digest mismatch)"
        return arrays, "hit"

    def write(self, kind: Kind, key: str, arrays: dict[str, np.ndarray]) -> str | None:
        """Store an item atomically (temporary file in the same folder, then a rename).
        Returns None, or why it could not be stored: the cache only saves time, so a store
        that fails (read-only, full, an entry path taken by a folder) leaves the item in
        memory and the run goes on."""
        meta = {"format": FORMAT, "kind": kind.name, "version": kind.version, "key": key,
                "digest": _digest(arrays)}
        buf = io.BytesIO()
        np.savez(buf, __meta__=np.array(json.dumps(meta)), **arrays)
        path = self.path(kind, key)
        tmp = None
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".tmp", dir=self.root)
            with os.fdopen(fd, "wb") as f:
                f.write(buf.getbuffer())
            os.replace(tmp, path)
        except OSError as e:
            return f"{e.filename or path}: {e.strerror or type(e).__name__}"
        finally:
            if tmp is not None and os.path.lexists(tmp):
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
        return None


def unusable(root: str | Path) -> str | None:
    """Why the folder ``root`` cannot hold the patient cache (a file on the way, ``/proc``,
    ``/sys``, read-only, no permission), or None; nothing is left behind."""
    from ..errors import InputError
    from .outdir import check_location

    root = Path(root)
    try:
        check_location(root)
    except InputError as e:
        return e.problem
    if root.is_dir():
        try:
            fd, probe = tempfile.mkstemp(prefix=".v2r-probe-", dir=root)
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            return f"cannot write in it ({e.strerror})"
    return None


def open_store(root: str | Path | None = None, off: bool = False) -> tuple[Cache | None, str | None]:
    """The on-disk cache at ``root`` (None: :func:`default_root`), or None when ``off``; where
    the location is unusable (a read-only HOME, ``/proc``, under a file), None and the
    warning that says so: the run goes on with the memory tier alone."""
    if off:
        return None, None
    root = Path(root) if root is not None else default_root()
    why = unusable(root)
    if why:
        return None, f"patient cache {root}: {why}; this run goes on without the disk cache"
    return Cache(root), None


def not_stored(record: dict[str, str]) -> list[str]:
    """The warnings of a :func:`recording`: the items the disk cache could not store."""
    return [f"patient cache: {name} was built but not stored ({status.split('not stored: ', 1)[1]}); the next "
            "run builds it again" for name, status in record.items() if "not stored: " in status]


_ACTIVE: contextvars.ContextVar[Cache | None] = contextvars.ContextVar("v2r_cache", default=None)
_RECORD: contextvars.ContextVar[dict | None] = contextvars.ContextVar("v2r_cache_record", default=None)
_MEMORY: OrderedDict[tuple[str, str], Any] = OrderedDict()


@contextlib.contextmanager
def use(cache: Cache | None):
    """Make ``cache`` (None: memory only) the one :func:`fetch` reads and writes."""
    token = _ACTIVE.set(cache)
    try:
        yield cache
    finally:
        _ACTIVE.reset(token)


@contextlib.contextmanager
def recording():
    """Collect ``{kind name: status}`` of every :func:`fetch` inside the block."""
    record: dict[str, str] = {}
    token = _RECORD.set(record)
    try:
        yield record
    finally:
        _RECORD.reset(token)


def active() -> Cache | None:
    """The on-disk cache :func:`fetch` uses now (None: memory only)."""
    return _ACTIVE.get()


def clear_memory() -> None:
    """Forget the items kept in this process (the disk is left alone)."""
    _MEMORY.clear()


def fetch(kind: Kind, key_parts: tuple, build: Callable[[], Any]) -> Any:
    """The item of ``kind`` for inputs ``key_parts``, built by ``build()`` only when neither
    memory nor the active cache holds a sound copy. An item found in memory that the active
    cache lacks (built in this process before that cache was active: a notebook's
    ``register`` then ``prepare``, a reused Ray worker) is stored there too."""
    key = content_key(FORMAT, kind.name, kind.version, *key_parts)
    cache = _ACTIVE.get()
    mem_key = (kind.name, key)
    if mem_key in _MEMORY:
        item = _recall(mem_key)
        status = "memory"
        if cache is not None and not cache.path(kind, key).is_file():
            problem = cache.write(kind, key, kind.encode(item))
            status = f"memory; not stored: {problem}" if problem else "memory; stored"
        _note(kind, status)
        return item
    status = "off"
    item = None
    if cache is not None:
        arrays, status = cache.read(kind, key)
        if arrays is not None:
            try:
                item = kind.decode(arrays)
            except Exception as e:  # noqa: BLE001 - arrays that do not make the item: rebuild
                status = f"rebuilt: undecodable ({type(e).__name__})"
    if item is None:
        item = build()
        if cache is not None:
            problem = cache.write(kind, key, kind.encode(item))
            if problem:
                status = f"{status}; not stored: {problem}"
    _note(kind, status)
    return _keep(mem_key, item)


def key_of(kind: Kind, key_parts: tuple) -> str:
    """The key :func:`fetch` files an item of ``kind`` for ``key_parts`` under."""
    return content_key(FORMAT, kind.name, kind.version, *key_parts)


def entry_path(kind: Kind, key_parts: tuple) -> Path | None:
    """Where the active cache keeps that item (None: memory only); an item's own run files
    may live beside it (the patient network's training folder)."""
    c = _ACTIVE.get()
    return None if c is None else c.path(kind, key_of(kind, key_parts))


def put(kind: Kind, key_parts: tuple, item: Any) -> str | None:
    """Store ``item`` under ``key_parts``, replacing what was there (an index that names the
    latest of several items), in memory and in the active cache; returns why the disk could
    not take it, or None."""
    key = key_of(kind, key_parts)
    _keep((kind.name, key), item)
    c = _ACTIVE.get()
    return None if c is None else c.write(kind, key, kind.encode(item))


def held(kind: Kind, key_parts: tuple) -> bool:
    """Whether :func:`fetch` would find the item without building it: in memory, or as an
    entry of the active cache (not yet checked: a bad entry is still rebuilt by fetch)."""
    key = key_of(kind, key_parts)
    cache = _ACTIVE.get()
    return (kind.name, key) in _MEMORY or (cache is not None and cache.path(kind, key).is_file())


def remember(name: str, key_parts: tuple, build: Callable[[], Any]) -> Any:
    """The memory tier of :func:`fetch` alone, for what is worth reusing within a process (the
    cases of one patient in a batch) but not worth a file: built once per content of
    ``key_parts``, kept among this process's items."""
    mem_key = (name, content_key(FORMAT, name, *key_parts))
    return _recall(mem_key) if mem_key in _MEMORY else _keep(mem_key, build())


def memory_keys() -> list[tuple[str, str]]:
    """The keys of the items this process holds in memory now."""
    return list(_MEMORY)


def memory_items(exclude=()) -> dict[tuple[str, str], Any]:
    """The items held in memory (but those of ``exclude``) that pickle: what a forked child
    hands back to its parent (:mod:`v2r.runtime.ahead`)."""
    import pickle

    out = {}
    for k, item in _MEMORY.items():
        if k in exclude:
            continue
        try:
            pickle.dumps(item)
        except Exception:  # noqa: BLE001 - an item that cannot travel is rebuilt where needed
            continue
        out[k] = item
    return out


def adopt(items: dict[tuple[str, str], Any], record: dict[str, str]) -> None:
    """Take in what a forked child did (:mod:`v2r.runtime.ahead`): its memory items, and the statuses
    it recorded into the current :func:`recording` block."""
    for k, item in items.items():
        _keep(k, item)
    for name, status in record.items():
        _note_name(name, status)


def _recall(mem_key: tuple) -> Any:
    """An item held in memory, marked as the most recently used."""
    _MEMORY.move_to_end(mem_key)
    return _MEMORY[mem_key]


def _keep(mem_key: tuple, item: Any) -> Any:
    """Hold ``item`` in memory, dropping the least recently used beyond ``MEMORY_ITEMS``."""
    _MEMORY[mem_key] = item
    while len(_MEMORY) > MEMORY_ITEMS:
        _MEMORY.popitem(last=False)
    return item


def _note(kind: Kind, status: str) -> None:
    _note_name(kind.name, status)


def _note_name(name: str, status: str) -> None:
    """Record where the item came from; a later fetch of it from memory (another stage using
    the same item) does not hide that."""
    record = _RECORD.get()
    if record is not None and not (status == "memory" and name in record):
        record[name] = status


# ---------------------------------------------------------------- codecs shared by the kinds

def rng_state(rng: np.random.Generator) -> str:
    """A numpy Generator's state as JSON (part of a key, or stored with an item)."""
    return json.dumps(rng.bit_generator.state, sort_keys=True)


def set_rng_state(rng: np.random.Generator, state: str) -> None:
    rng.bit_generator.state = json.loads(state)


def fetch_random(kind: Kind, key_parts: tuple, rng: np.random.Generator,
                 build: Callable[[np.random.Generator], Any]) -> Any:
    """:func:`fetch` for an item drawn from ``rng``: the key includes the state before, the
    item carries the state after, and ``rng`` is left in that state whether the item was
    built or read, so later draws are the same either way. ``kind`` must encode and decode
    ``(item, state_after)`` pairs."""

    def make():
        item = build(rng)
        return item, rng_state(rng)

    item, after = fetch(kind, (*key_parts, rng_state(rng)), make)
    set_rng_state(rng, after)
    return item


def sparse_to_arrays(prefix: str, m) -> dict[str, np.ndarray]:
    """A scipy CSR matrix as ``<prefix>_data / _indices / _indptr / _shape`` arrays."""
    m = m.tocsr()
    return {f"{prefix}_data": m.data, f"{prefix}_indices": m.indices, f"{prefix}_indptr": m.indptr,
            f"{prefix}_shape": np.asarray(m.shape, dtype=np.int64)}


def sparse_from_arrays(prefix: str, d: dict[str, np.ndarray]):
    import scipy.sparse as sp

    return sp.csr_matrix((d[f"{prefix}_data"], d[f"{prefix}_indices"], d[f"{prefix}_indptr"]),
                         shape=tuple(int(x) for x in d[f"{prefix}_shape"]))
