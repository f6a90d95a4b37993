"""The ``lftrack view`` subcommand and the ``--view`` flags of ``lftrack run`` (Bokeh is imported only when used)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_view_flags", "add_view_parser", "cmd_view", "start_run_view"]


def add_view_parser(sub: Any) -> None:
    p = sub.add_parser("view", help="serve a live web view of a run directory (while it runs, or after)",
                       description="Serve a local web page (Bokeh) that follows RUN_DIR as the agents' telemetry "
                                   "grows, or plays a finished run directory; prints the URL. Attaching to a run "
                                   "by its id over Zenoh is not available yet: give the run directory.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (lftrack run/simulate/collect --out)")
    p.add_argument("--port", type=_port, default=0, help="TCP port (default: a free one)")
    p.add_argument("--address", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine)")
    p.add_argument("--telemetry", help="folder of the agents' telemetry files (default RUN_DIR/agents; for a "
                                       "collect that is running, its --telemetry folder)")
    p.set_defaults(handler=cmd_view)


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

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        print(f"lftrack view: {run_dir} is not a directory; give a run directory (lftrack run --out DIR)",
              file=sys.stderr)
        return 2
    try:
        serve(run_dir, address=args.address, port=args.port, telemetry=args.telemetry and Path(args.telemetry),
              on_ready=lambda url: print(f"live view of {run_dir}: {url} (Ctrl-C to stop)", flush=True))
    except OSError as exc:  # the port is taken, the address is not this machine's
        print(f"lftrack view: cannot listen on {args.address}:{args.port}: {exc}; choose another --port/--address",
              file=sys.stderr)
        return 2
    return 0


def start_run_view(args: argparse.Namespace, out: Path) -> Any:
    """``lftrack run --view``: the view server on its own thread; prints the URL. None without ``--view``."""
    if not getattr(args, "view", False):
        return None
    from lftrack.agents.view.server import start_in_thread

    out.mkdir(parents=True, exist_ok=True)
    server = start_in_thread(out, port=args.view_port)
    print(f"live view: {server.url}", flush=True)
    return server
