"""Speed of the ideal reference simulator (``lftrack.agents.core.reference.simulate``) against ``solve_ivp``.

For every follower count ``N``, graph (``ring(N)`` and ``random_connected(N, extra_edges=N)``, leader at
follower 0) and algorithm (``first-order``, ``second-order`` and the smooth baseline
``consensus-first-order``), with leader input ``sin(2 pi 0.1 t)`` and seeded random initial conditions:

* our fixed-step simulator, RK4 and Euler at ``dt``, is timed over a horizon ``T`` fixed per ``N``
  (modelled, not measured, so every machine solves the same problem: ``T = 10, 10, 5, 1`` s for
  ``N = 5, 100, 1000, 10000``, an RK4 run of about 1 to 3 s; see :func:`model_steps`, or set
  ``--duration``). The best of ``--repeats`` runs is kept and reported as follower-steps per second
  ``N * steps / wall``, microseconds per step and nanoseconds per edge-step;
* both are compared at ``T`` with a fine RK4 run (``--fine-dt``): the error is the max-abs difference of
  every recorded quantity (plant, observers, ``d``, ``u``) and of the leader state at the final time;
* the same right-hand side (:func:`lftrack.agents.core.reference.derivatives`, state packed into one flat
  vector) is integrated by ``scipy.integrate.solve_ivp(method="RK45")`` over the same horizon at the
  loosest ``rtol = atol`` whose final error is no larger than that of the fixed-step row (searched,
  see :func:`ivp_matched`); its wall time (best of ``--repeats`` when a run is short) and the ratio
  ``solve_ivp wall / our wall`` are reported. Every solve_ivp run is stopped after ``--ivp-timeout``
  seconds (the ``sgn`` term makes the system discontinuous and adaptive steps can collapse); the ratio
  is then a lower bound ``> x``;
* "no Python loop over agents": the Python-level calls per step (``sys.setprofile``, setup excluded by
  differencing two run lengths) must not depend on ``N``, and the per-step time should grow with the
  edge count only (marginal ns per edge-step between the two largest sizes);
* memory: peak RSS growth and the tracemalloc peak of one run at the largest ``N``, each in a fresh
  subprocess.

Usage::

    python bench/reference_speed.py            # full run, N = 5, 100, 1000, 10000 (30-60 min)
    python bench/reference_speed.py --quick    # tiny sizes, a few seconds: checks the script works
    python bench/reference_speed.py --json results.json --sizes 1000 10000 --algorithms first-order

Run the full benchmark on a quiet machine: timings are the best of ``--repeats`` runs, but the ratios
and the ns per edge-step are only as good as the machine is idle.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere without installing lftrack
    sys.path.insert(0, str(ROOT))

from lftrack.agents.core import graph as graphs  # noqa: E402
from lftrack.agents.core.algorithms import get_algorithm  # noqa: E402
from lftrack.agents.core.leader import LeaderModel  # noqa: E402
from lftrack.agents.core.params import Params  # noqa: E402
from lftrack.agents.core.profiles import Sine  # noqa: E402
from lftrack.agents.core.reference import Problem, derivatives, laplacian_operator, simulate  # noqa: E402

SIGNALS = ("x", "v", "u", "x0_hat", "u0_hat", "v0_hat", "v_hat", "d")  # every follower signal of the built-ins
SIZES = (5, 100, 1000, 10_000)
GRAPHS = ("ring", "random")
ALGORITHMS = ("first-order", "second-order", "consensus-first-order")
METHODS = ("rk4", "euler")
SEED = 20240611
TOL_START, TOL_FLOOR, TOL_MAX = 1e-3, 1e-13, 1e-1  # solve_ivp rtol = atol; RK45 clips rtol below 100 eps
STEP_COST_S, STEP_COST_PER_FOLLOWER_S = 300e-6, 0.2e-6  # RK4 second-order step, dev machine, for T
ERR_FLOOR = 1e-12  # below this the fine reference is no better than roundoff: solve_ivp need not match it


# --- the problem ---------------------------------------------------------------------------------


def build_problem(n: int, graph_kind: str, algorithm: str, seed: int = SEED) -> Problem:
    """Leader at follower 0, ``u0 = sin(2 pi 0.1 t)``, default gains, seeded initial conditions."""
    if graph_kind == "ring":
        g = graphs.ring(n)
    elif graph_kind == "random":
        g = graphs.random_connected(n, extra_edges=n, seed=seed)
    else:
        raise ValueError(f"unknown graph {graph_kind!r}; choose one of {GRAPHS}")
    alg = get_algorithm(algorithm)
    rng = np.random.default_rng([seed, n])
    x = rng.uniform(-3.0, 3.0, size=(n, 1))
    v = rng.uniform(-1.0, 1.0, size=(n, 1)) if alg.order == 2 else None
    leader = LeaderModel.build(alg.order, [Sine(amplitude=1.0, frequency=0.1)], [0.0],
                               [0.0] if alg.order == 2 else None)
    return Problem(g, alg, Params(), leader, x, v)


def edge_count(problem: Problem) -> int:
    return problem.graph.A.nnz // 2


def run_fixed(problem: Problem, steps: int, dt: float, method: str) -> dict[str, np.ndarray]:
    """``simulate`` recording only the first and the last step (what a benchmark should time)."""
    duration = steps * dt
    return simulate(problem, duration=duration, dt=dt, method=method, record_dt=duration)


def final_values(ts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The recorded quantities and the leader state at the final time."""
    keys = [k for k in SIGNALS if k in ts] + ["x0", "v0"]
    return {k: np.asarray(ts[k][-1]) for k in keys}


