"""The nonconvex time / tau-domain EMPC of thesis Eq. (7.2.1), solved by IPOPT via CasADi
(:mod:`.formulation`: the re-solves; :mod:`.by_mode`: mode-dependent delays; :mod:`.build`:
the NLP; :mod:`.model`: the train and track as CasADi expressions; :mod:`.settings`)."""

from railmpc.formulations.nonconvex.by_mode import ByBrakingMode
from railmpc.formulations.nonconvex.formulation import NonconvexFormulation
from railmpc.formulations.nonconvex.settings import EnergyAt, NonconvexSettings

__all__ = ["ByBrakingMode", "EnergyAt", "NonconvexFormulation", "NonconvexSettings"]
