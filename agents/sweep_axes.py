"""The axes of ``lftrack sweep`` besides delay × loss: any scenario value, the algorithm, the tick rate.

A :class:`Variant` is the scenario with some values changed, and a label saying which. ``--param
params.c=0.25,0.5,1`` sets ``[params] c`` through the scenario's own table (:func:`~lftrack.scenarios.scenario_spec`
→ :func:`~lftrack.scenarios.parse`), so every value is validated as in a file; ``--algorithm a,b`` and ``--rate``
replace the algorithm (of the same order) and every agent's rate. :func:`variants` is the product of the axes.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from dataclasses import dataclass
from typing import Any

from lftrack.agents.core.algorithms import AlgorithmError, get_algorithm
from lftrack.scenarios import Scenario, ScenarioError, parse, scenario_spec

__all__ = ["Variant", "parse_param", "variants", "with_algorithm", "with_rate", "with_value"]


@dataclass(frozen=True)
class Variant:
    """One setting of the extra axes: ``label`` (``""`` for the scenario as is) and the scenario it gives."""

    label: str
    scenario: Scenario
    settings: tuple[tuple[str, Any], ...] = ()


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # a bare word: a string (e.g. a remedy kind)


def parse_param(text: str) -> tuple[str, list[Any]]:
    """``"params.c=0.25,0.5,1"`` → ``("params.c", [0.25, 0.5, 1])``; a value may be JSON (``[1,2]``, ``true``)."""
    key, sep, values = text.partition("=")
    key = key.strip()
    if not sep or not key or not values.strip():
        raise ValueError(f"--param expects KEY=V1,V2,... (e.g. params.c=0.25,0.5,1), got {text!r}")
    parts, depth, cur = [], 0, ""
    for ch in values:  # split on commas outside brackets
        depth += ch in "[{"
        depth -= ch in "]}"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    return key, [_value(p.strip()) for p in parts if p.strip()]


def with_value(scenario: Scenario, key: str, value: Any) -> Scenario:
    """``scenario`` with the table value at dotted ``key`` set (validated by the loader, errors name the key)."""
    spec = scenario_spec(scenario)
    *path, last = key.split(".")
    table = spec
    for name in path:
        table = table.setdefault(name, {})
        if not isinstance(table, dict):
            raise ScenarioError(scenario.source, key, f"{name} is not a table")
    table[last] = value
    return dataclasses.replace(parse(spec, f"{scenario.source} with {key} = {value!r}"), source=scenario.source)


def with_algorithm(scenario: Scenario, name: str) -> Scenario:
    """The same scenario with another algorithm of the same order."""
    try:
        algorithm = get_algorithm(name)
    except AlgorithmError as exc:
        raise ScenarioError(scenario.source, "--algorithm", str(exc)) from None
    if algorithm.order != scenario.algorithm.order:
        raise ScenarioError(scenario.source, "--algorithm", f"{algorithm.name} is of order {algorithm.order}, "
                            f"the scenario's plant of order {scenario.algorithm.order}")
    return dataclasses.replace(scenario, algorithm=algorithm)


def with_rate(scenario: Scenario, rate: float) -> Scenario:
    """Every agent ticking at ``rate`` Hz."""
    return dataclasses.replace(scenario, runtime=dataclasses.replace(scenario.runtime, rate_hz=float(rate), rates={}))


def variants(scenario: Scenario, *, params: list[tuple[str, list[Any]]] = (), algorithms: list[str] = (),
             rates: list[float] = ()) -> list[Variant]:
    """Every combination of the axes (algorithm first, then rate, then the ``--param`` keys in order)."""
    axes: list[tuple[str, list[Any]]] = []
    if algorithms:
        axes.append(("algorithm", list(algorithms)))
    if rates:
        axes.append(("rate_hz", list(rates)))
    axes += list(params)
    out = []
    for combo in itertools.product(*(values for _, values in axes)):
        sc = scenario
        for (key, _), value in zip(axes, combo, strict=True):
            if key == "algorithm":
                sc = with_algorithm(sc, value)
            elif key == "rate_hz":
                sc = with_rate(sc, value)
            else:
                sc = with_value(sc, key, value)
        settings = tuple((key, value) for (key, _), value in zip(axes, combo, strict=True))
        label = ", ".join(f"{key.split('.')[-1]}={value}" for key, value in settings)
        out.append(Variant(label, sc, settings))
    return out