def final_error(a: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> tuple[float, float]:
    """(max-abs difference over every common quantity, the same for the plant position ``x`` only)."""
    common = [k for k in ref if k in a]
    full = max(float(np.max(np.abs(a[k] - ref[k]))) for k in common)
    return full, float(np.max(np.abs(a["x"] - ref["x"])))


def timed(fn: Callable[[], Any], repeats: int) -> tuple[list[float], Any]:
    walls, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
    return walls, out


def nice_steps(x: float, lo: int, hi: int) -> int:
    """The largest of 1, 2, 5 x 10^k not above ``x``, clamped to ``[lo, hi]``."""
    x = min(max(x, lo), hi)
    base = 10 ** math.floor(math.log10(x))
    return max(lo, min(hi, max(m * base for m in (1, 2, 5) if m * base <= x)))


def model_steps(n: int, dt: float, target: float, lo: int, hi: int) -> int:
    """Steps of the horizon for ``n`` followers: deterministic, so every machine solves the same problem.

    The largest 1, 2, 5 x 10^k steps whose modelled RK4 second-order time ``STEP_COST_S + n *
    STEP_COST_PER_FOLLOWER_S`` per step (measured on the development machine) is at most ``target``;
    with the default 4 s that is T = 10, 10, 5, 1 s at dt = 1 ms for N = 5, 100, 1000, 10000, and a real
    RK4 run of 1 to 3 s (Euler about 4x less).
    """
    del dt  # the model is per step
    return nice_steps(target / (STEP_COST_S + n * STEP_COST_PER_FOLLOWER_S), lo, hi)


def python_calls_per_step(problem: Problem, dt: float, method: str, s1: int = 4, s2: int = 12) -> float:
    """Python-level calls (Python functions and C functions called from Python) per step.

    Independent of ``N`` iff nothing loops over agents in Python inside the step loop; the setup
    (graph checks, tables) is the same in both runs and cancels.
    """
    def count(steps: int) -> int:
        n = 0

        def profiler(frame: Any, event: str, arg: Any) -> None:
            nonlocal n
            if event in ("call", "c_call"):
                n += 1

        sys.setprofile(profiler)
        try:
            run_fixed(problem, steps, dt, method)
        finally:
            sys.setprofile(None)
        return n

    count(s1)  # warm-up: first calls may import or cache (seen once in scipy.sparse)
    return (count(s2) - count(s1)) / (s2 - s1)


# --- solve_ivp on the same right-hand side ------------------------------------------------------


class IvpTimeout(Exception):
    """Raised from the right-hand side when a solve_ivp run exceeds its wall-time budget."""


class FlatSystem:
    """The reference system as ``y' = f(t, y)`` on one flat vector, for ``solve_ivp``."""

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.L = laplacian_operator(problem.graph)
        self.b = problem.graph.b.reshape(-1, 1)
        self.p = problem.vector_params()
        y0 = problem.initial_state()
        self.layout: list[tuple[str, str, tuple[int, ...], slice]] = []
        offset = 0
        for group in ("f", "l"):
            for key, arr in y0[group].items():
                self.layout.append((group, key, arr.shape, slice(offset, offset + arr.size)))
                offset += arr.size
        self.y0 = self.pack(y0)
        self.deadline = math.inf
        self.nfev = 0

    def pack(self, y: dict[str, dict[str, np.ndarray]]) -> np.ndarray:
        return np.concatenate([np.ravel(y[g][k]) for g, k, _, _ in self.layout])

    def unpack(self, v: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        out: dict[str, dict[str, np.ndarray]] = {"f": {}, "l": {}}
        for g, k, shape, sl in self.layout:
            out[g][k] = v[sl].reshape(shape)
        return out

    def fun(self, t: float, v: np.ndarray) -> np.ndarray:
        if time.perf_counter() > self.deadline:
            raise IvpTimeout
        self.nfev += 1
        dy = derivatives(self.problem, self.L, self.b, self.p, self.problem.leader.u0(t), self.unpack(v))[0]
        return self.pack(dy)

    def final_values(self, t: float, v: np.ndarray) -> dict[str, np.ndarray]:
        """The quantities :func:`final_values` takes from ``simulate``, computed from a flat state."""
        y = self.unpack(v)
        _, obs, u, leader = derivatives(self.problem, self.L, self.b, self.p, self.problem.leader.u0(t), y)
        values = {**y["f"], **obs, "u": u, "x0": leader["x0"], "v0": leader["v0"]}
        return {k: np.asarray(values[k]) for k in [*SIGNALS, "x0", "v0"] if k in values}


@dataclass
class IvpTry:
    tol: float
    status: str  # "ok", "timed out", "failed: <message>"
    wall_s: float
    nfev: int
    err: float | None = None
    err_x: float | None = None


@dataclass
class IvpResult:
    status: str  # "matched", "timed out", "accuracy not reached", "failed", "skipped"
    tol: float | None = None
    wall_s: float | None = None  # best of the timed runs at the matched tolerance
    walls: list[float] = field(default_factory=list)
    nfev: int | None = None
    err: float | None = None
    err_x: float | None = None
    tries: list[IvpTry] = field(default_factory=list)


def ivp_once(system: FlatSystem, duration: float, tol: float, timeout: float,
             ref: dict[str, np.ndarray]) -> IvpTry:
    system.nfev = 0
    t0 = time.perf_counter()
    system.deadline = t0 + timeout
    try:
        sol = solve_ivp(system.fun, (0.0, duration), system.y0, method="RK45", rtol=tol, atol=tol,
                        t_eval=[duration])
    except IvpTimeout:
        return IvpTry(tol, "timed out", time.perf_counter() - t0, system.nfev)
    finally:
        system.deadline = math.inf
    wall = time.perf_counter() - t0
    if not sol.success:
        return IvpTry(tol, f"failed: {sol.message}", wall, system.nfev)
    err, err_x = final_error(system.final_values(duration, sol.y[:, -1]), ref)
    return IvpTry(tol, "ok", wall, system.nfev, err, err_x)


def ivp_matched(problem: Problem, duration: float, target: float, ref: dict[str, np.ndarray], *,
                timeout: float, max_tries: int, repeats: int) -> IvpResult:
    """The loosest ``rtol = atol`` (from ``1e-3``, within ``[TOL_FLOOR, TOL_MAX]``) with final error ``<= target``.

    The next tolerance is predicted from the last error (global error ~ tolerance for RK45, halved for
    safety), or bisected geometrically once a bracket is known: ``passing`` (accurate enough, the
    loosest seen), ``too_loose`` (not accurate enough, the tightest seen) and ``too_slow`` (timed out,
    the loosest seen). A timeout before anything passes tries ``TOL_MAX`` once, so that "timed out" means
    no tolerance looser than the one that timed out was accurate enough either.
    """
    system = FlatSystem(problem)
    result = IvpResult("accuracy not reached")
    passing: IvpTry | None = None
    too_loose: float | None = None
    too_slow: float | None = None
    tol: float | None = TOL_START
    for _ in range(max_tries):
        if tol is None:
            break
        attempt = ivp_once(system, duration, tol, timeout, ref)
        result.tries.append(attempt)
        if attempt.status.startswith("failed"):
            result.status = "failed"
            break
        if attempt.status == "timed out":
            too_slow = tol if too_slow is None else max(too_slow, tol)
        elif attempt.err is not None and attempt.err <= target:
            passing = attempt if passing is None or tol > passing.tol else passing
        else:
            too_loose = tol if too_loose is None else min(too_loose, tol)
        tol = _next_tol(attempt, target, passing, too_loose, too_slow)
    if passing is not None:
        result.status, result.tol = "matched", passing.tol
        result.err, result.err_x, result.nfev = passing.err, passing.err_x, passing.nfev
        result.walls = [passing.wall_s]
        # repeat short runs to take the best of several, as for our simulator
        while len(result.walls) < repeats and passing.wall_s < min(10.0, timeout / 2):
            again = ivp_once(system, duration, passing.tol, timeout, ref)
            if again.status != "ok":
                break
            result.walls.append(again.wall_s)
        result.wall_s = min(result.walls)
    elif too_slow is not None and result.status != "failed":
        result.status = "timed out"
    return result


def _next_tol(last: IvpTry, target: float, passing: IvpTry | None, too_loose: float | None,
              too_slow: float | None) -> float | None:
    """The tolerance to try next, or ``None`` when the search is done."""
    if passing is not None:  # loosen, staying tighter than any tolerance known to be too loose
        if passing.tol >= TOL_MAX or (too_loose is not None and too_loose <= 2 * passing.tol):
            return None
        if too_loose is not None:
            return math.sqrt(passing.tol * too_loose)
        assert passing.err is not None
        return min(TOL_MAX, passing.tol * min(100.0, max(2.0, 0.5 * target / max(passing.err, 1e-300))))
    if too_loose is None:  # only timeouts so far: try the loosest tolerance once
        return TOL_MAX if last.tol < TOL_MAX else None
    if too_slow is not None and too_slow < too_loose:  # bracketed between too slow and too loose
        return math.sqrt(too_slow * too_loose) if too_loose > 4 * too_slow else None
    if too_loose <= TOL_FLOOR:
        return None
    assert last.err is not None
    return max(TOL_FLOOR, too_loose * max(1e-4, min(0.5, 0.5 * target / last.err)))


# --- one case: (N, graph, algorithm) ------------------------------------------------------------


@dataclass
class Row:
    n: int
    graph: str
    edges: int
    algorithm: str
    method: str
    dt: float
    duration: float
    steps: int
    wall_s: float
    walls: list[float]
    follower_steps_per_s: float
    us_per_step: float
    ns_per_edge_step: float
    ns_per_follower_step: float
    py_calls_per_step: float
    err: float
    err_x: float
    fine_dt: float
    ivp: IvpResult
    ratio: float | None  # solve_ivp wall / our wall (> 1: we are faster); a lower bound if timed out
    ratio_is_lower_bound: bool


@dataclass
class Settings:
    sizes: tuple[int, ...]
    graphs: tuple[str, ...]
    algorithms: tuple[str, ...]
    methods: tuple[str, ...]
    dt: float
    fine_dt: float
    target: float
    duration: float | None
    repeats: int
    ivp: bool
    ivp_timeout: float
    ivp_tries: int
    min_steps: int
    max_steps: int
    memory_steps: int


def run_case(n: int, graph_kind: str, algorithm: str, s: Settings, log: Callable[[str], None]) -> list[Row]:
    problem = build_problem(n, graph_kind, algorithm)
    edges = edge_count(problem)
    if s.duration is not None:
        steps = max(1, round(s.duration / s.dt))
    else:
        steps = model_steps(n, s.dt, s.target, s.min_steps, s.max_steps)
    duration = steps * s.dt
    fine_steps = max(1, round(duration / s.fine_dt))
    t0 = time.perf_counter()
    ref = final_values(run_fixed(problem, fine_steps, duration / fine_steps, "rk4"))
    log(f"N={n} {graph_kind} {algorithm}: T={duration:g} s, {steps} steps; "
        f"fine RK4 reference ({fine_steps} steps) {time.perf_counter() - t0:.1f} s")
    rows = []
    for method in s.methods:
        walls, ts = timed(lambda m=method: run_fixed(problem, steps, s.dt, m), s.repeats)
        wall = min(walls)
        err, err_x = final_error(final_values(ts), ref)
        calls = python_calls_per_step(problem, s.dt, method)
        if s.ivp:
            ivp = ivp_matched(problem, duration, max(err, ERR_FLOOR), ref, timeout=s.ivp_timeout, max_tries=s.ivp_tries,
                              repeats=s.repeats)
        else:
            ivp = IvpResult("skipped")
        if ivp.wall_s is not None:
            ratio, lower = ivp.wall_s / wall, False
        elif ivp.status == "timed out":
            ratio, lower = min(t.wall_s for t in ivp.tries if t.status == "timed out") / wall, True
        else:
            ratio, lower = None, False
        rows.append(Row(n, graph_kind, edges, algorithm, method, s.dt, duration, steps, wall, walls,
                        n * steps / wall, wall / steps * 1e6, wall / (steps * edges) * 1e9,
                        wall / (steps * n) * 1e9, calls, err, err_x, s.fine_dt, ivp, ratio, lower))
        log(f"  {method}: best {wall:.3f} s of {len(walls)}, err {err:.2e}; solve_ivp {ivp.status}"
            + (f" at tol {ivp.tol:.1e} in {ivp.wall_s:.3f} s" if ivp.wall_s is not None else ""))
    return rows


# --- memory, in a fresh process ------------------------------------------------------------------


def _maxrss_bytes() -> int:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss if sys.platform == "darwin" else rss * 1024  # Linux reports KiB, macOS bytes


def memory_probe(n: int, graph_kind: str, algorithm: str, method: str, steps: int, dt: float) -> dict:
    """Peak RSS growth of building the problem and of one ``simulate`` run, then its tracemalloc peak.

    The simulate delta is 0 when the run stays below the peak already reached (imports, graph build):
    the tracemalloc peak of a second run is then the number to read.
    """
    rss0 = _maxrss_bytes()
    problem = build_problem(n, graph_kind, algorithm)
    state_bytes = sum(a.nbytes for group in problem.initial_state().values() for a in group.values())
    rss1 = _maxrss_bytes()
    run_fixed(problem, steps, dt, method)
    rss2 = _maxrss_bytes()
    tracemalloc.start()
    run_fixed(problem, steps, dt, method)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"n": n, "graph": graph_kind, "algorithm": algorithm, "method": method, "steps": steps,
            "state_bytes": state_bytes, "build_peak_rss_delta_bytes": rss1 - rss0,
            "peak_rss_delta_bytes": rss2 - rss1, "tracemalloc_peak_bytes": peak}


def memory_in_subprocess(n: int, graph_kind: str, algorithm: str, method: str, steps: int, dt: float) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--memory-probe",
           json.dumps([n, graph_kind, algorithm, method, steps, dt])]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=600)
    return json.loads(out.stdout.strip().splitlines()[-1])


