"""Secure runs: a per-run CA and one certificate per agent (lftrack certs), access control from the graph, and
``lftrack run --secure`` against outsiders (no certificate, another CA's) and a forging insider (a stolen f2).

Not covered by the access control: a peer that keeps opening TLS connections makes every agent do handshakes.
With the outsiders retrying every 100 ms, three attacked secure runs tracked 2.1-2.9x virtual time (load 6-8);
with zenoh's default retry (1 s, doubling), as below, 2.3x, against 1.4x unattacked: whether the handshakes or
the load made the difference was not separated here. Tracking is printed, not asserted (see test_probes)."""

from __future__ import annotations

import json
import stat
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from attack_kit import ATTACK_AT, DURATION, SCENARIO, Attacker, LiveRun
from cryptography import x509
from cryptography.x509.oid import NameOID

from lftrack import scenarios
from lftrack.agents.cli import main
from lftrack.agents.runtime.agent import cores_for
from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.runtime.telemetry_stream import Chunk, decode_chunk, encode_chunk
from lftrack.agents.runtime.virtual import simulate_virtual, summarize
from lftrack.agents.secure import COORDINATOR, SecureError, acl_config, secure_cfg, write_certs
from lftrack.transport import keys
from lftrack.transport.wire import Message, StartMessage, encode, encode_start
from lftrack.transport.zenoh_link import ZenohOptions

SC = scenarios.load(SCENARIO)
RUN = "sec-unit"


