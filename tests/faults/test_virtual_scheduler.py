"""The discrete-event scheduler of virtual runs: time order, then scheduling order, never a clock."""

from __future__ import annotations

from lftrack.agents.runtime.virtual import VirtualScheduler


def test_callbacks_run_in_time_then_scheduling_order() -> None:
    sched, seen = VirtualScheduler(), []
    sched.call_later(0.2, lambda: seen.append(("b", sched.now())))
    sched.call_at(0.1, lambda: seen.append(("a", sched.now())))
    sched.call_at(0.2, lambda: seen.append(("c", sched.now())))
    assert sched.run_until(0.15) == 1 and sched.now() == 0.15
    assert sched.run_until(1.0) == 2 and sched.now() == 1.0
    assert seen == [("a", 0.1), ("b", 0.2), ("c", 0.2)]


def test_call_soon_runs_after_what_is_already_due_now() -> None:
    """Like asyncio: ticks due at t run before the deliveries they schedule at t (Jacobi, not Gauss-Seidel)."""
    sched, seen = VirtualScheduler(), []

    def tick(name: str) -> None:
        seen.append(f"tick {name}")
        sched.call_soon(lambda: seen.append(f"deliver from {name}"))

    sched.call_at(1.0, lambda: tick("a"))
    sched.call_at(1.0, lambda: tick("b"))
    sched.run_until(1.0)
    assert seen == ["tick a", "tick b", "deliver from a", "deliver from b"]


def test_the_past_is_clamped_to_now() -> None:
    sched, seen = VirtualScheduler(start=5.0), []
    sched.call_at(1.0, lambda: seen.append(sched.now()))
    sched.call_later(-1.0, lambda: seen.append(sched.now()))
    sched.run_until(5.0)
    assert seen == [5.0, 5.0] and sched.pending == 0
