"""Synthetic cases with ground truth: smooth and biomechanical deformations, ray-cast views,
instruments and depth errors (``v2r synth``). Lengths in mm."""