# --- report -------------------------------------------------------------------------------------


def _g(x: float | None, fmt: str = ".3g") -> str:
    return "-" if x is None else format(x, fmt)


def _mib(b: float) -> str:
    return f"{b / 2**20:.2f}"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def ivp_cells(r: Row) -> list[str]:
    ivp = r.ivp
    if ivp.status == "matched":
        return [f"{ivp.tol:.0e}", _g(ivp.err, ".2e"), str(ivp.nfev), _g(ivp.wall_s, ".3f"), _g(r.ratio, ".3g")]
    if ivp.status == "timed out":
        last = max((t for t in ivp.tries if t.status == "timed out"), key=lambda t: t.tol)
        return [f"{last.tol:.0e}", "-", f"> {last.nfev}", f"timed out (> {last.wall_s:.3g})",
                f"> {r.ratio:.3g}" if r.ratio is not None else "-"]
    if ivp.status == "accuracy not reached":
        best = min((t for t in ivp.tries if t.err is not None), key=lambda t: t.err or math.inf)
        return [f"{best.tol:.0e}", f"{best.err:.2e} (not reached)", str(best.nfev), f"{best.wall_s:.3f}", "-"]
    return ["-", "-", "-", ivp.status, "-"]


def main_table(rows: list[Row]) -> str:
    header = ["N", "graph", "edges", "algorithm", "method", "dt", "T s", "steps", "wall s", "follower-steps/s",
              "ns/edge-step", "py calls/step", "err vs fine", "ivp tol", "ivp err", "ivp nfev", "solve_ivp wall s",
              "ratio ivp/ours"]
    body = [[str(r.n), r.graph, str(r.edges), r.algorithm, r.method, f"{r.dt:g}", f"{r.duration:g}", str(r.steps),
             f"{r.wall_s:.3f}", f"{r.follower_steps_per_s:.3g}", f"{r.ns_per_edge_step:.3g}",
             f"{r.py_calls_per_step:g}", f"{r.err:.2e}", *ivp_cells(r)] for r in rows]
    return table(header, body)


