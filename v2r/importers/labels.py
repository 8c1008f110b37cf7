"""Liver masks from label images in the encodings real datasets use.

Encodings (anything else is refused: guessing would silently invert or drop the liver):

- ``"nonzero"``: two values, background 0 and liver 1 or 255 (labelme's ``label.png``,
  the usual binary masks). With class names (labelme's ``label_names.txt``) the liver
  is the value whose name is "liver", and any number of classes is allowed.
- ``"zero"``: liver 0, background one other value (the P2I-LReg synthetic ``lbl*.png``).

Label images are read with Pillow so that palette PNGs (labelme's) give their class
indices; OpenCV would expand the palette to colours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.decoding import check_image
from ..errors import InputError, missing

ENCODINGS = ("nonzero", "zero")


def read_label(path: str | Path) -> np.ndarray:
    """(H, W) int64 label values: palette indices for palette PNGs, gray levels otherwise.

    A colour image whose channels are all equal is read as gray; other colour images
    are refused (a colour-coded label has no fixed liver value).
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise missing(path)
    check_image(path, what="label", png=True)  # from the header: PNG, within the pixel budget
    try:
        with Image.open(path) as im:
            mode = im.mode
            arr = np.asarray(im)
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise InputError(path, f"unreadable image ({e})") from None
    if arr.ndim == 3:
        if mode in ("RGBA", "LA") and arr.shape[2] in (2, 4):
            arr = arr[..., :-1]
        if not (arr == arr[..., :1]).all():
            raise InputError(path, f"label is a colour image ({mode}); expected a single-channel or palette label")
        arr = arr[..., 0]
    if arr.ndim != 2 or not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool):
        raise InputError(path, f"label must be an integer image, got {arr.dtype} of shape {arr.shape}")
    return arr.astype(np.int64)


def read_label_names(path: str | Path) -> list[str] | None:
    """Class names, one a line (labelme's ``label_names.txt``), or None if the file is absent."""
    path = Path(path)
    if not path.is_file():
        return None
    names = [ln.strip() for ln in path.read_text(errors="replace").splitlines()]
    return [n for n in names if n]


def _values(arr: np.ndarray) -> list[int]:
    return [int(v) for v in np.unique(arr)]


def _shown(values: list[int]) -> str:
    return "{" + ", ".join(map(str, values[:8])) + (", ..." if len(values) > 8 else "") + "}"


def liver_mask(path: str | Path, encoding: str, names: list[str] | None = None,
               names_path: str | Path | None = None) -> np.ndarray:
    """(H, W) bool liver mask (True = liver) decoded from the label image at ``path``.

    encoding: "nonzero" or "zero" (see the module doc); names: class names indexed by
    label value ("nonzero" only), read from ``names_path``. Raises InputError on an
    unknown encoding, naming the file and the values found.
    """
    path = Path(path)
    if encoding not in ENCODINGS:
        raise InputError(None, f"unknown mask encoding {encoding!r} (choose from {', '.join(ENCODINGS)})")
    arr = read_label(path)
    values = _values(arr)
    if encoding == "zero":
        if len(values) > 2 or (len(values) == 2 and values[0] != 0):
            raise InputError(path, f"unknown mask encoding: values {_shown(values)}; expected liver = 0 "
                                   "and one background value")
        return arr == 0
    if names is not None:
        where = names_path or "label names"
        lower = [n.lower() for n in names]
        if "liver" not in lower:
            raise InputError(where, f"no class named 'liver' among {names}")
        if values[-1] >= len(names):
            raise InputError(path, f"label value {values[-1]} has no name in {where} ({len(names)} classes)")
        return arr == lower.index("liver")
    if set(values) <= {0, 1}:
        return arr == 1
    if set(values) <= {0, 255}:
        return arr == 255
    raise InputError(path, f"unknown mask encoding: values {_shown(values)}; expected {{0, 1}} or {{0, 255}} "
                           "with liver = the non-zero value")
