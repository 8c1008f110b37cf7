"""The robust rigid seed (Vis2Reg's rigid stage): see :mod:`v2r.rigid.seed`."""

from .seed import Candidate, ExternalMatches, RigidSeed, RigidSettings, rigid_seed

__all__ = ["Candidate", "ExternalMatches", "RigidSeed", "RigidSettings", "rigid_seed"]
