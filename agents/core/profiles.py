"""Leader input profiles ``u0(t)``: declarative, pure, vectorized over time.

Every profile gives ``value(t)`` and its time derivative ``rate(t)`` (the paper's ``du0/dt``, whose
bound ``w`` Assumption ``u0-constraint`` needs). Profiles are built from plain dictionaries such as
``{"kind": "sine", "amplitude": 1.0, "frequency": 0.1}``; nothing is ever evaluated as code.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, is_dataclass
from importlib.metadata import entry_points
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "PROFILE_KINDS",
    "Chirp",
    "Constant",
    "FadingSine",
    "Profile",
    "ProfileError",
    "Ramp",
    "Sine",
    "Step",
    "Sum",
    "profile_class",
    "profile_from_spec",
    "profile_to_spec",
]

ArrayLike = float | np.ndarray


class ProfileError(ValueError):
    """A profile description is malformed."""


@dataclass(frozen=True)
class Profile:
    """Base class: ``value(t)`` and ``rate(t)`` accept scalars or arrays of times."""

    kind: ClassVar[str] = ""

    def value(self, t: ArrayLike) -> np.ndarray:
        raise NotImplementedError

    def rate(self, t: ArrayLike) -> np.ndarray:
        raise NotImplementedError


@dataclass(frozen=True)
class Constant(Profile):
    """``u0 = value``."""

    kind: ClassVar[str] = "constant"
    value_: float = 0.0

    def value(self, t: ArrayLike) -> np.ndarray:
        return np.full_like(np.asarray(t, dtype=float), self.value_)

    def rate(self, t: ArrayLike) -> np.ndarray:
        return np.zeros_like(np.asarray(t, dtype=float))


@dataclass(frozen=True)
class Sine(Profile):
    """``u0 = offset + amplitude sin(2 pi frequency t + phase)`` (the paper: amplitude 1, frequency 0.1)."""

    kind: ClassVar[str] = "sine"
    amplitude: float = 1.0
    frequency: float = 0.1
    phase: float = 0.0
    offset: float = 0.0

    def value(self, t: ArrayLike) -> np.ndarray:
        w = 2 * np.pi * self.frequency
        return self.offset + self.amplitude * np.sin(w * np.asarray(t, dtype=float) + self.phase)

    def rate(self, t: ArrayLike) -> np.ndarray:
        w = 2 * np.pi * self.frequency
        return self.amplitude * w * np.cos(w * np.asarray(t, dtype=float) + self.phase)


@dataclass(frozen=True)
class Step(Profile):
    """``u0 = before`` for ``t < time``, ``after`` from then on (not C1: violates the assumption)."""

    kind: ClassVar[str] = "step"
    time: float = 0.0
    before: float = 0.0
    after: float = 1.0

    def value(self, t: ArrayLike) -> np.ndarray:
        return np.where(np.asarray(t, dtype=float) < self.time, self.before, self.after).astype(float)

    def rate(self, t: ArrayLike) -> np.ndarray:
        return np.zeros_like(np.asarray(t, dtype=float))


@dataclass(frozen=True)
class Ramp(Profile):
    """``u0 = offset + slope max(0, t - start)``."""

    kind: ClassVar[str] = "ramp"
    slope: float = 1.0
    start: float = 0.0
    offset: float = 0.0

    def value(self, t: ArrayLike) -> np.ndarray:
        return self.offset + self.slope * np.maximum(0.0, np.asarray(t, dtype=float) - self.start)

    def rate(self, t: ArrayLike) -> np.ndarray:
        return np.where(np.asarray(t, dtype=float) >= self.start, self.slope, 0.0).astype(float)


@dataclass(frozen=True)
class FadingSine(Profile):
    """``u0 = offset + amplitude exp(-decay t) sin(2 pi frequency t + phase)``.

    ``du0/dt -> 0`` as ``t -> inf``: the case of the Corollary (simplified input observer).
    """

    kind: ClassVar[str] = "fading_sine"
    amplitude: float = 1.0
    frequency: float = 0.1
    decay: float = 0.1
    phase: float = 0.0
    offset: float = 0.0

    def value(self, t: ArrayLike) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        w = 2 * np.pi * self.frequency
        return self.offset + self.amplitude * np.exp(-self.decay * t) * np.sin(w * t + self.phase)

    def rate(self, t: ArrayLike) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        w = 2 * np.pi * self.frequency
        env = self.amplitude * np.exp(-self.decay * t)
        return env * (w * np.cos(w * t + self.phase) - self.decay * np.sin(w * t + self.phase))


@dataclass(frozen=True)
class Chirp(Profile):
    """``u0 = amplitude sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T)))``: linear sweep f0 -> f1 over T s."""

    kind: ClassVar[str] = "chirp"
    amplitude: float = 1.0
    f0: float = 0.05
    f1: float = 0.5
    duration: float = 60.0

    def _phase(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = (self.f1 - self.f0) / self.duration
        return 2 * np.pi * (self.f0 * t + 0.5 * k * t**2), 2 * np.pi * (self.f0 + k * t)

    def value(self, t: ArrayLike) -> np.ndarray:
        phase, _ = self._phase(np.asarray(t, dtype=float))
        return self.amplitude * np.sin(phase)

    def rate(self, t: ArrayLike) -> np.ndarray:
        phase, dphase = self._phase(np.asarray(t, dtype=float))
        return self.amplitude * dphase * np.cos(phase)


@dataclass(frozen=True)
class Sum(Profile):
    """The sum of several profiles."""

    kind: ClassVar[str] = "sum"
    terms: tuple[Profile, ...] = ()

    def value(self, t: ArrayLike) -> np.ndarray:
        return sum((p.value(t) for p in self.terms), np.zeros_like(np.asarray(t, dtype=float)))

    def rate(self, t: ArrayLike) -> np.ndarray:
        return sum((p.rate(t) for p in self.terms), np.zeros_like(np.asarray(t, dtype=float)))


PROFILE_KINDS: dict[str, type[Profile]] = {
    cls.kind: cls for cls in (Constant, Sine, Step, Ramp, FadingSine, Chirp, Sum)
}


def _field_names(cls: type[Profile]) -> dict[str, str]:
    """Spec key -> dataclass field (``value`` is stored as ``value_`` to keep the method name)."""
    return {f.name.rstrip("_"): f.name for f in fields(cls)}


PROFILE_ENTRY_POINTS = "lftrack.profiles"


def _import_profile(ref: str, where: str) -> type[Profile]:
    module_name, _, attr = ref.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), attr, None)
    except ImportError as exc:
        raise ProfileError(f"{where}.kind: cannot import module {module_name!r} ({exc})") from None
    if not (isinstance(cls, type) and issubclass(cls, Profile) and is_dataclass(cls)):
        raise ProfileError(f"{where}.kind: {ref} is not a Profile dataclass")
    return cls


def profile_class(kind: Any, where: str = "profile") -> type[Profile]:
    """The class of ``kind``: a built-in kind, an entry point of group ``lftrack.profiles``, or ``module:Class``
    (a frozen :class:`Profile` dataclass with float fields; leader inputs are plug-ins like algorithms)."""
    if isinstance(kind, str) and kind in PROFILE_KINDS:
        return PROFILE_KINDS[kind]
    if isinstance(kind, str) and ":" in kind:
        return _import_profile(kind, where)
    eps = {ep.name: ep.value for ep in entry_points(group=PROFILE_ENTRY_POINTS)}
    if isinstance(kind, str) and kind in eps:
        return _import_profile(eps[kind], where)
    raise ProfileError(f"{where}.kind: expected one of {sorted({*PROFILE_KINDS, *eps})} or 'module:Class', "
                       f"got {kind!r}")


def profile_from_spec(spec: Mapping[str, Any], where: str = "profile") -> Profile:
    """Build a profile from ``{"kind": ..., <parameters>}``; ``where`` names the place for errors."""
    if not isinstance(spec, Mapping):
        raise ProfileError(f"{where}: expected a table with a 'kind' key, got {spec!r}")
    kind = spec.get("kind")
    cls = profile_class(kind, where)
    names = _field_names(cls)
    unknown = sorted(set(spec) - {"kind"} - set(names))
    if unknown:
        raise ProfileError(f"{where}: unknown key(s) {unknown} for kind {kind!r}; allowed: {sorted(names)}")
    if cls is Sum:
        terms = spec.get("terms")
        if not isinstance(terms, Sequence) or isinstance(terms, str) or not terms:
            raise ProfileError(f"{where}.terms: expected a non-empty list of profiles")
        return Sum(terms=tuple(profile_from_spec(s, f"{where}.terms[{k}]") for k, s in enumerate(terms)))
    kwargs: dict[str, float] = {}
    for key, value in spec.items():
        if key == "kind":
            continue
        if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
            raise ProfileError(f"{where}.{key}: expected a finite number, got {value!r}")
        kwargs[names[key]] = float(value)
    if cls is Chirp and kwargs.get("duration", 1.0) <= 0:
        raise ProfileError(f"{where}.duration: expected > 0")
    return cls(**kwargs)


def profile_to_spec(profile: Profile) -> dict[str, Any]:
    """Inverse of :func:`profile_from_spec` (for run records)."""
    if isinstance(profile, Sum):
        return {"kind": "sum", "terms": [profile_to_spec(p) for p in profile.terms]}
    cls = type(profile)
    kind = profile.kind if PROFILE_KINDS.get(profile.kind) is cls else f"{cls.__module__}:{cls.__qualname__}"
    spec: dict[str, Any] = {"kind": kind}
    for key, name in _field_names(cls).items():
        spec[key] = getattr(profile, name)
    return spec