def scaling_table(rows: list[Row]) -> str:
    """Per (graph, algorithm, method): us/step and ns/edge-step at every N, and the marginal cost."""
    sizes = sorted({r.n for r in rows})
    header = ["graph", "algorithm", "method"]
    header += [f"us/step N={n}" for n in sizes] + [f"ns/edge-step N={n}" for n in sizes]
    header += ["step-time growth / edge growth", "marginal ns/edge-step", "py calls/step (all N)"]
    body = []
    keys = sorted({(r.graph, r.algorithm, r.method) for r in rows}, key=lambda k: (k[1], k[0], k[2]))
    for key in keys:
        by_n = {r.n: r for r in rows if (r.graph, r.algorithm, r.method) == key}
        cells = list(key)
        cells += [f"{by_n[n].us_per_step:.1f}" if n in by_n else "-" for n in sizes]
        cells += [f"{by_n[n].ns_per_edge_step:.3g}" if n in by_n else "-" for n in sizes]
        ns = sorted(by_n)
        if len(ns) >= 2:
            a, b = by_n[ns[-2]], by_n[ns[-1]]
            lo = by_n[100] if 100 in by_n and ns[-1] != 100 else by_n[ns[0]]
            growth = (b.us_per_step / lo.us_per_step) / (b.edges / lo.edges)
            marginal = (b.us_per_step - a.us_per_step) * 1e3 / (b.edges - a.edges)
            cells += [f"{growth:.3g} (N={lo.n}->{b.n})", f"{marginal:.3g} (N={a.n}->{b.n})"]
        else:
            cells += ["-", "-"]
        cells.append(", ".join(f"{by_n[n].py_calls_per_step:g}" for n in ns))
        body.append(cells)
    return table(header, body)


