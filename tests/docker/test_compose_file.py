"""The checked-in docker-compose.yml is what ``lftrack compose paper-first-order`` prints, and it is well formed.

No Docker Engine needed: the structure is checked on the text (and with PyYAML and ``docker-compose config``
where those happen to be installed).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
from compose_testkit import unavailable

from lftrack import scenarios
from lftrack.agents.cli import main
from lftrack.agents.compose import compose_file
from lftrack.agents.runtime.grouping import traffic
from lftrack.agents.runtime.host import host_groups

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO / "docker-compose.yml"


def _services(text: str) -> dict[str, str]:
    """Service name -> its block of text (the file is hand-formatted: two-space service keys)."""
    body = text.split("\nservices:\n", 1)[1].split("\nvolumes:\n", 1)[0]
    parts = re.split(r"^  ([a-z0-9_-]+):\n", body, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def _dials(block: str) -> list[str]:
    return re.findall(r'-e, "tcp/([a-z0-9_-]+):7447"', block)


def _depends(block: str) -> list[str]:
    return re.findall(r"^      ([a-z0-9_-]+):\n        condition: service_healthy$", block, flags=re.M)


def test_checked_in_file_is_what_lftrack_compose_prints(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compose", "paper-first-order"]) == 0
    printed = capsys.readouterr().out
    assert printed == COMPOSE_FILE.read_text(), "regenerate: lftrack compose paper-first-order > docker-compose.yml"


@pytest.mark.parametrize("name", ["paper-first-order", "paper-second-order"])
def test_every_dial_target_and_dependency_is_a_service(name: str) -> None:
    scenario = scenarios.load(name)
    services = _services(compose_file(name))
    assert set(services) == {*scenario.agent_ids, "collector", "router"}
    for agent in scenario.agent_ids:
        block = services[agent]
        assert f"--id, {agent}," in block
        assert '-l, "tcp/0.0.0.0:7447"' in block
        assert set(_dials(block)) <= set(scenario.agent_ids) - {agent}
        assert sorted(_depends(block)) == sorted(_dials(block)), agent  # started after whom it dials
    assert sorted(_dials(services["collector"])) == sorted(scenario.agent_ids)
    assert sorted(_depends(services["collector"])) == sorted(scenario.agent_ids)
    # every neighbour pair of the graph (and the leader's) is dialled by one side
    links = {frozenset(pair) for a in scenario.agent_ids for pair in ((a, d) for d in _dials(services[a]))}
    g = scenario.graph
    expected = {frozenset((g.ids[i], g.ids[j])) for i, j, _ in g.edges}
    expected |= {frozenset(("leader", g.ids[i])) for i in range(g.n) if g.b[i] > 0}
    assert links == expected


def test_a_scenario_file_is_bind_mounted(tmp_path: Path) -> None:
    own = tmp_path / "mine" / "ring.toml"
    own.parent.mkdir()
    own.write_text(scenarios.resolve("paper-first-order").read_text().replace('"paper-first-order"', '"ring"'))
    out = tmp_path / "stack" / "docker-compose.yml"
    out.parent.mkdir()
    assert main(["compose", str(own), "--out", str(out), "--run", "mine", "--speed", "2"]) == 0
    text = out.read_text()
    assert '"../mine/ring.toml:/scenario/ring.toml:ro"' in text
    assert "--scenario, /scenario/ring.toml," in text and "--run, mine," in text
    assert '"${LFTRACK_SPEED:-2}"' in text


def test_the_yaml_parses_with_merged_anchor() -> None:
    import yaml  # PyYAML is in the [test] extra
    doc = yaml.safe_load(COMPOSE_FILE.read_text())
    leader = doc["services"]["leader"]
    assert leader["init"] is True and leader["image"] == "${LFTRACK_IMAGE:-lftrack:latest}"
    assert leader["command"][:4] == ["--scenario", "paper-first-order", "--id", "leader"]
    assert all(isinstance(arg, str) for s in doc["services"].values() for arg in s.get("command", []))
    assert doc["services"]["collector"]["depends_on"]["f5"] == {"condition": "service_healthy"}
    assert doc["services"]["router"]["profiles"] == ["router"]


def test_docker_compose_accepts_the_file() -> None:
    if shutil.which("docker-compose") is None:
        unavailable("docker-compose is not installed")
    for profile in ([], ["--profile", "router"]):
        out = subprocess.run(["docker-compose", "-f", str(COMPOSE_FILE), *profile, "config", "-q"],
                             capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
        assert out.returncode == 0, out.stderr


@pytest.mark.parametrize("per_container", [2, 4, 7])
def test_agents_grouped_per_container(per_container: int) -> None:
    """``--agents-per-container K``: services host1.. run `lftrack host` for K agents each (every agent once,
    neighbours together: the launcher's groups); hosts dial each host holding a neighbour once, the collector dials
    and waits for every host."""
    scenario = scenarios.load("plane-random-20")
    text = compose_file("plane-random-20", per_container=per_container)
    services = _services(text)
    hosts = [s for s in services if s not in ("collector", "router")]
    assert hosts == [f"host{k + 1}" for k in range(-(-len(scenario.agent_ids) // per_container))]
    members = {h: re.search(r'--agents, "?([a-z0-9,]+)"?,', services[h]).group(1).split(",") for h in hosts}
    assert sorted(a for h in hosts for a in members[h]) == sorted(scenario.agent_ids)
    assert [members[h] for h in hosts] == host_groups(scenario.agent_ids, per_container, links=traffic(scenario))
    assert all(len(m) <= per_container for m in members.values())
    assert "lftrack host " in text and "lftrack agent " not in text and "--id," not in text
    where = {a: h for h, m in members.items() for a in m}
    g = scenario.graph
    pairs = {frozenset((g.ids[i], g.ids[j])) for i, j, _ in g.edges}
    pairs |= {frozenset(("leader", g.ids[i])) for i in range(g.n) if g.b[i] > 0}
    talk = {frozenset(where[a] for a in p) for p in pairs if len({where[a] for a in p}) == 2}
    links = [frozenset((h, d)) for h in hosts for d in _dials(services[h])]
    assert set(links) == talk and len(links) == len(talk)  # one link per pair of neighbouring hosts
    for h in hosts:
        assert sorted(_depends(services[h])) == sorted(_dials(services[h]))
    assert sorted(_dials(services["collector"])) == sorted(_depends(services["collector"])) == sorted(hosts)
    assert f"--agents-per-container {per_container}`" in text
