"""The batched engine's whole tick compiled: the plug-in's algebra traced (:mod:`._trace`) into one numba function
with the loops over links of :mod:`._kernels`, that runs ticks until a follower diverges or the link faults need
their next block.

The tick is :func:`~lftrack.agents.batch.engine.simulate_batch`'s, in the same order and with the same
arithmetic (its numpy form stays, for algorithms the tracer cannot follow and where numba is missing; the two are
tested equal). The generated module depends on the algorithm's declaration and code paths (its remedy, the
discretization, which gains are per follower), not on the gains' values, which it takes as inputs; it is written
once per machine into :func:`kernel_dir` and compiled there with numba's disk cache.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from lftrack.agents.batch import _kernels
from lftrack.agents.batch._trace import HELPERS, NotTraceable, Sym, Trace, emit
from lftrack.agents.core.algorithm import LEADER_SIGNALS, Algorithm
from lftrack.agents.core.discrete import Step
from lftrack.agents.core.params import Params, Remedy

__all__ = ["TickProgram", "cached", "kernel_dir", "load", "trace_tick"]

DIED, NEXT_BLOCK, DONE = 1, 2, 0  # why run() returned


@dataclass(frozen=True)
class TickProgram:
    """An algorithm's tick as source code, and the inputs its gains give it."""

    source: str
    observed: tuple[str, ...]  # observe's outputs, in buffer order o0, o1, …
    scalars: np.ndarray  # pv
    per_follower: np.ndarray  # pf, (n, N)

    @property
    def name(self) -> str:
        return "lftrack_tick_" + hashlib.sha256(self.source.encode()).hexdigest()[:20]


def _leaf(what: str) -> Sym:
    return Sym("leaf", (what,))


def _traced_params(p: Params) -> Params:
    """``p`` with every gain a value known at trace time (the remedy's kind stays: it picks a code path)."""
    known = {name: Sym("known", known=getattr(p, name)) for name in ("k1", "k2", "l", "c", "tau", "d0")}
    remedy = object.__new__(Remedy)
    for name, value in (("kind", p.remedy.kind), ("width", Sym("known", known=p.remedy.width)),
                        ("leak", Sym("known", known=p.remedy.leak))):
        object.__setattr__(remedy, name, value)
    traced = object.__new__(Params)  # bypasses the checks of real values: p passed them
    for name, value in {**known, "remedy": remedy,
                        "extra": {k: Sym("known", known=v) for k, v in p.extra.items()}}.items():
        object.__setattr__(traced, name, value)
    return traced


