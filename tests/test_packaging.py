"""The distribution installs exactly one top-level import name, ``lftrack``, with everything inside it."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out),
                    str(ROOT)], check=True, stdin=subprocess.DEVNULL, capture_output=True, timeout=240)
    (path,) = out.glob("lftrack-*.whl")
    return zipfile.ZipFile(path)


def test_the_only_top_level_name_is_lftrack(wheel: zipfile.ZipFile) -> None:
    names = wheel.namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"lftrack"}
    info = next(t for t in top if t.endswith(".dist-info"))
    assert wheel.read(f"{info}/top_level.txt").decode().split() == ["lftrack"]
    entry_points = wheel.read(f"{info}/entry_points.txt").decode()
    assert "lftrack = lftrack.agents.cli:main" in entry_points
    assert "lftrack = lftrack.agents.testing.plugin" in entry_points
    import lftrack

    assert f"Version: {lftrack.__version__}" in wheel.read(f"{info}/METADATA").decode()  # one version, one place


def test_the_wheel_holds_the_packages_and_the_shipped_scenarios(wheel: zipfile.ZipFile) -> None:
    names = set(wheel.namelist())
    for module in ("lftrack/__init__.py", "lftrack/__main__.py", "lftrack/agents/cli.py",
                   "lftrack/agents/runtime/shell.py", "lftrack/agents/core/algorithms/first_order.py",
                   "lftrack/transport/wire.py", "lftrack/scenarios/loader.py",
                   "lftrack/scenarios/paper-first-order.toml"):
        assert module in names, module
    for folder in ("agents", "transport", "scenarios"):  # every module of the checkout, under lftrack/
        for module in (ROOT / folder).rglob("*.py"):
            assert f"lftrack/{module.relative_to(ROOT)}" in names, f"the wheel lacks {module.relative_to(ROOT)}"
    shipped = {p.name for p in (ROOT / "scenarios").glob("*.toml")}
    assert {Path(n).name for n in names if n.startswith("lftrack/scenarios/") and n.endswith(".toml")} == shipped
