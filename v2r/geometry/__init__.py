"""Geometry of the preop liver and the cameras: similarity transforms, pinhole cameras, surface
properties, volume meshes and distance to data. Lengths in mm."""
