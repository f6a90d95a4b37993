"""Small typed readers over a TOML table that raise :class:`ScenarioError` naming file, key and expectation."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["ScenarioError", "Table"]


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

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> ScenarioError:
        where = self.key(name) if name else (self.path or "<top level>")
        return ScenarioError(self.source, where, message)

    def has(self, name: str) -> bool:
        return name in self.data

    def table(self, name: str, *, required: bool = False) -> Table:
        if name not in self.data:
            if required:
                raise self.error(name, "missing table")
            return Table(self.source, {}, self.key(name))
        return Table(self.source, self.data[name], self.key(name))

    def raw(self, name: str, default: Any = None, *, required: bool = False) -> Any:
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
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(name, f"expected an integer >= {minimum}, got {value!r}")
        return value

    def numbers(self, name: str, *, length: int | None = None, minimum: float | None = None,
                required: bool = False, default: Any = None) -> np.ndarray:
        value = self.raw(name, default, required=required)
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

    def refuse_unknown(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.data) - allowed)
        if unknown:
            raise self.error(unknown[0], f"unknown key; allowed here: {sorted(allowed)}")
