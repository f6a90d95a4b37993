"""A real headless Chromium opens ``lftrack run --view`` during a real run and sees the plots grow with the agents'
values. Needs Debian's ``chromium`` and ``chromium-driver`` and Selenium: skipped with the reason outside CI,
a failure with ``CI=true``. ``LFTRACK_SCREENSHOTS=DIR`` keeps the screenshot as ``DIR/live-view.png`` (the
README's ``docs/img/live-view.png`` is made so)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from lftrack.agents.runtime.telemetry import read_records

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(540)]

CHROMIUM, DRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
ROWS = """const doc = window.Bokeh && Bokeh.documents[0];
const src = doc && doc.get_model_by_name(arguments[0]);
return src ? [src.data.t.length, src.data.t[src.data.t.length - 1], src.data.px[src.data.px.length - 1]] : null;"""


def unavailable(reason: str) -> None:
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"CI=true but {reason}", pytrace=False)
    pytest.skip(reason)


@pytest.fixture
def browser() -> Iterator[Any]:
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        unavailable("selenium is not installed (pip install -e '.[test]')")
    for path in (CHROMIUM, DRIVER):
        if not os.access(path, os.X_OK):
            unavailable(f"{path} is missing (apt-get install chromium chromium-driver)")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1500"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.set_script_timeout(60)  # a loaded machine: the page's scripts may wait for the CPU
    try:
        yield driver
    finally:
        driver.quit()


def wait_for(condition: Any, what: str, proc: subprocess.Popen[str], limit: float = 180.0) -> Any:
    """Poll ``condition()`` until it is truthy; fail (with the run's output) if the run ends or ``limit`` passes.

    A script that times out in a browser starved of CPU, or a driver that does not answer within its HTTP timeout
    (120 s: seen under stress-ng), counts as "not yet"."""
    from selenium.common.exceptions import TimeoutException
    from urllib3.exceptions import ReadTimeoutError

    start = time.monotonic()
    deadline = start + limit
    while time.monotonic() < deadline:
        try:
            value = condition()
        except (TimeoutException, ReadTimeoutError):
            value = None
        if value:
            print(f"{what}: after {time.monotonic() - start:.1f} s")
            return value
        if proc.poll() is not None:
            pytest.fail(f"the run ended before {what}: {proc.communicate()}")
        time.sleep(0.5)
    pytest.fail(f"no {what} within {limit:g} s")


def test_the_live_view_follows_a_real_run(browser: Any, tmp_path: Path) -> None:
    """A run far longer than the test (600 simulated s): the view attaches while it goes, whatever the machine's
    load, and the test ends it with SIGINT (``interrupted``, exit 130) once the page has followed it."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "lftrack", "run", "paper-first-order", "--duration", "600",
                             "--view", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, cwd=tmp_path)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert line.startswith("live view: http://"), (line, proc.stderr.read() if proc.stderr else "")
        browser.get(line.split("live view: ", 1)[1].strip())
        first = wait_for(lambda: (r := browser.execute_script(ROWS, "f1")) and r[0] > 0 and r, "f1 rows", proc)
        grown = wait_for(lambda: (r := browser.execute_script(ROWS, "f1")) and r[1] >= first[1] + 5.0 and r,
                         "f1 rows 5 s further on", proc)
        leader = wait_for(lambda: (r := browser.execute_script(ROWS, "leader")) and r[0] > 0 and r, "leader rows",
                          proc)
        shot = tmp_path / "live-view.png"
        browser.save_screenshot(str(shot))
        assert proc.poll() is None, "the run should still be going: the view attached to a running run"
        assert grown[0] > first[0] and leader[0] > 0
        ticks = {r["t"]: r["v"]["x"][0] for r in read_records(out / "agents" / "f1.telemetry") if r["k"] == "tick"}
        assert ticks[grown[1]] == pytest.approx(grown[2])  # the browser holds f1's own value at that tick
        if os.environ.get("LFTRACK_SCREENSHOTS"):
            Path(os.environ["LFTRACK_SCREENSHOTS"]).mkdir(parents=True, exist_ok=True)
            shutil.copy(shot, Path(os.environ["LFTRACK_SCREENSHOTS"]) / "live-view.png")
        assert shot.stat().st_size > 10_000
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 130, stderr
        assert json.loads((out / "status.json").read_text())["state"] == "interrupted"
    finally:
        if proc.poll() is None:
            proc.terminate()
        if proc.stdout is not None and not proc.stdout.closed:
            proc.communicate(timeout=60)  # and its pipes closed, whatever happened
