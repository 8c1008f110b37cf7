"""Files shipped beside the code: the named pipelines (``pipelines/*.toml``) and the training
config of the shipped checkpoint (``training/*.toml``).

Both folders sit at the top of the repository, where users look for them. A wheel (or
``pip install .``) carries them inside the package as ``v2r/pipelines`` and ``v2r/training``
(``[tool.setuptools.package-dir]`` in pyproject.toml), found with :mod:`importlib.resources`;
a source checkout (``pip install -e .``, or ``PYTHONPATH`` at the repository) has them at the top.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

SHIPPED = ("pipelines", "training")


def shipped_dir(name: str) -> Path:
    """The folder of shipped files ``name`` ("pipelines" or "training") on disk."""
    if name not in SHIPPED:
        raise ValueError(f"no shipped folder {name!r} (choose from {', '.join(SHIPPED)})")
    inside = resources.files("v2r") / name
    if inside.is_dir():
        # pip installs wheels unzipped, so the package's folder is a plain directory.
        return Path(str(inside))
    return Path(__file__).resolve().parents[2] / name
