"""Key builders, id validation and zenoh-style key matching (checked against zenoh itself)."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from lftrack.transport.errors import InvalidKeyError
from lftrack.transport.keys import (
    alive_key,
    alive_pattern,
    data_key,
    follower_id,
    inbox_key,
    key_matches,
    parse_alive_key,
    parse_data_key,
    validate_agent_id,
    validate_key_expr,
    validate_run_id,
)


def test_builders() -> None:
    assert data_key("r1", "leader", "f1") == "lftrack/r1/leader/f1"
    assert inbox_key("r1", "f2") == "lftrack/r1/*/f2"
    assert alive_key("r1", "f3") == "lftrack/r1/alive/f3"
    assert alive_pattern("r1") == "lftrack/r1/alive/*"
    assert follower_id(12) == "f12"


@pytest.mark.parametrize("run", ["a", "Run_2-b", "x" * 64])
def test_valid_run_ids(run: str) -> None:
    assert validate_run_id(run) == run


@pytest.mark.parametrize("run", ["", "x" * 65, "a/b", "a*", "a b", "é", 3, None])
def test_invalid_run_ids_say_what_is_expected(run: object) -> None:
    with pytest.raises(InvalidKeyError, match=r"expected 1\.\.64 characters"):
        validate_run_id(run)  # type: ignore[arg-type]


@pytest.mark.parametrize("agent", ["leader", "f1", "f10", "f999"])
def test_valid_agent_ids(agent: str) -> None:
    assert validate_agent_id(agent) == agent


@pytest.mark.parametrize("agent", ["f0", "f01", "F1", "f", "leader2", "", "*", "f1/f2", 1])
def test_invalid_agent_ids_say_what_is_expected(agent: object) -> None:
    with pytest.raises(InvalidKeyError, match="expected 'leader' or 'f<k>'"):
        validate_agent_id(agent)  # type: ignore[arg-type]


def test_alive_is_reserved() -> None:
    with pytest.raises(InvalidKeyError, match="reserved"):
        validate_agent_id("alive")
    with pytest.raises(InvalidKeyError, match="reserved"):
        data_key("r", "alive", "f1")
    with pytest.raises(InvalidKeyError):
        follower_id(0)


def test_parse_round_trips() -> None:
    assert parse_data_key(data_key("r1", "f2", "leader")) == ("r1", "f2", "leader")
    assert parse_alive_key(alive_key("r1", "f4")) == ("r1", "f4")


@pytest.mark.parametrize(
    "key",
    [
        "lftrack/r1/leader",
        "lftrack/r1/leader/f1/x",
        "zenoh/r1/leader/f1",
        "lftrack/r1/alive/f1",
        "lftrack/r1/*/f1",
        "lftrack/r 1/leader/f1",
        "",
    ],
)
def test_parse_data_key_rejects_bad_keys(key: str) -> None:
    with pytest.raises(InvalidKeyError):
        parse_data_key(key)


def test_parse_alive_key_rejects_data_keys() -> None:
    with pytest.raises(InvalidKeyError, match="third chunk"):
        parse_alive_key("lftrack/r1/leader/f1")


@pytest.mark.parametrize(
    ("expr", "key", "expected"),
    [
        ("a/b", "a/b", True),
        ("a/b", "a/c", False),
        ("a/*", "a/b", True),
        ("a/*", "a", False),  # '*' is exactly one chunk
        ("a/*", "a/b/c", False),
        ("a/**", "a", True),  # '**' may be empty
        ("a/**", "a/b/c", True),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/x/y/c", True),
        ("a/**/c", "a/x/y/d", False),
        ("**", "x/y", True),
        ("**/*/b", "a/b", True),
        ("*/**/b", "b", False),
        ("lftrack/r1/*/f1", "lftrack/r1/leader/f1", True),
        ("lftrack/r1/*/f1", "lftrack/r1/leader/f2", False),
        ("lftrack/r1/*/f1", "lftrack/r2/leader/f1", False),
    ],
)
def test_key_matches_examples(expr: str, key: str, expected: bool) -> None:
    assert key_matches(expr, key) is expected


@pytest.mark.parametrize(("expr", "key"), [("a//b", "a"), ("a/b*", "a"), ("a", "a/*"), ("a/$*", "a"), (1, "a")])
def test_key_matches_rejects_malformed_input(expr: object, key: str) -> None:
    with pytest.raises(InvalidKeyError):
        key_matches(expr, key)  # type: ignore[arg-type]


def test_validate_key_expr_returns_chunks() -> None:
    assert validate_key_expr("a/*/**") == ["a", "*", "**"]
    with pytest.raises(InvalidKeyError, match="concrete"):
        validate_key_expr("a/*", wildcards=False)


def _reference_match(pattern: list[str], chunks: list[str]) -> bool:
    """Direct recursive definition of the semantics."""
    if not pattern:
        return not chunks
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(_reference_match(rest, chunks[i:]) for i in range(len(chunks) + 1))
    return bool(chunks) and head in ("*", chunks[0]) and _reference_match(rest, chunks[1:])


patterns = st.lists(st.sampled_from(["a", "b", "*", "**"]), min_size=1, max_size=6)
concrete = st.lists(st.sampled_from(["a", "b", "c"]), min_size=1, max_size=6)


@settings(max_examples=300, deadline=None)
@given(patterns, concrete)
def test_key_matches_agrees_with_zenoh_and_the_definition(pattern: list[str], chunks: list[str]) -> None:
    expr, key = "/".join(pattern), "/".join(chunks)
    ours = key_matches(expr, key)
    assert ours == _reference_match(pattern, chunks)
    assert ours == zenoh.KeyExpr.autocanonize(expr).includes(zenoh.KeyExpr(key))
