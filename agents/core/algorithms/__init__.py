"""The algorithm registry: the built-ins of this package, entry points, and ``module:ATTR`` references.

An algorithm is named in a scenario (``algorithm = "first-order"``) by

- a built-in name: every public module of this package lists its algorithms in ``ALGORITHMS``;
- an entry-point name in the group ``lftrack.algorithms`` (``my-law = "my_package.laws:MY_LAW"`` under
  ``[project.entry-points."lftrack.algorithms"]`` of the third party's ``pyproject.toml``);
- a reference ``"my_package.laws:MY_LAW"``: the module is imported and ``MY_LAW`` must be an
  :class:`~lftrack.agents.core.algorithm.Algorithm`.

Naming a module imports it: a scenario that names one is code, trust it as such.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Mapping
from functools import cache
from importlib.metadata import entry_points
from types import MappingProxyType

from lftrack.agents.core.algorithm import Algorithm, AlgorithmError, NeighbourEntry, State

__all__ = ["ALGORITHMS", "Algorithm", "AlgorithmError", "NeighbourEntry", "State", "available", "get_algorithm",
           "reference_of"]

ENTRY_POINT_GROUP = "lftrack.algorithms"


@cache
def _builtins() -> Mapping[str, Algorithm]:
    found: dict[str, Algorithm] = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        for alg in getattr(module, "ALGORITHMS", ()):
            if alg.name in found:
                raise AlgorithmError(f"two built-in algorithms are named {alg.name!r}")
            found[alg.name] = alg
    return MappingProxyType(dict(sorted(found.items())))


def _entry_points() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available() -> dict[str, str]:
    """Every algorithm name that can be used without a ``module:ATTR`` reference, with where it comes from."""
    out = {name: f"built-in: {alg.summary}" for name, alg in _builtins().items()}
    out.update({name: f"entry point: {value}" for name, value in _entry_points().items() if name not in out})
    return out


def _import(ref: str, what: str) -> Algorithm:
    module_name, _, attr = ref.partition(":")
    if not module_name or not attr:
        raise AlgorithmError(f"{what}: expected 'package.module:NAME', got {ref!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise AlgorithmError(f"{what}: cannot import module {module_name!r} ({exc}); is it installed or on "
                             "PYTHONPATH for every agent process?") from None
    alg = getattr(module, attr, None)
    if not isinstance(alg, Algorithm):
        raise AlgorithmError(f"{what}: {module_name}.{attr} is {type(alg).__name__}, not an lftrack Algorithm")
    return alg


def get_algorithm(name: str) -> Algorithm:
    """The algorithm a scenario names (see the module docstring); the error lists the choices."""
    builtins = _builtins()
    if name in builtins:
        return builtins[name]
    if ":" in name:
        return _import(name, f"algorithm {name!r}")
    eps = _entry_points()
    if name in eps:
        return _import(eps[name], f"algorithm {name!r} (entry point {ENTRY_POINT_GROUP})")
    raise AlgorithmError(f"unknown algorithm {name!r}: expected one of {sorted(available())}, or a reference "
                         "'package.module:NAME'")


def reference_of(alg: Algorithm) -> str:
    """How another process finds ``alg`` again: its built-in name or ``module:ATTR``."""
    if _builtins().get(alg.name) is alg:
        return alg.name
    module = importlib.import_module(alg.rhs.__module__)
    for attr, value in vars(module).items():
        if value is alg:
            return f"{module.__name__}:{attr}"
    raise AlgorithmError(f"algorithm {alg.name!r} is not a module-level name of {module.__name__}; define it at "
                         "module level so agent processes can import it")


class _Builtins(Mapping[str, Algorithm]):
    """``ALGORITHMS``: the built-ins by name (imported on first use)."""

    def __getitem__(self, name: str) -> Algorithm:
        return _builtins()[name]

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(_builtins())

    def __len__(self) -> int:
        return len(_builtins())


ALGORITHMS: Mapping[str, Algorithm] = _Builtins()
