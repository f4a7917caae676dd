"""Scenario files: schema, loading, built-ins, and conversion to the numerical objects."""

from railmpc.scenario.build import Built, build
from railmpc.scenario.loader import ScenarioError, builtin_names, load_scenario, scenario_from_dict, scenario_to_toml
from railmpc.scenario.schema import ScenarioSpec

__all__ = [
    "Built",
    "ScenarioError",
    "ScenarioSpec",
    "build",
    "builtin_names",
    "load_scenario",
    "scenario_from_dict",
    "scenario_to_toml",
]
