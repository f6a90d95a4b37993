"""Hosts on CPUs of their own: which layouts get them (:func:`~lftrack.agents.runtime.host.host_cpus`) and what
``lftrack host --cpu`` does to the process (:func:`~lftrack.agents.runtime.host.pin_to_cpu`; always in a child
process, so that the test's own process keeps its CPUs)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from lftrack.agents.runtime.host import host_cpus, host_groups

needs_affinity = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs os.sched_setaffinity (Linux)")


def test_one_host_per_cpu_gets_a_cpu_each() -> None:
    groups = [["leader", "f1"], ["f2", "f3", "f4"]]
    assert host_cpus(groups, allowed={7, 3}) == [3, 7]  # in order of the CPUs
    assert host_cpus(groups, allowed={0, 1}) == [0, 1]


@pytest.mark.parametrize(("groups", "allowed"), [
    ([["leader", "f1"], ["f2"]], {0, 1}),  # a process of one agent: the kernel places it
    ([["leader", "f1"], ["f2", "f3"], ["f4", "f5"]], {0, 1}),  # more hosts than CPUs
    ([["leader", "f1"], ["f2", "f3"]], {0, 1, 2}),  # fewer: the kernel may spread their threads over the idle one
    ([["leader", "f1", "f2"]], {0}),  # one host: nothing to keep apart
])
def test_other_layouts_are_left_to_the_kernel(groups: list[list[str]], allowed: set[int]) -> None:
    assert host_cpus(groups, allowed=allowed) == []


@needs_affinity
def test_auto_counts_the_cpus_this_process_may_use(tmp_path: Path) -> None:
    """Under ``taskset`` (or a container's CPU set) ``auto`` makes one host per CPU it may use, not per CPU of the
    machine."""
    ids = ["leader", *(f"f{i}" for i in range(1, 40))]
    assert len(host_groups(ids, "auto")) == len(os.sched_getaffinity(0))
    code = ("import os\nos.sched_setaffinity(0, {min(os.sched_getaffinity(0))})\n"
            "from lftrack.agents.runtime.host import host_groups\n"
            f"print(len(host_groups({ids!r}, 'auto')))\n")
    assert _child(code).stdout.split() == ["1"]


def _child(code: str) -> subprocess.CompletedProcess[str]:
    res = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).parents[2])
    assert res.returncode == 0, res.stderr
    return res


@needs_affinity
def test_a_pinned_host_has_every_thread_on_its_cpu_zenoh_s_included() -> None:
    """numpy's BLAS threads exist before the pin; zenoh's start when the session opens, after it."""
    cpu = max(os.sched_getaffinity(0))
    res = _child(f"""
        import os, threading
        import lftrack.agents.cli  # what lftrack host imports, numpy and its BLAS threads among it
        from lftrack.agents.runtime.host import pin_to_cpu
        from lftrack.transport.zenoh_link import ZenohOptions, free_tcp_endpoint
        import zenoh
        assert pin_to_cpu({cpu})
        session = zenoh.open(ZenohOptions(listen=[free_tcp_endpoint()]).build_config())
        t = threading.Thread(target=lambda: None); t.start(); t.join()
        allowed = {{}}
        for tid in os.listdir("/proc/self/task"):
            status = open(f"/proc/self/task/{{tid}}/status").read()
            allowed[tid] = status.split("Cpus_allowed_list:")[1].split()[0]
        print(len(allowed), sorted(set(allowed.values())))
        session.close()
    """)
    threads, cpus = res.stdout.split(maxsplit=1)
    assert int(threads) > 3 and cpus.strip() == f"['{cpu}']", res.stdout


@needs_affinity
@pytest.mark.parametrize("cpu", ["-1", "True", "1.0", "10_000"])
def test_a_cpu_that_is_not_usable_is_refused(cpu: str) -> None:
    res = _child(f"""
        from lftrack.agents.runtime.host import pin_to_cpu
        import os
        before = os.sched_getaffinity(0)
        try:
            pin_to_cpu({cpu})
        except ValueError as exc:
            print("refused:", exc)
        assert os.sched_getaffinity(0) == before
    """)
    assert res.stdout.startswith("refused: --cpu"), res.stdout


@needs_affinity
def test_a_cpu_this_process_may_not_use_is_refused_by_the_host_command(tmp_path: Path) -> None:
    unusable = max(os.sched_getaffinity(0)) + 1
    res = subprocess.run([sys.executable, "-m", "lftrack", "host", "--scenario", "paper-first-order", "--agents",
                          "f1,f2", "--run", "cpu-test", "--out", str(tmp_path), "--cpu", str(unusable)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert f"--cpu {unusable}: this process may run on CPUs" in res.stderr
