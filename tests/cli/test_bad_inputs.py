"""Every bad input of ``bad_inputs.CASES`` through the real CLI: exit 2, no traceback, a message naming the file
(or flag), the key and what is expected; the README table lists exactly these cases; a diverging run ends
``diverged``; the resource guard's override lets a large scenario through."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest
from bad_inputs import CASES, GOOD, README, Case, readme_block, readme_table, scenario

from lftrack import scenarios
from lftrack.agents import cli

IN_CI = os.environ.get("CI") == "true"


@pytest.fixture
def read_only(tmp_path: Path) -> Iterator[Path]:
    """A folder nobody can write into: mode 555, or (as root, who ignores modes) a read-only tmpfs mount."""
    folder = tmp_path / "ro"
    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o555)
        yield folder
        folder.chmod(0o755)
        return
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(folder)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        if IN_CI:
            pytest.fail(f"root cannot mount a read-only tmpfs: {mounted.stderr}")
        pytest.skip(f"root, and a read-only tmpfs cannot be mounted: {mounted.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def _args(case: Case, tmp_path: Path, read_only: Path | None) -> tuple[list[str], Path | None]:
    file = None
    if case.text is not None:
        file = tmp_path / f"{case.id}{case.suffix}"
        file.write_text(case.text)
    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    existing = tmp_path / "existing.txt"
    existing.write_text("not a folder\n")
    subs = {"{file}": str(file), "{good}": str(good), "{tmp}": str(tmp_path), "{existing}": str(existing),
            "{ro}": str(read_only)}
    out = []
    for arg in case.args:
        for k, v in subs.items():
            arg = arg.replace(k, v)
        out.append(arg)
    return out, file


def _check(case: Case, code: int, stderr: str, file: Path | None) -> None:
    assert code == 2, f"{case.id}: exit {code}, stderr: {stderr}"
    assert "Traceback" not in stderr, f"{case.id}: {stderr}"
    assert case.key in stderr, f"{case.id}: the key {case.key!r} is not named: {stderr}"
    assert case.expect in stderr, f"{case.id}: {case.expect!r} is not said: {stderr}"
    if file is not None:
        assert str(file) in stderr, f"{case.id}: the file is not named: {stderr}"


def _needs_ro(case: Case) -> bool:
    return any("{ro}" in a for a in case.args)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_exits_2_naming_file_key_and_expectation(case: Case, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str],
                                                          request: pytest.FixtureRequest) -> None:
    ro = request.getfixturevalue("read_only") if _needs_ro(case) else None
    args, file = _args(case, tmp_path, ro)
    try:
        code = cli.main(args)
    except SystemExit as exc:  # argparse refuses a flag with exit 2
        code = int(exc.code or 0)
    _check(case, code, capsys.readouterr().err, file)
    assert not (tmp_path / "out").exists() and not (tmp_path / "o").exists(), "refused, yet a run directory was made"


SUBPROCESS = ("edge-bool", "leader-to-zero", "followers-1e9", "duration-virtual", "deep-nesting", "jobs-0",
              "loss-1.5-flag", "out-proc", "out-readonly", "out-file", "x-bool")


@pytest.mark.parametrize("name", SUBPROCESS)
def test_bad_input_through_python_m_lftrack(name: str, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    case = next(c for c in CASES if c.id == name)
    ro = request.getfixturevalue("read_only") if _needs_ro(case) else None
    args, file = _args(case, tmp_path, ro)
    env = {k: v for k, v in os.environ.items() if k != scenarios.ALLOW_LARGE_ENV}
    res = subprocess.run([sys.executable, "-m", "lftrack", *args], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path, env=env)
    _check(case, res.returncode, res.stderr, file)


def test_at_least_40_cases_and_the_readme_table_lists_them_all() -> None:
    assert len(CASES) >= 40 and len({c.id for c in CASES}) == len(CASES)
    assert sum(c.text is not None for c in CASES) >= 20 and sum(c.text is None for c in CASES) >= 20
    block = readme_block(README.read_text())
    assert block == readme_table(), "README table out of date: run python tests/cli/bad_inputs.py"


def test_the_good_file_is_good(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The flag cases fail for their flag, not for the file they run."""
    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    assert cli.main(["check", str(good)]) == 0


def test_allow_large_lets_a_large_run_through(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "long.toml"
    path.write_text(scenario(tables="[simulation]\ndt = 1e-12"))
    with pytest.raises(scenarios.ScenarioError, match=scenarios.ALLOW_LARGE_ENV):
        scenarios.load(path)
    monkeypatch.setenv(scenarios.ALLOW_LARGE_ENV, "1")
    assert scenarios.load(path).simulation.dt == 1e-12


@pytest.mark.parametrize("command", [["simulate"], ["run", "--virtual"]])
def test_an_overflowing_state_ends_diverged_not_complete(command: list[str], tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "huge.toml"
    path.write_text(scenario().replace("x = [0.0, 1.0", "x = [0.0, 1e308"))
    out = tmp_path / "run"
    assert cli.main([*command, str(path), "--out", str(out)]) == 0
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "diverged" and "f1" in status["detail"], status
    assert "status: diverged" in capsys.readouterr().out


def test_a_finite_run_stays_complete(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    assert cli.main(["simulate", str(good), "--out", str(tmp_path / "run")]) == 0
    assert json.loads((tmp_path / "run" / "status.json").read_text())["state"] == "complete"


@pytest.mark.parametrize(("kw", "words"), [
    ({"delays": [-0.1, 0.5]}, "delay"),  # only the largest was checked
    ({"losses": [-0.2, 0.5]}, "probability"),
    ({"seeds": -1}, "seeds must be an integer >= 1"),
    ({"seeds": True}, "seeds must be an integer >= 1"),
    ({"jobs": 0}, "jobs must be an integer >= 1"),
    ({"jobs": 1.5}, "jobs must be an integer >= 1"),
    ({"duration": float("inf")}, "duration must be a finite number > 0"),
])
def test_sweep_refuses_a_bad_grid_from_python_before_any_work(kw: dict, words: str, tmp_path: Path) -> None:
    from lftrack.agents.sweep import sweep

    args = {"delays": [0.0], "losses": [0.0], "seeds": 1, "jobs": 1, "duration": 2.0, **kw}
    with pytest.raises(ValueError, match=words):
        sweep(scenarios.parse(tomllib.loads(GOOD), "good.toml"), args.pop("delays"), args.pop("losses"),
              out=tmp_path / "sweep", **args)
    assert not (tmp_path / "sweep").exists()
