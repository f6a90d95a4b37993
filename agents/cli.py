"""The ``lftrack`` command line: ``simulate | run | replay | agent | host | sweep | compose | collect | certs | status |
view | scenarios | check``: the parser and the commands of one machine; the commands of a network of machines
(``agent``, ``host``, ``collect``, ``compose``, ``certs``) and the Zenoh flags are in :mod:`lftrack.agents.cli_network`.

Exit codes: 0 done; 1 the run failed or was degraded (an agent died, a write failed during the run: the run
directory says why); 2 bad input (a scenario, a flag, an ``--out`` that cannot be used); 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lftrack.agents.cli_args import (
    agent_id,
    bound,
    cfg_entry,
    existing_file,
    folder,
    non_negative_int,
    non_negatives,
    out_dir,
    out_file,
    positive_float,
    positive_floats,
    positive_int,
    probabilities,
    run_id,
)
from lftrack.agents.cli_network import (
    add_agent_flags,
    add_zenoh_flags,
    cmd_agent,
    cmd_certs,
    cmd_collect,
    cmd_compose,
    cmd_host,
    config_file,
    zenoh_options,
)
from lftrack.agents.cli_output import layout_line, print_health, print_status
from lftrack.agents.runlock import RunDirError
from lftrack.scenarios import ScenarioError

__all__ = ["main"]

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
  lftrack view --run demo --scenario S -e tcp/A:7447  the live view of run demo on other machines, over Zenoh
  lftrack compose paper-first-order --swarm          the stack for docker stack deploy (Docker Swarm)

Scenario keys: docs/scenarios.md. Zenoh flags (-e, -l, -c, --cfg, --mode) are those of zenoh's own
tools; without -c/--config the file named by $ZENOH_CONFIG is used."""


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except ScenarioError as exc:
        print(f"lftrack: scenario error: {exc}", file=sys.stderr)
        return 2
    except RunDirError as exc:
        print(f"lftrack: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lftrack: interrupted", file=sys.stderr)
        return 130
    except RuntimeError as exc:  # a run that could not complete: the run directory says so too
        print(f"lftrack: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a write failed during the run (disk full, folder gone): status.json says so if it can
        notes = "".join(f"; {n}" for n in getattr(exc, "__notes__", []))
        print(f"lftrack: I/O error: {exc.strerror or exc}{f': {exc.filename}' if exc.filename else ''}{notes}",
              file=sys.stderr)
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
    _check_size(scenario, args, reference=True)
    out = Path(args.out) if args.out else default_out_dir(scenario.name, "simulate")
    metrics = simulate_to_dir(scenario, out, force=args.force, dt=args.dt, method=args.method,
                              duration=args.duration)
    print(summary_table(metrics))
    print_health(metrics)
    print_status(out)
    print(f"run directory: {out}")
    return 0


def _check_size(scenario: Any, args: argparse.Namespace, *, reference: bool = False) -> None:
    """The resource guard (:func:`lftrack.scenarios.check_run_size`) on the scenario with this command's flags."""
    from lftrack.scenarios import check_run_size

    given = {k: getattr(args, k, None) for k in ("duration", "dt", "rate")}
    if isinstance(given["rate"], list):  # sweep --rate: the fastest of its rates
        given["rate"] = max(given["rate"])
    check_run_size(scenario, duration=given["duration"], dt=given["dt"], rate_hz=given["rate"], reference=reference,
                   keys={("rate_hz" if k == "rate" else k): f"--{k}" for k, v in given.items() if v is not None})


def cmd_run(args: argparse.Namespace) -> int:
    from lftrack import scenarios
    from lftrack.agents.analysis.report import summary_table
    from lftrack.agents.rundir import default_out_dir
    from lftrack.agents.view.command import start_run_view

    scenario = scenarios.load(args.scenario)
    _check_size(scenario, args)
    out = Path(args.out) if args.out else default_out_dir(scenario.name, "run")
    start_run_view(args, out)
    if args.engine == "batch" and not args.virtual:
        print("lftrack run: --engine batch needs --virtual (real agents are processes)", file=sys.stderr)
        return 2
    why: list[str] = []
    if args.virtual and args.engine == "batch":
        from lftrack.agents.batch import run_batch_to_dir, unbatchable

        why = unbatchable(scenario)
        if why:
            print(f"lftrack run: the batched engine cannot run {scenario.name} ({', '.join(why)}); "
                  "falling back to the agent runner", file=sys.stderr)
        else:
            _compile_notice("run", [scenario])
    if args.virtual and args.engine == "batch" and not why:
        metrics = run_batch_to_dir(scenario, out, seed=args.seed, duration=args.duration)
    elif args.virtual:
        from lftrack.agents.runtime.virtual import run_virtual_to_dir

        metrics = run_virtual_to_dir(scenario, out, seed=args.seed, duration=args.duration,
                                     record_inputs=args.record)
    else:
        from lftrack.agents.runtime.launch import run_to_dir

        metrics = run_to_dir(scenario, out, speed=args.speed, duration=args.duration, seed=args.seed, run=args.run,
                             config=config_file(args), cfg=args.cfg, secure=args.secure,
                             agents_per_process=args.agents_per_process)
    print(summary_table(metrics))
    if (layout := layout_line(metrics.get("launcher", {}))) is not None:
        print(layout)
    dev = metrics.get("deviation_from_ideal", {}).get("x", {})
    if dev:
        print(f"deviation from the ideal run of the same tick: x max {dev['max']:.3e}, rms {dev['rms']:.3e}")
    print_health(metrics)
    print_status(out)
    print(f"run directory: {out}")
    for death in metrics.get("deaths", []):
        print(f"lftrack: degraded: {death['agent']} {death['reason']} at t = {death['t']:.2f} s; its data ends "
              "there (report.md)", file=sys.stderr)
    return 1 if metrics.get("deaths") else 0


def cmd_status(args: argparse.Namespace) -> int:
    from lftrack.agents.rundir import read_status

    status = read_status(Path(args.run_dir))
    if status is None:
        print(f"lftrack status: no readable status.json in {args.run_dir} (not a run directory?)", file=sys.stderr)
        return 2
    print(f"{status.get('state')} (lftrack {status.get('kind')}, updated {status.get('updated')})")
    if status.get("detail"):
        print(f"  {status['detail']}")
    for warning in status.get("warnings", []):
        print(f"  warning: {warning}")
    return {"complete": 0, "running": 3}.get(status.get("state", ""), 1)


def cmd_replay(args: argparse.Namespace) -> int:
    from lftrack.agents.runtime.replay import ReplayError, format_replay, replay_run

    try:
        result = replay_run(Path(args.run_dir), agents=args.agents.split(",") if args.agents else None)
    except (ReplayError, OSError) as exc:
        print(f"lftrack replay: {exc}", file=sys.stderr)
        return 2
    print(format_replay(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2) + "\n", encoding="utf-8")
    return 0 if result.exact else 1


def _compile_notice(command: str, batched: list[Any]) -> None:
    """What the batched runs of ``batched`` (scenarios) are about to compile, or why they run slower."""
    from lftrack.agents.batch._kernels import UNCOMPILED
    from lftrack.agents.batch.engine import to_compile, why_not_compiled

    if UNCOMPILED:
        print(f"lftrack {command}: warning: {UNCOMPILED} (pip install -U numba)", file=sys.stderr)
        return
    for why in dict.fromkeys(why_not_compiled(sc) for sc in batched):
        if why:
            print(f"lftrack {command}: note: {why}: its tick runs in numpy (slower: ~20x for one run)",
                  file=sys.stderr)
    pending = to_compile(batched)
    if pending:
        print(f"lftrack {command}: compiling the batched engine's tick ({', '.join(pending)}; the first use on "
              "this machine, ~15-40 s each; then it loads from a cache)", file=sys.stderr)


def _sweeps_batched(scenario: Any, grid_variants: list[Any], engine: str) -> list[Any]:
    """The scenarios of a sweep of ``scenario`` (or of ``grid_variants``) that run on the batched engine."""
    from lftrack.agents._sweep_runs import choose_engine

    try:
        return [sc for sc in [v.scenario for v in grid_variants] or [scenario]
                if choose_engine(sc, engine)[0] == "batch"]
    except ValueError:  # the sweep itself says what is wrong
        return []


def cmd_sweep(args: argparse.Namespace) -> int:
    from lftrack import scenarios
    from lftrack.agents.analysis.metrics import TAIL_WINDOW_S
    from lftrack.agents.rundir import default_out_dir
    from lftrack.agents.sweep import sweep
    from lftrack.agents.sweep_axes import variants

    scenario = scenarios.load(args.scenario)
    _check_size(scenario, args)
    algorithms = [a for a in (args.algorithm or "").split(",") if a.strip()]
    grid_variants = variants(scenario, params=args.param or [], algorithms=algorithms, rates=args.rate or [])
    name = scenario.name + (f"-{algorithms[0]}" if len(algorithms) == 1 else "")
    out = Path(args.out) if args.out else default_out_dir(name, "sweep")
    batched = _sweeps_batched(scenario, grid_variants, args.engine)
    if batched:
        _compile_notice("sweep", batched)
    try:
        table = sweep(scenario, args.delay, args.loss, seeds=args.seeds, jobs=args.jobs, out=out,
                      duration=args.duration, engine=args.engine, variants=grid_variants)
    except ValueError as exc:
        print(f"lftrack sweep: {exc}", file=sys.stderr)
        return 2
    print(f"steady tracking error max|x_i - x0| over the last {TAIL_WINDOW_S:g} s (rows: delay s, columns: loss), "
          f"mean over {args.seeds} seed(s)")
    for label in table.variants:
        grid = table.grid("tail_error", label)
        warned = {(c["delay"], c["loss"]) for c in table.cells if c["warnings"] and c["variant"] == label}
        if label:
            print(f"[{label}] engine {table.engines[label]}")
        print("delay \\ loss " + "".join(f"{p:>9g}" for p in table.losses))
        for d, row in zip(table.delays, grid, strict=True):
            print(f"{d:>12g} " + "".join(f"{v:>8.3f}{'!' if (d, p) in warned else ' '}"
                                         for p, v in zip(table.losses, row, strict=True)))
        if warned:
            print(f"!: {len(warned)} cell(s) with health warnings (see report.md)")
        print(f"ideal graph, same tick: {table.ideals[label].get('tail_error') or float('nan'):.3f}")
    print(f"sweep directory: {out} (report.md: 95% intervals)")
    return 0


def _param(text: str) -> tuple[str, list[Any]]:
    from lftrack.agents.sweep_axes import parse_param

    try:
        return parse_param(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _agents_per_process(text: str) -> int | str:
    """``auto`` or a count >= 1."""
    if text == "auto":
        return text
    try:
        return positive_int(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 or 'auto', got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    import lftrack
    from lftrack.agents.view.command import add_view_flags, add_view_parser

    parser = argparse.ArgumentParser(prog="lftrack", description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"lftrack {lftrack.__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="ideal-graph reference run of a scenario")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one (e.g. paper-first-order)")
    p.add_argument("--out", type=out_dir, help="run directory (default: runs/<scenario>-simulate-<time>)")
    p.add_argument("--method", choices=("euler", "rk4"), help="integrator (default: the scenario's)")
    p.add_argument("--dt", type=positive_float, help="fixed step in seconds (default: the scenario's)")
    p.add_argument("--duration", type=positive_float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--force", action="store_true", help="replace the results of another kind of run in --out")
    p.set_defaults(handler=cmd_simulate)

    p = sub.add_parser("run", help="the scenario as real agent processes over Zenoh (or --virtual)")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one")
    p.add_argument("--out", type=out_dir, help="run directory (default: runs/<scenario>-run-<time>)")
    p.add_argument("--speed", type=positive_float, help="simulated seconds per wall second (default: the scenario's)")
    p.add_argument("--duration", type=positive_float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--virtual", action="store_true", help="deterministic virtual time in one process")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="seed of tick jitter and link faults (real and virtual alike)")
    p.add_argument("--record", action="store_true",
                   help="with --virtual: record every input of each agent, for `lftrack replay` (real runs always do)")
    p.add_argument("--engine", choices=("agents", "batch"), default="agents",
                   help="with --virtual: the agent runner (default; real cores, codec, bus) or the batched engine "
                        "(same algebra on arrays, faster; falls back where it cannot batch)")
    p.add_argument("--run", type=run_id, help="run id (default: a fresh one; reuse one only on purpose)")
    p.add_argument("-c", "--config", type=existing_file,
                   help="zenoh configuration file for the launcher and every agent")
    p.add_argument("--cfg", action="append", type=cfg_entry, default=[], metavar="KEY:VALUE",
                   help="zenoh config entry for the launcher and every agent, VALUE in JSON5 (repeatable)")
    p.add_argument("--secure", action="store_true",
                   help="mutual TLS with a fresh CA and per-agent certificates, and access control from the graph")
    p.add_argument("--agents-per-process", type=_agents_per_process, default=1, metavar="K",
                   help="real runs: K agents per process on one Zenoh session (`lftrack host`), or 'auto' "
                        "(one process per core); default 1")
    add_view_flags(p)
    p.set_defaults(handler=cmd_run)

    p = sub.add_parser("replay", help="re-execute a run's agents from their records; exit 1 unless it matches",
                       description="Feed every input an agent recorded (messages with their arrival times, ticks, "
                                   "restarts) to a fresh core in virtual time and compare each tick with the run's "
                                   "record. A run equals its replay to the bit: a difference means a core that is "
                                   "not deterministic, or records that are not this run's.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory of `lftrack run`, `collect` or `run --virtual "
                   "--record`")
    p.add_argument("--agents", help="comma list of agents to replay (default: every agent with telemetry)")
    p.add_argument("--json", metavar="FILE", help="also write the result as JSON to FILE")
    p.set_defaults(handler=cmd_replay)

    p = sub.add_parser("agent", help="run one agent (for other machines and containers)")
    p.add_argument("--scenario", required=True, help="a scenario file, or the name of a shipped one")
    p.add_argument("--id", required=True, type=agent_id, help="agent id: leader, f1, f2, ...")
    add_agent_flags(p)
    p.set_defaults(handler=cmd_agent)

    p = sub.add_parser("host", help="run several agents in one process and one Zenoh session",
                       description="Run the listed agents as `lftrack agent` would run each of them (same keys, "
                                   "tokens, faults, telemetry files), on one event loop and one Zenoh session.")
    p.add_argument("--scenario", required=True, help="a scenario file, or the name of a shipped one")
    p.add_argument("--agents", required=True, help="comma list of agent ids, e.g. leader,f1,f2")
    p.add_argument("--cpu", type=int, metavar="N",
                   help="run on CPU N only (`lftrack run` gives each host a CPU of its own when it can)")
    add_agent_flags(p)
    p.set_defaults(handler=cmd_host)

    p = sub.add_parser("sweep", help="delay x loss grid in virtual time, with heat maps")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one")
    p.add_argument("--delay", type=non_negatives, default=[0, 0.01, 0.05, 0.1, 0.2],
                   help="constant delays in s, comma list (default: 0,0.01,0.05,0.1,0.2)")
    p.add_argument("--loss", type=probabilities, default=[0, 0.1, 0.3, 0.5],
                   help="Bernoulli loss probabilities, comma list (default: 0,0.1,0.3,0.5)")
    p.add_argument("--seeds", type=positive_int, default=1, help="runs per cell with different seeds (default: 1)")
    p.add_argument("--jobs", type=positive_int, default=1, help="parallel worker processes (default: 1)")
    p.add_argument("--duration", type=positive_float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--out", type=out_dir, help="sweep directory (default: runs/<scenario>-sweep-<time>)")
    p.add_argument("--algorithm", help="algorithm(s) instead of the scenario's (same order), comma list: side by side, "
                                       "e.g. first-order,first-order-simplified")
    p.add_argument("--rate", type=positive_floats,
                   help="every agent's tick rate(s), Hz, comma list (default: the scenario's)")
    p.add_argument("--param", type=_param, action="append",
                   help="sweep a scenario value too, KEY=V1,V2,... (repeatable), e.g. params.c=0.25,0.5,1")
    p.add_argument("--engine", choices=("auto", "batch", "agents"), default="auto",
                   help="auto (default): the batched engine where it applies, else the agent runner")
    p.set_defaults(handler=cmd_sweep)

    p = sub.add_parser("compose", help="print a docker-compose file for a scenario (one service per agent)")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one")
    p.add_argument("--run", type=run_id, help="run id of the stack (default: ${LFTRACK_RUN:-compose} in the file)")
    p.add_argument("--speed", type=positive_float, help="default simulated seconds per wall second (LFTRACK_SPEED)")
    p.add_argument("--image", default="lftrack:latest", help="default image of the services (LFTRACK_IMAGE)")
    p.add_argument("--out", type=out_file, help="write the file here instead of printing it")
    p.add_argument("--pythonpath", type=folder, help="folder of algorithm plug-ins the scenario names (module:NAME): "
                   "mounted read-only into every container and put on PYTHONPATH")
    p.add_argument("--secure", action="store_true", help="mutual TLS and access control with the certificates of "
                   "`lftrack certs` in $LFTRACK_CERTS (default ./certs), each container mounting only its own key")
    p.add_argument("--agents-per-container", type=positive_int, default=1, metavar="K",
                   help="K agents per container on one Zenoh session (`lftrack host`; services host1, host2, ...); "
                        "default 1, one container per agent")
    p.add_argument("--swarm", action="store_true", help="the stack for `docker stack deploy` on Docker Swarm (no "
                   "build, depends_on or router profile; restart policies; the collector on a manager node)")
    p.set_defaults(handler=cmd_compose)

    p = sub.add_parser("collect", help="coordinate agents started elsewhere (compose, other machines), then merge")
    p.add_argument("--scenario", required=True, help="a scenario file, or the name of a shipped one")
    p.add_argument("--run", type=run_id, help="run id shared by every agent of the run (default: $LFTRACK_RUN, else "
                   "the run of the --secure certificates; required). Starts are signed with $LFTRACK_START_TOKEN "
                   "when it is set")
    add_zenoh_flags(p)
    p.add_argument("--telemetry", metavar="FOLDER",
                   help="read the agents' telemetry files from this shared folder (default: receive them over zenoh, "
                        "no shared disk needed)")
    p.add_argument("--out", type=out_dir, help="run directory (default: runs/<scenario>-collect-<time>)")
    p.add_argument("--speed", type=positive_float, help="simulated seconds per wall second (default: the scenario's)")
    p.add_argument("--duration", type=positive_float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--presence-timeout", type=positive_float, default=60.0,
                   help="seconds to wait for every agent's liveliness token")
    p.add_argument("--secure", metavar="DIR", help="certificate folder of `lftrack certs`: mutual TLS "
                   "(tls/ endpoints only) and the run's access control, as the coordinator")
    p.add_argument("--require-tracking", type=bound, default=None, metavar="BOUND",
                   help="exit 1 unless every follower's |x_i - x0| over the last 20 s is below BOUND "
                        "(default none)")
    p.set_defaults(handler=cmd_collect)

    p = sub.add_parser("status", help="the state of a run directory (exit 0 complete, 3 running, 1 otherwise)",
                       description="Print status.json of RUN_DIR; a 'running' run whose process is gone is "
                                   "reported (and recorded) as 'abandoned'.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory")
    p.set_defaults(handler=cmd_status)

    p = sub.add_parser("certs", help="a per-run CA, per-agent certificates and access control for --secure runs")
    p.add_argument("scenario", help="a scenario file, or the name of a shipped one")
    p.add_argument("--run", help="the run id the certificates are for (default: $LFTRACK_RUN, else a fresh one; "
                   "written to run.json)")
    p.add_argument("--out", required=True, type=out_dir, help="folder to write into")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="an extra DNS name or IP address every certificate is valid for (repeatable)")
    p.add_argument("--days", type=positive_int, default=30, help="validity of the certificates in days")
    p.set_defaults(handler=cmd_certs)

    add_view_parser(sub, add_zenoh_flags=add_zenoh_flags, zenoh_options=zenoh_options)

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
