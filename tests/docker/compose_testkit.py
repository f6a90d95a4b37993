"""Helpers of the Docker tests: engine and image checks, a compose project of the checked-in file.

Without an engine or the image these tests skip and say why; with ``CI=true`` they fail instead. A missing or
stale ``lftrack:latest`` (no ``lftrack collect``, or sources that differ from the checkout) is built with
``.ci/build-images`` (needs root and the local base image or debootstrap; no registry is used).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO / "docker-compose.yml"
IMAGE = os.environ.get("LFTRACK_IMAGE", "lftrack:latest")
PACKAGES = ("agents", "transport", "scenarios")  # installed as lftrack.agents, ... (the checkout's folders)

def unavailable(reason: str) -> None:
    """Skip outside CI; under ``CI=true`` a missing resource is a failure."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"CI=true but {reason}", pytrace=False)
    pytest.skip(reason)


def run(*args: str, timeout: float = 60.0, env: dict[str, str] | None = None,
         check: bool = False) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout, env=env, check=check,
                          stdin=subprocess.DEVNULL)


def image_mismatch(image: str) -> str | None:
    """Why ``image`` does not run this checkout's code (None: every installed source file is the same)."""
    script = ("import hashlib, importlib.util, pathlib\n"
              "root = pathlib.Path(importlib.util.find_spec('lftrack').origin).parent\n"
              "for p in sorted(root.glob('*.py')):\n"
              "    print('lftrack/' + p.name, hashlib.sha256(p.read_bytes()).hexdigest())\n"
              f"for pkg in {PACKAGES!r}:\n"
              "    for p in sorted((root / pkg).rglob('*')):\n"
              "        if p.suffix in ('.py', '.toml'):\n"
              "            print(p.relative_to(root), hashlib.sha256(p.read_bytes()).hexdigest())\n")
    out = run("docker", "run", "--rm", "--network", "none", "--entrypoint", "python", image, "-c", script,
               timeout=60)
    if out.returncode != 0:
        return f"cannot inspect {image}: {out.stderr.strip()[:300]}"
    inside = dict(line.split() for line in out.stdout.splitlines() if line.strip())
    if not inside:
        return f"{image} holds no lftrack sources"
    for rel, digest in inside.items():
        here = REPO / rel
        if not here.exists() or hashlib.sha256(here.read_bytes()).hexdigest() != digest:
            return f"{image} holds another {rel} than this checkout"
    for pkg in ("lftrack", *PACKAGES):
        for here in (REPO / pkg).rglob("*"):
            packaged = all((d / "__init__.py").exists() for d in here.parents if d.is_relative_to(REPO / pkg))
            rel = str(here.relative_to(REPO))
            if here.suffix in (".py", ".toml") and packaged and "__pycache__" not in rel and rel not in inside:
                return f"{image} lacks {rel}"
    return None


class Stack:
    """One compose project of the checked-in docker-compose.yml, with its own run directory."""

    def __init__(self, project: str, run_dir: Path, image: str, **env: str) -> None:
        self.project, self.run_dir = project, run_dir
        self.files = [COMPOSE_FILE]  # more with -f: overrides
        self.profiles: list[str] = []
        self.env = {**os.environ, "LFTRACK_IMAGE": image, "LFTRACK_RUN_DIR": str(run_dir),
                    "LFTRACK_UID": str(os.getuid()), "LFTRACK_GID": str(os.getgid()), **env}

    def compose(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
        files = [arg for f in self.files for arg in ("-f", str(f))]
        profiles = [arg for p in self.profiles for arg in ("--profile", p)]
        return run("docker-compose", *files, *profiles, "-p", self.project, *args, timeout=timeout, env=self.env)

    def container(self, service: str) -> str:
        return f"{self.project}_{service}_1"

    @property
    def network(self) -> str:
        return f"{self.project}_default"

    def logs(self, service: str) -> str:
        out = run("docker", "logs", self.container(service))
        return out.stdout + out.stderr

    def wait_t0(self, timeout: float = 90.0) -> float:
        """The run's ``t0`` (wall, epoch s) as the collector logs it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = re.search(r"t0 = (\d+\.\d+)", self.logs("collector"))
            if found:
                return float(found.group(1))
            time.sleep(0.2)
        raise AssertionError(f"the collector never started the run:\n{self.logs('collector')[-3000:]}")

    def wait_collector(self, timeout: float) -> int:
        out = run("docker", "wait", self.container("collector"), timeout=timeout)
        assert out.returncode == 0, out.stderr
        return int(out.stdout.strip())

    def metrics(self) -> dict[str, Any]:
        return json.loads((self.run_dir / "metrics.json").read_text())

    def resources(self) -> dict[str, list[str]]:
        """Containers, networks and volumes of this project still known to the engine."""
        label = f"label=com.docker.compose.project={self.project}"
        found = {}
        for kind, args in (("containers", ("ps", "-a", "-q")), ("networks", ("network", "ls", "-q")),
                           ("volumes", ("volume", "ls", "-q"))):
            found[kind] = run("docker", *args, "--filter", label).stdout.split()
        return found


def tracking_error(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """``t`` and, per follower, ``|x_i - x0|`` (max over dim) from the run's time series."""
    from lftrack.agents.analysis.timeseries_io import load_npz

    ts, _ = load_npz(run_dir / "timeseries.npz")
    return ts["t"], np.abs(ts["x"] - ts["x0"][:, None, :]).max(axis=2)
