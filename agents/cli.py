"""The ``lftrack`` command line: ``simulate | run | agent | sweep | compose``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from scenarios import ScenarioError

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except ScenarioError as exc:
        print(f"lftrack: scenario error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lftrack: interrupted", file=sys.stderr)
        return 130


def cmd_simulate(args: argparse.Namespace) -> int:
    import scenarios
    from agents.analysis.report import summary_table
    from agents.rundir import default_out_dir
    from agents.simulate import simulate_to_dir

    scenario = scenarios.load(args.scenario)
    out = Path(args.out) if args.out else default_out_dir(scenario.name, "simulate")
    metrics = simulate_to_dir(scenario, out, dt=args.dt, method=args.method, duration=args.duration)
    print(summary_table(metrics))
    print(f"run directory: {out}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    import scenarios
    from agents.analysis.report import summary_table
    from agents.rundir import default_out_dir

    scenario = scenarios.load(args.scenario)
    out = Path(args.out) if args.out else default_out_dir(scenario.name, "run")
    if args.virtual:
        from agents.runtime.virtual import run_virtual_to_dir

        metrics = run_virtual_to_dir(scenario, out, seed=args.seed, duration=args.duration)
    else:
        from agents.runtime.launch import run_to_dir

        metrics = run_to_dir(scenario, out, speed=args.speed, duration=args.duration)
    print(summary_table(metrics))
    dev = metrics.get("deviation_from_ideal", {}).get("x", {})
    if dev:
        print(f"deviation from the ideal run of the same tick: x max {dev['max']:.3e}, rms {dev['rms']:.3e}")
    print(f"run directory: {out}")
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    import scenarios
    from agents.runtime.process import AgentOptions, agent_main
    from transport.zenoh_link import ZenohOptions

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    scenario = scenarios.load(args.scenario)
    zopts = ZenohOptions(mode=args.mode, connect=args.connect, listen=args.listen, config_file=args.config,
                         cfg=args.cfg)
    opts = AgentOptions(run=args.run, agent_id=args.id, out=Path(args.out), t0=args.t0, speed=args.speed,
                        duration=args.duration, start_timeout=args.start_timeout, seed=args.seed)
    try:
        return asyncio.run(agent_main(scenario, opts, zopts))
    except (ValueError, RuntimeError) as exc:
        print(f"lftrack agent: {exc}", file=sys.stderr)
        return 2


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lftrack", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="ideal-graph reference run of a scenario")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one (e.g. paper-first-order)")
    p.add_argument("--out", help="run directory (default: runs/<scenario>-simulate-<time>)")
    p.add_argument("--method", choices=("euler", "rk4"), help="integrator (default: the scenario's)")
    p.add_argument("--dt", type=_positive, help="fixed step in seconds (default: the scenario's)")
    p.add_argument("--duration", type=_positive, help="simulated seconds (default: the scenario's)")
    p.set_defaults(handler=cmd_simulate)

    p = sub.add_parser("run", help="the scenario as real agent processes over Zenoh (or --virtual)")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one")
    p.add_argument("--out", help="run directory (default: runs/<scenario>-run-<time>)")
    p.add_argument("--speed", type=_positive, help="simulated seconds per wall second (default: the scenario's)")
    p.add_argument("--duration", type=_positive, help="simulated seconds (default: the scenario's)")
    p.add_argument("--virtual", action="store_true", help="deterministic virtual time in one process")
    p.add_argument("--seed", type=int, default=0, help="seed of tick jitter and faults (virtual runs)")
    p.set_defaults(handler=cmd_run)

    p = sub.add_parser("agent", help="run one agent (for other machines and containers)")
    p.add_argument("--scenario", required=True, help="a scenario file, or the name of a shipped one")
    p.add_argument("--id", required=True, help="agent id: leader, f1, f2, ...")
    p.add_argument("--run", default="lftrack", help="run id shared by every agent of the run")
    p.add_argument("--mode", choices=("peer", "client"), default="peer", help="zenoh session mode")
    p.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    p.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("-c", "--config", help="zenoh configuration file")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="zenoh config entry, VALUE in JSON5, e.g. transport/link/tx/lease:5000 (repeatable)")
    p.add_argument("--out", default="telemetry", help="folder for this agent's telemetry file")
    p.add_argument("--t0", type=float, help="start at this wall time (epoch s) instead of waiting for a coordinator")
    p.add_argument("--speed", type=_positive, help="simulated seconds per wall second, with --t0")
    p.add_argument("--duration", type=_positive, help="simulated seconds, with --t0")
    p.add_argument("--start-timeout", type=_positive, default=120.0, help="seconds to wait for the start message")
    p.add_argument("--seed", type=int, default=0, help="seed of the tick jitter")
    p.set_defaults(handler=cmd_agent)
    return parser


if __name__ == "__main__":
    sys.exit(main())
