"""Secure runs with Zenoh's own mechanisms: mutual TLS with a per-run CA, and access control from the graph.

:func:`write_certs` (``lftrack certs SCENARIO --out DIR``) makes a fresh CA (ECDSA P-256, generated with the
``cryptography`` package; its private key is never written, so nobody can mint another certificate for the run)
and one certificate per agent id and for the ``coordinator``: common name = the id, subject alternative names
``localhost``, ``127.0.0.1``, the id itself (a compose service name) and any ``hosts`` given. It also writes
``acl.json5``, Zenoh's ``access_control`` for the run (the same for every session):

- default deny, on both flows;
- an agent may put only on its own links of the graph (``lftrack/<run>-$*/<me>/<dst>``: the data keys of any
  start of this run, :func:`lftrack.transport.keys.data_run_id`) and declare only its own liveliness token;
- an agent may stream only its own telemetry (put on ``.../control/telemetry/<me>``) and serve only its own file
  (declare the queryable ``.../control/files/<me>`` and reply on it);
- only the coordinator may put the start (``lftrack/<run>/control/start``) and the release
  (``.../control/release``), query the agents' files and declare the coordinator's token;
- every session of the run may declare subscribers and liveliness subscribers on ``lftrack/**`` and receive
  (egress) anything under ``lftrack/**``.

:func:`secure_cfg` turns a certificate folder into the ``--cfg`` entries of one session (``transport/link/tls``
with ``enable_mtls``, and the ``access_control``); endpoints must then be ``tls/...``
(:func:`tls_endpoint`). What this stops and what it does not: README, "Untrusted networks".
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lftrack.transport import keys

if TYPE_CHECKING:
    from lftrack.scenarios import Scenario

__all__ = ["COORDINATOR", "SecureError", "acl_config", "certificates_run", "secure_cfg", "tls_endpoint",
           "write_certs"]

COORDINATOR = "coordinator"  # the common name of the coordinator's certificate (never an agent id)
VALID_DAYS = 30
_MESSAGES_ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                 "liveliness_query", "declare_liveliness_subscriber"]


class SecureError(RuntimeError):
    """A secure run cannot be set up (no ``cryptography``, a missing or foreign certificate folder)."""


def _crypto() -> Any:
    try:
        from cryptography import x509  # noqa: F401
    except ImportError:
        raise SecureError("secure runs need the 'cryptography' package: pip install 'lftrack[secure]'") from None
    import cryptography

    return cryptography


def _links(scenario: Scenario, run: str) -> dict[str, list[str]]:
    """Per agent id, whom it sends estimates to: the targets of its core (followers: graph neighbours; the
    leader: the followers with b_i > 0), so the ACL allows exactly the keys the agents publish on."""
    from lftrack.agents.runtime.agent import cores_for

    return {agent: sorted(core.targets) for agent, core in cores_for(scenario, run).items()}


def acl_config(scenario: Scenario, run: str) -> dict[str, Any]:
    """Zenoh's ``access_control`` of ``run`` (see the module docstring)."""
    keys.validate_run_id(run)
    data = f"{run[:50]}-$*"  # every data run id of this run: <run>-<t0 in ms>
    agents = scenario.agent_ids
    rules: list[dict[str, Any]] = [
        {"id": "observe", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": ["lftrack/**"]},
        {"id": "receive", "permission": "allow", "flows": ["egress"], "messages": _MESSAGES_ALL,
         "key_exprs": ["lftrack/**"]},
        {"id": "replies", "permission": "allow", "flows": ["ingress"], "messages": ["reply"],
         "key_exprs": [keys.alive_pattern(run), keys.coordinator_key(run)]},
        {"id": "coordinator", "permission": "allow", "flows": ["ingress"], "messages": ["put", "liveliness_token"],
         "key_exprs": [keys.control_key(run), keys.coordinator_key(run), keys.release_key(run)]},
        {"id": "coordinator-fetch", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [keys.files_pattern(run)]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "run", "cert_common_names": [*agents, COORDINATOR]},
                                      {"id": COORDINATOR, "cert_common_names": [COORDINATOR]}]
    policies: list[dict[str, Any]] = [{"id": "everyone", "rules": ["observe", "receive", "replies"],
                                       "subjects": ["run"]},
                                      {"id": COORDINATOR, "rules": ["coordinator", "coordinator-fetch"],
                                       "subjects": [COORDINATOR]}]
    for agent, targets in _links(scenario, run).items():
        rules.append({"id": f"own-{agent}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "liveliness_token"],
                      "key_exprs": [*(f"lftrack/{data}/{agent}/{dst}" for dst in targets),
                                    keys.alive_key(run, agent), keys.telemetry_key(run, agent)]})
        rules.append({"id": f"serve-{agent}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["declare_queryable", "reply"], "key_exprs": [keys.files_key(run, agent)]})
        subjects.append({"id": agent, "cert_common_names": [agent]})
        policies.append({"id": f"own-{agent}", "rules": [f"own-{agent}", f"serve-{agent}"], "subjects": [agent]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def write_certs(scenario: Scenario, out: Path, *, run: str, hosts: Sequence[str] = (),
                days: int = VALID_DAYS) -> Path:
    """A per-run CA, a key and certificate per agent and for the coordinator, and the run's ACL, into ``out``."""
    _crypto()
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    keys.validate_run_id(run)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"lftrack run {run} CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write(out / "ca.pem", ca.public_bytes(serialization.Encoding.PEM), private=False)
    for ident in [*scenario.agent_ids, COORDINATOR]:
        key = ec.generate_private_key(ec.SECP256R1())
        names: list[x509.GeneralName] = [x509.DNSName("localhost"), x509.DNSName(ident),
                                         x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        for host in hosts:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ident)])).issuer_name(ca_name)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=days))
                .add_extension(x509.SubjectAlternativeName(names), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(out / f"{ident}.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)
        _write(out / f"{ident}.key", key.private_bytes(serialization.Encoding.PEM,
                                                       serialization.PrivateFormat.PKCS8,
                                                       serialization.NoEncryption()), private=True)
    _write(out / "acl.json5", (json.dumps(acl_config(scenario, run), indent=1) + "\n").encode(), private=False)
    _write(out / "run.json", (json.dumps({"run": run, "scenario": scenario.name, "ids": [*scenario.agent_ids,
                                                                                        COORDINATOR]}) + "\n").encode(),
           private=False)
    return out


def _write(path: Path, data: bytes, *, private: bool) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    if private:
        os.chmod(path, 0o600)


def certificates_run(folder: Path) -> str | None:
    """The run the certificates in ``folder`` were made for (its ``run.json``); ``None`` if it has none."""
    try:
        run = json.loads((Path(folder) / "run.json").read_text()).get("run")
    except (OSError, ValueError, AttributeError):
        return None
    return run if isinstance(run, str) else None


def secure_cfg(folder: Path, ident: str, *, run: str) -> list[str]:
    """The ``--cfg`` entries of session ``ident`` (an agent id or ``coordinator``) of ``run``, from ``folder``."""
    folder = Path(folder).resolve()
    meta_path = folder / "run.json"
    if not meta_path.is_file():
        raise SecureError(f"{folder} is not a certificate folder of lftrack certs (no run.json)")
    meta = json.loads(meta_path.read_text())
    if meta.get("run") != run:
        raise SecureError(f"the certificates in {folder} are for run {meta.get('run')!r}, not {run!r}: "
                          f"make them with lftrack certs SCENARIO --run {run} --out DIR")
    for name in ("ca.pem", f"{ident}.pem", f"{ident}.key", "acl.json5"):
        if not (folder / name).is_file():
            raise SecureError(f"{folder / name} is missing: is {ident!r} an id of this run ({meta.get('ids')})?")
    for name in ("ca.pem", f"{ident}.pem", f"{ident}.key", "acl.json5"):
        if not os.access(folder / name, os.R_OK):
            raise SecureError(f"{folder / name} is not readable by this user (uid {os.getuid()}): in containers, "
                              "give the files to the containers' user, e.g. chown -R 1000:1000 on the folder")
    cert, key = str(folder / f"{ident}.pem"), str(folder / f"{ident}.key")
    tls = {"root_ca_certificate": str(folder / "ca.pem"), "listen_private_key": key, "listen_certificate": cert,
           "connect_private_key": key, "connect_certificate": cert, "enable_mtls": True,
           "verify_name_on_connect": True}
    acl = (folder / "acl.json5").read_text()
    return [f"transport/link/tls:{json.dumps(tls)}", f"access_control:{acl.strip()}"]


def tls_endpoint(endpoint: str) -> str:
    """``tcp/host:port`` as ``tls/host:port`` (other endpoints unchanged)."""
    return "tls/" + endpoint[4:] if endpoint.startswith("tcp/") else endpoint


def tls_endpoints(endpoints: Iterable[str]) -> list[str]:
    return [tls_endpoint(e) for e in endpoints]
