"""Shipped scenario files and the loader that validates them."""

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

__all__ = ["RuntimeSettings", "Scenario", "ScenarioError", "SimulationSettings", "load", "parse", "resolve",
           "scenario_spec", "shipped"]
