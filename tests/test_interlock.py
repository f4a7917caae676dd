"""The plant's interlock: traction and braking are never applied together at the actuators,
whatever commands arrive, whatever the delays (equal, unequal, mode-dependent, not whole
periods), the rate limits, or the solver's failures."""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railmpc.closed_loop import simulate
from railmpc.metrics import compute_metrics
from railmpc.plant import Command, Plant
from railmpc.scenario.build import build
from railmpc.scenario.builtins import BUILTINS
from railmpc.scenario.loader import scenario_from_dict
from railmpc.track import flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train

PERIOD_S = 0.1


def _train(d_trk: float, d_brk: float, d_from_trk: float | None, rate: float | None) -> Train:
    env = TractionEnvelope(EnvelopeKind.CONSTANT, 1.0)
    return Train(
        1.0,
        0.01,
        0.0,
        0.0,
        env,
        1.0,
        traction_delay_s=d_trk,
        braking_delay_s=d_brk,
        braking_delay_from_traction_s=d_from_trk,
        traction_rate_limit_n_per_s=rate,
        braking_rate_limit_n_per_s=rate,
    )


delays = st.floats(0.0, 3.0, allow_nan=False).map(lambda x: round(x, 3))
forces = st.one_of(st.just(0.0), st.floats(0.0, 1.2, allow_nan=False))
commands = st.lists(st.tuples(forces, forces), min_size=1, max_size=120)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    d_trk=delays,
    d_brk=delays,
    extra=st.one_of(st.none(), st.floats(0.0, 2.0, allow_nan=False)),
    rate=st.one_of(st.none(), st.floats(0.2, 20.0, allow_nan=False)),
    substeps=st.integers(1, 4),
    cmds=commands,
)
def test_arbitrary_commands_never_apply_both(
    d_trk: float, d_brk: float, extra: float | None, rate: float | None, substeps: int, cmds: list[Any]
) -> None:
    train = _train(d_trk, d_brk, None if extra is None else d_brk + extra, rate)
    plant = Plant(train, flat_track(1e6, 100.0), PERIOD_S, substeps)
    for trk, brk in cmds:
        rec = plant.advance(Command(trk, brk))
        assert rec.command.traction_n in (0.0, trk) and rec.command.braking_n in (0.0, brk)
    for _ in range(80):  # let every delay line drain
        plant.advance(Command(0.0, 0.0))
    assert plant.monitor.both_applied_s == 0.0


def test_the_interlock_keeps_the_brake_and_passes_what_is_safe() -> None:
    """Asked for both at once on an idle train it keeps the brake; traction after a brake
    waits until the brake's ramp down is over; a lone command on an idle train passes."""
    plant = Plant(_train(0.5, 0.5, None, 2.0), flat_track(1e6, 100.0), PERIOD_S, 2)
    assert plant.advance(Command(1.0, 0.5)).command == Command(0.0, 0.5)
    out = [plant.advance(Command(1.0, 0.0)).command.traction_n for _ in range(20)]
    first = out.index(1.0)
    # 0.5 N ramps off at 2 N/s in 0.25 s after its release acts, 0.5 s after it was issued
    assert 0 < first <= 6 and all(x == 1.0 for x in out[first:])
    fresh = Plant(_train(0.5, 0.5, None, 2.0), flat_track(1e6, 100.0), PERIOD_S, 2)
    assert fresh.advance(Command(1.0, 0.0)).command == Command(1.0, 0.0)
    assert fresh.interlock.cut == 0


def _short(formulation: str, **sections: dict[str, Any]) -> dict[str, Any]:
    d = BUILTINS[f"short-2km-{formulation}"]()
    for name, values in sections.items():
        d.setdefault(name, {}).update(values)
    return d


@pytest.mark.parametrize(
    ("formulation", "train", "fault"),
    [
        ("nonconvex", {}, 0.3),
        ("nonconvex", {"braking_delay_from_traction_s": 3.5}, 0.3),
        ("convex", {"traction_delay_s": 1.5}, 0.3),
    ],
    ids=["unequal", "mode-dependent", "equal"],
)
def test_failing_solvers_never_apply_both(formulation: str, train: dict[str, float], fault: float) -> None:
    """Closed loop with 30 % of the re-solves failing or timing out, thesis noise and the
    guard: never both applied."""
    d = _short(formulation, train=train, simulation={"solver_fault_rate": fault, "seed": 3})
    b = build(scenario_from_dict(d, "test"))
    log = simulate(b.plant, b.controller, b.timeout_s, None, b.guard)
    assert log.both_applied_s == 0.0
    sch = b.spec.schedule
    metrics = compute_metrics(log, sch.destination_m, (sch.arrival_min_s, sch.arrival_max_s))
    assert metrics.interlock_cuts == b.plant.interlock.cut == log.interlock_cuts
