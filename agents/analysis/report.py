"""A run's ``report.md``: parameters (paper-given and assumed), the metrics table and figure links."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ._common import atomic_open, to_jsonable

__all__ = ["summary_table", "write_report"]

_FIGURE_ORDER = ("figure3.png", "figure4.png")
_TAIL_FIGURES = ("adaptive_gain.png", "errors.png")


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


def _attack_warning(metrics: Mapping[str, Any]) -> list[str]:
    """The warning at the top of a report of a run under attack (``metrics["security"]["under_attack"]``)."""
    sec = metrics.get("security")
    if not isinstance(sec, Mapping) or not sec.get("under_attack"):
        return []
    parts = [f"{sec.get('rejected_total', 0)} message(s) refused"]
    reasons = {**sec.get("rejected", {}), **{f"start: {k}": v for k, v in sec.get("control_rejected", {}).items()}}
    if reasons:
        parts[0] += " (" + ", ".join(f"{k} {v}" for k, v in reasons.items()) + ")"
    if sec.get("overflowed"):
        parts.append(f"{sec['overflowed']} sample(s) dropped unread by agents that fell behind")
    return [f"> **Warning: this run was under attack** (or shared its network with other agents, or went unstable): "
            f"{'; '.join(parts)}. See the Security section; the numbers below include the effect.", ""]


def write_report(
    out_dir: str | os.PathLike[str],
    metrics: Mapping[str, Any],
    meta: Mapping[str, Any],
    extra_sections: dict[str, str] | None = None,
) -> Path:
    """Write ``out_dir/report.md`` atomically and return its path.

    Sections: run description, parameters (``meta["params"]``, with ``meta["assumed"]`` marking the
    values the paper leaves open: an entry is a note on a param, a value, or ``{"value", "reason"}``), the
    :func:`summary_table`, links to the PNGs already in ``out_dir``, then ``extra_sections``
    (title -> Markdown body) in order.
    """
    out = Path(out_dir)
    followers = meta.get("followers") or metrics.get("followers") or []
    title = meta.get("scenario") or meta.get("algorithm") or "run"
    lines = [f"# lftrack run report: {title}", "", *_attack_warning(metrics)]
    facts = {
        "algorithm": meta.get("algorithm"),
        "order": meta.get("order"),
        "followers": ", ".join(map(str, followers)) or None,
        "dim": meta.get("dim"),
        "dt": meta.get("dt"),
        "method": meta.get("method"),
        "duration [s]": metrics.get("duration"),
    }
    lines += [f"- **{k}**: {v}" for k, v in facts.items() if v is not None]
    lines += ["", "## Parameters", ""]
    lines += _parameter_rows(meta.get("params", {}) or {}, meta.get("assumed", {}) or {})
    lines += ["", "## Metrics", "", "```text", summary_table(metrics), "```", ""]
    lines += ["## Figures", "", *_figure_lines(out), ""]
    for section, body in (extra_sections or {}).items():
        lines += [f"## {section}", "", body.rstrip(), ""]
    path = out / "report.md"
    with atomic_open(path, "w") as fh:
        fh.write("\n".join(lines))
    return path
