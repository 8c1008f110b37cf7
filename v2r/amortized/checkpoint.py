"""Checkpoints of the amortized network: weights, architecture, training state, provenance.

A checkpoint is a ``torch.save`` dict read back with ``weights_only=True`` (tensors and
plain Python values only, nothing executed on load):

    format: "v2r-checkpoint/1"; v2r_version; network: NetworkSettings as a dict;
    model: state_dict; stage, step: where training stood; config: the training settings;
    split: the training patients and test livers (names, mesh hashes); history: the curves;
    optimizer / scheduler: present in training checkpoints, dropped from shipped ones.

A missing, unreadable or incompatible file is an :class:`~v2r.errors.InputError`.
"""

from __future__ import annotations

import os
import tempfile
from functools import lru_cache
from pathlib import Path

import torch

from ..errors import InputError, first_line, missing
from .network import NetworkSettings, Vis2RegNet

FORMAT = "v2r-checkpoint/1"
SHIPPED = Path(__file__).resolve().parent / "checkpoints" / "vis2reg-cpu.pt"


def v2r_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("v2r")
    except metadata.PackageNotFoundError:
        return "unknown"


def default_checkpoint() -> Path:
    """The checkpoint shipped inside the package (found after ``pip install -e .`` or a wheel)."""
    return SHIPPED


def save_checkpoint(path: str | Path, net: Vis2RegNet, **extra) -> Path:
    """Write ``net`` and ``extra`` (JSON-like values and tensors) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    d = {"format": FORMAT, "v2r_version": v2r_version(), "network": net.settings.to_dict(),
         "model": net.state_dict(), **extra}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        torch.save(d, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict, validated: InputError when missing, unreadable or of another format."""
    path = Path(path)
    if not path.is_file():
        raise missing(path, "checkpoint")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several kinds for corrupt or foreign files
        raise InputError(path, f"not a readable v2r checkpoint ({first_line(e, typed=True)[:160]})") \
            from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        got = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise InputError(path, f"not a v2r checkpoint (format {got!r}, expected {FORMAT!r})")
    for key in ("network", "model"):
        if key not in d:
            raise InputError(path, f"checkpoint has no {key!r}")
    return d


def network_from_checkpoint(d: dict, path: str | Path | None = None) -> Vis2RegNet:
    """The network of a checkpoint dict (eval mode); InputError if its settings or weights
    do not fit this version of v2r."""
    try:
        settings = NetworkSettings.from_dict(d["network"])
    except (TypeError, ValueError) as e:
        raise InputError(path, f"checkpoint's network settings are incompatible with this v2r ({e})") from None
    net = Vis2RegNet(settings)
    try:
        net.load_state_dict(d["model"], strict=True)
    except RuntimeError as e:
        first = first_line(e)[:160]
        raise InputError(path, f"checkpoint's weights do not fit its network ({first})") from None
    return net.eval()


def load_network(path: str | Path | None = None) -> Vis2RegNet:
    """The network of the checkpoint at ``path`` (None: the shipped one), in eval mode.

    Cached per file (path, size, modification time): registering many cases loads it once.
    """
    path = Path(path) if path else default_checkpoint()
    if path.is_dir():
        raise missing(path, "checkpoint")
    if not path.is_file():
        hint = " (the shipped checkpoint: reinstall v2r or train one with `v2r train`)" if path == SHIPPED else ""
        raise InputError(path, "checkpoint missing" + hint)
    st = path.stat()
    return _cached(str(path.resolve()), st.st_size, st.st_mtime_ns)


@lru_cache(maxsize=2)
def _cached(path: str, size: int, mtime_ns: int) -> Vis2RegNet:
    return network_from_checkpoint(read_checkpoint(path), path)
