"""Importers: real data in other layouts written as v2r cases (``v2r import KIND SRC OUT_DIR``).

- :mod:`.p2ilreg`: the P2I-LReg / Self-P2IR dataset (real and synthetic keyframes).
- :mod:`.rgbd`: a plain folder of RGB-D frames with masks and one intrinsics file.

Shared pieces, one concept each: :mod:`.units` (length units of meshes, clouds and
depth), :mod:`.labels` (mask encodings), :mod:`.intrinsics` (intrinsics and distortion
files), :mod:`.undistort` (lens undistortion to an ideal pinhole), :mod:`.caseset`
(grouping frames into F-view cases and writing them all atomically).

Everything an importer writes is in millimetres and in the case format of
``docs/case-format.md``; the layouts and conventions are in ``docs/importers.md``.
"""
