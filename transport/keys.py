"""Key expressions of lftrack, scoped by neighbour.

Layout (``<run>`` a run id, ``<src>``/``<dst>``/``<agent>`` agent ids)::

    lftrack/<run>/<src>/<dst>           one estimate stream per directed link
    lftrack/<run>/*/<me>                what an agent subscribes to (its inbox)
    lftrack/<run>/alive/<agent>         liveliness token of an agent
    lftrack/<run>/control/start         the coordinator's start message (wire.StartMessage)
    lftrack/<run>/control/coordinator   liveliness token of the coordinator
    lftrack/<run>/control/telemetry/<agent>   byte ranges of the agent's telemetry file (telemetry over Zenoh)
    lftrack/<run>/control/files/<agent>       the agent's queryable over that file (missing ranges, afterwards)
    lftrack/<run>/control/release       the collector has every agent's telemetry: lingering agents exit

The control plane (start, liveliness) lives under the run id the agents were given; the estimate streams of
one start live under :func:`data_run_id` (the run id and the start's ``t0`` in ms), so a payload recorded in an
earlier run that reused the run id never matches a later one (it is not delivered, or fails the envelope
check). :func:`new_run_id` gives a fresh, unguessable run id.

Agent ids are ``"leader"`` and ``"f1"``, ``"f2"``, ... (no leading zeros); ``"alive"`` and
``"control"`` are reserved (neither is an agent id, so control keys are never data keys and
faults never touch them). Run ids match ``[A-Za-z0-9_-]{1,64}``. :func:`key_matches` implements
zenoh's ``*`` (exactly one chunk) and ``**`` (any number of chunks, including none) for the
in-memory transport.
"""

from __future__ import annotations

import re
import secrets
from functools import lru_cache

from lftrack.transport.errors import InvalidKeyError, shown

__all__ = [
    "ALIVE",
    "CONTROL",
    "LEADER",
    "PREFIX",
    "alive_key",
    "alive_pattern",
    "control_key",
    "coordinator_key",
    "data_key",
    "data_run_id",
    "files_key",
    "files_pattern",
    "follower_id",
    "inbox_key",
    "key_matches",
    "new_run_id",
    "parse_alive_key",
    "parse_data_key",
    "release_key",
    "telemetry_key",
    "telemetry_pattern",
    "validate_agent_id",
    "validate_key_expr",
    "validate_run_id",
]

PREFIX = "lftrack"
LEADER = "leader"
ALIVE = "alive"  # reserved chunk: never an agent id
CONTROL = "control"  # reserved chunk of the run's control plane: never an agent id

_RUN_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_AGENT_RE = re.compile(r"leader|f[1-9][0-9]{0,8}")
_FORBIDDEN_CHARS = frozenset("#?$")  # zenoh reserves these; '$*' sub-chunk globs are not supported


def validate_run_id(run: str) -> str:
    """Return ``run`` if it is a valid run id, else raise :class:`InvalidKeyError`."""
    if not isinstance(run, str) or _RUN_RE.fullmatch(run) is None:
        raise InvalidKeyError(f"invalid run id {shown(run, 80)}: expected 1..64 characters from [A-Za-z0-9_-]")
    return run


def validate_agent_id(agent: str) -> str:
    """Return ``agent`` if it is a valid agent id, else raise :class:`InvalidKeyError`."""
    if agent == ALIVE:
        raise InvalidKeyError(f"{ALIVE!r} is reserved for liveliness keys and is not a valid agent id")
    if not isinstance(agent, str) or _AGENT_RE.fullmatch(agent) is None:
        raise InvalidKeyError(
            f"invalid agent id {shown(agent, 40)}: expected 'leader' or 'f<k>' with k a positive integer"
            " without leading zeros (f1, f2, ...)"
        )
    return agent


def new_run_id(prefix: str = "run") -> str:
    """A fresh run id, ``<prefix>-<16 random hex digits>``: unguessable, so no earlier run shares it."""
    return validate_run_id(f"{prefix[:40]}-{secrets.token_hex(8)}")


def data_run_id(run: str, t0: float) -> str:
    """The run id of the estimate streams of the start at wall time ``t0``: ``<run>-<t0 in ms>``.

    Every agent of one start derives the same id from the coordinator's ``t0``; a new start (a new ``t0``) gets a
    new one even when ``run`` is reused. ``run`` is cut to 50 characters so that the id stays within 64.
    """
    validate_run_id(run)
    return f"{run[:50]}-{round(t0 * 1000) % 10**13}"


def follower_id(index: int) -> str:
    """Agent id of follower ``index`` (1-based): ``follower_id(3) == "f3"``."""
    if isinstance(index, bool) or not isinstance(index, int) or index < 1:
        raise InvalidKeyError(f"follower index must be an integer >= 1, got {index!r}")
    return validate_agent_id(f"f{index}")


def data_key(run: str, src: str, dst: str) -> str:
    """Key of the estimate stream ``src -> dst``: ``lftrack/<run>/<src>/<dst>``."""
    return f"{PREFIX}/{validate_run_id(run)}/{validate_agent_id(src)}/{validate_agent_id(dst)}"


def inbox_key(run: str, me: str) -> str:
    """Key expression matching every stream addressed to ``me``: ``lftrack/<run>/*/<me>``."""
    return f"{PREFIX}/{validate_run_id(run)}/*/{validate_agent_id(me)}"


def alive_key(run: str, agent: str) -> str:
    """Liveliness token key of ``agent``: ``lftrack/<run>/alive/<agent>``."""
    return f"{PREFIX}/{validate_run_id(run)}/{ALIVE}/{validate_agent_id(agent)}"


