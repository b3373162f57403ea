"""Test-wide fixtures."""

from __future__ import annotations

import ctypes
import logging
import os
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


@pytest.fixture(autouse=True)
def _ordinary_scheduling() -> Iterator[None]:
    """A daemon run in-process applies its ``[realtime]`` section (SCHED_FIFO, mlockall) to the test
    process itself: put the test process back on SCHED_OTHER, unlocked, after every test."""
    yield
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.munlockall()
    except (OSError, AttributeError):
        pass


@pytest.fixture
def published(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    """Every health document a HealthReporter writes during the test, in order."""
    from onboard.runtime.health import HealthReporter

    docs: list[dict] = []
    original = HealthReporter._write

    def spy(self: HealthReporter, doc: dict) -> None:
        docs.append(doc)
        original(self, doc)

    monkeypatch.setattr(HealthReporter, "_write", spy)
    return docs
