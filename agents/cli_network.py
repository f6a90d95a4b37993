"""The commands that run on a network of machines: ``agent``, ``host``, ``collect``, ``compose``, ``certs``, and the
Zenoh and agent flags they share with ``run`` and ``view``."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from lftrack.agents.cli_args import (
    cfg_entry,
    existing_file,
    finite_float,
    non_negative_float,
    non_negative_int,
    out_dir,
    positive_float,
    run_id,
)
from lftrack.agents.cli_output import print_health

__all__ = ["RUN_ENV", "ZENOH_CONFIG_ENV", "add_agent_flags", "add_zenoh_flags", "cmd_agent", "cmd_certs",
           "cmd_collect", "cmd_compose", "cmd_host", "config_file", "run_id_of", "zenoh_options"]


ZENOH_CONFIG_ENV = "ZENOH_CONFIG"
"""Zenoh's own variable for a configuration file (``zenoh.Config.DEFAULT_CONFIG_PATH_ENV``), used without -c."""


def cmd_agent(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from lftrack import scenarios
    from lftrack.agents.runtime.process import agent_main

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    scenario = scenarios.load(args.scenario)
    try:
        run = run_id_of(args, "agent")
        zopts = zenoh_options(args, args.id, run)
        return asyncio.run(agent_main(scenario, agent_options(args, args.id, run), zopts))
    except (ValueError, RuntimeError) as exc:  # SecureError is a RuntimeError
        print(f"lftrack agent: {exc}", file=sys.stderr)
        return 2


def agent_options(args: argparse.Namespace, agent_id: str, run: str) -> Any:
    """The options of one agent from the flags ``agent`` and ``host`` share."""
    from lftrack.agents.runtime.process import AgentOptions

    return AgentOptions(run=run, agent_id=agent_id, out=Path(args.out), t0=args.t0, speed=args.speed,
                        duration=args.duration, start_timeout=args.start_timeout, seed=args.seed,
                        linger=args.linger, start_token=start_token())


def cmd_host(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from lftrack import scenarios
    from lftrack.agents.runtime.host import host_main

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    scenario = scenarios.load(args.scenario)
    ids = [a.strip() for a in args.agents.split(",") if a.strip()]
    try:
        if args.secure:
            raise ValueError("--secure runs one agent per process (each holds only its own key): use lftrack agent")
        run = run_id_of(args, "host")
        return asyncio.run(host_main(scenario, [agent_options(args, a, run) for a in ids],
                                     zenoh_options(args, None, run), cpu=args.cpu))
    except (ValueError, RuntimeError) as exc:
        print(f"lftrack host: {exc}", file=sys.stderr)
        return 2


def cmd_compose(args: argparse.Namespace) -> int:
    from lftrack.agents.compose import compose_file

    out = Path(args.out) if args.out else None
    try:
        text = compose_file(args.scenario, run=args.run, speed=args.speed, image=args.image, out=out,
                            pythonpath=args.pythonpath, secure=args.secure, per_container=args.agents_per_container,
                            swarm=args.swarm)
    except ValueError as exc:  # flags that do not go together (a bad scenario is handled by main)
        print(f"lftrack compose: {exc}", file=sys.stderr)
        return 2
    if out is None:
        sys.stdout.write(text)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        print(f"wrote {out}", file=sys.stderr)
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    import logging

    from lftrack import scenarios
    from lftrack.agents.analysis.report import summary_table
    from lftrack.agents.rundir import default_out_dir
    from lftrack.agents.runtime.collect import CollectOptions, collect_to_dir

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    scenario = scenarios.load(args.scenario)
    out = Path(args.out) if args.out else default_out_dir(scenario.name, "collect")
    try:
        from lftrack.agents.secure import COORDINATOR

        zopts = zenoh_options(args, COORDINATOR, run_id_of(args, "collect"))
        opts = CollectOptions(run=run_id_of(args, "collect"), out=out, speed=args.speed,
                              telemetry=Path(args.telemetry) if args.telemetry else None,
                              duration=args.duration, presence_timeout=args.presence_timeout,
                              require_tracking=args.require_tracking, start_token=start_token())
        metrics, ok = collect_to_dir(scenario, opts, zopts)
    except PermissionError as exc:
        print(f"lftrack collect: {exc} (in a compose stack: set LFTRACK_UID/LFTRACK_GID to the owner of "
              "LFTRACK_RUN_DIR)", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"lftrack collect: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"lftrack collect: {exc}; run directory: {out}", file=sys.stderr)
        return 1
    print(summary_table(metrics))
    print_health(metrics)  # an attack is one of the warnings (under_attack)
    errors = metrics["tracking_per_follower"]
    print("tail |x_i - x0| per follower: " + ", ".join(f"{f} {'n/a' if e is None else f'{e:.3g}'}"
                                                         for f, e in errors.items()))
    for agent, gaps in metrics["launcher"]["outages"].items():
        for gap in gaps:
            print(f"{agent} was gone from t = {gap['lost']:.2f} s for {gap['gap_s']:.2f} s")
    print(f"run directory: {out}")
    for death in metrics.get("deaths", []):
        print(f"lftrack collect: degraded: {death['agent']} {death['reason']} at t = {death['t']:.2f} s",
              file=sys.stderr)
    if not ok:
        print(f"lftrack collect: a follower did not track within {args.require_tracking:g}", file=sys.stderr)
    return 0 if ok and not metrics.get("deaths") else 1


RUN_ENV = "LFTRACK_RUN"  # the run id of `lftrack agent` and `lftrack collect` when --run is not given


def run_id_of(args: argparse.Namespace, command: str) -> str:
    """``--run``, else ``$LFTRACK_RUN``, else the run the ``--secure`` certificates were made for: there is no
    default, so that no two runs share an id by accident."""
    from lftrack.transport.keys import validate_run_id

    run = args.run or os.environ.get(RUN_ENV) or certificates_run(args)
    if not run:
        raise ValueError(f"lftrack {command} needs the run id: --run RUN or {RUN_ENV}=RUN, the same for every agent "
                         "of the run and its coordinator, and a fresh one per run (e.g. --run demo-$(date +%s))")
    return validate_run_id(run)


def certificates_run(args: argparse.Namespace) -> str | None:
    folder = getattr(args, "secure", None)
    if not isinstance(folder, str):  # `lftrack run --secure` makes its own
        return None
    from lftrack.agents.secure import certificates_run

    return certificates_run(Path(folder))


def start_token() -> bytes | None:
    """The run's start token from the environment (``LFTRACK_START_TOKEN``; empty or unset: none)."""
    from lftrack.agents.runtime.process import START_TOKEN_ENV

    token = os.environ.get(START_TOKEN_ENV, "")
    return token.encode() if token else None


def add_zenoh_flags(p: argparse.ArgumentParser) -> None:
    """The session flags of zenoh's own examples."""
    p.add_argument("--mode", choices=("peer", "client"), default="peer", help="zenoh session mode")
    p.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    p.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("-c", "--config", type=existing_file,
                   help=f"zenoh configuration file (default: ${ZENOH_CONFIG_ENV} if set, as zenoh's "
                   "own tools; else zenoh's defaults)")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", type=cfg_entry,
                   help="zenoh config entry, VALUE in JSON5, e.g. transport/link/tx/lease:5000 (repeatable)")


def add_agent_flags(p: argparse.ArgumentParser) -> None:
    """The flags of ``agent`` and ``host`` after the agent id(s)."""
    p.add_argument("--run", type=run_id, help="run id shared by every agent of the run and its coordinator (default: "
                   "$LFTRACK_RUN, else the run of the --secure certificates; required). Starts are checked "
                   "against $LFTRACK_START_TOKEN when it is set")
    add_zenoh_flags(p)
    p.add_argument("--out", default="telemetry", type=out_dir, help="folder for the agents' telemetry files "
                   "(one per agent)")
    p.add_argument("--t0", type=finite_float,
                   help="start at this wall time (epoch s) instead of waiting for a coordinator")
    p.add_argument("--speed", type=positive_float, help="simulated seconds per wall second: with --t0, the run's; "
                   "else a start with another speed is refused")
    p.add_argument("--duration", type=positive_float, help="simulated seconds: with --t0, the run's; else a start "
                   "with another duration is refused")
    p.add_argument("--start-timeout", type=positive_float, default=120.0, help="seconds to wait for the start message")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the tick jitter")
    p.add_argument("--linger", type=non_negative_float, default=0.0, metavar="SECONDS",
                   help="after the end, keep serving the telemetry file to the collector for up to SECONDS "
                        "(it releases the agent once it has everything; default 0: exit at once)")
    p.add_argument("--secure", metavar="DIR", help="certificate folder of `lftrack certs`: mutual TLS "
                   "(tls/ endpoints only) and the run's access control")


def zenoh_options(args: argparse.Namespace, ident: str | None = None, run: str | None = None) -> Any:
    """The session flags; with ``--secure DIR``, TLS endpoints and the certificate and ACL of ``ident``."""
    from lftrack.transport.zenoh_link import ZenohOptions

    cfg, listen = list(args.cfg), list(args.listen)
    if getattr(args, "secure", None):
        from lftrack.agents.secure import SecureError, secure_cfg

        plain = [e for e in [*args.connect, *args.listen] if not e.startswith("tls/")]
        if plain:
            raise SecureError(f"--secure talks TLS only: give tls/ endpoints, not {plain}")
        cfg += secure_cfg(Path(args.secure), ident or "", run=run or "")
        if not listen and args.mode == "peer":
            listen = ["tls/127.0.0.1:0"]
    return ZenohOptions(mode=args.mode, connect=args.connect, listen=listen, config_file=config_file(args), cfg=cfg)


def config_file(args: argparse.Namespace) -> str | None:
    """``-c FILE``, else ``$ZENOH_CONFIG``: -c wins over the environment, like zenoh's own tools."""
    return args.config or os.environ.get(ZENOH_CONFIG_ENV) or None


def cmd_certs(args: argparse.Namespace) -> int:
    from lftrack import scenarios
    from lftrack.agents.secure import SecureError, write_certs
    from lftrack.transport.keys import new_run_id, validate_run_id

    scenario = scenarios.load(args.scenario)
    try:
        run = validate_run_id(args.run or os.environ.get(RUN_ENV) or new_run_id())
        out = write_certs(scenario, Path(args.out), run=run, hosts=args.host, days=args.days)
    except (SecureError, ValueError) as exc:
        print(f"lftrack certs: {exc}", file=sys.stderr)
        return 2
    print(f"wrote a CA, keys and certificates for {', '.join([*scenario.agent_ids, 'coordinator'])} and the "
          f"access control of run {run} to {out}; give each machine ca.pem, acl.json5, run.json and its own "
          "<id>.pem/.key (lftrack agent/collect --secure DIR take the run id from run.json)")
    return 0
