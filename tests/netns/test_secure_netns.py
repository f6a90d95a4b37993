"""A secure run in the netns lab: agents in their own namespaces on mutual TLS under the run's access control.

The certificates are made for the lab's addresses (agents dial each other by IP); an outsider on the bridge, the
host's own namespace without a certificate, gets no session with any agent."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest
import zenoh

from lftrack.agents.testing.netns import NetnsLab
from lftrack.scenarios import Scenario

pytestmark = [pytest.mark.netns, pytest.mark.slow, pytest.mark.timeout(200)]

Lab = Callable[[Sequence[str]], NetnsLab]


def test_a_secure_run_over_the_lab_network(netns_lab: Lab, paper_first_order: Scenario, tmp_path: Path) -> None:
    sc = paper_first_order
    lab = netns_lab(sc.agent_ids)
    out = tmp_path / "run"
    seen: list[int] = []

    def outsider() -> None:  # from the host namespace, no certificate: plain TCP and TLS without a client cert
        config = zenoh.Config()
        for key, value in (("listen/endpoints", "[]"), ("scouting/multicast/enabled", "false"),
                           ("connect/endpoints", json.dumps([lab.endpoint(a, s) for a in sc.agent_ids
                                                              for s in ("tcp", "tls")]))):
            config.insert_json5(key, value)
        session = zenoh.open(config)
        try:
            sub = session.declare_subscriber("lftrack/**", lambda sample: seen.append(1))
            time.sleep(2.0)
            sub.undeclare()
        finally:
            session.close()

    metrics = lab.run(sc, out, duration=12.0, speed=2.0, secure=True, schedule=[(4.0, outsider)])
    assert metrics["launcher"]["secure"] is True
    assert set(metrics["launcher"]["exit_codes"].values()) == {0}
    assert json.loads((out / "status.json").read_text())["state"] == "complete"
    assert metrics["security"]["under_attack"] is False
    links = metrics["network"]["links"]
    assert links and all(link["received"] > 0 for link in links.values()), links  # the ACL lets the graph talk
    assert (out / "secure" / "acl.json5").is_file() and not (out / "secure" / "ca.key").exists()
    assert seen == []  # the outsider heard nothing
