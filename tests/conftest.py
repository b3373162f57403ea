"""Test-wide fixtures."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import pytest

from core import logging as project_logging


@pytest.fixture(autouse=True)
def _isolated_logging() -> Iterator[None]:
    """Remove the handler a test's ``setup_logging`` installed, so no test sees another's log output."""
    root = logging.getLogger()
    level = root.level
    yield
    for handler in list(root.handlers):
        if getattr(handler, project_logging._HANDLER_FLAG, False):
            root.removeHandler(handler)
    root.setLevel(level)
