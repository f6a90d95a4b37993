"""The ``lftrack`` command line: ``simulate | run | agent | sweep | compose | collect | view | scenarios | check``."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lftrack.scenarios import ScenarioError

__all__ = ["main"]

ZENOH_CONFIG_ENV = "ZENOH_CONFIG"
"""Zenoh's own variable for a configuration file (``zenoh.Config.DEFAULT_CONFIG_PATH_ENV``), used without -c."""

DESCRIPTION = """\
Distributed leader-follower tracking (Yan & Fang's input observers) as asynchronous agents over
Eclipse Zenoh, held against the ideal graph. Every run leaves a run directory: report.md (health
and warnings first), metrics.json, figures, time series."""

EPILOG = """\
SCENARIO is a TOML file or the name of a shipped scenario (lftrack scenarios lists them).

examples:
  lftrack scenarios                                  shipped scenarios, one a line
  lftrack check my-scenario.toml                     validate a file and summarise it
  lftrack simulate paper-first-order                 the ideal graph (reference simulator)
  lftrack run paper-first-order --virtual            the agents in virtual time, with the file's faults
  lftrack run paper-first-order                      one process per agent over Zenoh on this machine
  lftrack sweep paper-first-order --jobs 2           delay x loss grid, heat maps and report.md
  lftrack run paper-first-order --view               ... with a live web view (prints its URL)
  lftrack view runs/paper-first-order-run-...        the live view of a run directory (running or finished)

Scenario keys: docs/scenarios.md. Zenoh flags (-e, -l, -c, --cfg, --mode) are those of zenoh's own
tools; without -c/--config the file named by $ZENOH_CONFIG is used."""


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
    except RuntimeError as exc:  # a run that could not complete: the run directory says so too
        print(f"lftrack: {exc}", file=sys.stderr)
        return 1


def cmd_scenarios(args: argparse.Namespace) -> int:
    from lftrack.agents.scenario_info import shipped_lines

    print("\n".join(shipped_lines()))
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from lftrack import scenarios
    from lftrack.agents.scenario_info import check_text

    print(check_text(scenarios.load(args.file)))  # a bad file: ScenarioError, exit 2 with the loader's message
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from lftrack import scenarios
    from lftrack.agents.analysis.report import summary_table
    from lftrack.agents.rundir import default_out_dir
    from lftrack.agents.simulate import simulate_to_dir

    scenario = scenarios.load(args.scenario)
    out = Path(args.out) if args.out else default_out_dir(scenario.name, "simulate")
    metrics = simulate_to_dir(scenario, out, dt=args.dt, method=args.method, duration=args.duration)
    print(summary_table(metrics))
    _print_health(metrics)
    print(f"run directory: {out}")
    return 0


def _print_health(metrics: dict[str, Any]) -> None:
    """The run's health warnings (``metrics["health"]``), after its summary table."""
    warnings = metrics.get("health", {}).get("warnings", [])
    print(f"health: {len(warnings)} warning(s), see report.md" if warnings else "health: OK, no warnings")
    for w in warnings:
        print(f"  warning ({w['code']}): {w['message']}")


def cmd_run(args: argparse.Namespace) -> int:
    from lftrack import scenarios
    from lftrack.agents.analysis.report import summary_table
    from lftrack.agents.rundir import default_out_dir
    from lftrack.agents.view.command import start_run_view

    scenario = scenarios.load(args.scenario)
    out = Path(args.out) if args.out else default_out_dir(scenario.name, "run")
    start_run_view(args, out)
    if args.virtual:
        from lftrack.agents.runtime.virtual import run_virtual_to_dir

        metrics = run_virtual_to_dir(scenario, out, seed=args.seed, duration=args.duration)
    else:
        from lftrack.agents.runtime.launch import run_to_dir

        metrics = run_to_dir(scenario, out, speed=args.speed, duration=args.duration, seed=args.seed)
    print(summary_table(metrics))
    dev = metrics.get("deviation_from_ideal", {}).get("x", {})
    if dev:
        print(f"deviation from the ideal run of the same tick: x max {dev['max']:.3e}, rms {dev['rms']:.3e}")
    _print_health(metrics)
    print(f"run directory: {out}")
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from lftrack import scenarios
    from lftrack.agents.runtime.process import AgentOptions, agent_main

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    scenario = scenarios.load(args.scenario)
    zopts = _zenoh_options(args)
    opts = AgentOptions(run=args.run, agent_id=args.id, out=Path(args.out), t0=args.t0, speed=args.speed,
                        duration=args.duration, start_timeout=args.start_timeout, seed=args.seed)
    try:
        return asyncio.run(agent_main(scenario, opts, zopts))
    except (ValueError, RuntimeError) as exc:
        print(f"lftrack agent: {exc}", file=sys.stderr)
        return 2


