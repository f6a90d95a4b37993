"""Shipped scenario files, the loader that validates them, and the ``[network]`` table <-> fault model."""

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

__all__ = ["RuntimeSettings", "Scenario", "ScenarioError", "SimulationSettings", "load", "network_spec", "parse",
           "parse_network", "resolve", "scenario_spec", "shipped"]
