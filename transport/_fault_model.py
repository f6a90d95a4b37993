"""The fault model as data: delay and loss laws, per-link faults, partitions, crashes, clock offsets.

Public names are re-exported by :mod:`lftrack.transport.faults`; see its docstring for the semantics. A scenario's
``[network]`` table is read into these types by :func:`lftrack.scenarios.parse_network` (and written back by
:func:`lftrack.scenarios.network_spec`); nothing here knows about scenario files.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace

import numpy as np

__all__ = ["Bernoulli", "Constant", "Crash", "Delay", "FaultModel", "GilbertElliott", "LinkFaults", "LinkRule",
           "LogNormal", "Loss", "Normal", "Partition", "Uniform"]


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _probability(name: str, p: float) -> None:
    _check(math.isfinite(p) and 0.0 <= p <= 1.0, f"{name} must be a probability in [0, 1], got {p!r}")


@dataclass(frozen=True)
class Constant:
    """Every message waits ``value`` seconds."""

    value: float = 0.0

    def __post_init__(self) -> None:
        _check(math.isfinite(self.value) and self.value >= 0, f"constant delay must be >= 0, got {self.value!r}")

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return np.full(n, self.value)


@dataclass(frozen=True)
class Uniform:
    """Delay uniform in ``[low, high)`` seconds."""

    low: float
    high: float

    def __post_init__(self) -> None:
        _check(0 <= self.low <= self.high < math.inf, f"uniform delay needs 0 <= low <= high, got {self}")

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.uniform(self.low, self.high, n)


@dataclass(frozen=True)
class Normal:
    """Gaussian delay (``mean``, ``std`` in seconds), clipped at 0."""

    mean: float
    std: float

    def __post_init__(self) -> None:
        _check(math.isfinite(self.mean) and 0 <= self.std < math.inf, f"normal delay needs std >= 0, got {self}")

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.normal(self.mean, self.std, n)


@dataclass(frozen=True)
class LogNormal:
    """Log-normal delay with ``median`` seconds and log-scale ``sigma`` (heavy right tail)."""

    median: float
    sigma: float

    def __post_init__(self) -> None:
        _check(0 < self.median < math.inf and 0 <= self.sigma < math.inf,
               f"lognormal delay needs median > 0 and sigma >= 0, got {self}")

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.lognormal(math.log(self.median), self.sigma, n)


Delay = Constant | Uniform | Normal | LogNormal


@dataclass(frozen=True)
class Bernoulli:
    """Each message is lost independently with probability ``p``."""

    p: float = 0.0

    def __post_init__(self) -> None:
        _probability("loss p", self.p)

    @property
    def mean_loss(self) -> float:
        return self.p


@dataclass(frozen=True)
class GilbertElliott:
    """Burst loss: a good/bad Markov chain stepped once per message, losing with ``loss_good``/``loss_bad``.

    ``p_gb`` is P(good → bad), ``p_bg`` P(bad → good); the chain starts good. The long-run loss rate is
    ``(p_bg loss_good + p_gb loss_bad) / (p_gb + p_bg)`` and a bad burst lasts ``1 / p_bg`` messages on average.
    """

    p_gb: float
    p_bg: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p_gb", "p_bg", "loss_good", "loss_bad"):
            _probability(name, getattr(self, name))

    @property
    def mean_loss(self) -> float:
        total = self.p_gb + self.p_bg
        return self.loss_good if total == 0 else (self.p_bg * self.loss_good + self.p_gb * self.loss_bad) / total


Loss = Bernoulli | GilbertElliott


@dataclass(frozen=True)
class LinkFaults:
    """The faults of one directed link."""

    delay: Delay = field(default_factory=Constant)
    jitter: float = 0.0  # s, uniform in [-jitter, +jitter], added to the delay (total clipped at 0)
    loss: Loss = field(default_factory=Bernoulli)
    duplicate: float = 0.0  # probability of a second copy

    def __post_init__(self) -> None:
        _check(math.isfinite(self.jitter) and self.jitter >= 0, f"jitter must be >= 0, got {self.jitter!r}")
        _probability("duplicate", self.duplicate)

    @property
    def clean(self) -> bool:
        """No delay, jitter, loss or duplication."""
        return (self.delay == Constant(0.0) and self.jitter == 0 and self.duplicate == 0
                and isinstance(self.loss, Bernoulli) and self.loss.p == 0)


@dataclass(frozen=True)
class LinkRule:
    """Override for the links matching ``src -> dst`` (``"*"`` = any); ``None`` keeps the value below."""

    src: str = "*"
    dst: str = "*"
    delay: Delay | None = None
    jitter: float | None = None
    loss: Loss | None = None
    duplicate: float | None = None

    def matches(self, src: str, dst: str) -> bool:
        return self.src in ("*", src) and self.dst in ("*", dst)

    def apply(self, base: LinkFaults) -> LinkFaults:
        changes = {f.name: getattr(self, f.name) for f in fields(LinkFaults) if getattr(self, f.name) is not None}
        return replace(base, **changes)


@dataclass(frozen=True)
class Partition:
    """No message gets through the cut links while ``start <= t < end`` (simulated seconds, send time).

    ``links``: pairs ``(a, b)`` (``"*"`` allowed), both directions unless ``directed``; ``groups``: every
    link between agents of two different groups (agents in no group keep their links).
    """

    start: float
    end: float
    links: tuple[tuple[str, str], ...] = ()
    groups: tuple[tuple[str, ...], ...] = ()
    directed: bool = False

    def __post_init__(self) -> None:
        _check(0 <= self.start < self.end, f"a partition needs 0 <= start < end, got [{self.start}, {self.end})")
        _check(bool(self.links) != bool(self.groups), "a partition has either links or groups (exactly one)")

    def cuts(self, src: str, dst: str) -> bool:
        """Whether this window cuts ``src -> dst`` (at any time inside the window)."""
        if self.groups:
            where = {a: k for k, group in enumerate(self.groups) for a in group}
            return src in where and dst in where and where[src] != where[dst]

        def hit(a: str, b: str) -> bool:
            return a in ("*", src) and b in ("*", dst)

        return any(hit(a, b) or (not self.directed and hit(b, a)) for a, b in self.links)


@dataclass(frozen=True)
class Crash:
    """``agent`` stops at ``at``; with ``restart`` it comes back then, ``resume``-ing its state or fresh."""

    agent: str
    at: float
    restart: float | None = None
    resume: bool = False

    def __post_init__(self) -> None:
        _check(math.isfinite(self.at) and self.at >= 0, f"crash time must be >= 0, got {self.at!r}")
        _check(self.restart is None or self.restart > self.at, f"restart must come after the crash, got {self}")


@dataclass(frozen=True)
class FaultModel:
    """Everything a run injects. ``FaultModel()`` (or :meth:`none`) injects nothing.

    A scenario carries its own as :attr:`lftrack.scenarios.Scenario.faults` (its ``[network]`` table, parsed once).

    >>> FaultModel(default=LinkFaults(delay=Constant(0.05), loss=Bernoulli(0.1)))  # doctest: +ELLIPSIS
    FaultModel(...)
    """

    default: LinkFaults = field(default_factory=LinkFaults)
    links: tuple[LinkRule, ...] = ()
    partitions: tuple[Partition, ...] = ()
    crashes: tuple[Crash, ...] = ()
    clock_offsets: Mapping[str, float] = field(default_factory=dict)
    seed: int | None = None  # the scenario's own seed, mixed into the run's

    @classmethod
    def none(cls) -> FaultModel:
        return cls()

    def link(self, src: str, dst: str) -> LinkFaults:
        """The faults of ``src -> dst``: the default, then every matching override in order."""
        faults = self.default
        for rule in self.links:
            if rule.matches(src, dst):
                faults = rule.apply(faults)
        return faults

    def windows(self, src: str, dst: str) -> tuple[tuple[float, float], ...]:
        """The partition windows ``(start, end)`` that cut ``src -> dst``."""
        return tuple((p.start, p.end) for p in self.partitions if p.cuts(src, dst))

    def crashes_of(self, agent: str) -> tuple[Crash, ...]:
        return tuple(sorted((c for c in self.crashes if c.agent == agent), key=lambda c: c.at))

    def clock_offset(self, agent: str) -> float:
        return float(self.clock_offsets.get(agent, 0.0))

    @property
    def is_none(self) -> bool:
        """Injects nothing at all."""
        return (self.default.clean and all(r.apply(self.default).clean for r in self.links) and not self.partitions
                and not self.crashes and not any(self.clock_offsets.values()))
