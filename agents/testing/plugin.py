"""The ``lftrack`` pytest plugin (entry point ``pytest11``): the ``lftrack_run`` fixture.

::

    def test_partition(lftrack_run):
        result = lftrack_run("paper-first-order",
                             faults={"partition": [{"start": 20, "end": 30, "links": [["leader", "f1"]]}]})
        assert tail_error(result) < 1.0

``lftrack_run(scenario, *, faults=None, virtual=True, duration=None, seed=0, keep_dir=False) -> RunResult``;
``keep_dir=True`` (always for ``virtual=False``) also writes the run directory under pytest's ``tmp_path``
(``result.path``), so a failing test leaves the figures and report behind.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol

import pytest

if TYPE_CHECKING:  # imported lazily: loading the plugin must not slow down every pytest session
    from lftrack.agents.testing import RunResult
    from lftrack.scenarios import Scenario
    from lftrack.transport.faults import FaultModel

__all__ = ["LftrackRun", "lftrack_run"]


class LftrackRun(Protocol):
    """The type of the ``lftrack_run`` fixture."""

    def __call__(self, scenario: str | Scenario, *, faults: FaultModel | Mapping[str, Any] | None = None,
                 virtual: bool = True, duration: float | None = None, seed: int = 0,
                 keep_dir: bool = False) -> RunResult: ...


@pytest.fixture
def lftrack_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., RunResult]:
    """Run a scenario (virtual time by default, with optional faults) and return a :class:`RunResult`."""

    def _run(scenario: str | Scenario, *, faults: FaultModel | Mapping[str, Any] | None = None,
             virtual: bool = True, duration: float | None = None, seed: int = 0,
             keep_dir: bool = False) -> RunResult:
        from lftrack.agents.testing import run

        out = tmp_path_factory.mktemp("lftrack-run") if keep_dir or not virtual else None
        return run(scenario, faults=faults, virtual=virtual, duration=duration, seed=seed, out=out)

    return _run


def pytest_report_header(config: pytest.Config) -> str:
    import lftrack

    return f"lftrack {lftrack.__version__}: fixture lftrack_run (virtual-time runs with injected faults)"
