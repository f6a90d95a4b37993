"""The public API, re-exported as ``lftrack.load_scenario``, ``lftrack.simulate``, ``lftrack.run_virtual``,
``lftrack.run`` and ``lftrack.RunResult``.

Every function takes a :class:`~lftrack.scenarios.Scenario` or the name/path of one and returns a
:class:`RunResult`. With ``out`` a run directory is written (the same files as the command line); without it,
``simulate`` and ``run_virtual`` analyse in memory. ``run`` starts real agent processes over Zenoh and always
writes its run directory.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lftrack.agents.testing import RunResult
from lftrack.agents.testing import run as _run
from lftrack.scenarios import Scenario
from lftrack.scenarios import load as _load
from lftrack.transport.faults import FaultModel

__all__ = ["RunResult", "load_scenario", "run", "run_virtual", "simulate"]

Faults = FaultModel | Mapping[str, Any] | None


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (``"paper-first-order"``) or a TOML/JSON scenario file, validated."""
    return _load(name_or_path)


def _scenario(scenario: Scenario | str | Path) -> Scenario:
    return scenario if isinstance(scenario, Scenario) else _load(scenario)


def simulate(scenario: Scenario | str | Path, *, out: str | Path | None = None, dt: float | None = None,
             method: str | None = None, duration: float | None = None) -> RunResult:
    """The ideal-graph reference run (instant, lossless exchange), with the scenario's integrator unless given."""
    from lftrack.agents.analysis.metrics import compute_metrics
    from lftrack.agents.simulate import ideal_run, simulate_to_dir

    sc = _scenario(scenario)
    if out is not None:
        metrics = simulate_to_dir(sc, Path(out), dt=dt, method=method, duration=duration)
        from lftrack.agents.analysis.timeseries_io import load_npz

        ts, _ = load_npz(Path(out) / "timeseries.npz")
        return RunResult(sc, metrics, ts, {}, path=Path(out))
    ts, meta = ideal_run(sc, dt=dt, method=method, duration=duration)
    return RunResult(sc, compute_metrics(ts, meta), ts, {})


def run_virtual(scenario: Scenario | str | Path, *, seed: int = 0, duration: float | None = None,
                faults: Faults = None, out: str | Path | None = None) -> RunResult:
    """The agents in deterministic virtual time, with ``faults`` (default: the scenario's ``[network]``)."""
    return _run(_scenario(scenario), faults=faults, virtual=True, duration=duration, seed=seed,
                out=None if out is None else Path(out))


def run(scenario: Scenario | str | Path, *, out: str | Path, duration: float | None = None, seed: int = 0,
        faults: Faults = None) -> RunResult:
    """One OS process per agent over Zenoh on this machine; the run directory goes to ``out``."""
    return _run(_scenario(scenario), faults=faults, virtual=False, duration=duration, seed=seed, out=Path(out))
