"""The ``report.md`` of a sweep folder: health, the grid, the parameters, the tables (mean and 95 % interval over
seeds, one per variant), the variants side by side, the heat maps, the worst cells."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lftrack.agents.analysis._common import atomic_open
from lftrack.agents.analysis.metrics import TAIL_WINDOW_S
from lftrack.agents.analysis.report import parameters_section

if TYPE_CHECKING:
    from lftrack.agents.sweep import SweepTable
    from lftrack.scenarios import Scenario

__all__ = ["write_sweep_report"]

WORST = 5


def _num(v: Any) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3g}"


def _iv(c: dict[str, Any], metric: str) -> str:
    """``mean [lo, hi]`` (the mean alone with one seed)."""
    lo, hi = c.get(f"{metric}_lo"), c.get(f"{metric}_hi")
    return _num(c.get(metric)) + ("" if lo is None or hi is None else f" [{_num(lo)}, {_num(hi)}]")


def _health(table: SweepTable) -> list[str]:
    cells = table.cells
    warned = [c for c in cells if c["warnings"]]
    diverged = [c for c in cells if c["diverged"]]
    lines = [f"{len(warned)} of {len(cells)} cells have runs with health warnings, {len(diverged)} diverged "
             "(cell marks in the heat maps: red triangle = warnings, hatched = diverged)."]
    by_code = Counter(code for c in cells for code in c["warning_codes"])
    if by_code:
        example = {}
        for r in table.runs:
            for code, msg in zip((r.get("warnings") or "").split(";"), r.get("warning_messages", []), strict=False):
                example.setdefault(code, (r, msg))
        lines.append("")
        for code, n in by_code.most_common():
            r, msg = example.get(code, ({}, ""))
            variant = f"{r['variant']}, " if r.get("variant") else ""
            where = f" (e.g. {variant}delay {r.get('delay'):g} s, loss {r.get('loss'):g}: {msg})" if msg else ""
            lines.append(f"- **{code}** in {n} cell{'s' * (n != 1)}{where}")
    return lines


def _grid_table(table: SweepTable, variant: str) -> list[str]:
    head = "| delay \\ loss | " + " | ".join(f"{p:g}" for p in table.losses) + " |"
    lines = [head, "| --- |" + " --- |" * len(table.losses)]
    for d in table.delays:
        row = []
        for p in table.losses:
            c = table.cell(d, p, variant)
            text = f"diverged ({c['diverged']} of {c['seeds']})" if c["diverged"] else _iv(c, "tail_error")
            row.append(text + (" !" if c["warnings"] else ""))
        lines.append(f"| {d:g} s | " + " | ".join(row) + " |")
    return lines


def _worst(table: SweepTable) -> list[str]:
    def badness(c: dict[str, Any]) -> tuple[int, float]:
        tail = c["tail_error"]
        return (c["diverged"] > 0, -math.inf if tail is None else tail)

    worst = sorted(table.cells, key=badness, reverse=True)[:WORST]
    several = len(table.variants) > 1
    lines = [("| variant " if several else "") + "| delay [s] | loss | tail error | / ideal | d growth | diverged | "
             "warnings |", ("| --- " if several else "") + "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [(f"| {c['variant']} " if several else "") +
              f"| {c['delay']:g} | {c['loss']:g} | {_iv(c, 'tail_error')} | {_iv(c, 'ratio_to_ideal')} | "
              f"{_iv(c, 'd_growth')} | {c['diverged']} of {c['seeds']} | {', '.join(c['warning_codes']) or '-'} |"
              for c in worst]
    return lines


def _side_by_side(table: SweepTable) -> list[str]:
    """Every cell, one column per variant: the tail error's mean and interval."""
    lines = ["| delay [s] | loss | " + " | ".join(table.variants) + " |",
             "| --- | --- |" + " --- |" * len(table.variants)]
    for d in table.delays:
        for p in table.losses:
            texts = []
            for v in table.variants:
                c = table.cell(d, p, v)
                texts.append(f"diverged ({c['diverged']} of {c['seeds']})" if c["diverged"] else _iv(c, "tail_error"))
            lines.append(f"| {d:g} | {p:g} | " + " | ".join(texts) + " |")
    lines += ["", "Reference per variant (ideal graph, same tick; no-observer baseline; engine):", ""]
    for v in table.variants:
        ideal, base = table.ideals.get(v, {}), table.baselines.get(v, {})
        lines.append(f"- **{v}**: ideal {_num(ideal.get('tail_error'))}, baseline "
                     f"{_num(base.get('tail_error')) if base.get('algorithm') else 'n/a'}, engine "
                     f"{table.engines.get(v, '?')}")
    return lines


