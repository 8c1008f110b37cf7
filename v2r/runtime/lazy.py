"""Lazily imported public names of a package (so importing it stays light), and a torch
tensor check that imports nothing."""

from __future__ import annotations

import importlib
import sys


def lazy_attributes(package: str, table: dict[str, str]):
    """Module-level ``(__getattr__, __dir__)`` for ``package`` whose public names are
    imported from their submodule on first use; table: name -> submodule (relative)."""

    def __getattr__(name: str):
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{module}", package), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(table))

    return __getattr__, __dir__


def is_tensor(x) -> bool:
    """Whether ``x`` is a torch tensor, without importing torch: a tensor can only exist once
    torch is imported, so numpy-only users (the CLI's checks, the metrics, elastic ICP, the
    patient network) never pay its import."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)