def alive_pattern(run: str) -> str:
    """Key expression matching every liveliness token of the run: ``lftrack/<run>/alive/*``."""
    return f"{PREFIX}/{validate_run_id(run)}/{ALIVE}/*"


def control_key(run: str) -> str:
    """Key of the coordinator's start message: ``lftrack/<run>/control/start``."""
    return f"{PREFIX}/{validate_run_id(run)}/{CONTROL}/start"


def coordinator_key(run: str) -> str:
    """Liveliness token key of the run's coordinator: ``lftrack/<run>/control/coordinator``."""
    return f"{PREFIX}/{validate_run_id(run)}/{CONTROL}/coordinator"


def telemetry_key(run: str, agent: str) -> str:
    """Key of ``agent``'s telemetry chunks: ``lftrack/<run>/control/telemetry/<agent>`` (5 chunks: never an inbox)."""
    return f"{PREFIX}/{validate_run_id(run)}/{CONTROL}/telemetry/{validate_agent_id(agent)}"


def telemetry_pattern(run: str) -> str:
    """Every agent's telemetry chunks: ``lftrack/<run>/control/telemetry/*``."""
    return f"{PREFIX}/{validate_run_id(run)}/{CONTROL}/telemetry/*"


def files_key(run: str, agent: str) -> str:
    """Key of ``agent``'s telemetry file queryable: ``lftrack/<run>/control/files/<agent>``."""
    return f"{PREFIX}/{validate_run_id(run)}/{CONTROL}/files/{validate_agent_id(agent)}"


def files_pattern(run: str) -> str:
    """Every agent's telemetry file queryable: ``lftrack/<run>/control/files/*``."""
    return f"{PREFIX}/{validate_run_id(run)}/{CONTROL}/files/*"


def release_key(run: str) -> str:
    """Key of the collector's release: ``lftrack/<run>/control/release``."""
    return f"{PREFIX}/{validate_run_id(run)}/{CONTROL}/release"


def _split(key: str, what: str) -> list[str]:
    if not isinstance(key, str):
        raise InvalidKeyError(f"{what} must be a str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != PREFIX:
        raise InvalidKeyError(f"invalid {what} {shown(key, 160)}: expected '{PREFIX}/<run>/<a>/<b>'")
    return parts


def parse_data_key(key: str) -> tuple[str, str, str]:
    """Split ``lftrack/<run>/<src>/<dst>`` into ``(run, src, dst)``, validating each part."""
    _, run, src, dst = _split(key, "data key")
    return validate_run_id(run), validate_agent_id(src), validate_agent_id(dst)


def parse_alive_key(key: str) -> tuple[str, str]:
    """Split ``lftrack/<run>/alive/<agent>`` into ``(run, agent)``, validating each part."""
    _, run, alive, agent = _split(key, "liveliness key")
    if alive != ALIVE:
        raise InvalidKeyError(f"invalid liveliness key {shown(key, 160)}: third chunk must be {ALIVE!r}")
    return validate_run_id(run), validate_agent_id(agent)


def validate_key_expr(key_expr: str, *, wildcards: bool = True) -> list[str]:
    """Check ``key_expr`` and return its chunks.

    Chunks are separated by ``/`` and must be non-empty; ``*`` and ``**`` are allowed as whole
    chunks when ``wildcards`` is true (a concrete key, as published, has none). ``#``, ``?`` and
    ``$`` are rejected, as zenoh reserves them.
    """
    if not isinstance(key_expr, str):
        raise InvalidKeyError(f"key expression must be a str, got {type(key_expr).__name__}")
    chunks = key_expr.split("/")
    for chunk in chunks:
        if not chunk:
            raise InvalidKeyError(f"invalid key expression {key_expr!r}: empty chunk (leading/trailing '/' or '//')")
        if not _FORBIDDEN_CHARS.isdisjoint(chunk):
            raise InvalidKeyError(f"invalid key expression {key_expr!r}: '#', '?' and '$' are not allowed")
        if "*" in chunk:
            if not wildcards:
                raise InvalidKeyError(f"invalid key {key_expr!r}: a concrete key has no '*' wildcards")
            if chunk not in ("*", "**"):
                raise InvalidKeyError(f"invalid key expression {key_expr!r}: '*' must be a whole chunk")
    return chunks


def key_matches(key_expr: str, key: str) -> bool:
    """Whether the concrete ``key`` belongs to the set ``key_expr`` (zenoh ``*``/``**`` semantics).

    Raises :class:`InvalidKeyError` if either is malformed. Results are cached (a run uses few
    distinct keys), which keeps the in-memory bus cheap per publication.
    """
    if not isinstance(key_expr, str) or not isinstance(key, str):
        raise InvalidKeyError(f"key expressions must be str, got {type(key_expr).__name__}/{type(key).__name__}")
    return _matches(key_expr, key)


@lru_cache(maxsize=16384)
def _matches(key_expr: str, key: str) -> bool:
    pattern = validate_key_expr(key_expr)
    chunks = validate_key_expr(key, wildcards=False)
    # Glob matching over chunks: '*' is a one-chunk wildcard, '**' a zero-or-more one.
    # Greedy with a single backtrack point (the last '**') is exact for this pattern class.
    p = c = 0
    star_p, star_c = -1, 0
    while c < len(chunks):
        if p < len(pattern) and pattern[p] == "**":
            star_p, star_c = p, c
            p += 1
        elif p < len(pattern) and pattern[p] in ("*", chunks[c]):
            p += 1
            c += 1
        elif star_p >= 0:
            star_c += 1
            p, c = star_p + 1, star_c
        else:
            return False
    while p < len(pattern) and pattern[p] == "**":
        p += 1
    return p == len(pattern)
