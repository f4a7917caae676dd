"""A digest of closed-loop runs, to check that a change leaves them the same to the bit.

    python benchmarks/run_digest.py short-2km-convex:3 thesis-tp1-min-time-2.8 ...
    PYTHONPATH=../railmpc-OTHER/src python benchmarks/run_digest.py <the same runs>

Each argument is a scenario (a built-in name or a file), with ``:SEED`` for a noise seed.
The digest (SHA-1, 16 hex digits) covers every per-period array of the run (time,
position, speed, acceleration, commands, applied forces, the controller's estimate), every
re-plan's record (when, from where, its status, iterations, relaxation gap and nodes) and
the run's end (position, energy, worst overspeed); solve times, which are wall-clock, are
left out. Two checkouts that print the same digests ran the same trips. The CPU time of
each run is printed beside it, for scale only.
"""

from __future__ import annotations

import argparse
import hashlib
import time

import numpy as np

from railmpc import load_scenario, run
from railmpc.montecarlo import seeded
from railmpc.results import RunResult
from railmpc.scenario import ScenarioError, ScenarioSpec

ARRAYS = ("t_s", "s_m", "v_mps", "a_mps2", "traction_cmd_n", "braking_cmd_n", "traction_applied_n", "braking_applied_n")


def digest(result: RunResult) -> str:
    """The run's digest (see the module's description)."""
    log = result.log
    h = hashlib.sha1()
    for name in ARRAYS:
        h.update(np.ascontiguousarray(getattr(log, name)).tobytes())
    if log.estimate is not None:
        h.update(np.ascontiguousarray(log.estimate).tobytes())
    for r in log.solves:
        h.update(repr((r.t_s, r.s_m, r.t_pred_s, r.s_pred_m, r.v_pred_mps, str(r.status))).encode())
        h.update(repr((r.iterations, r.relaxation_gap, r.nodes)).encode())
    h.update(repr((log.final_s_m, log.energy_j, log.max_overspeed_mps)).encode())
    return h.hexdigest()[:16]


def _spec(arg: str) -> ScenarioSpec:
    """The scenario of ``SCENARIO`` or ``SCENARIO:SEED``."""
    name, _, seed = arg.partition(":")
    spec = load_scenario(name)
    if not seed:
        return spec
    if not seed.isdigit():
        raise ScenarioError(f"{arg}: the seed {seed!r} is not a non-negative integer")
    return seeded(spec, int(seed))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="SCENARIO or SCENARIO:SEED")
    args = ap.parse_args().runs
    try:
        specs = [_spec(arg) for arg in args]  # every argument read before any run
    except ScenarioError as e:
        ap.error(str(e))
    for arg, spec in zip(args, specs, strict=True):
        t0 = time.process_time()
        result = run(spec)
        cpu = time.process_time() - t0
        stop = float(result.metrics.stop_error_m)
        print(f"{arg}  {digest(result)}  stop {stop:+.6f} m  ({cpu:.1f} s CPU)", flush=True)


if __name__ == "__main__":
    main()