def cmd_sweep(args: argparse.Namespace) -> int:
    from lftrack import scenarios
    from lftrack.agents.analysis.metrics import TAIL_WINDOW_S
    from lftrack.agents.rundir import default_out_dir
    from lftrack.agents.sweep import sweep

    scenario = _with_overrides(scenarios.load(args.scenario), args)
    out = Path(args.out) if args.out else default_out_dir(scenario.name, "sweep")
    table = sweep(scenario, args.delay, args.loss, seeds=args.seeds, jobs=args.jobs, out=out, duration=args.duration)
    grid = table.grid("tail_error")
    warned = {(c["delay"], c["loss"]) for c in table.cells if c["warnings"]}
    print(f"steady tracking error max|x_i - x0| over the last {TAIL_WINDOW_S:g} s (rows: delay s, columns: loss)")
    print("delay \\ loss " + "".join(f"{p:>9g}" for p in table.losses))
    for d, row in zip(table.delays, grid, strict=True):
        print(f"{d:>12g} " + "".join(f"{v:>8.3f}{'!' if (d, p) in warned else ' '}"
                                     for p, v in zip(table.losses, row, strict=True)))
    if warned:
        print(f"!: {len(warned)} cell(s) with health warnings (see report.md)")
    print(f"ideal graph, same tick: {table.ideal.get('tail_error', float('nan')):.3f}")
    print(f"sweep directory: {out}")
    return 0


def _with_overrides(scenario: Any, args: argparse.Namespace) -> Any:
    """``--algorithm`` and ``--rate`` of ``sweep``: the same scenario with another algorithm or tick rate."""
    import dataclasses

    from lftrack.agents.core.algorithms import AlgorithmError, get_algorithm
    from lftrack.scenarios import ScenarioError

    if args.algorithm:
        try:
            algorithm = get_algorithm(args.algorithm)
        except AlgorithmError as exc:
            raise ScenarioError(scenario.source, "--algorithm", str(exc)) from None
        if algorithm.order != scenario.algorithm.order:
            raise ScenarioError(scenario.source, "--algorithm", f"{algorithm.name} is of order {algorithm.order}, "
                                f"the scenario's plant of order {scenario.algorithm.order}")
        scenario = dataclasses.replace(scenario, algorithm=algorithm, name=f"{scenario.name}-{algorithm.name}")
    if args.rate:
        scenario = dataclasses.replace(scenario, runtime=dataclasses.replace(scenario.runtime, rate_hz=args.rate,
                                                                             rates={}))
    return scenario


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers >= 0, got {text!r}")
    return values


def cmd_compose(args: argparse.Namespace) -> int:
    from lftrack.agents.compose import compose_file

    out = Path(args.out) if args.out else None
    text = compose_file(args.scenario, run=args.run, speed=args.speed, image=args.image, out=out,
                        pythonpath=args.pythonpath)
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
    zopts = _zenoh_options(args)
    opts = CollectOptions(run=args.run, telemetry=Path(args.telemetry), out=out, speed=args.speed,
                          duration=args.duration, presence_timeout=args.presence_timeout,
                          require_tracking=args.require_tracking)
    try:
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
    errors = metrics["tracking_per_follower"]
    print("tail |x_i - x0| per follower: " + ", ".join(f"{f} {'n/a' if e is None else f'{e:.3g}'}"
                                                         for f, e in errors.items()))
    for agent, gaps in metrics["launcher"]["outages"].items():
        for gap in gaps:
            print(f"{agent} was gone from t = {gap['lost']:.2f} s for {gap['gap_s']:.2f} s")
    print(f"run directory: {out}")
    if not ok:
        print(f"lftrack collect: a follower did not track within {args.require_tracking:g}", file=sys.stderr)
        return 1
    return 0


def _bound(text: str) -> float | None:
    return None if text.lower() == "none" else _positive(text)


def _folder(text: str) -> str:
    if not Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"no such folder: {text!r}")
    return text


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def _add_zenoh_flags(p: argparse.ArgumentParser) -> None:
    """The session flags of zenoh's own examples."""
    p.add_argument("--mode", choices=("peer", "client"), default="peer", help="zenoh session mode")
    p.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    p.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("-c", "--config", help=f"zenoh configuration file (default: ${ZENOH_CONFIG_ENV} if set, as zenoh's "
                   "own tools; else zenoh's defaults)")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="zenoh config entry, VALUE in JSON5, e.g. transport/link/tx/lease:5000 (repeatable)")


def _zenoh_options(args: argparse.Namespace) -> Any:
    from lftrack.transport.zenoh_link import ZenohOptions

    config = args.config or os.environ.get(ZENOH_CONFIG_ENV) or None  # -c wins over the environment, like zenoh
    return ZenohOptions(mode=args.mode, connect=args.connect, listen=args.listen, config_file=config, cfg=args.cfg)


