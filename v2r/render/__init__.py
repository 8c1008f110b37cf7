"""Rendering: the differentiable point rasterizer (``points``) and exact ray casting of meshes
(``raycast``). Camera frame, mm."""
