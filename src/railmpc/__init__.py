"""railmpc: delay-compensating economic MPC for commuter trains.

The public API::

    from railmpc import load_scenario, run, write_outputs
    result = run(load_scenario("thesis-tp1-min-time-2.8"))
    print(result.metrics.stop_error_m)
    write_outputs(result, "out/")
"""

from railmpc.api import RunResult, run, trajectory_csv, write_outputs
from railmpc.metrics import Metrics
from railmpc.records import RunStatus, TripLog
from railmpc.scenario import ScenarioError, ScenarioSpec, builtin_names, load_scenario, scenario_to_toml

__all__ = [
    "Metrics",
    "RunResult",
    "RunStatus",
    "ScenarioError",
    "ScenarioSpec",
    "TripLog",
    "builtin_names",
    "load_scenario",
    "run",
    "scenario_to_toml",
    "trajectory_csv",
    "write_outputs",
]

__version__ = "0.1.0"