def test_certs_one_ca_one_certificate_per_agent_and_no_ca_key(tmp_path: Path) -> None:
    out = write_certs(SC, tmp_path / "certs", run=RUN, hosts=["10.0.0.7", "agents.example"])
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    ids = [*SC.agent_ids, COORDINATOR]
    assert sorted(p.name for p in out.iterdir()) == sorted(["ca.pem", "acl.json5", "run.json",
                                                            *(f"{i}.{e}" for i in ids for e in ("pem", "key"))])
    for ident in [*SC.agent_ids, COORDINATOR]:
        cert = x509.load_pem_x509_certificate((out / f"{ident}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == ident
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {"localhost", ident, "agents.example"} <= set(sans.get_values_for_type(x509.DNSName))
        assert {str(ip) for ip in sans.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.7"}
        assert stat.S_IMODE((out / f"{ident}.key").stat().st_mode) == 0o600
    other = write_certs(SC, tmp_path / "other", run=RUN)
    assert (other / "ca.pem").read_bytes() != (out / "ca.pem").read_bytes()  # a fresh CA every time


def test_access_control_follows_the_graph() -> None:
    acl = acl_config(SC, RUN)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["own-leader"]["key_exprs"] == [f"lftrack/{RUN}-$*/leader/f1", keys.alive_key(RUN, "leader"),
                                                keys.telemetry_key(RUN, "leader")]
    assert rules["own-f1"]["key_exprs"] == [f"lftrack/{RUN}-$*/f1/f2", f"lftrack/{RUN}-$*/f1/f5",
                                            keys.alive_key(RUN, "f1"), keys.telemetry_key(RUN, "f1")]
    assert rules["serve-f1"]["key_exprs"] == [keys.files_key(RUN, "f1")]  # its own file, nobody else's
    assert rules["coordinator"]["key_exprs"] == [keys.control_key(RUN), keys.coordinator_key(RUN),
                                                 keys.release_key(RUN)]
    assert rules["coordinator-fetch"]["messages"] == ["query"]  # only the coordinator asks for files
    policies = {p["id"]: p for p in acl["policies"]}
    assert policies["coordinator"]["subjects"] == [COORDINATOR] and policies["own-f3"]["subjects"] == ["f3"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["f3"]["cert_common_names"] == ["f3"]
    for rule in acl["rules"]:  # only the coordinator puts control messages; nobody but the owner its keys
        if "put" in rule["messages"] and "ingress" in rule["flows"]:
            owner = rule["id"].removeprefix("own-")
            for key in rule["key_exprs"]:
                if owner == COORDINATOR:
                    assert key in (keys.control_key(RUN), keys.coordinator_key(RUN), keys.release_key(RUN)), key
                else:
                    assert key.split("/")[2] == owner or key in (keys.alive_key(RUN, owner),
                                                                 keys.telemetry_key(RUN, owner)), key


def test_secure_cfg_checks_the_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = write_certs(SC, tmp_path / "certs", run=RUN)
    cfg = secure_cfg(out, "f2", run=RUN)
    tls = json.loads(cfg[0].partition(":")[2])
    assert tls["enable_mtls"] is True and tls["listen_certificate"].endswith("f2.pem")
    ZenohOptions(listen=["tls/127.0.0.1:0"], cfg=cfg).build_config()  # zenoh takes it
    with pytest.raises(SecureError, match="for run"):
        secure_cfg(out, "f2", run="another")
    with pytest.raises(SecureError, match="missing"):
        secure_cfg(out, "f9", run=RUN)
    with pytest.raises(SecureError, match="not a certificate folder"):
        secure_cfg(tmp_path, "f2", run=RUN)
    assert main(["agent", "--scenario", SCENARIO, "--id", "f2", "--run", RUN, "--secure", str(out),
                 "-l", "tcp/127.0.0.1:7447"]) == 2
    assert "tls/ endpoints" in capsys.readouterr().err
    assert main(["certs", SCENARIO, "--run", RUN, "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "acl.json5").is_file()


def test_the_launcher_gives_its_agents_the_certificate_folder() -> None:
    from lftrack.agents.cli import build_parser
    from lftrack.agents.runtime.command import agent_command

    args = agent_command("s.toml", "f1", run="r", out="o", listen=["tls/127.0.0.1:7001"], secure=Path("/c"))
    assert args[args.index("--secure") + 1] == "/c" and build_parser().parse_args(args).secure == "/c"
    assert build_parser().parse_args(["run", SCENARIO, "--secure"]).secure is True
    assert build_parser().parse_args(["collect", "--scenario", SCENARIO, "--secure", "/c"]).secure == "/c"


def _session_config(certs: Path | None, ident: str, *, eager: bool = True) -> zenoh.Config:
    cfg = ["listen/endpoints:[]"] + (["connect/retry:{period_init_ms: 100, period_max_ms: 500}"] if eager else [])
    if certs is not None:
        cfg += secure_cfg(certs, ident, run=json.loads((certs / "run.json").read_text())["run"])
    return ZenohOptions(cfg=cfg).build_config()


def _query(session: zenoh.Session, key: str) -> list[bytes]:
    """The payloads of the successful replies to a query of the first bytes of a telemetry file."""
    return [r.ok.payload.to_bytes() for r in session.get(f"{key}?from=0;to=64", timeout=5.0) if r.ok is not None]


@pytest.mark.integration
@pytest.mark.timeout(600)
def test_a_secure_run_shuts_out_outsiders_and_confines_an_insider(tmp_path: Path) -> None:
    """``lftrack run --secure``: a plain peer and a peer with another CA's certificate cannot connect (nothing
    they put arrives, not even as a refusal); with f2's stolen certificate, forged leader messages and starts are
    dropped by Zenoh's access control before any agent sees them, and what f2 may still send on its own links
    meets the agents' own checks ('future' at f3). Telemetry streams only from its owner: f2's chunks forged on
    f3's telemetry key never reach a session with the coordinator's certificate, f3's own do, and only the
    coordinator's session may query an agent's file. The genuine traffic flows on every link of the graph and the
    run completes; its tracking is printed."""
    _, vm = summarize(SC, simulate_virtual(SC, duration=DURATION, progress=False).records, duration=DURATION)
    out = tmp_path / "run"
    live = LiveRun(out, extra=["--secure"]).start()
    forged = 100
    try:
        endpoints = list(live.endpoints().values())
        assert all(e.startswith("tls/") for e in endpoints), endpoints
        run = live.run_id()
        foreign = write_certs(SC, tmp_path / "foreign", run=run)  # same names, another CA
        insider = Attacker(endpoints, config=_session_config(out / "secure", "f2"))
        observer = Attacker(endpoints, config=_session_config(out / "secure", COORDINATOR))
        # zenoh's default retry period for them (1 s, doubling): a peer that hammers TLS handshakes costs the
        # agents CPU, which no access control can refuse (the module docstring)
        outsiders = [Attacker([e.replace("tls/", "tcp/") for e in endpoints],
                              config=_session_config(None, "x", eager=False)),
                     Attacker(endpoints, config=_session_config(foreign, "leader", eager=False))]
        try:
            data_run = insider.data_run()
            now = insider.wait_sim(ATTACK_AT)
            assert all(not o.captured(lambda k: True) for o in outsiders)  # they could not even listen
            for a in [insider, *outsiders]:
                for k in range(forged):
                    leader = Message(data_run, "leader", "f1", 10**9 + k, now + 0.5, {"x0": np.array([50.0]),
                                                                                       "u0": np.zeros(1)})
                    a.put(keys.data_key(data_run, "leader", "f1"), encode(leader))
                    a.put(keys.control_key(run), encode_start(StartMessage(time.time() + 1, DURATION, 2.0)))
                if a is insider:  # another agent's telemetry: dropped by the ACL
                    for k in range(forged):
                        a.put(keys.telemetry_key(run, "f3"), encode_chunk(Chunk(10**6 + k, b"FORGED")))
                if a is insider:  # its own link: allowed by the ACL, refused by the agent
                    for k in range(forged):
                        own = Message(data_run, "f2", "f3", 10**9 + k, 1e300,
                                      {q: np.array([50.0]) for q in SC.algorithm.shared})
                        a.put(keys.data_key(data_run, "f2", "f3"), encode(own))
            fetched = {who: _query(a.session, keys.files_key(run, "f3")) for who, a in (("coordinator", observer),
                                                                                      ("f2", insider))}
        finally:
            for a in [insider, *outsiders, observer]:
                a.close()
        metrics = live.wait()
    finally:
        live.kill()
    assert metrics["launcher"]["secure"] is True
    streamed = [decode_chunk(p) for _, p in observer.captured(lambda k: k == keys.telemetry_key(run, "f3"))]
    assert streamed and not any(b"FORGED" in c.data for c in streamed), "f3's telemetry: genuine only"
    assert fetched["coordinator"] and fetched["f2"] == [], fetched  # the coordinator may read f3's file, f2 not
    assert json.loads((out / "status.json").read_text())["state"] == "complete"
    sec = metrics["security"]
    slack = metrics["network"]["agents"]["f3"]["overflowed"]  # an overloaded f3 may drop some unread
    assert set(sec["by_link"]) == {"f2->f3"} and set(sec["by_link"]["f2->f3"]) == {"future"}, sec
    assert forged - slack <= sec["by_link"]["f2->f3"]["future"] <= forged and sec["control_rejected"] == {}, sec
    net = metrics["network"]
    assert all(link["received"] > 0 for link in net["links"].values() if link["sent"]), net["links"]  # ACL: genuine
    assert {name for name, link in net["links"].items() if link["sent"]} == {
        f"{src}->{dst}" for src in SC.agent_ids for dst in cores_for(SC, RUN)[src].targets}
    assert net["agents"]["f1"]["received"]["leader"] <= net["links"]["leader->f1"]["sent"]
    ticks = [r for r in read_records(out / "agents" / "f1.telemetry") if r["k"] == "tick"]
    assert min(age for r in ticks for age in r["age"].values()) >= -1.0
    got = {f: float(e) for f, e in metrics["tracking"]["tail_max_per_follower"].items()}
    virtual = vm["tracking"]["tail_max_per_follower"]
    print(f"secure run under attack: tail errors x{({f: round(got[f] / virtual[f], 2) for f in got})} of virtual "
          "time")
