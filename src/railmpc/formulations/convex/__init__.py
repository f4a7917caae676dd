"""The convex position-domain EMPC of thesis Eq. (5.2.1), solved by Clarabel
(:mod:`.formulation`: the re-solves; :mod:`.template`: the rows assembled once;
:mod:`.rows`: the rows linearised at the last plan; :mod:`.settings`)."""

from railmpc.formulations.convex.formulation import ConvexFormulation
from railmpc.formulations.convex.settings import ConvexSettings, EnergyTerm

__all__ = ["ConvexFormulation", "ConvexSettings", "EnergyTerm"]