def trace_tick(alg: Algorithm, p: Params, *, implicit: bool, n: int) -> TickProgram:
    """The tick of ``alg`` with gains ``p`` (``tau`` a number or ``(N, 1)``) as a :class:`TickProgram`; raises
    :class:`~lftrack.agents.batch._trace.NotTraceable` (or what the plug-in raises) where it cannot be traced."""
    tp, trace = _traced_params(p), Trace()
    states, shared = alg.states, alg.shared
    elem = "[e]"  # element e of the flat (B * N * dim) views
    S = {q: _leaf(f"s.{q}") for q in states}
    lead = {g: _leaf(f"lead.{g}") for g in LEADER_SIGNALS}
    lead_h = {g: _leaf(f"lead_h.{g}") for g in LEADER_SIGNALS}
    b_now, b_h, h, deg_h = _leaf("b"), _leaf("b_h"), _leaf("h"), _leaf("deg_h")
    nbr = {q: _leaf(f"nbr.{q}") for q in shared}
    nbr_h = {q: _leaf(f"nbr_h.{q}") for q in shared}
    s_code = {id(S[q]): f"e_s{j}{elem}" for j, q in enumerate(states)}
    lead_code = {id(lead[g]): f"e_lead[{j}, e]" for j, g in enumerate(LEADER_SIGNALS)}
    lead_h_code = {id(lead_h[g]): f"e_lead_h[{j}, e]" for j, g in enumerate(LEADER_SIGNALS)}

    obs = alg.observe(S, lead, b_now, tp)
    observed = tuple(obs)
    missing = [q for q in shared if q not in obs]
    if missing:
        raise NotTraceable(f"observe does not return the shared fields {missing}")
    O = {q: _leaf(f"o.{q}") for q in observed}
    o_code = {id(O[q]): f"e_o{j}{elem}" for j, q in enumerate(observed)}
    ds, u = alg.rhs(S, O, nbr, lead, b_now, tp)
    if set(states) - set(ds):
        raise NotTraceable(f"rhs does not return the derivatives of {sorted(set(states) - set(ds))}")
    DS = {q: _leaf(f"ds.{q}") for q in states}
    stepped = alg.advance(S, O, nbr_h, lead_h, b_h, tp, Step(h, deg_h), ds=DS, implicit=implicit)
    moved = alg.rebase(S, lead_h, b_h, lead, b_now, tp) if alg.rebase is not None else None

    inner = " " * 16  # the loops' depth in _SOURCE (advance: one more, rebase: two more)
    advance = emit(((f"e_s{j}{elem}", stepped[q]) for j, q in enumerate(states)),
                   {**s_code, **o_code, **lead_h_code, id(b_h): "e_b_h[e]", id(h): "h", id(deg_h): "e_deg_h[e]",
                    **{id(nbr_h[q]): f"e_nbr_h[{j}, e]" for j, q in enumerate(shared)},
                    **{id(DS[q]): f"e_ds{j}{elem}" for j, q in enumerate(states)}}, trace, inner + "    ", "a")
    observe = emit(((f"e_o{j}{elem}", obs[q]) for j, q in enumerate(observed)),
                   {**s_code, **lead_code, id(b_now): "e_b[e]"}, trace, inner, "v")
    rhs = emit([*((f"e_ds{j}{elem}", ds[q]) for j, q in enumerate(states)), (f"e_u{elem}", u)],
               {**s_code, **o_code, **lead_code, id(b_now): "e_b[e]",
                **{id(nbr[q]): f"e_nbr[{j}, e]" for j, q in enumerate(shared)}}, trace, inner, "r")
    rebase = [] if moved is None else emit(
        ((f"e_s{j}{elem}", moved[q]) for j, q in enumerate(states)),
        {**s_code, **lead_code, **lead_h_code, id(b_now): "e_b[e]", id(b_h): "e_b_h[e]"},
        trace, inner + " " * 8, "m")
    last = {**{q: f"s{j}" for j, q in enumerate(states)}, **{q: f"o{j}" for j, q in enumerate(observed)}, "u": "u"}
    unknown = [q for q in alg.recorded if q not in last]
    if unknown:
        raise NotTraceable(f"recorded signals {unknown} are neither states, observations nor u")
    source = _SOURCE.format(
        kernels=_kernels_hash(), helpers=HELPERS, algorithm=alg.name,
        states=", ".join(f"s{j}" for j in range(len(states))),
        observed=", ".join(f"o{j}" for j in range(len(observed))),
        derivatives=", ".join(f"ds{j}" for j in range(len(states))),
        flat="\n".join(f"    e_{a} = {a}.reshape(n_e)" for a in [*(f"s{j}" for j in range(len(states))),
                                                                 *(f"o{j}" for j in range(len(observed))),
                                                                 *(f"ds{j}" for j in range(len(states))), "u"]),
        advance="\n".join(advance), observe="\n".join(observe), rhs="\n".join(rhs),
        rebase="\n".join(rebase) if rebase else inner + " " * 8 + "pass",
        has_rebase=moved is not None,
        shared=_tuple(f"o{observed.index(q)}" for q in shared),
        recorded=_tuple(last[q] for q in alg.recorded))
    per_follower = np.array(trace.per_follower, dtype=float).reshape(len(trace.per_follower), n)
    return TickProgram(source, observed, np.array(trace.scalars, dtype=float), per_follower)


def _tuple(names: Any) -> str:
    names = list(names)
    return "(" + ", ".join(names) + ("," if len(names) == 1 else "") + ")"


@functools.cache
def _kernels_hash() -> str:
    """What the generated module calls, hashed into it: numba's cache does not see a change of a callee."""
    text = Path(_kernels.__file__).read_bytes() + Path(__file__).read_bytes()
    import numba

    return hashlib.sha256(text + numba.__version__.encode()).hexdigest()[:16]


