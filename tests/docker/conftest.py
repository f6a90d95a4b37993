"""Fixtures of the Docker tests: the engine, the image, and one compose project per test (always ``down -v``).

Without an engine or the image the tests skip and say why; with ``CI=true`` they fail instead. The Docker tests
run after every other test, so that ``.ci/run`` can build the image while the rest of the suite runs
(``LFTRACK_IMAGE_BUILD``: the status file of that build, which the image fixture waits for).
"""

from __future__ import annotations

import os
import secrets
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from compose_testkit import IMAGE, REPO, Stack, image_mismatch, run, unavailable

BUILD_WAIT_S = 2400.0  # how long the Docker tests wait for a build .ci/run started (its own cap is 1800 s)
HERE = Path(__file__).parent


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The Docker tests last (a stable sort: the order within each part is kept), and with two test workers
    (pytest-xdist, ``--dist loadgroup``) one after the other, on one."""
    items.sort(key=lambda item: HERE in Path(str(item.path)).parents)
    for item in items:
        if HERE in Path(str(item.path)).parents:
            item.add_marker(pytest.mark.xdist_group("docker"))


def _build_status() -> Path | None:
    value = os.environ.get("LFTRACK_IMAGE_BUILD")
    return Path(value) if value else None


def _builder_alive(status: Path) -> bool:
    try:
        os.kill(int(status.with_suffix(".pid").read_text()), 0)
    except (OSError, ValueError):
        return False
    return True


_waited: list[str] = []  # the build's exit code once waited for ("" if it never said)


def _await_build(status: Path) -> str:
    """The exit code the build started by .ci/run wrote in ``status``, once it has; "" if it died without one or
    did not end within :data:`BUILD_WAIT_S`. Waited for once per session."""
    if not _waited:
        deadline = time.monotonic() + BUILD_WAIT_S
        while not (text := status.read_text().strip() if status.exists() else ""):
            if time.monotonic() > deadline or not _builder_alive(status):
                break
            time.sleep(2.0)
        _waited.append(text)
    return _waited[0]


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """Wait for .ci/run's image build before the first Docker test starts, outside its timeout (pytest-timeout
    counts fixture setup; this wrapper runs around it)."""
    status = _build_status()
    if status is not None and "lftrack_image" in getattr(item, "fixturenames", ()):
        _await_build(status)
    yield


def _check_build(status: Path) -> None:
    code, log = _await_build(status), status.with_suffix(".log")
    if code == "0":
        return
    tail = log.read_text(errors="replace")[-800:] if log.exists() else "(no log)"
    if not code:
        unavailable(f"the image build of .ci/run ended without an exit code or took over {BUILD_WAIT_S:g} s: {tail}")
    unavailable(f".ci/build-images (started by .ci/run) failed with exit code {code}: {tail}")


@pytest.fixture(scope="session")
def docker_engine() -> None:
    for tool in ("docker", "docker-compose"):
        if shutil.which(tool) is None:
            unavailable(f"{tool} is not installed")
    info = run("docker", "info", "--format", "{{.ServerVersion}}", timeout=30)
    if info.returncode != 0:
        unavailable(f"no Docker Engine: docker info failed: {info.stderr.strip()[:300]}")


@pytest.fixture(scope="session")
def lftrack_image(docker_engine: None) -> str:
    """The project image, (re)built with .ci/build-images when it is missing or stale."""
    if (status := _build_status()) is not None:
        _check_build(status)
    present = run("docker", "image", "inspect", IMAGE).returncode == 0
    why = image_mismatch(IMAGE) if present else f"image {IMAGE} is missing"
    if why is None:
        return IMAGE
    if IMAGE != "lftrack:latest" or os.geteuid() != 0:
        unavailable(f"{why}; build it with .ci/build-images (as root)")
    build = run(str(REPO / ".ci" / "build-images"), timeout=1800)
    if build.returncode != 0:
        unavailable(f"{why}, and .ci/build-images failed: {build.stderr.strip()[-800:]}")
    why = image_mismatch(IMAGE)
    if why is not None:
        unavailable(f"{why} even after .ci/build-images")
    return IMAGE


@pytest.fixture
def stack(lftrack_image: str, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Stack]:
    """A fresh project ``lftrack_test_<random>``; its logs land in tmp_path, then ``down -v`` always runs."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    s = Stack(f"lftrack_test_{secrets.token_hex(4)}", run_dir, lftrack_image)
    try:
        yield s
    finally:
        (tmp_path / "compose.log").write_text(s.compose("logs", "--no-color", timeout=60).stdout)
        down = s.compose("down", "-v", "--remove-orphans", "-t", "10", timeout=180)
        assert down.returncode == 0, down.stderr
