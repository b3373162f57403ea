"""Judging helpers every robot harness shares: the loop's timing as the device recorded it.

Every harness judges the daemon's loop from when its commands reached the simulated device (the
OpenCR's first packet of each cycle, the autopilot's kernel receive time of each setpoint, each
Set_Input_Vel frame at the motor controllers), never from the daemon's own loop statistics. The
figures have one name for every robot: ``command_period_error_p50``/``_p99``/``_max`` (ms).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hil.report import Figure

__all__ = ["MIN_PERIOD_SAMPLES", "command_period_figures", "period_errors_ms"]

#: Fewest intervals for which a 99th percentile is reported (fewer: the figures are None).
MIN_PERIOD_SAMPLES = 10


def period_errors_ms(arrivals: Sequence[float] | np.ndarray, period_s: float) -> np.ndarray:
    """|interval − ``period_s``| (ms) between consecutive arrival times (s, sorted here); empty for
    fewer than two arrivals."""
    if not (np.isfinite(period_s) and period_s > 0):
        raise ValueError(f"period_s must be finite and > 0, got {period_s!r}")
    t = np.sort(np.asarray(arrivals, dtype=np.float64))
    return np.abs(np.diff(t) - period_s) * 1e3 if len(t) > 1 else np.zeros(0)


def command_period_figures(errors_ms: np.ndarray, *, what: str, limit_ms: float | None) -> list[Figure]:
    """``command_period_error_p50``/``_p99``/``_max`` (ms) of ``errors_ms``; ``what`` says which
    arrivals they are (the figures' description); the p99 is judged ``<= limit_ms`` unless None.
    With fewer than :data:`MIN_PERIOD_SAMPLES` intervals every value is None (a judged p99 fails)."""
    e = np.asarray(errors_ms, dtype=np.float64)
    enough = len(e) >= MIN_PERIOD_SAMPLES
    p50, p99, worst = (float(np.percentile(e, 50)), float(np.percentile(e, 99)), float(e.max())) if enough \
        else (None, None, None)
    judged = "" if limit_ms is None else " (judged)"
    return [
        Figure("command_period_error_p50", p50, "ms", description=f"|interval − period| between {what}, median"),
        Figure("command_period_error_p99", p99, "ms", limit_ms, "<=", f"the same, 99th percentile{judged}"),
        Figure("command_period_error_max", worst, "ms", description="the same, largest"),
    ]