def write_sweep_report(table: SweepTable, scenario: Scenario, *, duration: float, seeds: int) -> Path:
    """Write ``table.out/report.md`` (the heat maps must already be in the folder) and return its path."""
    rates = sorted({scenario.runtime.rate_of(a) for a in scenario.agent_ids})
    ideal, base = table.ideal, table.baseline
    lines = [f"# lftrack sweep report: {scenario.name}", "", "## Health", "", *_health(table), "",
             "## Grid", "",
             f"- **delays** (constant, every directed link): {', '.join(f'{d:g}' for d in table.delays)} s",
             f"- **losses** (Bernoulli, every directed link): {', '.join(f'{p:g}' for p in table.losses)}",
             f"- **seeds per cell**: {seeds} (cells: mean over them and, with 2 seeds or more, its 95 % Student t "
             f"interval in brackets); **duration**: {duration:g} s; "
             f"**tail window**: last {TAIL_WINDOW_S:g} s (the whole run if shorter)",
             f"- **algorithm**: {scenario.algorithm.name}; **followers**: {scenario.graph.n}; "
             f"**agent rate**: {', '.join(f'{r:g}' for r in rates)} Hz; virtual time, engine "
             f"{'; '.join(sorted(set(table.engines.values()))) or 'agents'}",
             *([f"- **variants** (side by side): {'; '.join(table.variants)}"] if len(table.variants) > 1 else []),
             f"- **ideal graph, same tick** (Euler, dt = {ideal.get('dt', math.nan):g} s): tail error "
             f"{_num(ideal.get('tail_error'))}, d growth {_num(ideal.get('d_growth'))}"
             + (" (diverged)" if ideal.get("diverged") else ""),
             (f"- **no-observer baseline** ({base['algorithm']}, ideal graph, same tick): tail error "
              f"{_num(base.get('tail_error'))}" if base.get("algorithm") else
              "- **no-observer baseline**: not compared (the algorithm is a baseline itself)"),
             "", "## Parameters", "",
             parameters_section({"params": scenario.params.to_dict(), "assumed": scenario.assumed}), "",
             "## Steady tracking error", "",
             "max over followers of |x_i - x0| over the tail window, mean over seeds [95 % interval] (! = warnings):",
             ""]
    for v in table.variants:
        lines += ([f"### {v}", ""] if len(table.variants) > 1 else []) + [*_grid_table(table, v), ""]
    if len(table.variants) > 1:
        lines += ["## Variants side by side", "", *_side_by_side(table), ""]
    lines += ["## Heat maps", ""]
    for png in ("heatmap_tail_error.png", "heatmap_ratio_to_ideal.png", "heatmap_d_growth.png"):
        if (table.out / png).is_file():
            lines += [f"![{Path(png).stem}]({png})", ""]
    lines += [f"## Worst cells ({min(WORST, len(table.cells))} of {len(table.cells)})", "", *_worst(table), "",
              "Every run: `sweep.csv` (one row per run, with its warning codes); cells, runs and references: "
              "`sweep.json`.", ""]
    path = table.out / "report.md"
    with atomic_open(path, "w") as fh:
        fh.write("\n".join(lines))
    return path
