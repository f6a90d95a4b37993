"""lftrack: Yan & Fang's input-observer leader-follower tracking as asynchronous agents over Zenoh.

The public API (everything else is reachable as ``lftrack.agents``, ``lftrack.transport`` and
``lftrack.scenarios``, but may change between releases)::

    import lftrack

    scenario = lftrack.load_scenario("paper-first-order")
    ideal = lftrack.simulate(scenario)                  # ideal graph, reference simulator
    virtual = lftrack.run_virtual(scenario, seed=1)     # the agents in deterministic virtual time
    real = lftrack.run(scenario, out="runs/demo")       # one OS process per agent over Zenoh
    print(real.metrics["tracking"]["tail_max"])

Names are imported on first use, so ``import lftrack`` stays cheap.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

__version__ = "0.2.0"

__all__ = [
    "Algorithm",
    "RunResult",
    "Scenario",
    "ScenarioError",
    "__version__",
    "get_algorithm",
    "load_scenario",
    "run",
    "run_virtual",
    "simulate",
]

_LAZY = {
    "Algorithm": "lftrack.agents.core.algorithms",
    "get_algorithm": "lftrack.agents.core.algorithms",
    "RunResult": "lftrack.agents.api",
    "load_scenario": "lftrack.agents.api",
    "run": "lftrack.agents.api",
    "run_virtual": "lftrack.agents.api",
    "simulate": "lftrack.agents.api",
    "Scenario": "lftrack.scenarios",
    "ScenarioError": "lftrack.scenarios",
}

# Installed, agents/, transport/ and scenarios/ sit inside this package. In a source checkout they sit
# beside it: look there too, so `python -m lftrack` and the tests also run from the repository itself.
_here = Path(__file__).resolve().parent
if not (_here / "agents").is_dir() and (_here.parent / "agents" / "cli.py").is_file():
    __path__.append(str(_here.parent))


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'lftrack' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
