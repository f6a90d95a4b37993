"""Shipped scenario files, the loader that validates them, and the ``[network]`` table <-> fault model."""

from lftrack.scenarios._limits import ALLOW_LARGE_ENV, LIMITS, check_run_size
from lftrack.scenarios._network import network_spec, parse_network
from lftrack.scenarios._spec import scenario_spec
from lftrack.scenarios.loader import (
    RuntimeSettings,
    Scenario,
    ScenarioError,
    SimulationSettings,
    load,
    parse,
    resolve,
    shipped,
)

__all__ = ["ALLOW_LARGE_ENV", "LIMITS", "RuntimeSettings", "Scenario", "ScenarioError", "SimulationSettings",
           "check_run_size", "load", "network_spec", "parse", "parse_network", "resolve", "scenario_spec", "shipped"]
