"""Fixtures for the analysis tests."""

from __future__ import annotations

import pytest

from .synthetic import RunFactory, make_run


@pytest.fixture
def run_factory() -> RunFactory:
    """Factory of synthetic runs with known error signals (see :func:`make_run`)."""
    return make_run
