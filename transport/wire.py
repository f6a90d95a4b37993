"""The wire format of an estimate message: msgpack, schema version 1, strict decoding.

A payload is one msgpack map with short keys::

    {"v": 1,            schema version
     "r": "<run>",      run id
     "s": "<src>",      sender agent id
     "d": "<dst>",      receiver agent id
     "n": <seq>,        sender's sequence number, uint64, per (src, dst) stream
     "t": <stamp>,      sender's simulated time in seconds, float64
     "f": {name: bin}}  estimate fields, each dim (1..3) little-endian float64 values

Vectors travel as raw little-endian float64 bytes (``bin``): bit-exact, a little smaller and
10-25% faster to encode and decode than msgpack float lists (the cost does not grow with dim).
:func:`decode` rejects anything else with a :class:`~lftrack.transport.errors.WireError` whose
``reason`` is one of :data:`REJECT_REASONS`; :func:`check_envelope` then checks the message
against its key and the receiver.

The control plane has one message, the coordinator's start (:class:`StartMessage`, on
:func:`~lftrack.transport.keys.control_key`): the msgpack map ``{"t0", "duration", "speed"}``, read
as strictly by :func:`decode_start`.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from functools import lru_cache
from types import MappingProxyType
from typing import Any, NoReturn

import msgpack
import numpy as np

from lftrack.transport import keys
from lftrack.transport._start import (
    MAC_SIZE,
    MAX_CLOCK_SKEW,
    MAX_DURATION,
    MAX_SPEED,
    START_MAX_SIZE,
    StartMessage,
    decode_start,
    encode_start,
    start_mac,
)
from lftrack.transport.errors import REJECT_REASONS, InvalidKeyError, WireError, shown

__all__ = [
    "FIELD_NAME",
    "MAC_SIZE",
    "MAX_CLOCK_SKEW",
    "MAX_DIM",
    "MAX_DURATION",
    "MAX_FIELDS",
    "MAX_SPEED",
    "REJECT_REASONS",
    "SCHEMA_VERSION",
    "START_MAX_SIZE",
    "Message",
    "StartMessage",
    "WireError",
    "check_envelope",
    "decode",
    "decode_start",
    "encode",
    "encode_start",
    "start_mac",
    "trusted_message",
]

SCHEMA_VERSION = 1
MAX_DIM = 3
#: An estimate name: the algorithms declare which ones they exchange (the receiving agent checks that set).
FIELD_NAME = re.compile(r"[a-z][a-z0-9_]{0,23}")
MAX_FIELDS = 16  # estimate fields per message
_KEYS = frozenset({"v", "r", "s", "d", "n", "t", "f"})
_U64 = 2**64
_F64 = np.dtype("<f8")
_STRUCTS = {n: struct.Struct(f"<{n}d") for n in range(1, MAX_FIELDS * MAX_DIM + 1)}
_SIZES = frozenset(8 * dim for dim in range(1, MAX_DIM + 1))  # bytes of one vector
_packb = msgpack.Packer(use_bin_type=True, autoreset=True).pack  # ~30% faster than msgpack.packb
_unpackb = msgpack.unpackb
_frombuffer = np.frombuffer
_isfinite = math.isfinite


@lru_cache(maxsize=1024)
def _names_ok(names: tuple[object, ...]) -> bool:
    """Whether ``names`` (a message's field names, in order) are 1..MAX_FIELDS estimate names (cached)."""
    return (0 < len(names) <= MAX_FIELDS
            and all(type(n) is str and FIELD_NAME.fullmatch(n) is not None for n in names))


@lru_cache(maxsize=4096)
def _ids_ok(run: str, src: str, dst: str) -> bool:
    """Whether run/src/dst are a run id and two agent ids (cached: a run has few distinct ones)."""
    if type(run) is not str or type(src) is not str or type(dst) is not str:
        return False
    try:
        keys.validate_run_id(run)
        keys.validate_agent_id(src)
        keys.validate_agent_id(dst)
    except InvalidKeyError:
        return False
    return True


def _freeze_vector(name: str, value: Any) -> np.ndarray:
    arr = np.array(value, dtype=_F64)  # always a copy: the message must not alias sender state
    if arr.ndim != 1 or not 1 <= arr.shape[0] <= MAX_DIM:
        raise ValueError(f"field {name!r} must be a vector of 1..{MAX_DIM} floats, got shape {arr.shape}")
    if not all(map(_isfinite, arr.tolist())):  # ~5x cheaper than np.isfinite for 1..3 values
        raise ValueError(f"field {name!r} has non-finite values {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True)
class Message:
    """One estimate message on the directed link ``src -> dst``.

    ``fields`` maps 1..:data:`MAX_FIELDS` names (:data:`FIELD_NAME`) to read-only float64 vectors of shape
    ``(dim,)``, ``dim`` in 1..3 and equal for all fields. Construction validates and copies;
    a bad argument raises ``ValueError``/``TypeError`` (a bug in the sender, not a bad packet).
    Equality is bit-exact on the vectors.
    """

    run: str
    src: str
    dst: str
    seq: int  # sender's sequence number on this stream, 0 <= seq < 2**64
    stamp: float  # sender's simulated time, s
    fields: Mapping[str, np.ndarray]

    def __post_init__(self) -> None:
        if not _ids_ok(self.run, self.src, self.dst):
            keys.validate_run_id(self.run)  # raise the detailed error
            keys.validate_agent_id(self.src)
            keys.validate_agent_id(self.dst)
        if isinstance(self.seq, bool) or not isinstance(self.seq, int) or not 0 <= self.seq < _U64:
            raise ValueError(f"seq must be an int in [0, 2**64), got {self.seq!r}")
        stamp = float(self.stamp)
        if not math.isfinite(stamp):
            raise ValueError(f"stamp must be finite, got {self.stamp!r}")
        if not self.fields:
            raise ValueError(f"a message needs at least one field (at most {MAX_FIELDS})")
        if not _names_ok(tuple(self.fields)):
            raise ValueError(f"unknown fields {list(self.fields)!r}: at most {MAX_FIELDS}, each named like "
                             f"{FIELD_NAME.pattern}")
        frozen = {name: _freeze_vector(name, value) for name, value in self.fields.items()}
        if len({a.shape[0] for a in frozen.values()}) != 1:
            dims = {name: a.shape[0] for name, a in frozen.items()}
            raise ValueError(f"all fields must have the same dim, got {dims}")
        object.__setattr__(self, "stamp", stamp)
        object.__setattr__(self, "fields", MappingProxyType(frozen))

    @property
    def dim(self) -> int:
        """Length of every vector in ``fields``."""
        return next(iter(self.fields.values())).shape[0]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Message):
            return NotImplemented
        return (
            (self.run, self.src, self.dst, self.seq) == (other.run, other.src, other.dst, other.seq)
            and struct.pack("<d", self.stamp) == struct.pack("<d", other.stamp)
            and self.fields.keys() == other.fields.keys()
            and all(a.tobytes() == other.fields[k].tobytes() for k, a in self.fields.items())
        )

    def __hash__(self) -> int:
        return hash((self.run, self.src, self.dst, self.seq))


def encode(msg: Message) -> bytes:
    """Serialize ``msg`` (already validated by its constructor) to a compact payload."""
    return _packb(
        {
            "v": SCHEMA_VERSION,
            "r": msg.run,
            "s": msg.src,
            "d": msg.dst,
            "n": msg.seq,
            "t": msg.stamp,
            "f": {name: arr.tobytes() for name, arr in msg.fields.items()},
        }
    )


def decode(payload: bytes, *, max_size: int = 4096) -> Message:
    """Parse and validate a payload; raise :class:`WireError` if it is not a valid message.

    Straight-line fast path for valid payloads; the ``_reject_*`` helpers work out the reason
    only once something is known to be wrong.
    """
    if len(payload) > max_size:
        raise WireError("oversize", f"{len(payload)} bytes > max_size {max_size}")
    try:
        obj = _unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # unpackb raises a zoo of types (ValueError, TypeError, ...) on junk
        raise WireError("malformed", f"not one msgpack object: {type(exc).__name__}: {exc}") from None
    if type(obj) is not dict:
        raise WireError("malformed", f"top level is {type(obj).__name__}, expected a map")
    if obj.keys() != _KEYS or type(obj["v"]) is not int or obj["v"] != SCHEMA_VERSION:
        _reject_keys(obj)
    run, src, dst, seq, stamp, fields = obj["r"], obj["s"], obj["d"], obj["n"], obj["t"], obj["f"]
    if type(run) is not str or type(src) is not str or type(dst) is not str or not _ids_ok(run, src, dst):
        raise WireError("type", f"run/src/dst {shown(run)}/{shown(src)}/{shown(dst)} are not a run id and agent ids")
    if type(seq) is not int or seq < 0:  # msgpack ints are < 2**64 by construction
        raise WireError("type", f"seq must be an unsigned int, got {shown(seq)}")
    if type(stamp) is not float:
        raise WireError("type", f"stamp must be a float, got {type(stamp).__name__}")
    if not _isfinite(stamp):
        raise WireError("non_finite", f"stamp is {stamp}")
    if type(fields) is not dict or not _names_ok(tuple(fields)):
        _reject_fields(fields)
    blobs = tuple(fields.values())
    try:
        joined = b"".join(blobs)  # of what msgpack yields, only bin (bytes) joins: the type check
    except TypeError:
        _reject_fields(fields)
    size = len(joined) // len(blobs)
    if size not in _SIZES:
        _reject_fields(fields)
    arrays = {}
    for name, blob in fields.items():
        if len(blob) != size:
            _reject_fields(fields)
        arrays[name] = _frombuffer(blob, _F64)  # read-only: a view of immutable bytes
    if not all(map(_isfinite, _STRUCTS[len(joined) >> 3].unpack(joined))):
        raise WireError("non_finite", f"fields {sorted(fields)} hold NaN or infinity")
    return _trusted_message(run, src, dst, seq, stamp, MappingProxyType(arrays))


def _reject_keys(obj: dict[Any, Any]) -> NoReturn:
    if "v" not in obj:
        raise WireError("missing", "no schema version 'v'")
    version = obj["v"]
    if type(version) is not int:
        raise WireError("type", f"version must be an int, got {type(version).__name__}")
    if version != SCHEMA_VERSION:
        raise WireError("version", f"schema version {version}, this code reads {SCHEMA_VERSION}")
    missing = _KEYS - obj.keys()
    if missing:
        raise WireError("missing", f"keys {sorted(missing)} absent")
    unknown = sorted(map(shown, obj.keys() - _KEYS))
    raise WireError("unknown_field", f"unexpected keys {', '.join(unknown[:8])}{' ...' if len(unknown) > 8 else ''}")


def _reject_fields(fields: Any) -> NoReturn:
    if type(fields) is not dict:
        raise WireError("type", f"'f' must be a map, got {type(fields).__name__}")
    if not fields:
        raise WireError("missing", "no estimate fields")
    if len(fields) > MAX_FIELDS:
        raise WireError("unknown_field", f"{len(fields)} fields, at most {MAX_FIELDS}")
    bad = [n for n in fields if type(n) is not str or FIELD_NAME.fullmatch(n) is None]
    if bad:
        raise WireError("unknown_field", f"field names {', '.join(map(shown, bad[:4]))} do not match "
                        f"{FIELD_NAME.pattern}")
    for name, blob in fields.items():
        if type(blob) is not bytes:
            raise WireError("type", f"field {shown(name)} must be bin, got {type(blob).__name__}")
    lengths = {name: len(blob) for name, blob in fields.items()}
    raise WireError("dim", f"fields must all hold the same 1..{MAX_DIM} float64 values, got bytes {lengths}")


_SLOT_SETTERS = tuple(Message.__dict__[name].__set__ for name in ("run", "src", "dst", "seq", "stamp", "fields"))


def _trusted_message(run: str, src: str, dst: str, seq: int, stamp: float, fields: Mapping[str, np.ndarray]) -> Message:
    """Build a Message from already-validated parts, skipping ``__post_init__`` (decode's fast path).

    Sets the slots through their descriptors (what the frozen ``__init__`` does through
    ``object.__setattr__``, minus the attribute lookup): about 40% cheaper.
    """
    msg = object.__new__(Message)
    set_run, set_src, set_dst, set_seq, set_stamp, set_fields = _SLOT_SETTERS
    set_run(msg, run)
    set_src(msg, src)
    set_dst(msg, dst)
    set_seq(msg, seq)
    set_stamp(msg, stamp)
    set_fields(msg, fields)
    return msg


def check_envelope(msg: Message, *, key: str, run: str, me: str, neighbours: Collection[str]) -> None:
    """Check that ``msg``, received on ``key``, is meant for agent ``me`` of ``run``.

    Raises :class:`WireError` with reason ``key_mismatch`` (the key's run/src/dst disagree
    with the payload's), ``run_mismatch``, ``wrong_dst`` or ``not_neighbour`` (``msg.src`` is
    not in ``neighbours``, the receiver's in-neighbours).
    """
    try:
        key_parts = keys.parse_data_key(key)
    except InvalidKeyError as exc:
        raise WireError("key_mismatch", f"received on a key that is not a data key: {exc}") from None
    if key_parts != (msg.run, msg.src, msg.dst):
        raise WireError("key_mismatch", f"key {shown(key, 160)} vs payload run/src/dst {(msg.run, msg.src, msg.dst)}")
    if msg.run != run:
        raise WireError("run_mismatch", f"message of run {msg.run!r}, this is run {run!r}")
    if msg.dst != me:
        raise WireError("wrong_dst", f"message for {msg.dst!r} delivered to {me!r}")
    if msg.src not in neighbours:
        raise WireError("not_neighbour", f"{msg.src!r} is not an in-neighbour of {me!r}")


def trusted_message(run: str, src: str, dst: str, seq: int, stamp: float,
                    fields: Mapping[str, np.ndarray]) -> Message:
    """A :class:`Message` from a sender that already holds valid parts (ids checked once, fields float64
    vectors of one dim from the core algebra): skips the ~9 µs of validation and copying of ``Message()``.
    The receiver still decodes strictly, so a bug here cannot get past the wire."""
    return _trusted_message(run, src, dst, seq, float(stamp), fields)
