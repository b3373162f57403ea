"""The harness's child processes: a child that ends by itself keeps its CPU time (the kernel's
rusage at the reap), so a daemon that exits at its mission's end still has a measured CPU figure."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.process import ManagedProcess

_BURN = "import time\nt = time.process_time()\nwhile time.process_time() - t < {s}:\n    pass\n"


def test_cpu_time_survives_the_exit(tmp_path: Path) -> None:
    proc = ManagedProcess("burner", [sys.executable, "-c", _BURN.format(s=0.3)], tmp_path / "burner.log")
    running = proc.cpu_seconds()
    assert running is not None and running < 0.3
    t0 = time.monotonic()
    assert proc.wait(10.0) == 0
    assert proc.exited_at is not None and t0 <= proc.exited_at <= time.monotonic()
    cpu = proc.cpu_seconds()
    # at least the busy loop's 0.3 s; the interpreter's start-up adds a little, never seconds
    assert cpu is not None and 0.3 <= cpu < 3.0


def test_exit_code_and_timeout(tmp_path: Path) -> None:
    proc = ManagedProcess("sleeper", [sys.executable, "-c", "import sys, time; time.sleep(0.3); sys.exit(3)"],
                          tmp_path / "sleeper.log")
    assert proc.alive() and proc.returncode() is None
    with pytest.raises(subprocess.TimeoutExpired):
        proc.wait(0.05)
    assert proc.wait(10.0) == 3 and not proc.alive() and proc.returncode() == 3


def test_terminate_reports_the_signal(tmp_path: Path) -> None:
    proc = ManagedProcess("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "s.log")
    time.sleep(0.2)
    assert proc.terminate(5.0) == -15 and proc.cpu_seconds() is not None
