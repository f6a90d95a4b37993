"""A plug-in's algebra traced into scalar code, so that the batched engine can compile its whole tick.

The plug-ins' functions (``observe``, ``rhs``, ``discrete_step``, ``rebase``) are written once, on numpy
arrays. Called on :class:`Sym` values instead of arrays, they record what they compute: a graph of elementwise
operations, which :func:`emit` writes out as straight-line scalar code for one element ``(run, follower,
component)``. Only operations that numpy and scalar code round alike are traced: ``+ - * /``, negation,
``x**2`` (numpy squares), ``abs``, ``sign``, ``minimum``, ``maximum``, ``clip``, ``sqrt``, comparisons and
``where``; the emitted helpers repeat numpy's scalar loops (NaN propagation included), so the compiled tick
equals numpy's, value for value. Anything else (a reduction, indexing, a branch on a traced value, another numpy
function) raises :class:`NotTraceable`, and the engine keeps the numpy tick for that algorithm.

Parameters are traced as values known at trace time: an operation on parameters only is done then, with the
plug-in's own arithmetic on the concrete values (``p.l**2`` is Python's power, as in the numpy tick), and its
result becomes an input of the compiled code (:attr:`Trace.scalars`, :attr:`Trace.per_follower`), so that
other gains reuse the compiled code.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["HELPERS", "NotTraceable", "Sym", "Trace", "emit"]


class NotTraceable(TypeError):
    """The plug-in does something the tracer cannot turn into elementwise scalar code."""


_BINARY = {"+": operator.add, "-": operator.sub, "*": operator.mul, "/": operator.truediv,
           "<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge, "==": operator.eq,
           "!=": operator.ne, "&": operator.and_, "|": operator.or_, "min": np.minimum, "max": np.maximum}
_UNARY = {"neg": operator.neg, "abs": np.abs, "sign": np.sign, "sqrt": np.sqrt, "sq": np.square,
          "not": np.logical_not, "invert": operator.invert}
_UFUNCS = {np.add: "+", np.subtract: "-", np.multiply: "*", np.true_divide: "/", np.less: "<",
           np.less_equal: "<=", np.greater: ">", np.greater_equal: ">=", np.equal: "==", np.not_equal: "!=",
           np.logical_and: "&", np.logical_or: "|", np.minimum: "min", np.maximum: "max", np.negative: "neg",
           np.absolute: "abs", np.sign: "sign", np.sqrt: "sqrt", np.square: "sq", np.logical_not: "not"}
_BOOL = {"<", "<=", ">", ">=", "==", "!=", "&", "|", "not", "invert"}
_LOGIC = {"&", "|", "not", "invert"}  # on booleans only (numpy's bitwise / logical rules differ on numbers)
_ARITHMETIC = {"+", "-", "*", "/", "neg", "abs", "sign", "sqrt", "sq", "min", "max", "clip"}


class Sym:
    """A traced value: an input (``leaf``), a value known at trace time (``known``: a number, or an ``(N, 1)``
    array of per-follower values), or an operation on other Syms."""

    __slots__ = ("args", "known", "op")

    def __init__(self, op: str, args: tuple[Any, ...] = (), known: Any = None) -> None:
        self.op, self.args, self.known = op, args, known

    @property
    def is_known(self) -> bool:
        return self.op == "known"

    @property
    def is_bool(self) -> bool:
        return self.op in _BOOL or (self.op == "where" and self.args[1].is_bool and self.args[2].is_bool)

    # arithmetic -----------------------------------------------------------------------------------------
    def __add__(self, o: Any) -> Sym: return _apply("+", self, o)
    def __radd__(self, o: Any) -> Sym: return _apply("+", o, self)
    def __sub__(self, o: Any) -> Sym: return _apply("-", self, o)
    def __rsub__(self, o: Any) -> Sym: return _apply("-", o, self)
    def __mul__(self, o: Any) -> Sym: return _apply("*", self, o)
    def __rmul__(self, o: Any) -> Sym: return _apply("*", o, self)
    def __truediv__(self, o: Any) -> Sym: return _apply("/", self, o)
    def __rtruediv__(self, o: Any) -> Sym: return _apply("/", o, self)
    def __lt__(self, o: Any) -> Sym: return _apply("<", self, o)
    def __le__(self, o: Any) -> Sym: return _apply("<=", self, o)
    def __gt__(self, o: Any) -> Sym: return _apply(">", self, o)
    def __ge__(self, o: Any) -> Sym: return _apply(">=", self, o)
    def __eq__(self, o: Any) -> Sym: return _apply("==", self, o)  # type: ignore[override]
    def __ne__(self, o: Any) -> Sym: return _apply("!=", self, o)  # type: ignore[override]
    def __and__(self, o: Any) -> Sym: return _apply("&", self, o)
    def __rand__(self, o: Any) -> Sym: return _apply("&", o, self)
    def __or__(self, o: Any) -> Sym: return _apply("|", self, o)
    def __ror__(self, o: Any) -> Sym: return _apply("|", o, self)
    def __invert__(self) -> Sym: return _apply("invert", self)
    def __neg__(self) -> Sym: return _apply("neg", self)
    def __pos__(self) -> Sym: return self
    def __abs__(self) -> Sym: return _apply("abs", self)

    def __pow__(self, o: Any) -> Sym:
        if self.is_known:
            return _known(self.known ** _known_value(o))
        if isinstance(o, (int, float)) and not isinstance(o, bool) and o == 2:
            return _apply("sq", self)  # numpy's x**2 is square: x * x
        raise NotTraceable(f"power {o!r} of a traced value (only x**2 is traced)")

    def __rpow__(self, o: Any) -> Sym:
        if self.is_known:
            return _known(_known_value(o) ** self.known)
        raise NotTraceable("a power with a traced exponent")

    __hash__ = object.__hash__

    def __bool__(self) -> bool:
        if self.is_known:  # a branch on the gains: fixed for the run (the code of each branch is its own)
            return bool(self.known)
        raise NotTraceable("a branch (if / and / or) on a traced value")

    def __float__(self) -> float:
        raise NotTraceable("float() of a traced value")

    def __array__(self, *args: Any, **kwargs: Any) -> np.ndarray:
        raise NotTraceable("a traced value used as a numpy array")

    def __getattr__(self, name: str) -> Any:  # only for what a Sym does not have
        if name.startswith("__"):
            raise AttributeError(name)  # numpy's protocol lookups (__array_interface__, ...) must see it absent
        raise NotTraceable(f".{name} of a traced value (array methods and reductions are not traced)")

    def __getitem__(self, key: Any) -> Sym:
        raise NotTraceable("indexing a traced value (the tick is traced element by element)")

    def __array_ufunc__(self, ufunc: np.ufunc, method: str, *inputs: Any, **kwargs: Any) -> Any:
        op = _UFUNCS.get(ufunc)
        if method != "__call__" or kwargs or op is None:
            raise NotTraceable(f"numpy.{ufunc.__name__} ({method}) is not traced")
        return _apply(op, *inputs)

    def __array_function__(self, func: Callable[..., Any], types: Any, args: tuple[Any, ...],
                           kwargs: Mapping[str, Any]) -> Any:
        if func is np.where and len(args) == 3 and not kwargs:
            return _where(*args)
        if func is np.clip and len(args) == 3 and not kwargs:
            return _apply("clip", *args)
        raise NotTraceable(f"numpy.{func.__name__} is not traced")


def _known(value: Any) -> Sym:
    return Sym("known", known=value)


def _known_value(x: Any) -> Any:
    if isinstance(x, Sym):
        if not x.is_known:
            raise NotTraceable("an exponent that is traced")
        return x.known
    return x


def _lift(x: Any) -> Sym:
    if isinstance(x, Sym):
        return x
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise NotTraceable(f"a {type(x).__name__} mixed with traced values (numbers only)")
    return _known(x)


def _apply(op: str, *xs: Any) -> Sym:
    args = tuple(_lift(x) for x in xs)
    if all(a.is_known for a in args):  # parameters only: done now, with the plug-in's own arithmetic
        if op == "clip":
            return _known(np.clip(*(a.known for a in args)))
        fn = _BINARY.get(op) or _UNARY[op]
        return _known(fn(*(a.known for a in args)))
    if op in _ARITHMETIC and any(a.is_bool for a in args if not a.is_known):
        raise NotTraceable(f"arithmetic ({op}) on a traced boolean (numpy's bool rules are not traced)")
    if op in _LOGIC and not all(a.is_bool or (a.is_known and isinstance(a.known, (bool, np.bool_)))
                                for a in args):
        raise NotTraceable(f"{op} of a traced number (only of booleans)")
    return Sym(op, args)


def _where(cond: Any, a: Any, b: Any) -> Sym:
    c = _lift(cond)
    if c.is_known or not c.is_bool:
        raise NotTraceable("numpy.where on a condition that is not a traced boolean")
    return Sym("where", (c, _lift(a), _lift(b)))


HELPERS = '''
@_jit
def _sign(x):  # numpy's sign: 0 at 0, NaN at NaN
    return 1.0 if x > 0 else (-1.0 if x < 0 else (0.0 if x == 0 else x))


@_jit
def _min(a, b):  # numpy's minimum: NaN propagates, the second operand on a tie (+0 / -0)
    return a if (a < b or a != a) else b


@_jit
def _max(a, b):  # numpy's maximum: NaN propagates, the second operand on a tie
    return a if (a > b or a != a) else b


@_jit
def _clip(x, lo, hi):  # numpy's clip with number bounds: x on a tie with one, NaN propagates, hi if lo > hi
    m = x if (x != x or x >= lo) else lo
    return m if (m != m or m <= hi) else hi
'''

_INFIX = {"+", "-", "*", "/", "<", "<=", ">", ">=", "==", "!="}
_CALL = {"abs": "abs", "sign": "_sign", "sqrt": "np.sqrt", "min": "_min", "max": "_max", "clip": "_clip"}


@dataclass
class Trace:
    """The scalar code of traced outputs, and the values known at trace time its inputs ``pv[j]`` (numbers) and
    ``pf[j, e]`` (per follower, at element ``e``) hold."""

    scalars: list[float] = field(default_factory=list)
    per_follower: list[np.ndarray] = field(default_factory=list)  # each (N,)
    _slot: dict[int, tuple[Sym, str]] = field(default_factory=dict)  # by id, the Sym kept (its id stays its own)

    def known(self, s: Sym) -> str:
        """The code reading a value known at trace time."""
        if id(s) in self._slot:
            return self._slot[id(s)][1]
        v = s.known
        if isinstance(v, np.ndarray) and v.size > 1:
            code = f"pf[{len(self.per_follower)}, e]"
            self.per_follower.append(np.asarray(v, dtype=float).ravel())
        else:
            v = np.asarray(v).ravel()[0] if isinstance(v, np.ndarray) else v
            if isinstance(v, (bool, np.bool_)):
                code = "True" if v else "False"
            elif isinstance(v, (int, np.integer)) and abs(v) < 2**53:
                code = f"{float(v)!r}"  # an int of the plug-in's code: numpy takes it as that float64
            else:
                code = f"pv[{len(self.scalars)}]"
                self.scalars.append(float(v))
        self._slot[id(s)] = (s, code)
        return code


def emit(outputs: Iterable[tuple[str, Sym]], leaves: Mapping[int, str], trace: Trace,
         indent: str, prefix: str) -> list[str]:
    """Lines computing each ``(target, sym)`` of ``outputs`` into the code ``target`` (assigned after every
    value is computed, so a target may also be read as a leaf). ``leaves`` maps ``id(leaf)`` to the code that
    reads it; temporaries are named ``prefix0``, ``prefix1``, …"""
    lines: list[str] = []
    names: dict[int, tuple[Sym, str]] = {}  # by id, the Sym kept: a temporary's id is not reused meanwhile

    def code(s: Sym) -> str:
        if id(s) in names:
            return names[id(s)][1]
        if s.op == "leaf":
            if id(s) not in leaves:
                raise NotTraceable(f"an input of another phase of the tick ({s.args[0]}) is read here")
            return leaves[id(s)]
        if s.op == "known":
            return trace.known(s)
        args = [code(a) for a in s.args]
        if s.op in _INFIX:
            expr = f"{args[0]} {s.op} {args[1]}"
        elif s.op in ("&", "|"):
            expr = f"{args[0]} {'and' if s.op == '&' else 'or'} {args[1]}"
        elif s.op in ("not", "invert"):
            expr = f"not {args[0]}"
        elif s.op == "neg":
            expr = f"-{args[0]}"
        elif s.op == "sq":
            expr = f"{args[0]} * {args[0]}"
        elif s.op == "where":
            expr = f"{args[1]} if {args[0]} else {args[2]}"
        elif s.op == "clip" and not all(a.is_known and np.ndim(a.known) == 0 for a in s.args[1:]):
            expr = f"_min(_max({args[0]}, {args[1]}), {args[2]})"  # numpy's clip with array bounds: min(max())
        else:
            expr = f"{_CALL[s.op]}({', '.join(args)})"
        name = f"{prefix}{len(names)}"
        names[id(s)] = (s, name)
        lines.append(f"{indent}{name} = {expr}")
        return name

    stores = []
    for target, sym in outputs:
        s = _lift(sym) if not isinstance(sym, Sym) else sym
        if s.is_bool:
            raise NotTraceable(f"{target} is a boolean, not a value")
        stores.append(f"{indent}{target} = {code(s)}")
    return lines + stores
