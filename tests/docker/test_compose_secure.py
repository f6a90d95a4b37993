"""The secure stack, ``lftrack compose --secure``: mutual TLS, and each container holds only its own key.

No Docker Engine needed for all but the last test: the checked-in ``docker-compose.secure.yml`` is what the
generator prints; its structure is read back with PyYAML; and every service's command, given exactly the
certificate files its service mounts (copied from a real ``lftrack certs`` folder), builds a zenoh configuration
with TLS and the run's access control, taking the run id from the certificates. The last test runs the stack
(``-m docker``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml
from compose_testkit import REPO, Stack, unavailable

from lftrack import scenarios
from lftrack.agents.cli import build_parser, main
from lftrack.agents.cli_network import run_id_of, zenoh_options
from lftrack.agents.compose import CERTS, compose_file
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.secure import COORDINATOR, SecureError, write_certs

SECURE_FILE = REPO / "docker-compose.secure.yml"
SCENARIO = "paper-first-order"
SC = scenarios.load(SCENARIO)


def _doc(text: str) -> dict:
    return yaml.safe_load(text)


def test_checked_in_secure_file_is_what_lftrack_compose_prints(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compose", SCENARIO, "--secure"]) == 0
    assert capsys.readouterr().out == SECURE_FILE.read_text(), (
        "regenerate: lftrack compose paper-first-order --secure > docker-compose.secure.yml")


@pytest.mark.parametrize("name", ["paper-first-order", "paper-second-order"])
def test_every_session_talks_tls_and_mounts_only_its_own_key(name: str) -> None:
    sc = scenarios.load(name)
    services = _doc(compose_file(name, secure=True))["services"]
    assert set(services) == {*sc.agent_ids, "collector"}  # no router: it would need a certificate of its own
    for service, spec in services.items():
        ident = COORDINATOR if service == "collector" else service
        command = spec["command"]
        assert command[command.index("--secure") + 1] == CERTS and "--run" not in command  # the run: run.json
        endpoints = [command[i + 1] for i, flag in enumerate(command) if flag in ("-l", "-e")]
        assert endpoints and all(e.startswith("tls/") for e in endpoints), (service, endpoints)
        mounted = {m.rsplit(":", 2)[1]: m.rsplit(":", 2)[0] for m in spec["volumes"] if ":/certs/" in m}
        assert sorted(mounted) == sorted(f"{CERTS}/{f}" for f in ("ca.pem", "acl.json5", "run.json",
                                                                 f"{ident}.pem", f"{ident}.key")), service
        assert all(m.endswith(":ro") for m in spec["volumes"] if ":/certs/" in m)
        assert "LFTRACK_ROUTER" not in spec.get("environment", {})
    dials = {e for s in sc.agent_ids for e in services[s]["command"] if e.startswith("tls/") and "0.0.0.0" not in e}
    assert dials <= {f"tls/{a}:7447" for a in sc.agent_ids}


def _defaults(arg: str) -> str:
    """``arg`` as compose interpolates it with no variable set (``${NAME:-default}`` -> ``default``)."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", arg)


def _service_folder(certs: Path, spec: dict, into: Path) -> Path:
    """What the service sees in /certs: only the files it mounts, copied from ``certs``."""
    into.mkdir(parents=True)
    for mount in (m for m in spec["volumes"] if f":{CERTS}/" in m):
        host, inside, _ = mount.rsplit(":", 2)
        if inside.startswith(f"{CERTS}/"):
            shutil.copy2(certs / re.sub(r"^\$\{LFTRACK_CERTS:-\./certs\}/", "", host), into / Path(inside).name)
    return into


def test_each_service_builds_its_tls_and_access_control_from_its_own_files(tmp_path: Path) -> None:
    certs = write_certs(SC, tmp_path / "certs", run="stack-demo")
    services = _doc(compose_file(SCENARIO, secure=True))["services"]
    parser = build_parser()
    for service, spec in services.items():
        command = "collect" if service == "collector" else "agent"
        folder = _service_folder(certs, spec, tmp_path / "seen" / service)
        args = parser.parse_args([command, *[folder.as_posix() if a == CERTS else _defaults(a)
                                             for a in spec["command"]]])
        run = run_id_of(args, command)
        assert run == "stack-demo"  # from run.json: certificates and run id cannot disagree
        ident = COORDINATOR if service == "collector" else args.id
        options = zenoh_options(args, ident, run)
        options.build_config()  # zenoh takes the TLS section and the ACL
        tls = [c for c in options.cfg if c.startswith("transport/link/tls:")]
        assert len(tls) == 1 and f"{ident}.key" in tls[0] and '"enable_mtls": true' in tls[0]
        assert any(c.startswith("access_control:") for c in options.cfg)
        others = {p.name for p in folder.iterdir()} - {"ca.pem", "acl.json5", "run.json", f"{ident}.pem",
                                                       f"{ident}.key"}
        assert not others, (service, others)  # nobody else's key inside the container
        with pytest.raises(SecureError, match="missing"):  # and it is needed: another id cannot use this folder
            zenoh_options(args, "f2" if ident != "f2" else "f3", run)


def test_docker_compose_accepts_the_secure_file() -> None:
    if shutil.which("docker-compose") is None:
        unavailable("docker-compose is not installed")
    out = subprocess.run(["docker-compose", "-f", str(SECURE_FILE), "config", "-q"], capture_output=True, text=True,
                         timeout=60, stdin=subprocess.DEVNULL)
    assert out.returncode == 0, out.stderr


@pytest.mark.docker
@pytest.mark.timeout(600)
def test_the_secure_stack_runs(stack: Stack, tmp_path: Path) -> None:
    """A full ``up`` of the secure stack: every agent and the collector on mutual TLS under the run's access
    control, with its own key only; the run completes, the genuine traffic flows on every link, nothing refused."""
    certs = write_certs(SC, tmp_path / "certs", run=f"{stack.project}-secure")
    for path in certs.iterdir():  # the agents run as the image's user (uid 1000) and must read their key
        if os.geteuid() == 0:
            os.chown(path, 1000, 1000)
        else:
            path.chmod(0o644)  # a test folder only: the containers' user is not this one
    compose = tmp_path / "docker-compose.secure.yml"
    assert main(["compose", SCENARIO, "--secure", "--out", str(compose)]) == 0
    stack.files = [compose]
    stack.env.update(LFTRACK_CERTS=str(certs), LFTRACK_SPEED="4", LFTRACK_DURATION="20")
    up = stack.compose("up", "--no-build", "--abort-on-container-exit", "--exit-code-from", "collector",
                       timeout=400)
    assert up.returncode == 0, up.stdout[-4000:] + up.stderr[-2000:]
    assert json.loads((stack.run_dir / "status.json").read_text())["state"] == "complete"
    metrics = stack.metrics()
    assert metrics["security"]["under_attack"] is False
    links = metrics["network"]["links"]
    assert links and all(link["received"] > 0 for link in links.values()), links
    for agent in SC.agent_ids:
        start = next(r for r in read_records(stack.run_dir / "agents" / f"{agent}.telemetry")
                     if r.get("what") == "start")
        assert start["data_run"].startswith(f"{stack.project}-secure-")  # the run id of the certificates