def memory_table(mem: list[dict]) -> str:
    header = ["N", "graph", "algorithm", "method", "steps", "state MiB", "build: peak RSS delta MiB",
              "simulate: peak RSS delta MiB", "simulate: tracemalloc peak MiB"]
    body = [[str(m["n"]), m["graph"], m["algorithm"], m["method"], str(m["steps"]), _mib(m["state_bytes"]),
             _mib(m["build_peak_rss_delta_bytes"]), _mib(m["peak_rss_delta_bytes"]),
             _mib(m["tracemalloc_peak_bytes"])] for m in mem]
    return table(header, body)


def environment() -> dict[str, Any]:
    return {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
            "loadavg_start": os.getloadavg() if hasattr(os, "getloadavg") else None}


# --- command line --------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes and short horizons: checks the script works")
    ap.add_argument("--json", metavar="OUT", type=Path, help="also write every measurement as JSON")
    ap.add_argument("--sizes", type=int, nargs="+", help=f"follower counts (default {list(SIZES)})")
    ap.add_argument("--graphs", nargs="+", choices=GRAPHS, help="graphs (default both)")
    ap.add_argument("--algorithms", nargs="+", choices=ALGORITHMS, help="algorithms (default all three)")
    ap.add_argument("--methods", nargs="+", choices=METHODS, help="fixed-step methods (default both)")
    ap.add_argument("--dt", type=float, default=1e-3, help="step of the timed runs (default 1e-3)")
    ap.add_argument("--fine-dt", type=float, default=1e-4, help="step of the RK4 reference (default 1e-4)")
    ap.add_argument("--target", type=float,
                    help="modelled seconds per RK4 run, sets the horizon per N (default 4: T = 10, 10, 5, 1 s)")
    ap.add_argument("--duration", type=float, help="fixed horizon for every case instead of --target")
    ap.add_argument("--repeats", type=int, help="timed runs per measurement, best kept (default 3)")
    ap.add_argument("--no-ivp", action="store_true", help="skip the solve_ivp baseline")
    ap.add_argument("--ivp-timeout", type=float, help="wall-time cap per solve_ivp run in s (default 60)")
    ap.add_argument("--ivp-tries", type=int, default=6, help="tolerances tried per row (default 6)")
    ap.add_argument("--no-memory", action="store_true", help="skip the memory probe")
    ap.add_argument("--memory-probe", help=argparse.SUPPRESS)  # internal: one probe, JSON on stdout
    return ap.parse_args(argv)


