"""Judging registrations: the metrics (TRE, RRE, Dice), ``v2r bench``, ``v2r compare``, peers
and information bounds. Lengths in mm, angles in degrees."""
