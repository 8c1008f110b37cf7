"""Which device the torch parts run on: ``--device auto|cpu|cuda``.

CPU is the reference (the tests check it; one thread is bit-reproducible). "auto" takes
CUDA when torch sees a GPU. What honours the device (the rest stays on the CPU):
the rasterizer (:func:`v2r.render.points.rasterize_points` follows its points' device; its
discrete part always runs in numpy) and the amortized network (weights and inputs moved,
outputs brought back). The TTO (``v2r.tto.fit_tto``) builds its tensors on the CPU: its
device threading waits for the split of ``v2r/tto.py``.
"""

from __future__ import annotations

from ..errors import InputError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str = "cpu"):
    """``torch.device`` for "auto" (CUDA if available, else CPU), "cpu" or "cuda"
    (InputError when torch sees no GPU)."""
    import torch

    if name not in DEVICES:
        raise InputError(None, f"unknown device {name!r}; choose from {', '.join(DEVICES)}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError(None, "--device cuda: torch sees no CUDA GPU here (this torch build: "
                               f"{torch.__version__}); use --device cpu or auto")
    return torch.device(name)


_CURRENT = None


def current():
    """The device chosen with :func:`use` (CPU unless a caller chose another)."""
    import torch

    return _CURRENT if _CURRENT is not None else torch.device("cpu")


class use:
    """``with use(device):`` the torch parts that honour a device run there."""

    def __init__(self, device):
        self.device = device

    def __enter__(self):
        global _CURRENT
        self.before, _CURRENT = _CURRENT, self.device
        return self.device

    def __exit__(self, *exc):
        global _CURRENT
        _CURRENT = self.before
