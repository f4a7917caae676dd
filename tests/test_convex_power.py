"""The closed-loop convex formulation keeps a constant-power limit (traction and electric
brake) at both nodes of every interval, not only at its mean speed: checked against the
definition (F v <= P at the faster node) and against physics, the max-effort envelope of
the same train, which a plan that keeps every limit cannot beat."""

from __future__ import annotations

import numpy as np
import pytest

from railmpc.formulations.base import PlanRequest
from railmpc.formulations.convex import ConvexFormulation, ConvexSettings
from railmpc.formulations.envelope_fit import fit_envelope
from railmpc.planning.runtime import max_effort
from railmpc.track import flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train

LENGTH_M, LIMIT_MPS, POWER_W = 5000.0, 30.0, 10.0


def _train(rate: float | None = None) -> Train:
    """1 kg: 1 N up to 10 m/s, then 10 W; an electric brake of 1 N and 8 W beside a 0.3 N
    pneumatic brake (1.25 N in all), so both limits fall with speed over most of the run."""
    env = TractionEnvelope(EnvelopeKind.CONSTANT_POWER, 1.0, power_w=POWER_W)
    return Train(
        1.0, 0.01, 0.0, 0.0005, env, 1.25, traction_rate_limit_n_per_s=rate, braking_rate_limit_n_per_s=rate,
        regen_max_force_n=1.0, regen_power_w=8.0, pneumatic_max_force_n=0.3,
    )  # fmt: skip


def _min_time_plan(train: Train, nodes: int, pieces: int, rate: float | None = None, node_rows: bool = True):  # type: ignore[no-untyped-def]
    track = flat_track(LENGTH_M, LIMIT_MPS)
    settings = ConvexSettings(w_rho=1000.0, arrival_max_s=1000.0, rate_limit_n_per_s=rate, node_power_limits=node_rows)
    grid = np.linspace(0.0, LENGTH_M, nodes)
    f = ConvexFormulation(train, track, grid, fit_envelope(train.traction, LIMIT_MPS, pieces), settings)
    res = f.solve(PlanRequest(0.0, 0.0, 0.0))
    assert res.ok and res.plan is not None
    return res.plan


def test_a_min_time_plan_keeps_both_power_limits_at_its_faster_nodes_and_does_not_beat_physics() -> None:
    """With 12 pieces under P / v (fit gap 1 mN) the mean-speed pieces alone let the plan ask
    1.03 P at the faster node of its intervals, brake 1.05 times what the electric brake has
    there, and arrive 0.07 % before the max-effort envelope, which is impossible. With the
    node rows it keeps both limits and arrives within 0.3 % after the envelope (the
    plan's one force per 12.5 m interval, and the pieces' fit gap)."""
    train = _train()
    plan = _min_time_plan(train, 401, 12)
    v, force = plan.v_mps, plan.force_n
    faster = np.maximum(v[:-1], v[1:])
    assert np.max(force * faster) <= POWER_W * (1.0 + 1e-5)
    assert np.max(-force / train.max_braking(faster)) <= 1.0 + 1e-5
    envelope_s = max_effort(train, flat_track(LENGTH_M, LIMIT_MPS), 0.0, LENGTH_M, step_m=0.5).running_time_s
    assert envelope_s * (1.0 - 1e-5) <= plan.arrival_s <= envelope_s * 1.003


def test_a_rate_limited_plan_keeps_the_power_limits_at_its_node_forces() -> None:
    """A rate-limited plan holds a force per node (linear in time between them): each node
    force is one the train can exert at that node's speed, and its braking reaches what the
    brakes have there. Without the node rows (the limits at each interval's mean speed
    only) the same plan asks 1.36 P at a node and brakes 1.017 times what the brakes have
    (at a node at 15 m/s, where the electric brake is power-limited)."""
    train = _train(rate=0.5)
    for node_rows in (True, False):
        plan = _min_time_plan(train, 201, 3, rate=0.5, node_rows=node_rows)
        assert plan.node_force_n is not None
        g, v = plan.node_force_n, plan.v_mps
        pull, brake = np.max(g * v) / POWER_W, np.max(-g / train.max_braking(v))
        if node_rows:
            assert pull <= 1.0 + 1e-5
            assert brake == pytest.approx(1.0, abs=1e-5)
        else:
            assert pull > 1.2
            assert brake > 1.01
