"""The resource guard: a tiny file must not ask for a run that exhausts the machine.

The loader refuses, before building anything, a scenario whose size or step count exceeds :data:`LIMITS`
(followers, edges, simulated steps, agent ticks, recorded samples), with a :class:`ScenarioError` saying what it
would take and how to override it: set the environment variable :data:`ALLOW_LARGE_ENV` to ``1`` (agent
processes inherit it). The command line checks its own overrides (``--duration``, ``--dt``, ``--rate``) the same
way with :func:`check_run_size`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from lftrack.scenarios._validate import ScenarioError

__all__ = ["ALLOW_LARGE_ENV", "LIMITS", "allow_large", "check_count", "check_file_size", "check_run_size", "run_size"]

ALLOW_LARGE_ENV = "LFTRACK_ALLOW_LARGE"
"""Set to ``1`` to run a scenario beyond :data:`LIMITS` anyway."""

LIMITS: Mapping[str, float] = {
    "followers": 1_000,  # one process (or one virtual agent) each; the analysis holds N x N matrices
    "edges": 100_000,
    "steps": 1e7,  # steps of the reference simulator in one run (~0.2 ms each: ~30 min)
    "ticks": 1e7,  # agent ticks of one distributed or virtual run, all agents together
    "sample_bytes": 2e9,  # recorded time series of one run, float64
    "file_bytes": 16e6,  # a scenario file (the shipped ones are ~2 kB)
}
_STEP_S = 2e-4  # measured cost of one reference step (RK4, 5 followers, one core): the time estimate only


def allow_large() -> bool:
    return os.environ.get(ALLOW_LARGE_ENV, "") not in ("", "0")


def _override() -> str:
    return f"or set {ALLOW_LARGE_ENV}=1 to run it anyway"


def _bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 1e3:.3g} kB"


def _duration(s: float) -> str:
    for unit, size in (("years", 3.15e7), ("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if s >= size:
            return f"{s / size:.3g} {unit}"
    return f"{s:.3g} s"


def check_count(source: str, key: str, what: str, value: int) -> None:
    """Refuse ``value`` followers or edges beyond :data:`LIMITS` (``what``: ``"followers"`` or ``"edges"``)."""
    limit = LIMITS[what]
    if value > limit and not allow_large():
        raise ScenarioError(source, key, f"{value:,} {what} exceeds the limit of {limit:,.0f} (one agent per "
                            f"follower, N x N matrices in the analysis); make it smaller, {_override()}")


def check_file_size(source: str, size: int) -> None:
    """Refuse a scenario file larger than ``LIMITS["file_bytes"]`` before reading it."""
    if size > LIMITS["file_bytes"] and not allow_large():
        raise ScenarioError(source, "<file>", f"{_bytes(size)} exceeds the limit of {_bytes(LIMITS['file_bytes'])} "
                            f"for a scenario file; {_override()}")


def run_size(*, followers: int, dim: int, series: int, duration: float, dt: float, record_dt: float,
             tick_rates: float) -> dict[str, float]:
    """What one run takes: reference ``steps``, agent ``ticks`` (``tick_rates``: the sum of every agent's rate,
    Hz), recorded ``samples`` and their ``sample_bytes`` (``series`` arrays of ``(followers + 1) x dim``)."""
    samples = duration / record_dt + 1
    return {"steps": duration / dt, "ticks": duration * tick_rates, "samples": samples,
            "sample_bytes": samples * (followers + 1) * dim * series * 8.0}


def check_run_size(scenario: Any, *, duration: float | None = None, dt: float | None = None,
                   rate_hz: float | None = None, keys: Mapping[str, str] | None = None,
                   reference: bool = True) -> None:
    """Refuse a run of ``scenario`` (with the command line's overrides) beyond :data:`LIMITS`.

    ``keys`` names where each quantity came from (``{"duration": "--duration"}``); by default the file's keys.
    ``reference``: the run steps the reference simulator at ``simulation.dt`` (``simulate``; the loader checks it).
    """
    if allow_large():
        return
    names = {"duration": "duration", "dt": "simulation.dt", "record_dt": "simulation.record_dt",
             "rate_hz": "runtime.rate_hz", **(keys or {})}
    rt, sim = scenario.runtime, scenario.simulation
    agents = scenario.agent_ids
    rates = (rate_hz * len(agents) if rate_hz is not None else sum(rt.rate_of(a) for a in agents))
    T = duration if duration is not None else scenario.duration
    step = dt if dt is not None else sim.dt
    size = run_size(followers=scenario.graph.n, dim=scenario.dim, series=len(scenario.algorithm.recorded) + 1,
                    duration=T, dt=step, record_dt=sim.record_dt, tick_rates=rates)
    costs = (f"{size['steps']:.3g} reference steps (~{_duration(size['steps'] * _STEP_S)}), {size['ticks']:.3g} "
             f"agent ticks, {size['samples']:.3g} samples (~{_bytes(size['sample_bytes'])})")
    rate_key = names["rate_hz"] if rate_hz is not None or not rt.rates else f"{names['rate_hz']}/runtime.rates"
    checks = (("steps", f"{names['duration']} / {names['dt']}", f"duration {T:g} s / dt {step:g} s",
               "shorten duration or raise dt"),
              ("ticks", f"{names['duration']} x {rate_key}", f"duration {T:g} s x {rates:g} Hz (all agents' ticks)",
               "shorten duration or lower the tick rates"),
              ("sample_bytes", f"{names['duration']} / {names['record_dt']}",
               f"duration {T:g} s / record_dt {sim.record_dt:g} s", "shorten duration or raise record_dt"))
    for limit, key, what, fix in checks[0 if reference else 1:]:
        if size[limit] > LIMITS[limit]:
            bound = _bytes(LIMITS[limit]) if limit == "sample_bytes" else f"{LIMITS[limit]:.3g} {limit}"
            raise ScenarioError(scenario.source, key, f"a run too large: {what} is {costs}; the limit is {bound}; "
                                f"{fix}, {_override()}")


