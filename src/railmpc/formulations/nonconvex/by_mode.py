"""Mode-dependent delays for the nonconvex formulation: one problem per braking delay."""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

from railmpc.formulations.base import PlanRequest, SolveResult
from railmpc.formulations.nonconvex.formulation import NonconvexFormulation
from railmpc.train import Train


@dataclass
class ByBrakingMode:
    """Mode-dependent delays: the problem whose time region is the braking delay of the
    mode the train is in, chosen at each re-solve (braking from traction takes longer than
    braking from coasting)."""

    from_coasting: NonconvexFormulation
    from_traction: NonconvexFormulation

    @property
    def model(self) -> Train:
        return self.from_coasting.model

    @property
    def first_order_hold(self) -> bool:
        return self.from_coasting.first_order_hold

    def chosen(self, request: PlanRequest) -> NonconvexFormulation:
        long = request.braking_delay_s > self.from_coasting.model.braking_delay_s + 1e-9
        return self.from_traction if long else self.from_coasting

    def solve(self, request: PlanRequest) -> SolveResult:
        return self.chosen(request).solve(request)

    def prepare_run(self, request: PlanRequest) -> None:
        self.from_coasting.prepare_run(request)
        self.from_traction.prepare_run(request)

    def set_mass(self, mass_kg: float) -> None:
        self.from_coasting.set_mass(mass_kg)
        self.from_traction.set_mass(mass_kg)

    def warm_state(self) -> object:
        return (self.from_coasting.warm_state(), self.from_traction.warm_state())

    def restore_warm_state(self, state: object) -> None:
        coasting, traction = cast(tuple[object, object], state)
        self.from_coasting.restore_warm_state(coasting)
        self.from_traction.restore_warm_state(traction)
