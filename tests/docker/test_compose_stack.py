"""The paper's first-order scenario as a compose stack on the real engine: a run, a partition, a crash, teardown.

Every run is checked by what holds at any CPU load (:mod:`lftrack.agents.testing.soundness`: complete, equal to
its own replay, every tick slot ticked or counted missed, messages flow) and by what the faults must leave in
the records (outages, silences, segments), with wall-clock windows taken on the safe side (after a command
returned, before the next began). How well the agents track through a partition or a crash is asserted in
virtual time (tests/faults), where it is deterministic; the errors measured here are printed, not asserted.

Speed 2 (200 Hz simulated = 400 Hz wall per agent, as in tests/integration): six agents and the collector
share the host's cores. The partition and the crash tests run 100 simulated seconds: cutting off f1, the
leader's only neighbour, leaves every follower without the leader (errors up to 4 while it lasts), and the
group then needs about 50 s to come back (time constant about 10 s); see also the note on sequence numbers
in test_kill_and_restart. Every test prints what it measured (run with -s to see it).
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from compose_testkit import Stack, tracking_error

from lftrack.agents.runtime.telemetry import read_records
from lftrack.agents.testing.soundness import assert_sound

pytestmark = [pytest.mark.docker, pytest.mark.slow, pytest.mark.timeout(420)]

SPEED = 2.0
RATE = 200.0  # the scenario's tick, Hz simulated
# Max |x_i - x0| over the last 5 simulated seconds, every follower, printed by each test. On a quiet machine at a
# 200 Hz tick: peaks 0.25-0.27 (an error oscillating with the leader's input, period 10 s), with or without a
# fault earlier in the run; initial error 3. On a loaded machine late ticks make it larger, which is no defect.


def _final_errors(stack: Stack, window: float = 5.0) -> dict[str, float | None]:
    """Per follower, max ``|x_i - x0|`` over the last ``window`` s (NaN rows, where ticks were late, skipped)."""
    t, err = tracking_error(stack.run_dir)
    tail = err[t >= t[-1] - window]
    return {f"f{i + 1}": float(np.nanmax(tail[:, i])) if np.isfinite(tail[:, i]).any() else None
            for i in range(tail.shape[1])}


def _ran_to_the_end(stack: Stack, duration: float, margin: float = 5.0) -> None:
    """Every agent's last tick is within ``margin`` simulated s of the end (its slots are accounted for anyway)."""
    for path in sorted((stack.run_dir / "agents").glob("*.telemetry")):
        last = max(r["t"] for r in read_records(path) if r["k"] == "tick")
        assert last >= duration - margin, (path.stem, last)


def _sleep_until_sim(t0: float, t_sim: float) -> None:
    time.sleep(max(0.0, t0 + t_sim / SPEED - time.time()))


def _docker(*args: str) -> None:
    out = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert out.returncode == 0, out.stderr


def _report(name: str, **measured: Any) -> None:
    print(f"\n[{name}] " + json.dumps(measured, default=lambda v: round(v, 3) if isinstance(v, float) else str(v)))


def test_up_runs_the_scenario_and_every_follower_tracks(stack: Stack) -> None:
    stack.env.update(LFTRACK_SPEED=f"{SPEED:g}")
    started = time.monotonic()
    up = stack.compose("up", "--no-build", "--abort-on-container-exit", "--exit-code-from", "collector",
                       timeout=300)
    wall = time.monotonic() - started
    assert up.returncode == 0, up.stdout[-4000:] + up.stderr[-2000:]
    assert json.loads((stack.run_dir / "status.json").read_text())["state"] == "complete"
    for name in ("report.md", "metrics.json", "timeseries.npz", "figure3.png", "errors.png", "tracking.json"):
        assert (stack.run_dir / name).stat().st_size > 0, name
    assert sorted(p.name for p in (stack.run_dir / "agents").iterdir()) == [
        f"{a}.telemetry" for a in ("f1", "f2", "f3", "f4", "f5", "leader")]
    metrics = stack.metrics()
    assert_sound(stack.run_dir)
    _ran_to_the_end(stack, 60.0)
    final = _final_errors(stack)
    t, err = tracking_error(stack.run_dir)
    initial = float(np.nanmax(err[t <= 1.0]))
    assert metrics["launcher"]["outages"] == {} and metrics["launcher"]["start_resent"] == []
    for agent, stats in metrics["network"]["agents"].items():
        assert stats["rejected"] == {}, agent
    _report("up", wall_s=wall, final_error_5s=final, initial_error=initial,
            tail_max_20s=metrics["tracking"]["tail_max"], presence_s=metrics["launcher"]["presence_s"],
            on_time={a: s["on_time_fraction"] for a, s in metrics["network"]["agents"].items()})


