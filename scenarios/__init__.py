"""Shipped scenario files and the loader that validates them."""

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
           "shipped"]
