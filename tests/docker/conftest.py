"""Fixtures of the Docker tests: the engine, the image, and one compose project per test (always ``down -v``).

Without an engine or the image the tests skip and say why; with ``CI=true`` they fail instead.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from compose_testkit import IMAGE, REPO, Stack, image_mismatch, run, unavailable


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
