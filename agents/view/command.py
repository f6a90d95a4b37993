"""The ``lftrack view`` subcommand and the ``--view`` flags of ``lftrack run`` (Bokeh is imported only when used)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from lftrack.agents.cli_args import out_dir, run_id

__all__ = ["add_view_flags", "add_view_parser", "cmd_view", "start_run_view"]


def add_view_parser(sub: Any, *, add_zenoh_flags: Any, zenoh_options: Any) -> None:
    """The ``view`` subcommand; ``add_zenoh_flags``/``zenoh_options``: the session flags of the CLI and their
    :class:`~lftrack.transport.zenoh_link.ZenohOptions` (for ``--run``)."""
    p = sub.add_parser("view", help="serve a live web view of a run (its directory, or its run id over zenoh)",
                       description="Serve a local web page (Bokeh) that follows RUN_DIR as the agents' telemetry "
                                   "grows, or plays a finished run directory; or, with --run ID --scenario S, follows "
                                   "a running run over Zenoh from the agents' telemetry streams (-e: where to find "
                                   "them), from its start even when it joins late. Prints the URL.")
    p.add_argument("run_dir", metavar="RUN_DIR", nargs="?",
                   help="a run directory (lftrack run/simulate/collect --out); not with --run")
    p.add_argument("--run", type=run_id, help="attach to the running run with this id over zenoh (needs --scenario)")
    p.add_argument("--scenario", help="with --run: the run's scenario (file or shipped name)")
    p.add_argument("--out", type=out_dir, help="with --run: keep the mirrored telemetry in this folder "
                                               "(default: a temporary one, removed at the end)")
    p.add_argument("--port", type=_port, default=0, help="TCP port (default: a free one)")
    p.add_argument("--address", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine)")
    p.add_argument("--telemetry", help="folder of the agents' telemetry files (default RUN_DIR/agents; for a "
                                       "collect that is running, its --telemetry folder)")
    add_zenoh_flags(p)
    p.set_defaults(handler=cmd_view, zenoh_options=zenoh_options)


def add_view_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--view", action="store_true", help="serve the live view of the run while it goes (prints the URL)")
    p.add_argument("--view-port", type=_port, default=0, help="port of --view (default: a free one)")


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port in 0..65535 (0: a free one), got {text!r}")
    return value


def cmd_view(args: argparse.Namespace) -> int:
    from lftrack.agents.view.server import serve

    if (args.run is None) == (args.run_dir is None):
        print("lftrack view: give a run directory, or --run ID --scenario S to attach over zenoh (not both)",
              file=sys.stderr)
        return 2
    if args.run is not None:
        return _view_over_zenoh(args)
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        print(f"lftrack view: {run_dir} is not a directory; give a run directory (lftrack run --out DIR)",
              file=sys.stderr)
        return 2
    return _serve(args, run_dir, f"live view of {run_dir}", serve, telemetry=args.telemetry and Path(args.telemetry))


def _serve(args: argparse.Namespace, run_dir: Path, what: str, serve: Any, **kwargs: Any) -> int:
    try:
        serve(run_dir, address=args.address, port=args.port,
              on_ready=lambda url: print(f"{what}: {url} (Ctrl-C to stop)", flush=True), **kwargs)
    except OSError as exc:  # the port is taken, the address is not this machine's
        print(f"lftrack view: cannot listen on {args.address}:{args.port}: {exc}; choose another --port/--address",
              file=sys.stderr)
        return 2
    return 0


def _view_over_zenoh(args: argparse.Namespace) -> int:
    """``lftrack view --run ID --scenario S``: mirror the run's telemetry streams, and serve the view of the mirror."""
    import asyncio
    import shutil
    import tempfile

    from lftrack import scenarios
    from lftrack.agents.view.mirror import RunMirror
    from lftrack.agents.view.server import serve
    from lftrack.transport.zenoh_link import ZenohTransport

    if args.scenario is None:
        print("lftrack view: --run needs --scenario (the run's scenario: its graph and rates)", file=sys.stderr)
        return 2
    scenario = scenarios.load(args.scenario)
    options = args.zenoh_options(args)
    try:
        options.build_config()  # a bad endpoint or --cfg entry: said now, not from inside the server
    except ValueError as exc:
        print(f"lftrack view: {exc}", file=sys.stderr)
        return 2
    folder = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix=f"lftrack-view-{args.run}-"))
    mirror = RunMirror(scenario, args.run, folder)

    async def follow() -> None:
        transport = ZenohTransport.open(options, asyncio.get_running_loop())
        try:
            await mirror.follow(transport)
        finally:
            transport.close()

    try:
        return _serve(args, folder, f"live view of run {args.run} (mirrored into {folder})", serve, also=follow)
    finally:
        if not args.out:
            shutil.rmtree(folder, ignore_errors=True)


def start_run_view(args: argparse.Namespace, out: Path) -> Any:
    """``lftrack run --view``: the view server on its own thread; prints the URL. None without ``--view``."""
    if not getattr(args, "view", False):
        return None
    from lftrack.agents.view.server import start_in_thread

    out.mkdir(parents=True, exist_ok=True)
    server = start_in_thread(out, port=args.view_port)
    print(f"live view: {server.url}", flush=True)
    return server
