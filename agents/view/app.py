"""The live view's Bokeh document: one per browser tab, fed by its own :class:`~lftrack.agents.view.source.ViewSource`.

Panels: positions against the leader (x-t for dim 1, x-y for dim 2 and more), ``|x_i - x0|``, ``|x0_hat_i - x0|``,
``d_i``, message age per link, ticks on time per agent, the graph with links coloured by health, and the events
(faults injected, crashes, partitions) as they come. Data sources are named after the agent (``leader``, ``f1``
...), ``ticks``, ``links``, ``events``: a browser test reads them through ``Bokeh.documents[0]``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

from bokeh.document import Document
from bokeh.layouts import column, gridplot
from bokeh.models import ColumnDataSource, DataTable, Div, HoverTool, LabelSet, TableColumn
from bokeh.palettes import Category10_10, Category20_20
from bokeh.plotting import figure

from lftrack.agents.view.source import ViewSource, load_scenario

__all__ = ["HEALTH_COLOURS", "build_document"]

_log = logging.getLogger("lftrack.view")

HEALTH_COLOURS = {"ok": "#2ca02c", "late": "#ff7f0e", "stale": "#d62728", "none": "#9e9e9e"}
ROLLOVER = 20_000  # rows kept per data source in the browser
EVENT_ROWS = 500
POLL_MS = 500  # between polls, at least
BUSY_GAP = 2.0  # and at least this many times the last poll's duration: a loaded machine, where a poll of a
# busy run's telemetry takes longer than POLL_MS, must leave the server's loop free to serve the page (its
# scripts, the document): with a fixed period it served nothing else and a browser waited minutes for the page


def _palette(n: int) -> list[str]:
    colours = Category10_10 if n <= 10 else Category20_20
    return [colours[k % len(colours)] for k in range(n)]


def _waiting(doc: Document, run_dir: Path, telemetry: Path | None) -> None:
    """Until ``scenario.json`` is there (a run just started), a note; then the full view."""
    note = Div(text=f"<b>lftrack view</b>: waiting for {run_dir / 'scenario.json'} ...")
    doc.add_root(note)

    def retry() -> None:
        scenario = load_scenario(run_dir)
        if scenario is not None:
            doc.remove_periodic_callback(callback)
            doc.remove_root(note)
            _build(doc, run_dir, ViewSource(run_dir, scenario, telemetry=telemetry))

    callback = doc.add_periodic_callback(retry, POLL_MS)


def build_document(doc: Document, run_dir: Path, telemetry: Path | None = None) -> None:
    """Fill ``doc`` with the view of ``run_dir`` (agents' files in ``telemetry``, default ``run_dir/agents``)."""
    doc.title = f"lftrack view: {run_dir.name}"
    scenario = load_scenario(run_dir)
    if scenario is None:
        _waiting(doc, run_dir, telemetry)
    else:
        _build(doc, run_dir, ViewSource(run_dir, scenario, telemetry=telemetry))


def _status(run_dir: Path) -> str:
    try:
        status = json.loads((run_dir / "status.json").read_text())
        return f"{status.get('kind', '?')}, {status.get('state', '?')}"
    except (OSError, ValueError, AttributeError):
        return "no status.json yet"


def _build(doc: Document, run_dir: Path, source: ViewSource) -> None:
    graph = source.graph
    followers = [a for a in graph.agents if a != "leader"]
    colour = dict(zip(followers, _palette(len(followers)), strict=True)) | {"leader": "black"}
    plane = graph.dim > 1
    sources = {"leader": ColumnDataSource({"t": [], "px": [], "py": []}, name="leader")}
    for f in followers:
        cols = ["t", "px", "py", "track", "est", "d", *(f"age_{s}" for s in source.senders[f])]
        sources[f] = ColumnDataSource({c: [] for c in cols}, name=f)

    kw: dict[str, Any] = {"height": 300, "sizing_mode": "stretch_width", "tools": "pan,wheel_zoom,box_zoom,reset,save"}
    pos = figure(title="positions: x-y against the leader (black)" if plane else "positions x_i and the leader x0",
                 x_axis_label="x" if plane else "t [s]", y_axis_label="y" if plane else "x", **kw)
    track = figure(title="tracking error |x_i - x0|", x_axis_label="t [s]", **kw)
    est = figure(title="estimation error |x0_hat_i - x0|", x_axis_label="t [s]", x_range=track.x_range, **kw)
    gain = figure(title="adaptive gain d_i (largest component)", x_axis_label="t [s]", x_range=track.x_range, **kw)
    age = figure(title="message age per link (receiver's view) [s]", x_axis_label="t [s]", x_range=track.x_range,
                 **kw)
    x, y = ("px", "py") if plane else ("t", "px")
    pos.line(x, y, source=sources["leader"], color="black", line_width=3, legend_label="leader")
    for f in followers:
        src, c = sources[f], colour[f]
        pos.line(x, y, source=src, color=c, legend_label=f)
        track.line("t", "track", source=src, color=c, legend_label=f)
        est.line("t", "est", source=src, color=c, legend_label=f)
        gain.line("t", "d", source=src, color=c, legend_label=f)
        for s in source.senders[f]:
            age.line("t", f"age_{s}", source=src, color=c, line_dash="solid" if s == "leader" else "dashed",
                     legend_label=f"{s}->{f}")
    for p in (pos, track, est, gain, age):
        p.legend.click_policy = "hide"
        p.legend.label_text_font_size = "8pt"
        p.legend.location = "top_right"

    ticks = ColumnDataSource({"agent": graph.agents, "on_time": [0.0] * len(graph.agents),
                              "ticks": [0] * len(graph.agents), "colour": [colour[a] for a in graph.agents]},
                             name="ticks")
    bars = figure(title="ticks on time [%]", x_range=graph.agents, y_range=(0, 105), **kw)
    bars.vbar(x="agent", top="on_time", width=0.8, color="colour", source=ticks)
    bars.add_tools(HoverTool(tooltips=[("agent", "@agent"), ("ticks", "@ticks"), ("on time", "@on_time{0.0}%")]))

    links, nodes = _graph_sources(source)
    net = figure(title="graph: links by the age of the value used (green ok, orange late, red stale, grey none)",
                 height=300, sizing_mode="stretch_width", tools="hover,reset,save", match_aspect=True,
                 tooltips=[("link", "@label"), ("age [s]", "@age{0.000}")])
    net.segment("x0", "y0", "x1", "y1", color="colour", line_width=4, source=links)
    net.scatter("x", "y", size=28, color="colour", source=nodes)
    net.add_layout(LabelSet(x="x", y="y", text="name", source=nodes, text_align="center", text_baseline="middle",
                            text_color="white", text_font_size="9pt"))
    net.axis.visible = net.grid.visible = False

    events = ColumnDataSource({"t": [], "agent": [], "what": [], "detail": []}, name="events")
    table = DataTable(source=events, height=300, sizing_mode="stretch_width", index_position=None,
                      columns=[TableColumn(field="t", title="t [s]"), TableColumn(field="agent", title="agent"),
                               TableColumn(field="what", title="event"), TableColumn(field="detail", title="detail")])
    header = Div(text="", sizing_mode="stretch_width")
    doc.add_root(column(header, gridplot([[pos, track], [est, gain], [age, bars], [net, table]],
                                         sizing_mode="stretch_width"), sizing_mode="stretch_width"))

    def poll() -> None:
        update = source.poll()
        for name, rows in update.rows.items():
            if rows["t"]:
                sources[name].stream(rows, rollover=ROLLOVER)
        if update.events:
            events.stream(_event_rows(update.events[-EVENT_ROWS:]), rollover=EVENT_ROWS)
        live = source.live.agents
        ticks.data = {**ticks.data, "ticks": [live[a].ticks for a in graph.agents],
                      "on_time": [100 * (live[a].on_time_fraction or 0.0) for a in graph.agents]}
        states = source.link_states()
        links.data = {**links.data, "colour": [_edge_colour(states, e) for e in links.data["edge"]],
                      "age": [_edge_age(states, e) for e in links.data["edge"]]}
        t = max((a.t for a in live.values() if a.t is not None), default=0.0)
        header.text = (f"<b>lftrack view</b> of <code>{run_dir}</code> ({_status(run_dir)}): "
                       f"t = {t:.2f} s, {len(source.live.events)} events")

    failed = [""]  # the last poll failure logged: a failure repeated at every poll is logged once

    def tick() -> None:
        started = time.perf_counter()
        try:
            poll()
        except Exception as exc:  # the page keeps updating: the next poll comes as usual
            if repr(exc) != failed[0]:
                _log.exception("lftrack view: a poll of %s failed; trying again at the next one", run_dir)
            failed[0] = repr(exc)
        else:
            failed[0] = ""
        busy = time.perf_counter() - started
        doc.add_timeout_callback(tick, max(POLL_MS, round(BUSY_GAP * 1e3 * busy)))

    tick()


def _event_rows(events: list[dict[str, Any]]) -> dict[str, list[Any]]:
    rows: dict[str, list[Any]] = {"t": [], "agent": [], "what": [], "detail": []}
    for e in events:
        t = e.get("t")
        rows["t"].append(round(float(t), 4) if isinstance(t, int | float) and math.isfinite(t) else math.nan)
        rows["agent"].append(str(e.get("agent", ""))[:40])
        rows["what"].append(str(e.get("what", ""))[:40])
        rows["detail"].append(", ".join(f"{k}={e[k]}" for k in sorted(e) if k not in ("k", "t", "agent", "what"))[:200])
    return rows


def _graph_sources(source: ViewSource) -> tuple[ColumnDataSource, ColumnDataSource]:
    """Followers on a circle, the leader in the middle; one segment per undirected edge."""
    followers = [a for a in source.graph.agents if a != "leader"]
    at = {"leader": (0.0, 0.0)}
    for k, f in enumerate(followers):
        angle = math.pi / 2 - 2 * math.pi * k / max(len(followers), 1)
        at[f] = (math.cos(angle), math.sin(angle))
    edges = sorted({tuple(sorted(link)) for link in source.graph.links})
    links = ColumnDataSource({"x0": [at[a][0] for a, _ in edges], "y0": [at[a][1] for a, _ in edges],
                              "x1": [at[b][0] for _, b in edges], "y1": [at[b][1] for _, b in edges],
                              "edge": [f"{a}|{b}" for a, b in edges], "label": [f"{a} - {b}" for a, b in edges],
                              "colour": [HEALTH_COLOURS["none"]] * len(edges), "age": [math.nan] * len(edges)},
                             name="links")
    agents = source.graph.agents
    nodes = ColumnDataSource({"x": [at[a][0] for a in agents], "y": [at[a][1] for a in agents], "name": agents,
                              "colour": ["black", *_palette(len(followers))]}, name="nodes")
    return links, nodes


_RANK = {"none": 0, "ok": 1, "late": 2, "stale": 3}


def _edge_colour(states: dict[tuple[str, str], tuple[float | None, str]], edge: str) -> str:
    """The worse of the edge's two directions (a direction the graph does not have is left out)."""
    a, b = edge.split("|")
    healths = [states[d][1] for d in ((a, b), (b, a)) if d in states]
    known = [h for h in healths if h != "none"]
    if not known:
        return HEALTH_COLOURS["none"]
    worst = max(known, key=_RANK.__getitem__)
    if len(known) < len(healths):  # one direction has no value (yet, or any more): at least late
        worst = max(worst, "late", key=_RANK.__getitem__)
    return HEALTH_COLOURS[worst]


def _edge_age(states: dict[tuple[str, str], tuple[float | None, str]], edge: str) -> float:
    a, b = edge.split("|")
    ages = [states[d][0] for d in ((a, b), (b, a)) if d in states and states[d][0] is not None]
    return max(ages) if ages else math.nan
