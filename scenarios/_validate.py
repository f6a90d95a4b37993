"""Small typed readers over a TOML table that raise :class:`ScenarioError` naming file, key and expectation.

A table the schema declares (:mod:`lftrack.scenarios._schema`) is *tracked*: :meth:`Table.get` reads a key with the
type, limits and default declared there, :meth:`Table.refuse_unknown` allows exactly the declared keys, and reading
an undeclared key, or one with another default than the declared one, raises
:class:`~lftrack.scenarios._schema.SchemaError` (a bug in lftrack, not in the file). :func:`record_reads` collects
the paths read, so a test can show that every declared key is read by the loader.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import numpy as np

from lftrack.scenarios import _schema
from lftrack.scenarios._schema import REQUIRED, SchemaError

__all__ = ["MAX_DEPTH", "ScenarioError", "Table", "check_depth", "is_integer", "record_reads"]

_UNSET: Any = object()
_RECORDERS: list[set[str]] = []


@contextmanager
def record_reads() -> Iterator[set[str]]:
    """Collect the (normalised) paths of every key read from tracked tables inside the ``with`` block."""
    paths: set[str] = set()
    _RECORDERS.append(paths)
    try:
        yield paths
    finally:
        _RECORDERS.remove(paths)


class ScenarioError(ValueError):
    """A scenario file is wrong: the message names the file, the key and what is expected."""

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source, self.key = source, key
        super().__init__(f"{source}: {key}: {message}")


class Table:
    """A view on one TOML table that tracks which keys were read, so unknown keys can be refused."""

    def __init__(self, source: str, data: Any, path: str = "") -> None:
        self.source, self.path = source, path
        if not isinstance(data, Mapping):
            raise self.error("", f"expected a table, got {type(data).__name__}")
        self.data = data
        self.tracked = _schema.is_table(path)

    def _declared(self, name: str) -> _schema.Key | None:
        """The schema's key ``name`` of a tracked table (recorded as read); ``None`` in an untracked one."""
        if not self.tracked:
            return None
        key = _schema.lookup(self.key(name))
        if key is None:
            raise SchemaError(f"{self.key(name)} is not declared in lftrack.scenarios._schema; declare it there")
        for paths in _RECORDERS:
            paths.add(key.path)
        return key

    def default(self, name: str) -> Any:
        """The declared default of ``name`` (``None`` when it has none or is required)."""
        key = self._declared(name)
        return None if key is None or key.default is REQUIRED else key.default

    def get(self, name: str, *, required: bool | None = None, default: Any = _UNSET) -> Any:
        """Read the scalar ``name`` as the schema declares it; ``None`` if it is optional, absent and has no default.

        ``required`` and ``default`` override the declaration where it depends on other keys (``graph.followers``
        is required with ``edges``; ``name`` defaults to the file name).
        """
        key = self._declared(name)
        if key is None or key.kind not in _schema.SCALARS:
            raise SchemaError(f"{self.key(name)}: Table.get reads declared scalars {_schema.SCALARS}, not "
                              f"{None if key is None else key.kind!r}")
        value = key.default if default is _UNSET else default
        needed = (value is REQUIRED) if required is None else required
        value = None if value is REQUIRED else value
        if not needed and value is None and name not in self.data:
            return None
        if key.kind == "string":
            return self.string(name, value, choices=key.choices, required=needed)
        if key.kind == "integer":
            return self.integer(name, value, minimum=None if key.minimum is None else int(key.minimum),
                                required=needed)
        if key.kind == "bool":
            return self.boolean(name, value, required=needed)
        return self.number(name, value, minimum=key.minimum, positive=key.positive, required=needed)

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> ScenarioError:
        where = self.key(name) if name else (self.path or "<top level>")
        return ScenarioError(self.source, where, message)

    def has(self, name: str) -> bool:
        self._declared(name)
        return name in self.data

    def table(self, name: str, *, required: bool = False) -> Table:
        self._declared(name)
        if name not in self.data:
            if required:
                raise self.error(name, "missing table")
            return Table(self.source, {}, self.key(name))
        return Table(self.source, self.data[name], self.key(name))

    def raw(self, name: str, default: Any = None, *, required: bool = False) -> Any:
        key = self._declared(name)
        if (key is not None and default is not None and key.default is not None and key.default is not REQUIRED
                and key.default_doc is None and not _same(default, key.default)):
            raise SchemaError(f"{self.key(name)}: read with default {default!r}, declared {key.default!r}")
        if name not in self.data:
            if required:
                raise self.error(name, "missing")
            return default
        return self.data[name]

    def string(self, name: str, default: str | None = None, *, choices: Any = None,
               required: bool = False) -> str:
        value = self.raw(name, default, required=required)
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(name, f"expected one of {sorted(choices)}, got {value!r}")
        return value

    def number(self, name: str, default: float | None = None, *, minimum: float | None = None,
               positive: bool = False, required: bool = False) -> float:
        value = self.raw(name, default, required=required)
        if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
            raise self.error(name, f"expected a finite number, got {value!r}")
        if positive and not value > 0:
            raise self.error(name, f"expected a number > 0, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(name, f"expected a number >= {minimum}, got {value!r}")
        return float(value)

    def integer(self, name: str, default: int | None = None, *, minimum: int | None = None,
                required: bool = False) -> int:
        value = self.raw(name, default, required=required)
        if not is_integer(value):
            raise self.error(name, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(name, f"expected an integer >= {minimum}, got {value!r}")
        return value

    def numbers(self, name: str, *, length: int | None = None, minimum: float | None = None,
                required: bool = False, default: Any = None) -> np.ndarray:
        value = self.raw(name, default, required=required)
        if _has_bool(value):
            raise self.error(name, f"expected a list of numbers, got {value!r} (true/false are not numbers)")
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise self.error(name, f"expected a list of numbers, got {value!r}") from None
        if arr.ndim == 0 or not np.all(np.isfinite(arr)):
            raise self.error(name, f"expected a list of finite numbers, got {value!r}")
        if length is not None and arr.shape[0] != length:
            raise self.error(name, f"expected {length} entries, got {arr.shape[0]}")
        if minimum is not None and np.any(arr < minimum):
            raise self.error(name, f"every entry must be >= {minimum}, got {value!r}")
        return arr

    def indices(self, name: str, n: int, *, default: Any = None, what: str = "follower") -> list[int]:
        """A non-empty list of 1-based ``what`` numbers in ``1..n`` (integers, not booleans), returned 0-based."""
        value = self.raw(name, default)
        if not isinstance(value, list) or not value:
            raise self.error(name, f"expected a non-empty list of {what} numbers 1..{n}, got {value!r}")
        for v in value:
            if not is_integer(v) or not 1 <= v <= n:
                raise self.error(name, f"expected {what} numbers 1..{n} (1-based integers), got {v!r} in {value!r}")
        return [v - 1 for v in value]

    def boolean(self, name: str, default: bool | None = None, *, required: bool = False) -> bool:
        value = self.raw(name, default, required=required)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {value!r}")
        return value

    def refuse_unknown(self, allowed: Iterable[str] | None = None, *, extra: Iterable[str] = ()) -> None:
        """Refuse keys not in ``allowed`` (default: the keys the schema declares for this table) nor ``extra``."""
        if allowed is None:
            allowed = {k.name for k in _schema.children(self.path) if k.name != "*"}
        allowed = set(allowed) | set(extra)
        unknown = sorted(set(self.data) - allowed)
        if unknown:
            raise self.error(unknown[0], f"unknown key; allowed here: {sorted(allowed)}")


def is_integer(value: Any) -> bool:
    """``value`` is an int and not a bool (``True`` is an int in Python; 1.0 and "1" are not integers here)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _has_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return True
    return isinstance(value, list) and any(_has_bool(v) for v in value)


MAX_DEPTH = 16
"""Tables and lists nest at most this deep in a scenario file (the deepest declared key needs 5)."""


def check_depth(source: str, data: Any) -> None:
    """Refuse nesting deeper than :data:`MAX_DEPTH`, naming the key where it goes too deep (iterative: no recursion)."""
    stack: list[tuple[Any, str, int]] = [(data, "", 0)]
    while stack:
        value, path, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ScenarioError(source, path or "<top level>", f"nested more than {MAX_DEPTH} levels deep; "
                                "no scenario key needs that (see docs/scenarios.md)")
        if isinstance(value, Mapping):
            stack.extend((v, f"{path}.{k}" if path else str(k), depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((v, f"{path}[{i}]", depth + 1) for i, v in enumerate(value))


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(np.array_equal(np.asarray(a), np.asarray(b)))
    except (TypeError, ValueError):
        return a == b
