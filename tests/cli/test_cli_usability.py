"""A CLI a newcomer can use without reading the code: --version, scenarios, check, plain help, ZENOH_CONFIG, ETA."""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
from pathlib import Path

import pytest

import lftrack
from lftrack.agents import cli
from lftrack.agents.progress import Progress, eta_seconds, format_seconds
from lftrack.scenarios import shipped


def lftrack_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "lftrack", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_version(tmp_path: Path) -> None:
    res = lftrack_cli("--version", cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.strip() == f"lftrack {lftrack.__version__}"


def test_help_is_plain_text_and_lists_every_command() -> None:
    top = cli.build_parser().format_help()
    for name in ("simulate", "run", "agent", "sweep", "compose", "collect", "scenarios", "check"):
        assert f"    {name}" in top, name
    assert "ZENOH_CONFIG" in top and "docs/scenarios.md" in top
    for name, parser in {"lftrack": cli.build_parser(), **subcommands()}.items():
        text = parser.format_help()
        assert "``" not in text and ":func:" not in text and ":class:" not in text, name


def test_scenarios_lists_every_shipped_scenario_one_a_line(tmp_path: Path) -> None:
    res = lftrack_cli("scenarios", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert [line.split()[0] for line in lines] == list(shipped())
    assert all("followers, dim" in line for line in lines)


@pytest.mark.parametrize("name", list(shipped()))
def test_check_summarises_every_shipped_scenario(name: str, tmp_path: Path) -> None:
    res = lftrack_cli("check", str(shipped()[name]), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    out = res.stdout
    assert out.startswith(f"{name}: OK")
    for part in ("algorithm", "graph", "reachability", "every follower reaches the leader", "params", "runtime",
                 "network", "what the paper leaves open"):
        assert part in out, part
    assert "([assumed])" in out  # every shipped file states what the paper leaves open


def test_check_refuses_a_bad_file_with_the_loaders_message(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('algorithm = "first-order"\n[graph]\nfollowers = 2\nedges = [[1, 2]]\nleader_weights = [0, 0]\n'
                   '[leader.input]\nkind = "sine"\n[initial]\nx = [0, 1, 2]\n')
    res = lftrack_cli("check", str(bad), cwd=tmp_path)
    assert res.returncode == 2 and res.stdout == ""
    assert "bad.toml: graph: the leader is not globally reachable" in res.stderr and "Traceback" not in res.stderr
    typo = tmp_path / "typo.toml"
    typo.write_text(shipped()["paper-first-order"].read_text().replace("rate_hz", "rate"))
    res = lftrack_cli("check", str(typo), cwd=tmp_path)
    assert res.returncode == 2 and "runtime.rate: unknown key" in res.stderr


def test_zenoh_config_is_read_from_the_environment_unless_c_is_given(monkeypatch: pytest.MonkeyPatch,
                                                                     tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.json5").write_text("{}\n")  # -c must name an existing file
    base = ["agent", "--scenario", "paper-first-order", "--id", "f1"]
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    assert cli.zenoh_options(cli.build_parser().parse_args(base)).config_file is None
    monkeypatch.setenv("ZENOH_CONFIG", "/etc/zenoh/peer.json5")
    assert cli.zenoh_options(cli.build_parser().parse_args(base)).config_file == "/etc/zenoh/peer.json5"
    given = cli.build_parser().parse_args([*base, "-c", "mine.json5"])
    assert cli.zenoh_options(given).config_file == "mine.json5"
    collect = cli.build_parser().parse_args(["collect", "--scenario", "paper-first-order"])
    assert cli.zenoh_options(collect).config_file == "/etc/zenoh/peer.json5"


def test_the_progress_bar_shows_an_eta() -> None:
    assert eta_seconds(10.0, 0.25) == pytest.approx(30.0) and eta_seconds(10.0, 0.001) is None
    assert eta_seconds(0.1, 0.5) is None and eta_seconds(5.0, 1.0) is None
    assert [format_seconds(s) for s in (4.4, 65, 3725)] == ["4s", "1m05s", "1h02m"]
    stream = io.StringIO()
    bar = Progress(100.0, "work", stream=stream, enabled=True, every=0.0)
    bar._start -= 20.0  # 20 s ago
    bar.update(40.0)
    assert "40.0%" in stream.getvalue() and "ETA    30s" in stream.getvalue()
