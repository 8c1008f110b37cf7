"""What ``v2r register`` writes and how it is read back: result.json and the meshes, the HTML
report, exports for 3D Slicer and ParaView, ``v2r warp`` and small plots. Lengths in mm."""