def build_parser() -> argparse.ArgumentParser:
    import lftrack
    from lftrack.agents.view.command import add_view_flags, add_view_parser

    parser = argparse.ArgumentParser(prog="lftrack", description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"lftrack {lftrack.__version__}")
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
    p.add_argument("--seed", type=int, default=0, help="seed of tick jitter and link faults (real and virtual alike)")
    add_view_flags(p)
    p.set_defaults(handler=cmd_run)

    p = sub.add_parser("agent", help="run one agent (for other machines and containers)")
    p.add_argument("--scenario", required=True, help="a scenario file, or the name of a shipped one")
    p.add_argument("--id", required=True, help="agent id: leader, f1, f2, ...")
    p.add_argument("--run", default="lftrack", help="run id shared by every agent of the run")
    _add_zenoh_flags(p)
    p.add_argument("--out", default="telemetry", help="folder for this agent's telemetry file")
    p.add_argument("--t0", type=float, help="start at this wall time (epoch s) instead of waiting for a coordinator")
    p.add_argument("--speed", type=_positive, help="simulated seconds per wall second, with --t0")
    p.add_argument("--duration", type=_positive, help="simulated seconds, with --t0")
    p.add_argument("--start-timeout", type=_positive, default=120.0, help="seconds to wait for the start message")
    p.add_argument("--seed", type=int, default=0, help="seed of the tick jitter")
    p.set_defaults(handler=cmd_agent)

    p = sub.add_parser("sweep", help="delay x loss grid in virtual time, with heat maps")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one")
    p.add_argument("--delay", type=_floats, default=[0, 0.01, 0.05, 0.1, 0.2],
                   help="constant delays in s, comma list (default: 0,0.01,0.05,0.1,0.2)")
    p.add_argument("--loss", type=_floats, default=[0, 0.1, 0.3, 0.5],
                   help="Bernoulli loss probabilities, comma list (default: 0,0.1,0.3,0.5)")
    p.add_argument("--seeds", type=int, default=1, help="runs per cell with different seeds (default: 1)")
    p.add_argument("--jobs", type=int, default=1, help="parallel worker processes (default: 1)")
    p.add_argument("--duration", type=_positive, help="simulated seconds (default: the scenario's)")
    p.add_argument("--out", help="sweep directory (default: runs/<scenario>-sweep-<time>)")
    p.add_argument("--algorithm", help="run the scenario with this algorithm instead (same order), e.g. leader-relay")
    p.add_argument("--rate", type=_positive, help="every agent's tick rate, Hz (default: the scenario's)")
    p.set_defaults(handler=cmd_sweep)

    p = sub.add_parser("compose", help="print a docker-compose file for a scenario (one service per agent)")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one")
    p.add_argument("--run", default="compose", help="run id of the stack")
    p.add_argument("--speed", type=_positive, help="default simulated seconds per wall second (LFTRACK_SPEED)")
    p.add_argument("--image", default="lftrack:latest", help="default image of the services (LFTRACK_IMAGE)")
    p.add_argument("--out", help="write the file here instead of printing it")
    p.add_argument("--pythonpath", type=_folder, help="folder of algorithm plug-ins the scenario names (module:NAME): "
                   "mounted read-only into every container and put on PYTHONPATH")
    p.set_defaults(handler=cmd_compose)

    p = sub.add_parser("collect", help="coordinate agents started elsewhere (compose, other machines), then merge")
    p.add_argument("--scenario", required=True, help="a scenario file, or the name of a shipped one")
    p.add_argument("--run", default="lftrack", help="run id shared by every agent of the run")
    _add_zenoh_flags(p)
    p.add_argument("--telemetry", default="telemetry", help="folder the agents write their telemetry into")
    p.add_argument("--out", help="run directory (default: runs/<scenario>-collect-<time>)")
    p.add_argument("--speed", type=_positive, help="simulated seconds per wall second (default: the scenario's)")
    p.add_argument("--duration", type=_positive, help="simulated seconds (default: the scenario's)")
    p.add_argument("--presence-timeout", type=_positive, default=60.0,
                   help="seconds to wait for every agent's liveliness token")
    p.add_argument("--require-tracking", type=_bound, default=None, metavar="BOUND",
                   help="exit 1 unless every follower's |x_i - x0| over the last 20 s is below BOUND "
                        "(default none)")
    p.set_defaults(handler=cmd_collect)

    add_view_parser(sub)

    p = sub.add_parser("scenarios", help="list the shipped scenarios, one a line")
    p.set_defaults(handler=cmd_scenarios)

    p = sub.add_parser("check", help="validate a scenario file and summarise it (exit 2 with the reason if it is bad)",
                       description="Load FILE as lftrack would, then print its graph, reachability, parameters and "
                                   "what the paper leaves open (its [assumed] table). Exit 2 with the loader's "
                                   "message when the file is wrong.")
    p.add_argument("file", metavar="FILE", help="a scenario file (.toml or .json), or the name of a shipped one")
    p.set_defaults(handler=cmd_check)
    return parser


if __name__ == "__main__":
    sys.exit(main())
