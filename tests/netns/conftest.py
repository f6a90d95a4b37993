"""Fixtures for the network-namespace tests: a lab factory that skips (or, in CI, fails) where labs cannot run."""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from pathlib import Path

import pytest

from lftrack import scenarios
from lftrack.agents.testing.netns import NetnsLab, NetnsUnavailable, check_available
from lftrack.scenarios import Scenario

RATE_HZ = 100.0  # pinned here, so these timings do not move with the shipped scenario's tick
HERE = Path(__file__).parent


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """With two test workers (pytest-xdist, ``--dist loadgroup``) the labs run one after the other, on one."""
    for item in items:
        if HERE in Path(str(item.path)).parents:
            item.add_marker(pytest.mark.xdist_group("netns"))


@pytest.fixture(scope="session")
def _netns_ready() -> None:
    """Skip with the reason where a lab cannot run; with ``CI=true`` fail instead (CI must run these)."""
    try:
        check_available()
    except NetnsUnavailable as exc:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"network-namespace tests must run in CI, but: {exc}", pytrace=False)
        pytest.skip(f"network-namespace tests: {exc}")


@pytest.fixture
def netns_lab(_netns_ready: None) -> Iterator[Callable[[Sequence[str]], NetnsLab]]:
    """``netns_lab(agent_ids)``: an entered :class:`NetnsLab`, torn down (processes, rules, namespaces) after."""
    with ExitStack() as stack:
        yield lambda agents: stack.enter_context(NetnsLab(agents))


@pytest.fixture(scope="session")
def paper_first_order(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    """``paper-first-order`` at :data:`RATE_HZ` (a file, since the agent processes load it by path)."""
    shipped = Path(scenarios.__file__).parent / "paper-first-order.toml"
    text, n = re.subn(r"(?m)^rate_hz\s*=.*$", f"rate_hz = {RATE_HZ}", shipped.read_text())
    if n != 1:
        raise RuntimeError(f"{shipped}: expected one rate_hz line under [runtime], found {n}")
    path = tmp_path_factory.mktemp("scenario") / "paper-first-order.toml"
    path.write_text(text)
    return scenarios.load(str(path))
