"""The batched engine's per-tick loops over links, compiled (numba): what arrives, what is in use, what is sent.

Only bookkeeping lives here — mailboxes, the neighbour sums, the leader values in use; the algorithms' algebra
stays in the plug-ins, evaluated on arrays by numpy. Arrays (``B`` runs, ``N`` receivers, ``S`` slots, ``F``
fields, ``dim`` components):

- a mailbox, the tuple ``(held, values, pending, crowd, use_of, arrival, counts, history, src, sender_alive)``:
  ``held`` ``(B, N, S)`` the sender's tick of the value held (-1: none), ``values`` ``(F, B, N, S, dim)``,
  ``pending`` ``(R, B, N, S)`` the newest sender's tick of the copies used at tick ``j``, in row ``j % R`` (-1:
  none), ``crowd`` ``(R, B, N, S)`` how many other copies are used at that tick, ``use_of`` and ``arrival``
  ``(2, R, B, N, S)`` the tick at which the copy (0) and the duplicate (1) sent at tick ``q`` are used, and
  their arrival times (send time + delay), row ``q % R``; ``counts``
  ``(5, B, N, S)``: received, stale, overwritten, expired, closed (dropped in flight: the sender diverged);
  ``history`` ``(H, B or 1, senders, F, dim)`` the senders' values by tick, row ``tick % H``; ``src`` ``(N, S)``
  the sender of each slot, ``sender_alive`` ``(B, senders)``.

One call per tick and direction (:func:`receive`, :func:`send`): a call costs more than its loops at these sizes.

The arithmetic is the agents' own, term by term and in their order (the neighbour sum starts at 0.0 and adds
``a_ij (q_i - q_j)`` slot by slot), so the engine's results are those of numpy on the same values, bit for bit.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

try:
    import numba
except ImportError as exc:  # e.g. a numpy newer than the installed numba supports
    numba = None
    UNCOMPILED = (f"numba is not importable ({exc}): the batched engine's loops run as plain Python "
                  "(3x slower for one run, 25x for a batch of 20)")
else:
    UNCOMPILED = ""

__all__ = ["UNCOMPILED", "cached", "caching", "drain", "neighbour_sums", "post", "receive", "record", "send"]


def _jit(fn: Callable[..., Any]) -> Any:
    """Compiled on first use, cached on disk (next to this file, else in the user's cache directory); the plain
    function when numba cannot be imported (:data:`UNCOMPILED` says why)."""
    if numba is None:
        return fn
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # no writable cache location: compile in every process instead
        return numba.njit(nogil=True)(fn)


@_jit
def _row(k: int, base: int, tick: int, size: int) -> int:  # pragma: no cover
    """``tick % size`` for a tick near ``k`` (``base = k % size``), without a division per link."""
    row = base - (k - tick)
    while row < 0:
        row += size
    while row >= size:
        row -= size
    return row


@_jit
def _in_order(k: int, row: int, ring: int, use_of: np.ndarray, arrival: np.ndarray, counts: np.ndarray, before: int,
              b: int, i: int, s: int, ticks: np.ndarray, times: np.ndarray) -> None:  # pragma: no cover
    """Count the copies of link ``(b, i, s)`` used at tick ``k`` (found by their send ticks) in order of arrival
    (ties: the earlier send first): received where newer than the value held, overwritten from the second one
    received on, else stale. ``ticks``, ``times``: scratch of ``2 * ring``."""
    n = 0
    for q in range(max(0, k - ring + 1), k):
        r = _row(k, row, q, ring)
        for w in range(2):
            if use_of[w, r, b, i, s] == k:
                a, m = arrival[w, r, b, i, s], n
                while m > 0 and (times[m - 1] > a or (times[m - 1] == a and ticks[m - 1] > q)):
                    ticks[m], times[m] = ticks[m - 1], times[m - 1]
                    m -= 1
                ticks[m], times[m] = q, a
                n += 1
    held, taken = before, False
    for m in range(n):
        if ticks[m] > held:
            counts[0, b, i, s] += 1
            if taken:
                counts[2, b, i, s] += 1
            held, taken = ticks[m], True
        else:
            counts[1, b, i, s] += 1


@_jit
def _arrive(k: int, t: np.ndarray, max_age: float, box: tuple, alive: np.ndarray,
            ages: np.ndarray) -> None:  # pragma: no cover
    """Take the copies used at tick ``k``, in their order of arrival, as :meth:`FollowerCore.on_message` does:
    one newer than the value held is received (overwritten if another was received since the last tick), the
    others are stale; the newest is kept. Then, with ``max_age >= 0``, drop values older than ``max_age`` (s);
    ``ages`` gets ``held``. Copies of a sender no longer alive (it diverged) are dropped and counted as closed, as
    its transport drops what it has in flight; a receiver no longer ``alive`` ``(B, N)`` takes and counts nothing
    else."""
    held, values, pending, crowd, use_of, arrival, counts, history, src, sender_alive = box
    ring, depth = pending.shape[0], history.shape[0]
    row, base = k % ring, k % depth
    n_b, n_i, n_s = held.shape
    per_run = history.shape[1] > 1
    ticks, times = np.empty(2 * ring, dtype=np.int64), np.empty(2 * ring)  # scratch of _in_order
    for b in range(n_b):
        hb = b if per_run else 0
        for i in range(n_i):
            for s in range(n_s):
                p = pending[row, b, i, s]
                if p >= 0:
                    pending[row, b, i, s] = -1
                    others = crowd[row, b, i, s]
                    crowd[row, b, i, s] = 0
                    j = src[i, s]
                    if not sender_alive[b, j]:
                        counts[4, b, i, s] += 1 + others
                    elif alive[b, i]:
                        before = held[b, i, s]
                        if others == 0:
                            if p > before:
                                counts[0, b, i, s] += 1
                            else:
                                counts[1, b, i, s] += 1
                        else:
                            _in_order(k, row, ring, use_of, arrival, counts, before, b, i, s, ticks, times)
                        if p > before:
                            held[b, i, s] = p
                            h = _row(k, base, p, depth)
                            for f in range(values.shape[0]):
                                for d in range(values.shape[4]):
                                    values[f, b, i, s, d] = history[h, hb, j, f, d]
                if max_age >= 0 and alive[b, i] and held[b, i, s] >= 0 and t[k] - t[held[b, i, s]] > max_age:
                    counts[3, b, i, s] += 1
                    held[b, i, s] = -1
                ages[b, i, s] = held[b, i, s]


@_jit
def receive(k: int, t: np.ndarray, max_age: float, alive: np.ndarray, followers: tuple, follower_ages: np.ndarray,
            valid: np.ndarray, weight: np.ndarray, leader: tuple, leader_ages: np.ndarray, leader_valid: np.ndarray,
            leader_weight: np.ndarray, signal_field: np.ndarray) -> tuple:  # pragma: no cover
    """Both mailboxes take the copies used at tick ``k`` (:func:`_arrive`); returns what the tick uses:
    ``(heard, degree, leader values, b)``.

    ``heard`` ``(B, N, S)``: a neighbour's value is held (padding slots count as heard, with weight 0);
    ``degree`` ``(B, N, 1)``: ``sum_j a_ij`` over the neighbours heard, in slot order; the leader values
    ``(len(signal_field), B, N, dim)``: each signal's value where the leader is heard, else 0
    (``signal_field[g]``: the mailbox field of signal ``g``, -1 for one the algorithm does not receive);
    ``b`` ``(B, N, 1)``: ``b_i`` where the leader is heard, else 0."""
    _arrive(k, t, max_age, followers, alive, follower_ages)
    _arrive(k, t, max_age, leader, alive, leader_ages)
    held, leader_held, leader_values = followers[0], leader[0], leader[1]
    n_b, n_i, n_s = held.shape
    dim = leader_values.shape[4]
    heard = np.empty((n_b, n_i, n_s), dtype=np.bool_)
    degree = np.empty((n_b, n_i, 1))
    lead = np.zeros((signal_field.shape[0], n_b, n_i, dim))
    b_in = np.empty((n_b, n_i, 1))
    for b in range(n_b):
        for i in range(n_i):
            acc = 0.0
            for s in range(n_s):
                h = held[b, i, s] >= 0 or not valid[i, s]
                heard[b, i, s] = h
                acc = acc + (weight[i, s] if h else 0.0)
            degree[b, i, 0] = acc
            on = leader_held[b, i, 0] >= 0 and leader_valid[i, 0]
            b_in[b, i, 0] = leader_weight[i, 0] if on else 0.0
            if on:
                for g in range(signal_field.shape[0]):
                    f = signal_field[g]
                    if f >= 0:
                        for d in range(dim):
                            lead[g, b, i, d] = leader_values[f, b, i, 0, d]
    return heard, degree, lead, b_in


@_jit
def drain(k: int, box: tuple, alive: np.ndarray) -> None:  # pragma: no cover
    """After the last tick ``k - 1``: take every copy still in flight; one replacing a copy no tick used counts
    as overwritten."""
    held, counts, ring = box[0], box[6], box[2].shape[0]
    unused = np.zeros(held.shape, dtype=np.bool_)
    ages = np.empty(held.shape, dtype=np.int32)
    t = np.zeros(1)
    for j in range(k, k + ring):
        before = counts[0].copy()
        _arrive(j, t, -1.0, box, alive, ages)
        newer = counts[0] > before
        counts[2] += newer & unused
        unused |= newer


@_jit
def post(k: int, now: float, delivered: np.ndarray, after: np.ndarray, delay: np.ndarray, box: tuple,
         which: int) -> None:  # pragma: no cover
    """Copies sent at tick ``k`` (time ``now``) on the ``delivered`` links, used ``after`` ticks later, ``delay``
    (s) after ``now`` (``which``: 0 the copy, 1 the duplicate), into ``box`` = ``(pending, crowd, use_of,
    arrival)`` of a mailbox. Of the copies used at one tick the newest is kept; :func:`_arrive` counts them all."""
    pending, crowd, use_of, arrival = box
    ring = pending.shape[0]
    base = k % ring
    n_b, n_i, n_s = delivered.shape
    for b in range(n_b):
        for i in range(n_i):
            for s in range(n_s):
                if delivered[b, i, s]:
                    use = k + after[b, i, s]
                    use_of[which, base, b, i, s] = use
                    arrival[which, base, b, i, s] = now + delay[b, i, s]
                    row = _row(k, base, use, ring)
                    q = pending[row, b, i, s]
                    if q >= 0:
                        crowd[row, b, i, s] += 1
                    if k > q:
                        pending[row, b, i, s] = k


@_jit
def send(k: int, now: float, fields: tuple, history: np.ndarray, delivered: np.ndarray, after: np.ndarray,
         delay: np.ndarray, box: tuple, leader_delivered: np.ndarray, leader_after: np.ndarray,
         leader_delay: np.ndarray, leader_box: tuple) -> None:  # pragma: no cover
    """The messages of tick ``k``: the followers' values (``fields``: one ``(B, N, dim)`` array per field) into
    their ``history``, and the copies of both kinds of links posted (:func:`post`)."""
    row = k % history.shape[0]
    for f in range(len(fields)):
        q = fields[f]
        for b in range(q.shape[0]):
            for n in range(q.shape[1]):
                for d in range(q.shape[2]):
                    history[row, b, n, f, d] = q[b, n, d]
    post(k, now, delivered, after, delay, box, 0)
    post(k, now, leader_delivered, leader_after, leader_delay, leader_box, 0)


@_jit
def record(j: int, signals: tuple, out: np.ndarray, alive: np.ndarray) -> None:  # pragma: no cover
    """Row ``j`` of the recorded signals ``out`` ``(signals, rows, B, N, dim)``: NaN for a follower no longer
    ``alive`` ``(B, N)`` (its records end)."""
    for g in range(len(signals)):
        q = signals[g]
        for b in range(q.shape[0]):
            for n in range(q.shape[1]):
                for d in range(q.shape[2]):
                    out[g, j, b, n, d] = q[b, n, d] if alive[b, n] else np.nan


@_jit
def neighbour_sums(fields: tuple, values: np.ndarray, heard: np.ndarray,
                   weight: np.ndarray) -> np.ndarray:  # pragma: no cover
    """``sum_j a_ij (q_i - q_j)`` over the neighbours heard, per field: ``(F, B, N, dim)``; ``fields`` holds
    each ``q_i`` ``(B, N, dim)``, ``values`` the neighbours' ``q_j``."""
    n_f = len(fields)
    n_b, n_i, n_s = heard.shape
    dim = values.shape[4]
    out = np.empty((n_f, n_b, n_i, dim))
    for f in range(n_f):
        q = fields[f]
        for b in range(n_b):
            for i in range(n_i):
                for d in range(dim):
                    acc = 0.0
                    for s in range(n_s):
                        term = weight[i, s] * (q[b, i, d] - values[f, b, i, s, d])
                        acc = acc + (term if heard[b, i, s] else 0.0)
                    out[f, b, i, d] = acc
    return out


def cached(numpy_tick: bool = True) -> bool:
    """Whether the loops were compiled on this machine before (their disk cache exists): else the first batched
    run compiles them (~10-20 s). The compiled tick holds its own copy of the loops and calls only :func:`drain`
    from Python; the numpy tick calls them all (``numpy_tick``). Best effort: False when numba keeps no cache here."""
    if numba is None:
        return True  # nothing to compile
    try:
        return all(os.path.exists(k._cache._cache_file._index_path)
                   for k in ((receive, drain, post, send, record, neighbour_sums) if numpy_tick else (drain,)))
    except AttributeError:  # caching off (no writable location), or numba's internals moved
        return False


def caching() -> bool:
    """Whether numba keeps the compiled loops on disk here (it found a writable cache directory)."""
    if numba is None:
        return False
    from numba.core.caching import NullCache

    return getattr(receive, "_cache", None) is not None and not isinstance(receive._cache, NullCache)