def kernel_dir() -> Path:
    """Where generated modules are written: ``$LFTRACK_KERNEL_DIR``, else the user's cache directory, else the
    temporary directory."""
    env = os.environ.get("LFTRACK_KERNEL_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lftrack" / "kernels"


_LOADED: dict[str, ModuleType] = {}
_LOCK = threading.Lock()


def _private(folder: Path) -> Path:
    """``folder``, made if need be, refused if another user owns it or others may write in it (a shared temporary
    directory: nobody else may plant a module or numba cache there)."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = folder.stat()
    if st.st_uid != os.getuid() or st.st_mode & 0o022:
        raise OSError(f"{folder} is not this user's own (owner uid {st.st_uid}, mode {st.st_mode & 0o777:o})")
    return folder


def load(program: TickProgram) -> Any:
    """The compiled ``run`` of ``program`` (its module written on first use, compiled by numba on first call).
    Raises OSError where no directory is writable."""
    name = program.name
    with _LOCK:
        if name in _LOADED:
            return _LOADED[name].run
        path, why = None, []
        for folder in (kernel_dir(), Path(tempfile.gettempdir()) / f"lftrack-kernels-{os.getuid()}"):
            try:
                path = _private(folder) / f"{name}.py"
                if not path.exists() or path.read_text() != program.source:
                    tmp = folder / f".{name}.{os.getpid()}.{threading.get_ident()}.tmp"
                    tmp.write_text(program.source)
                    os.replace(tmp, path)  # atomic: concurrent writers write the same text
                break
            except OSError as exc:
                path = None
                why.append(str(exc))
        if path is None:
            raise OSError(f"no writable directory for the compiled tick (set LFTRACK_KERNEL_DIR): {'; '.join(why)}")
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules[name] = module
        _LOADED[name] = module
        return module.run


def cached(program: TickProgram) -> bool:
    """Whether ``program`` was compiled on this machine before (best effort, as :func:`._kernels.cached`)."""
    try:
        return os.path.exists(load(program)._cache._cache_file._index_path)
    except (AttributeError, OSError):  # caching off, nowhere to write, or numba's internals moved
        return False


_SOURCE = '''"""Generated by lftrack (agents/batch/_compiled.py) for the algorithm {algorithm!r}: do not edit.

The batched engine's tick; kernels {kernels}."""
import numba
import numpy as np

from lftrack.agents.batch._kernels import neighbour_sums, post, receive, record, send



def _jit(fn):
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError:  # no writable cache location: compile in every process instead
        return numba.njit(nogil=True, error_model="numpy")(fn)

{helpers}

@_jit
def run(k0, k_end, resume, t, slot_of, max_age, alive, died, f_box, f_ages, f_valid, f_weight, l_box, l_ages,
        l_valid, l_weight, signal_field, f_flight, l_flight, f_del, f_after, f_delay, f_after2, f_delay2, f_dup,
        l_del, l_after, l_delay, l_after2, l_delay2, l_dup, plan_start, plan_end, out, pv, pf,
        {states}, {observed}, {derivatives}, u, nbr_h, lead_h, e_b_h, e_deg_h):
    """Ticks k0 … k_end - 1 (with resume, k0 from its send on); returns where it stopped and why. The algebra
    runs on flat views: element e = (run, follower, component); pf[j, e] a per-follower value."""
    n_b, n_i, n_c = u.shape
    n_e = n_b * n_i * n_c
{flat}
    e_nbr_h = nbr_h.reshape(nbr_h.shape[0], n_e)
    e_lead_h = lead_h.reshape(lead_h.shape[0], n_e)
    k = k0
    while k < k_end:
        now = t[k]
        if not (resume and k == k0):
            if k > 0:
                h = now - t[k - 1]
                for e in range(n_e):
{advance}
            heard, degree, lead, b_now = receive(k, t, max_age, alive, f_box, f_ages[k], f_valid, f_weight, l_box,
                                                 l_ages[k], l_valid, l_weight, signal_field)
            e_b = b_now.reshape(n_b * n_i) if n_c == 1 else np.repeat(b_now.reshape(n_b * n_i), n_c)
            e_deg = degree.reshape(n_b * n_i) if n_c == 1 else np.repeat(degree.reshape(n_b * n_i), n_c)
            e_lead = lead.reshape(lead.shape[0], n_e)
            if {has_rebase} and k > 0:
                for e in range(n_e):
                    if e_b_h[e] != e_b[e]:
{rebase}
            for e in range(n_e):
{observe}
            nbr = neighbour_sums({shared}, f_box[1], heard, f_weight)
            e_nbr = nbr.reshape(nbr.shape[0], n_e)
            for e in range(n_e):
{rhs}
            dead = False
            for b in range(n_b):
                for i in range(n_i):
                    total = 0.0
                    for c in range(n_c):
                        total += u[b, i, c]
                    if alive[b, i] and not np.isfinite(total):
                        died[b, i] = k
                        alive[b, i] = False
                        dead = True
            e_nbr_h[...] = e_nbr
            e_lead_h[...] = e_lead
            e_b_h[...] = e_b
            e_deg_h[...] = e_deg
            if slot_of[k] >= 0:
                record(slot_of[k], {recorded}, out, alive)
            if dead:
                return k, {died_code}
            if k >= plan_end:
                return k, {next_code}
        j = k - plan_start
        fa, la = (j if f_after.shape[0] > 1 else 0), (j if l_after.shape[0] > 1 else 0)
        send(k, now, {shared}, f_box[7], f_del[j], f_after[fa], f_delay[fa], f_flight, l_del[j], l_after[la],
             l_delay[la], l_flight)
        if f_dup:
            post(k, now, f_after2[j] > 0, f_after2[j], f_delay2[j], f_flight, 1)
        if l_dup:
            post(k, now, l_after2[j] > 0, l_after2[j], l_delay2[j], l_flight, 1)
        k += 1
    return k, {done_code}
'''.replace("{died_code}", str(DIED)).replace("{next_code}", str(NEXT_BLOCK)).replace("{done_code}", str(DONE))
