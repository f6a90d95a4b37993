"""A run's ``report.md``: health and warnings first, then the run, parameters (paper-given and assumed), the
metrics table, the faults injected, the traffic refused and the figures; one function per section."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ._common import atomic_open, to_jsonable

__all__ = ["deaths_section", "figures_section", "health_section", "metrics_section", "parameters_section",
           "run_section", "security_section", "summary_table", "write_report"]

_FIGURE_ORDER = ("figure3.png", "figure4.png")
_TAIL_FIGURES = ("adaptive_gain.png", "errors.png", "tail.png", "paths_xy.png", "graph.png")


def _fmt_time(v: Any) -> str:
    return "never" if v is None else f"{float(v):.3f}"


def _fmt_num(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{float(v):.3e}"


def _by_threshold(settling: Mapping[str, Any]) -> list[str]:
    return sorted(settling, key=float, reverse=True)


def summary_table(metrics: Mapping[str, Any]) -> str:
    """Fixed-width text table: quantity x settling times and tail max, then ``d`` per follower.

    Settling times are in seconds ("never" = above the threshold at the end); the tail max is over
    the last ``tail_window`` seconds; "n/a" marks a value with no data (NaN / null).
    """
    quantities = {k: v for k, v in metrics.items() if isinstance(v, Mapping) and "settling_time" in v}
    lines: list[str] = []
    if quantities:
        ths = _by_threshold(next(iter(quantities.values()))["settling_time"])
        tail = next(iter(quantities.values())).get("tail_window")
        tail_head = f"tail max({tail:g}s)" if isinstance(tail, (int, float)) else "tail max"
        head = f"{'quantity':<15}" + "".join(f"{'t_s(' + th + ')':>11}" for th in ths)
        lines.append(head + f"{tail_head:>17}{'final max':>12}")
        lines.append("-" * len(lines[0]))
        for name, q in quantities.items():
            row = f"{name:<15}" + "".join(f"{_fmt_time(q['settling_time'].get(th)):>11}" for th in ths)
            lines.append(row + f"{_fmt_num(q.get('tail_max')):>17}{_fmt_num(q.get('final_max')):>12}")
    d = metrics.get("d")
    if isinstance(d, Mapping):
        finals = list(d.get("final", []))
        growth = list(d.get("growth_last_tail", [None] * len(finals)))
        names = list(metrics.get("followers") or [f"f{i + 1}" for i in range(len(finals))])
        if len(names) != len(finals):
            names = [f"f{i + 1}" for i in range(len(finals))]
        tail = d.get("tail_window")
        grow_head = f"growth(last {tail:g}s)" if isinstance(tail, (int, float)) else "growth"
        if lines:
            lines.append("")
        lines.append(f"{'adaptive gain':<15}{'d final':>12}{grow_head:>22}")
        lines.append("-" * len(lines[-1]))
        for name, fin, gro in zip(names, finals, growth, strict=False):
            lines.append(f"{name:<15}{_fmt_num(fin):>12}{_fmt_num(gro):>22}")
        lines.append(f"{'max':<15}{_fmt_num(d.get('max')):>12}")
    return "\n".join(lines)


def _fmt_value(v: Any) -> str:
    text = v if isinstance(v, str) else json.dumps(to_jsonable(v, nan_to_none=False))
    return "`" + text.replace("|", "\\|").replace("`", "'") + "`"


def _parameter_rows(params: Mapping[str, Any], assumed: Mapping[str, Any]) -> list[str]:
    """Markdown table rows; an ``assumed`` entry is a value, a note on a param, or ``{"value", "reason"}``."""
    rows = ["| name | value | source |", "| --- | --- | --- |"]
    for name in [*params, *(k for k in assumed if k not in params)]:
        value, source = params.get(name), "scenario"
        if name in assumed:
            a = assumed[name]
            note = (a.get("reason") or a.get("note")) if isinstance(a, Mapping) else None
            if name in params and isinstance(a, str):
                note = a
            elif name not in params:
                value = a.get("value", a) if isinstance(a, Mapping) else a
            source = "assumed (the paper leaves it open)" + (f": {note}" if note else "")
        rows.append(f"| `{name}` | {_fmt_value(value)} | {source.replace('|', '/')} |")
    return rows


def _figure_lines(out: Path) -> list[str]:
    pngs = sorted(p.name for p in out.glob("*.png"))
    if not pngs:
        return ["(no figures in this directory)"]
    main = [n for n in _FIGURE_ORDER if n in pngs]
    tail = [n for n in _TAIL_FIGURES if n in pngs]
    panels = [n for n in pngs if n not in main and n not in tail]
    lines = [f"![{Path(n).stem}]({n})" for n in main]
    if panels:
        lines += ["", "Panels: " + ", ".join(f"[{Path(n).stem}]({n})" for n in panels)]
    for n in tail:
        lines += ["", f"![{Path(n).stem}]({n})"]
    return lines


def _pct(v: Any) -> str:
    return "n/a" if v is None else f"{100 * float(v):.1f}%"


def health_section(metrics: Mapping[str, Any]) -> str | None:
    """The ``Health`` section: every warning of ``metrics["health"]``, then the checks and their rules."""
    h = metrics.get("health")
    if not isinstance(h, Mapping):
        return None
    warnings = h.get("warnings", [])
    th = h.get("thresholds", {})
    if warnings:
        lines = [f"**{len(warnings)} warning{'s' * (len(warnings) != 1)}**: the run completed, but", ""]
        lines += [f"- **{w['code']}**: {w['message']}" for w in warnings]
    else:
        lines = ["**OK**: no warnings."]
    window = h.get("window_s")
    lines += ["", "| check | this run | warns when |", "| --- | --- | --- |"]
    base = h.get("baseline") or {}
    if base.get("skipped"):
        theirs = f"skipped: {base['skipped']}"
    else:
        ratio = base.get("ratio")
        theirs = (f"{base['algorithm']}: {_fmt_num(base.get('tracking_steady_max'))}"
                  + (f", ratio {ratio:.3g}" if ratio is not None else ""))
    lines.append(f"| steady max\\|x_i - x0\\| (last {window:g} s) | {_fmt_num(h.get('tracking_steady_max'))} | "
                 f"above the no-observer baseline, ideal graph, same tick ({theirs}) |")
    growth = h.get("d_growth")
    if growth:
        rates = growth.get("rate_per_follower", {})
        worst = max((f for f in rates if rates[f] is not None), key=lambda f: rates[f], default=None)
        value = "n/a" if worst is None else f"{rates[worst]:.3g} /s ({worst})"
        unbounded = growth.get("unbounded") or []
        value += f"; not slowing: {', '.join(unbounded)}" if unbounded else "; none both fast and not slowing"
        lines.append(f"| d_i growth rate, max (last {window:g} s) | {value} | >= {th.get('d_rate_per_s', 0):g} /s "
                     f"and not slowing (second half >= {th.get('d_deceleration', 0):g} x first half) |")
    timing = h.get("timing")
    if timing:
        on_time = {a: v["on_time_fraction"] for a, v in timing.items() if v["on_time_fraction"] is not None}
        worst = min(on_time, key=lambda a: on_time[a], default=None)
        missed = sum(v["missed_ticks"] for v in timing.values())
        lines.append(f"| ticks on time, worst agent | {_pct(on_time.get(worst)) if worst else 'n/a'}"
                     f"{f' ({worst})' if worst else ''}, {missed} missed in all | below "
                     f"{100 * th.get('on_time_min', 0):g}% |")
        late = max(timing, key=lambda a: timing[a]["late_substeps"])
        lines.append(f"| late sub-steps, worst agent | {timing[late]['late_substeps']} ({late}) | above "
                     f"{100 * th.get('late_substeps_max', 0):g}% of its ticks |")
    return "\n".join(lines)


def deaths_section(metrics: Mapping[str, Any]) -> str | None:
    """The ``Processes that died`` section: each agent whose process ended before the run did
    (``metrics["deaths"]``, :mod:`lftrack.agents.runtime.deaths`), when, and why; ``None`` when none did."""
    deaths = metrics.get("deaths")
    if not deaths:
        return None
    lines = [f"**Degraded**: {len(deaths)} agent process{'es' * (len(deaths) != 1)} died before the end. The results "
             "hold what every agent flushed; a dead agent's data ends at its last record (NaN after it, shaded "
             "like a crash on the figures).", ""]
    for d in deaths:
        seen = d.get("seen_lost_t")
        lines.append(f"- **{d['agent']}** {d['reason']} at t = {float(d['t']):.3f} s (its last record, "
                     f"{d.get('ticks', 0)} ticks)" + ("" if seen is None else f"; its liveliness token went at "
                                                      f"t = {float(seen):.3f} s"))
    return "\n".join(lines)


def run_section(metrics: Mapping[str, Any], meta: Mapping[str, Any]) -> str:
    """The ``Run`` section: algorithm, order, followers, dim, tick, method, duration."""
    followers = meta.get("followers") or metrics.get("followers") or []
    shown = ", ".join(map(str, followers[:12])) + (f", ... ({len(followers)} in all)" if len(followers) > 12 else "")
    facts = {
        "algorithm": meta.get("algorithm"),
        "order": meta.get("order"),
        "followers": shown or None,
        "dim": meta.get("dim"),
        "dt": meta.get("dt"),
        "method": meta.get("method"),
        "duration [s]": metrics.get("duration"),
    }
    return "\n".join(f"- **{k}**: {v}" for k, v in facts.items() if v is not None)


def parameters_section(meta: Mapping[str, Any]) -> str:
    """The ``Parameters`` section: every gain, marking the values the paper leaves open."""
    return "\n".join(_parameter_rows(meta.get("params", {}) or {}, meta.get("assumed", {}) or {}))


def metrics_section(metrics: Mapping[str, Any]) -> str:
    """The ``Metrics`` section: :func:`summary_table` as a text block."""
    return "\n".join(["```text", summary_table(metrics), "```"])


def figures_section(out: Path) -> str:
    """The ``Figures`` section: the PNGs present in ``out``."""
    return "\n".join(_figure_lines(out))


def security_section(metrics: Mapping[str, Any]) -> str | None:
    """The ``Security`` section of a distributed run (``metrics["security"]``): what the agents refused.

    By reason (estimates, starts), per link, and the samples dropped unread; refused traffic is kept apart from
    the links' genuine sent/received/lost counts. The ``under_attack`` health warning points here."""
    sec = metrics.get("security")
    if not isinstance(sec, Mapping):
        return None
    if not sec.get("under_attack"):
        dropped = sec.get("overflowed", 0)
        return ("Nothing refused: every message the agents received was well formed, addressed to them, on time "
                "and in bounds." + (f" {dropped} samples were dropped unread by agents that fell behind." if dropped
                                    else ""))
    lines = [f"- estimate messages refused, by reason: {sec.get('rejected') or 'none'}",
             f"- start messages refused, by reason: {sec.get('control_rejected') or 'none'}",
             "- samples dropped unread (an agent fell behind: a flood, or a loaded machine): "
             f"{sec.get('overflowed', 0)}"]
    lines += [f"- {link}: {reasons}" for link, reasons in sec.get("by_link", {}).items()]
    lines.append("Refused traffic is not in the links' sent/received/lost counts: those are the genuine messages.")
    return "\n".join(lines)