def test_partition_of_f1_is_recorded_and_the_run_recovers(stack: Stack) -> None:
    duration, cut_at, cut_wall = 100.0, 10.0, 6.0
    stack.env.update(LFTRACK_SPEED=f"{SPEED:g}", LFTRACK_DURATION=f"{duration:g}")
    up = stack.compose("up", "--no-build", "-d", timeout=180)
    assert up.returncode == 0, up.stderr
    t0 = stack.wait_t0()
    _sleep_until_sim(t0, cut_at)
    cut = time.time()
    _docker("network", "disconnect", stack.network, stack.container("f1"))
    surely_cut = time.time()  # f1 was cut off at the latest here ...
    time.sleep(cut_wall)
    surely_not_healed = time.time()  # ... and still cut off here
    _docker("network", "connect", "--alias", "f1", stack.network, stack.container("f1"))
    healed = time.time()
    assert stack.wait_collector(duration / SPEED + 120) == 0, stack.logs("collector")[-4000:]
    m = stack.metrics()
    launcher, net = m["launcher"], m["network"]
    cut_t, healed_t = SPEED * (cut - t0), SPEED * (healed - t0)
    surely_out = SPEED * (surely_not_healed - surely_cut)  # simulated s f1 was cut off for certain
    outages = launcher["outages"]
    assert set(outages) == {"f1"}, outages  # only f1 was cut off; the leader and the others stayed
    gap = outages["f1"][0]
    assert cut_t <= gap["lost"] <= healed_t and gap["back"] is not None and gap["back"] >= healed_t
    assert [e["agent"] for e in launcher["start_resent"]] == ["f1"]
    silence = {link: launcher["message_gaps"][link]["max_age_s"] for link in ("f1->f2", "f1->f5", "leader->f1")}
    assert silence["f1->f2"] >= surely_out and silence["f1->f5"] >= surely_out, (silence, surely_out)
    received = {dst: net["agents"][dst]["received"]["f1"] for dst in ("f2", "f5")}
    for dst, n in received.items():  # f2 and f5 ran throughout: the gap shows in their counts
        assert n <= RATE * (duration - surely_out) + 1, (dst, n)
    assert_sound(stack.run_dir)  # the partition costs f1 some 15% of its links: above the floor anyway
    _ran_to_the_end(stack, duration)
    final = _final_errors(stack)
    _report("partition", cut_t=cut_t, healed_t=healed_t, outage=gap, silence_s=silence, received_from_f1=received,
            stale={a: net["agents"][a]["stale"] for a in ("f2", "f5")}, segments_f1=launcher["segments"]["f1"],
            final_error_5s=final)


def test_kill_and_restart_of_a_follower_rejoins_and_reconverges(stack: Stack) -> None:
    """f3 is killed (SIGKILL: no clean end), started again, sent the start again, and re-converges.

    A restarted agent numbers its messages from 0 again, and its neighbours' mailboxes keep the highest
    sequence number they saw, so they drop its first messages as stale until the new numbers pass the old
    ones (``stale`` counts them): the neighbours are deaf to it for about as long as it ran before the kill.
    """
    duration, kill_at, down_wall = 100.0, 10.0, 3.0
    stack.env.update(LFTRACK_SPEED=f"{SPEED:g}", LFTRACK_DURATION=f"{duration:g}")
    up = stack.compose("up", "--no-build", "-d", timeout=180)
    assert up.returncode == 0, up.stderr
    t0 = stack.wait_t0()
    _sleep_until_sim(t0, kill_at)
    killed = time.time()
    _docker("kill", stack.container("f3"))
    dead = time.time()  # `docker kill` returned: f3 is gone
    time.sleep(down_wall)
    _docker("start", stack.container("f3"))
    restarted = time.time()
    assert stack.wait_collector(duration / SPEED + 120) == 0, stack.logs("collector")[-4000:]
    m = stack.metrics()
    launcher, net = m["launcher"], m["network"]
    killed_t, dead_t, restarted_t = SPEED * (killed - t0), SPEED * (dead - t0), SPEED * (restarted - t0)
    gap = launcher["outages"]["f3"][0]
    assert set(launcher["outages"]) == {"f3"}
    assert killed_t <= gap["lost"] <= restarted_t and gap["back"] >= restarted_t
    assert [e["agent"] for e in launcher["start_resent"]] == ["f3"]
    segments = launcher["segments"]["f3"]
    assert [s["clean_end"] for s in segments] == [False, True], segments
    # what f3 flushed before the kill (telemetry is flushed every 0.5 wall s), then its second life
    assert 0.0 < segments[0]["t_last"] <= dead_t and segments[1]["t_first"] >= gap["back"] - 0.5
    silence = {link: launcher["message_gaps"][link]["max_age_s"] for link in ("f3->f2", "f3->f4")}
    assert min(silence.values()) >= gap["gap_s"]
    assert_sound(stack.run_dir)  # both lives of f3 replay exactly, each from a fresh core
    _ran_to_the_end(stack, duration)
    final = _final_errors(stack)
    _report("kill-restart", killed_t=killed_t, dead_t=dead_t, restarted_t=restarted_t, outage=gap, segments_f3=segments,
            silence_s=silence, stale={a: net["agents"][a]["stale"] for a in ("f2", "f4")},
            received_from_f3={a: net["agents"][a]["received"]["f3"] for a in ("f2", "f4")}, final_error_5s=final)


