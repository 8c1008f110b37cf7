"""The boundary: the case format, bounded decoding of its files, strict JSON and TOML settings,
units, plausibility checks, output folders written whole, and the patient cache. Lengths in mm."""
