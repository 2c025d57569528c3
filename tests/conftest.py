"""What every test gets."""

from __future__ import annotations

import logging

import pytest


@pytest.fixture(autouse=True)
def _root_logger_restored():
    """A program's main() under test (ptp up, make demo) configures the root logger on the test's
    captured stderr; a later test's log line would hit that closed stream. Each test gets back the
    root logger it started with."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
