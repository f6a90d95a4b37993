"""What a run injected, as plain data: fault windows for the figures and the faults section of ``report.md``.

Works on the ``[network]`` table of the model (:func:`lftrack.scenarios.network_spec`) and on telemetry
records, so this package needs nothing from the transport layer.

``meta["faults"]`` (written by the run analysis, saved with the time series)::

    {"model": {...},                                   # the [network] table that was applied
     "partitions": [{"start", "end", "label"}],        # from the model: partitions apply in every run
     "crashes": [{"agent", "start", "end", "kind", "resume"}]}  # from the agents' crash/restart events, the
                                                       # "died" events of processes that died (kind "died"),
                                                       # for collected runs liveliness outages; end None: for good
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["describe_model", "fault_meta", "faults_section", "read_fault_files"]


def _partition_label(p: Mapping[str, Any]) -> str:
    arrow = " -> " if p.get("directed") else " - "
    if p.get("links"):
        text = ", ".join(arrow.join(link) for link in p["links"])
    else:
        text = " | ".join("{" + ", ".join(g) + "}" for g in p.get("groups", []))
    return text + (" (directed)" if p.get("directed") else "")


def _crashes_from_records(records: Mapping[str, Iterable[Mapping[str, Any]]]) -> list[dict[str, Any]]:
    out = []
    for agent, recs in records.items():
        open_: dict[str, Any] | None = None
        for r in recs:
            if r.get("k") != "event":
                continue
            if r.get("what") == "crash" and open_ is None:
                open_ = {"agent": agent, "start": float(r["t"]), "end": None, "kind": "crash",
                         "resume": bool(r.get("resume", False))}
                out.append(open_)
            elif r.get("what") == "restart" and open_ is not None:
                open_["end"] = float(r["t"])
                open_ = None
            elif r.get("what") == "died" and open_ is None:  # the process died: down for good
                out.append({"agent": agent, "start": float(r["t"]), "end": None, "kind": "died", "resume": None})
    return out


def fault_meta(model: Mapping[str, Any] | None, records: Mapping[str, Iterable[Mapping[str, Any]]] | None = None,
               outages: Mapping[str, Iterable[Mapping[str, Any]]] | None = None) -> dict[str, Any]:
    """``meta["faults"]`` of a run (see the module docstring)."""
    model = dict(model or {})
    partitions = [{"start": float(p["start"]), "end": float(p["end"]), "label": _partition_label(p)}
                  for p in model.get("partition", [])]
    crashes = _crashes_from_records(records or {})
    for agent, gaps in (outages or {}).items():
        crashes += [{"agent": agent, "start": float(g["lost"]), "end": None if g.get("back") is None
                     else float(g["back"]), "kind": "outage", "resume": None} for g in gaps]
    return {"model": model, "partitions": partitions, "crashes": sorted(crashes, key=lambda c: c["start"])}


_PARAM_ORDER = ("value", "low", "high", "mean", "std", "median", "sigma", "p", "p_gb", "p_bg", "loss_good", "loss_bad")


def _law(law: Any) -> str:
    if not isinstance(law, Mapping):
        return str(law)
    kind = law.get("kind")
    if kind == "constant":
        return f"{law['value']:g} s"
    if kind == "bernoulli":
        return f"{law['p']:g} (Bernoulli)"
    names = sorted((k for k in law if k != "kind"), key=lambda k: (*_PARAM_ORDER, k).index(k))
    return f"{kind}(" + ", ".join(f"{k}={law[k]:g}" for k in names if isinstance(law[k], int | float)) + ")"


def _link_text(fields: Mapping[str, Any]) -> str:
    parts = []
    for name in ("delay", "jitter", "loss", "duplicate"):
        value = fields.get(name)
        if value is None or (not isinstance(value, Mapping) and float(value) == 0.0):
            continue
        if isinstance(value, Mapping) and value.get("kind") in ("constant", "bernoulli") and not any(
                float(v) for k, v in value.items() if k != "kind"):
            continue
        parts.append(f"{name} {_law(value) if isinstance(value, Mapping) else f'{value:g}'}")
    return ", ".join(parts) or "nothing"


def describe_model(model: Mapping[str, Any]) -> list[str]:
    """Markdown bullet lines for a ``[network]`` table: links, partitions, crashes, clock offsets, seed."""
    lines = [f"- every link: {_link_text(model.get('default', {}))}"]
    lines += [f"- link {r.get('src', '*')} -> {r.get('dst', '*')}: {_link_text(r)}" for r in model.get("link", [])]
    lines += [f"- partition [{p['start']:g}, {p['end']:g}) s: {_partition_label(p)}"
              for p in model.get("partition", [])]
    for c in model.get("crash", []):
        back = (f"restarts at {c['restart']:g} s ({'state resumed' if c.get('resume') else 'fresh state'})"
                if c.get("restart") is not None else "for good")
        lines.append(f"- crash of {c['agent']} at {c['at']:g} s, {back} (virtual runs)")
    lines += [f"- clock offset of {a}: {off:+g} s" for a, off in model.get("clock_offset", {}).items()]
    if model.get("seed") is not None:
        lines.append(f"- scenario seed {model['seed']}")
    return lines


def read_fault_files(out: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    """``faults.json`` and the events of ``fault_events.jsonl`` in a run directory (``None`` / ``[]`` if absent)."""
    faults = json.loads((out / "faults.json").read_text()) if (out / "faults.json").is_file() else None
    events: list[dict[str, Any]] = []
    if (out / "fault_events.jsonl").is_file():
        with open(out / "fault_events.jsonl", encoding="utf-8") as f:
            events = [json.loads(line) for line in f if line.strip()]
    return faults, events


_COUNTERS = ("offered", "forwarded", "delayed", "lost", "partitioned", "duplicated", "reordered", "closed")


def faults_section(meta: Mapping[str, Any], out: Path, *, max_links: int = 12) -> str | None:
    """The ``Faults`` section of a distributed run's report, or ``None`` for a run without a network (ideal)."""
    info = meta.get("faults")
    if info is None:
        return None
    faults, events = read_fault_files(out)
    model = (faults or {}).get("model", info.get("model", {}))
    clean = (_link_text(model.get("default", {})) == "nothing" and not model.get("link")
             and not model.get("partition") and not model.get("crash") and not model.get("clock_offset")
             and not info.get("crashes") and not events)
    if clean:
        return "No faults injected: a clean network (no delay, loss, duplication, partition or crash)."
    lines = ["What was injected (the scenario's `[network]` table, or the faults given to the run):", ""]
    lines += describe_model(model)
    windows = [f"- partition [{p['start']:g}, {p['end']:g}) s: {p['label']}" for p in info.get("partitions", [])]
    for c in info.get("crashes", []):
        end = "the end (never back)" if c["end"] is None else f"{c['end']:g} s"
        how = {"crash": "down", "died": "dead (its process died)"}.get(c["kind"], "gone (liveliness)")
        windows.append(f"- {c['agent']} {how} from {c['start']:g} s to {end}")
    if windows:
        lines += ["", "Shaded on every time plot (partitions orange; crashes and outages red, restarts green):",
                  "", *windows]
    if faults is not None:
        stats = faults.get("statistics", {})
        lines += ["", f"Counts (`faults.json`, run seed {faults.get('seed')}, link seed {faults.get('fault_seed')}):",
                  "", "| " + " | ".join(_COUNTERS) + " |", "|" + " --- |" * len(_COUNTERS),
                  "| " + " | ".join(str(stats.get(k, 0)) for k in _COUNTERS) + " |"]
        links = faults.get("links", {})
        busy = sorted(links.items(), key=lambda kv: -(kv[1].get("lost", 0) + kv[1].get("partitioned", 0)))
        if busy:
            kinds = sorted({k for _, n in busy for k in n})
            lines += ["", f"Per link ({min(len(busy), max_links)} of {len(busy)}, most lost + partitioned first):", "",
                      "| link | " + " | ".join(kinds) + " |", "| --- |" + " --- |" * len(kinds)]
            lines += ["| " + link + " | " + " | ".join(str(n.get(k, 0)) for k in kinds) + " |"
                      for link, n in busy[:max_links]]
    if events:
        counts = Counter(e.get("kind", "?") for e in events)
        lines += ["", f"Events (`fault_events.jsonl`, {len(events)}): "
                  + ", ".join(f"{k} {n}" for k, n in sorted(counts.items()))]
    return "\n".join(lines)
