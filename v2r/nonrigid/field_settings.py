"""Architecture of the displacement field (:class:`v2r.nonrigid.field.DisplacementField`): a
setting of the fit, kept free of torch so that pipeline settings load without it."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FieldSettings:
    """Architecture of :class:`DisplacementField`.

    hidden, layers: width and number of sine layers. omega0: SIREN frequency of the
    hidden layers; first_omega0: of the first layer (30 in the SIREN paper; lower values
    give a smoother, better extrapolating field). pe_frequencies: NeRF-style octaves
    of the positional encoding (0 = raw coordinates only). feature_dim: width of the
    optional per-point feature f(x). out_scale: the last layer's initial weight scale
    (0 = Δ ≡ 0 at the start, the paper's identity initialisation).
    """

    hidden: int = 128
    layers: int = 3
    omega0: float = 30.0
    first_omega0: float = 30.0
    pe_frequencies: int = 4
    feature_dim: int = 0
    out_scale: float = 0.0
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    # hidden 4096 x 32 layers is 5e8 parameters (~9 GB with their gradients and Adam's state; a
    # registration with it had not ended after 40 s); 1024 x 16 is still 8 x 5 the defaults
    RANGES = {
        "hidden": "[1, 1024]", "layers": "[1, 16]", "omega0": "(0, 1000]", "first_omega0": "(0, 1000]",
        "pe_frequencies": "[0, 16]", "feature_dim": "[0, 4096]", "out_scale": "[0, inf)"
    }