def test_stop_and_down_leave_nothing_behind(stack: Stack) -> None:
    stack.env.update(LFTRACK_SPEED="1", LFTRACK_DURATION="600")
    assert stack.compose("up", "--no-build", "-d", timeout=180).returncode == 0
    stack.wait_t0()
    time.sleep(2.0)  # agents ticking
    started = time.monotonic()
    stop = stack.compose("stop", "-t", "10", timeout=180)
    stop_s = time.monotonic() - started
    assert stop.returncode == 0, stop.stderr
    codes = {}
    for service in ("leader", "f1", "f2", "f3", "f4", "f5", "collector"):
        out = subprocess.run(["docker", "inspect", "-f", "{{.State.ExitCode}}", stack.container(service)],
                             capture_output=True, text=True, timeout=30)
        codes[service] = int(out.stdout.strip())
    # SIGTERM reached every agent through docker-init and the supervisor (no SIGKILL after the grace period)
    assert all(codes[a] == 0 for a in ("leader", "f1", "f2", "f3", "f4", "f5")), codes
    assert codes["collector"] == 130, codes  # interrupted, and its run directory says so
    assert json.loads((stack.run_dir / "status.json").read_text())["state"] == "interrupted"
    before = stack.resources()
    started = time.monotonic()
    down = stack.compose("down", "-v", timeout=180)
    down_s = time.monotonic() - started
    assert down.returncode == 0, down.stderr
    after = stack.resources()
    assert after == {"containers": [], "networks": [], "volumes": []}, after
    _report("down", stop_s=stop_s, down_s=down_s, exit_codes=codes,
            before={k: len(v) for k, v in before.items()})


# The official eclipse/zenoh image cannot be pulled here (no registry): a zenoh-python session in router mode,
# in the project image, stands in for it. What is tested is the agents' side: LFTRACK_ROUTER puts agents and
# collector in client mode with the router as their only endpoint.
_STAND_IN_ROUTER = (
    "import json, signal, zenoh\n"
    "c = zenoh.Config()\n"
    "c.insert_json5('mode', '\"router\"')\n"
    "c.insert_json5('listen/endpoints', json.dumps(['tcp/0.0.0.0:7447']))\n"
    "c.insert_json5('scouting/multicast/enabled', 'false')\n"
    "s = zenoh.open(c)\n"
    "print('router up', flush=True)\n"
    "signal.sigwait({signal.SIGTERM, signal.SIGINT})\n"
    "s.close()\n")


def test_client_router_topology_with_a_stand_in_router(stack: Stack, tmp_path: Path) -> None:
    duration = 30.0
    override = tmp_path / "router.yml"
    override.write_text("services:\n  router:\n    image: ${LFTRACK_IMAGE:-lftrack:latest}\n"
                        f"    entrypoint: {json.dumps(['python', '-c', _STAND_IN_ROUTER])}\n    command: []\n")
    stack.files.append(override)
    stack.profiles.append("router")
    stack.env.update(LFTRACK_ROUTER="tcp/router:7447", LFTRACK_SPEED=f"{SPEED:g}", LFTRACK_DURATION=f"{duration:g}")
    assert stack.compose("up", "--no-build", "-d", timeout=180).returncode == 0
    stack.wait_t0()
    listening = subprocess.run(["docker", "exec", stack.container("f1"), "grep", "-q", ":1D17 00000000:0000 0A",
                                "/proc/net/tcp"], capture_output=True, timeout=30)
    assert listening.returncode == 1, "f1 listens on 7447: it is not in client mode"
    assert stack.wait_collector(duration / SPEED + 120) == 0, stack.logs("collector")[-4000:]
    net = stack.metrics()["network"]
    assert_sound(stack.run_dir)
    _report("router", links={k: v["received"] for k, v in net["links"].items()},
            on_time={a: s["on_time_fraction"] for a, s in net["agents"].items()})
