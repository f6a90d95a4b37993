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
    return parser


if __name__ == "__main__":
    sys.exit(main())
