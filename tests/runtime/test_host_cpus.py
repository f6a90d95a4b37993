"""Hosts on CPUs of their own: which layouts get them (:func:`~lftrack.agents.runtime.host.host_cpus`) and what
``lftrack host --cpu`` does to the process (:func:`~lftrack.agents.runtime.host.pin_to_cpu`; in a child process,
so that the test's own process keeps its CPUs)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from lftrack.agents.runtime.host import host_cpus, pin_to_cpu

needs_affinity = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs os.sched_setaffinity (Linux)")


def test_every_host_gets_a_cpu_when_there_are_enough() -> None:
    groups = [["leader", "f1"], ["f2", "f3", "f4"]]
    assert host_cpus(groups, allowed={3, 1, 7}) == {"leader": 1, "f2": 3}  # in order of the CPUs
    assert host_cpus(groups, allowed={0, 1}) == {"leader": 0, "f2": 1}


@pytest.mark.parametrize("groups", [[["leader", "f1"], ["f2"]],  # a process of one agent: the kernel places it
                                    [["leader", "f1"], ["f2", "f3"], ["f4", "f5"]],  # more hosts than CPUs
                                    [["leader", "f1", "f2"]]])  # one host: nothing to keep apart
def test_other_layouts_are_left_to_the_kernel(groups: list[list[str]]) -> None:
    assert host_cpus(groups, allowed={0, 1}) == {}


def _child(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)


@needs_affinity
def test_a_pinned_host_and_the_threads_it_starts_run_on_its_cpu() -> None:
    cpu = min(os.sched_getaffinity(0))
    res = _child("import os, threading\n"
                 "from lftrack.agents.runtime.host import pin_to_cpu\n"
                 f"pin_to_cpu({cpu})\n"
                 "seen = []\n"
                 "t = threading.Thread(target=lambda: seen.append(sorted(os.sched_getaffinity(0))))\n"
                 "t.start(); t.join()\n"
                 "print(sorted(os.sched_getaffinity(0)), seen[0])\n")
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == [f"[{cpu}]", f"[{cpu}]"]


@needs_affinity
@pytest.mark.parametrize("cpu", [-1, True, 1.0])
def test_a_cpu_that_is_not_a_cpu_number_is_refused(cpu: object) -> None:
    with pytest.raises(ValueError, match="--cpu must be an integer >= 0"):
        pin_to_cpu(cpu)  # type: ignore[arg-type]


@needs_affinity
def test_a_cpu_this_process_may_not_use_is_refused_by_the_host_command(tmp_path) -> None:
    unusable = max(os.sched_getaffinity(0)) + 1
    res = subprocess.run([sys.executable, "-m", "lftrack", "host", "--scenario", "paper-first-order", "--agents",
                          "f1,f2", "--run", "cpu-test", "--out", str(tmp_path), "--cpu", str(unusable)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert f"--cpu {unusable}: this process may run on CPUs" in res.stderr