def write_report(
    out_dir: str | os.PathLike[str],
    metrics: Mapping[str, Any],
    meta: Mapping[str, Any],
    extra_sections: dict[str, str] | None = None,
) -> Path:
    """Write ``out_dir/report.md`` atomically and return its path.

    Sections, each made by its own function: ``Processes that died`` (:func:`deaths_section`, only when an agent
    died), ``Health`` (:func:`health_section`, first: the warnings),
    ``Run``, ``Parameters`` (``meta["params"]``, with ``meta["assumed"]`` marking the values the paper leaves
    open: an entry is a note on a param, a value, or ``{"value", "reason"}``), ``Metrics`` (:func:`summary_table`),
    ``Faults`` (distributed runs: :func:`~lftrack.agents.analysis.faults.faults_section`), ``Security``
    (distributed runs: :func:`security_section`), ``Figures`` (links to the PNGs already in ``out_dir``), then
    ``extra_sections`` (title -> Markdown body) in order.
    """
    from .faults import faults_section

    out = Path(out_dir)
    title = meta.get("scenario") or meta.get("algorithm") or "run"
    sections: dict[str, str | None] = {
        "Processes that died": deaths_section(metrics),
        "Health": health_section(metrics),
        "Run": run_section(metrics, meta),
        "Parameters": parameters_section(meta),
        "Metrics": metrics_section(metrics),
        "Faults": faults_section(meta, out),
        "Security": security_section(metrics),
        "Figures": figures_section(out),
        **(extra_sections or {}),
    }
    lines = [f"# lftrack run report: {title}", ""]
    for section, body in sections.items():
        if body is not None:
            lines += [f"## {section}", "", body.rstrip(), ""]
    path = out / "report.md"
    with atomic_open(path, "w") as fh:
        fh.write("\n".join(lines))
    return path
