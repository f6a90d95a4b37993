"""The transport layer stands alone: nothing under ``lftrack.transport`` imports the scenarios or the agents.

Scenario files are read into the fault model by :func:`lftrack.scenarios.parse_network`; the transport only
knows the model types. Checked twice: every ``import`` statement in the source (also the late ones inside
functions), and what importing every transport module really pulls in (in a fresh interpreter).
"""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import lftrack
import lftrack.transport

FORBIDDEN = ("lftrack.scenarios", "lftrack.agents")
TRANSPORT_DIR = Path(lftrack.transport.__file__).parent


def _imported(path: Path) -> set[str]:
    """Absolute names of every module an ``import`` statement in ``path`` names (relative ones resolved)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(["lftrack", "transport"][: 3 - node.level] + ([base] if base else []))
            names.update([base, *(f"{base}.{alias.name}" for alias in node.names)])
    return names


def _forbidden(name: str) -> bool:
    return any(name == f or name.startswith(f + ".") for f in FORBIDDEN)


def test_the_check_sees_late_and_relative_imports(tmp_path: Path) -> None:
    source = tmp_path / "late.py"
    source.write_text("def f():\n    from lftrack.scenarios._validate import Table\n    from .. import agents\n")
    assert sorted(filter(_forbidden, _imported(source))) == ["lftrack.agents", "lftrack.scenarios._validate",
                                                             "lftrack.scenarios._validate.Table"]


def test_no_transport_source_imports_scenarios_or_agents() -> None:
    sources = sorted(TRANSPORT_DIR.glob("*.py"))
    assert len(sources) > 5, TRANSPORT_DIR
    offending = {p.name: sorted(filter(_forbidden, _imported(p))) for p in sources}
    assert {k: v for k, v in offending.items() if v} == {}


def test_importing_every_transport_module_loads_no_scenario_or_agent_module() -> None:
    modules = [f"lftrack.transport.{m.name}" for m in pkgutil.iter_modules([str(TRANSPORT_DIR)])]
    code = ("import importlib, json, sys\n"
            f"for m in {modules!r}:\n"
            "    importlib.import_module(m)\n"
            f"print(json.dumps(sorted(m for m in sys.modules if m.startswith({FORBIDDEN!r}))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(lftrack.__file__).parents[1])  # the lftrack this test imported
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == []
