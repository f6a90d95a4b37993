"""The implicit (proximal) step of the sgn terms (lftrack.agents.core.discrete) does what defines it.

One follower, two neighbours and maybe its leader, their values held over the step (as an agent holds its
mailbox). With ``s`` the sliding variable of eq. ``u0-estimation-first`` / ``u0-estimation-second`` computed
here from the paper's formula, ``q`` the observer state under the switching term (``z`` / ``u0_hat``) and
``s_pred`` the sliding variable the explicit step reaches without the switching term:

- the sign used is the set-valued ``Sgn`` at the *end* of the step: ``q+ = q_pred - h d sigma``,
  ``sigma in Sgn(s(q+))``;
- so when ``|s_pred| <= h d kappa`` the step lands on the sliding surface, ``s(q+) = 0``, and otherwise it is
  the explicit sgn step;
- the adaptive gain integrates ``tau |s|`` at the end point: ``d+ = d + h tau |s(q+)|``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lftrack.agents.core.algorithm import Algorithm, State
from lftrack.agents.core.algorithms import ALGORITHMS
from lftrack.agents.core.discrete import Step, implicit_switching
from lftrack.agents.core.params import Params, Remedy

TOL = 1e-9
value = st.floats(-3.0, 3.0)
weight = st.floats(0.2, 2.0)


def _sliding(alg: Algorithm, s: State, leader: dict, b: float, heard: list, p: Params) -> tuple[Any, State, State]:
    obs = alg.observe(s, leader, b, p)
    nbr = {q: sum(a * (obs[q] - v[q]) for a, v in heard) for q in alg.shared}
    gain = p.l * b if alg.order == 1 else b  # l b_i in u0-estimation-first, b_i in u0-estimation-second
    return nbr["u0_hat"] + gain * (obs["u0_hat"] - leader["u0"]), obs, nbr


@st.composite
def cases(draw: st.DrawFn) -> tuple:
    name = draw(st.sampled_from(["first-order", "second-order"]))
    alg = ALGORITHMS[name]
    p = Params(k1=draw(st.floats(0.5, 2.0)), l=draw(st.floats(0.5, 2.0)), c=draw(st.floats(0.2, 2.0)),
               tau=draw(st.floats(0.1, 3.0)))
    s = {k: np.array([draw(value)]) for k in alg.states}
    s["d"] = np.array([draw(st.floats(0.01, 20.0))])
    heard = [(draw(weight), {q: np.array([draw(value)]) for q in alg.shared}) for _ in range(2)]
    leader = {q: np.array([draw(value)]) for q in ("x0", "u0", "v0")}
    b = draw(st.one_of(st.just(0.0), weight))
    return alg, p, s, heard, leader, b, draw(st.floats(1e-3, 0.3))


def _step(case: tuple) -> dict[str, Any]:
    alg, p, s, heard, leader, b, h = case
    q = "z" if alg.order == 1 else "u0_hat"
    s_now, obs, nbr = _sliding(alg, s, leader, b, heard, p)
    ds, _ = alg.rhs(s, obs, nbr, leader, b, p)
    new = alg.discrete_step(s, obs, nbr, leader, b, p, Step(h, sum(a for a, _ in heard)), ds)  # type: ignore[misc]
    s_new = _sliding(alg, new, leader, b, heard, p)[0]
    no_switch, _ = alg.rhs({**s, "d": np.zeros(1)}, obs, nbr, leader, b, p)
    q_pred = s[q] + h * no_switch[q]
    s_pred = _sliding(alg, {**s, q: q_pred}, leader, b, heard, p)[0]
    bumped = _sliding(alg, {**s, q: s[q] + 1.0}, leader, b, heard, p)[0]
    kappa = float(bumped[0] - s_now[0])  # d s / d q, from the paper's formula
    return {"alg": alg, "p": p, "s": s, "h": h, "q": q, "new": new, "s_now": s_now, "s_new": s_new,
            "s_pred": s_pred, "q_pred": q_pred, "kappa": kappa, "explicit": {k: v + h * ds[k] for k, v in s.items()},
            "width": h * s["d"] * kappa}


@settings(max_examples=400, deadline=None)
@given(cases())
def test_the_sign_is_taken_at_the_end_of_the_step(case: tuple) -> None:
    r = _step(case)
    sigma = (r["q_pred"] - r["new"][r["q"]]) / (r["h"] * r["s"]["d"])
    assert np.all(np.abs(sigma) <= 1 + TOL)
    off = np.abs(r["s_new"]) > TOL
    np.testing.assert_allclose(sigma[off], np.sign(r["s_new"][off]), rtol=0, atol=1e-7)
    np.testing.assert_allclose(r["new"]["d"], r["s"]["d"] + r["h"] * r["p"].tau * np.abs(r["s_new"]),
                               rtol=0, atol=TOL)  # adaptive-gain at the end point


@settings(max_examples=400, deadline=None)
@given(cases())
def test_lands_on_the_surface_when_the_width_allows_else_is_the_explicit_step(case: tuple) -> None:
    r = _step(case)
    s_pred, width = float(r["s_pred"][0]), float(r["width"][0])
    assume(abs(abs(s_pred) - width) > 1e-6 * (1 + width))
    if abs(s_pred) < width:
        assert abs(float(r["s_new"][0])) <= TOL
    else:
        np.testing.assert_allclose(r["s_new"], s_pred - width * np.sign(s_pred), rtol=0, atol=TOL)
        if np.sign(s_pred) == np.sign(float(r["s_now"][0])):  # same side: the explicit sgn step, exactly
            for k in ("x", r["q"], "x0_hat"):
                np.testing.assert_allclose(r["new"][k], r["explicit"][k], rtol=0, atol=TOL)


@pytest.mark.parametrize("name", ["first-order", "second-order"])
def test_every_other_state_takes_the_explicit_step(name: str) -> None:
    alg = ALGORITHMS[name]
    rng = np.random.default_rng(3)
    p = Params()
    s = {k: rng.normal(size=2) for k in alg.states}
    heard = [(1.0, {q: rng.normal(size=2) for q in alg.shared})]
    leader = {q: rng.normal(size=2) for q in ("x0", "u0", "v0")}
    _, obs, nbr = _sliding(alg, s, leader, 1.0, heard, p)
    ds, _ = alg.rhs(s, obs, nbr, leader, 1.0, p)
    new = alg.discrete_step(s, obs, nbr, leader, 1.0, p, Step(0.01, 1.0), ds)  # type: ignore[misc]
    for k in set(alg.states) - {"z" if alg.order == 1 else "u0_hat", "d"}:
        np.testing.assert_array_equal(new[k], s[k] + 0.01 * ds[k])


def test_boundary_layer_is_solved_at_the_end_point_too() -> None:
    p = Params(remedy=Remedy("boundary_layer", width=0.05))
    s_pred = np.linspace(-1.0, 1.0, 41)
    d, h, kappa = np.full_like(s_pred, 2.0), 0.01, 3.0
    sigma, s_end = implicit_switching(s_pred, np.zeros_like(s_pred), kappa, d, h, p)
    np.testing.assert_allclose(sigma, np.clip(s_end / 0.05, -1, 1), rtol=0, atol=1e-12)  # sat at the end point
    np.testing.assert_allclose(s_end, s_pred - h * d * kappa * sigma, rtol=0, atol=1e-12)


def test_no_width_is_the_explicit_sign() -> None:
    sigma, s_end = implicit_switching(np.array([0.3, -0.2, 0.0]), np.zeros(3), 0.0, np.ones(3), 0.01, Params())
    np.testing.assert_array_equal(sigma, [1.0, -1.0, 0.0])
    np.testing.assert_array_equal(s_end, [0.3, -0.2, 0.0])