def settings_from(args: argparse.Namespace) -> Settings:
    q = args.quick
    return Settings(
        sizes=tuple(args.sizes or ((5, 300) if q else SIZES)),
        graphs=tuple(args.graphs or GRAPHS),
        algorithms=tuple(args.algorithms or ALGORITHMS),
        methods=tuple(args.methods or METHODS),
        dt=args.dt,
        fine_dt=args.fine_dt,
        target=args.target or (0.02 if q else 4.0),
        duration=args.duration,
        repeats=args.repeats or (1 if q else 3),
        ivp=not args.no_ivp,
        ivp_timeout=args.ivp_timeout or (2.0 if q else 60.0),
        ivp_tries=args.ivp_tries,
        min_steps=20 if q else 100,
        max_steps=100_000,
        memory_steps=20 if q else 200,
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.memory_probe:
        n, graph_kind, algorithm, method, steps, dt = json.loads(args.memory_probe)
        print(json.dumps(memory_probe(n, graph_kind, algorithm, method, steps, dt)))
        return 0
    s = settings_from(args)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    env = environment()
    started = time.perf_counter()
    rows: list[Row] = []
    for n in s.sizes:
        for graph_kind in s.graphs:
            for algorithm in s.algorithms:
                rows.extend(run_case(n, graph_kind, algorithm, s, log))
    mem: list[dict] = []
    if not args.no_memory:
        n_max = max(s.sizes)
        # --quick probes one graph and one method only: each probe is a fresh interpreter (~0.5 s)
        for graph_kind in s.graphs[-1:] if args.quick else s.graphs:
            for algorithm in s.algorithms:
                for method in s.methods[:1] if args.quick else s.methods:
                    mem.append(memory_in_subprocess(n_max, graph_kind, algorithm, method, s.memory_steps, s.dt))
    env["loadavg_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    env["total_s"] = time.perf_counter() - started

    print(f"# Reference simulator speed{' (--quick: sizes too small to mean anything)' if args.quick else ''}\n")
    print(f"Python {env['python']}, numpy {env['numpy']}, scipy {env['scipy']}, {env['platform']}, "
          f"{env['cpus']} CPUs, load average {env['loadavg_start']} at start, {env['loadavg_end']} at end; "
          f"{env['total_s']:.0f} s in all.\n")
    print(f"Input sin(2 pi 0.1 t), default gains, leader at follower 0, seed {SEED}. Wall time: best of "
          f"{s.repeats} run(s) of `simulate(..., record_dt=T)`, setup included. Error: max-abs difference at T "
          f"of every recorded quantity and the leader state from RK4 at dt = {s.fine_dt:g}. solve_ivp: RK45, "
          f"rtol = atol = the loosest tolerance (searched from {TOL_START:g}, within [{TOL_FLOOR:g}, "
          f"{TOL_MAX:g}]) whose error is <= max(the row's, {ERR_FLOOR:g}: roundoff), each run capped "
          f"at {s.ivp_timeout:g} s; ratio = solve_ivp wall / our wall (> 1: ours is faster).\n")
    print(main_table(rows))
    print("\n## Scaling (no Python loop over agents)\n")
    print("Constant Python calls per step across N means the step loop does not iterate over agents; "
          "N < 256 uses a dense L (`DENSE_BELOW`), hence a different count there. Marginal ns/edge-step is "
          "the per-step time added per extra edge between the two largest sizes.\n")
    print(scaling_table(rows))
    if mem:
        print(f"\n## Memory at N = {max(s.sizes)} (fresh process each, {s.memory_steps} steps, endpoints "
              "recorded only)\n")
        print(memory_table(mem))
    if args.json:
        doc = {"environment": env, "settings": asdict(s), "rows": [asdict(r) for r in rows], "memory": mem}
        args.json.write_text(json.dumps(doc, indent=2), encoding="utf-8")
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
