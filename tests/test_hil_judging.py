"""Known answers of the judging helpers every harness shares (hil.judging)."""

from __future__ import annotations

import numpy as np
import pytest

from hil.judging import MIN_PERIOD_SAMPLES, command_period_figures, period_errors_ms


def test_period_errors_by_hand() -> None:
    # intervals 10, 11, 9, 170, 10 ms against a 10 ms period; unsorted input is sorted first
    t = [0.0, 0.021, 0.01, 0.03, 0.2, 0.21]
    assert list(period_errors_ms(t, 0.01)) == pytest.approx([0.0, 1.0, 1.0, 160.0, 0.0])
    assert len(period_errors_ms([0.0], 0.01)) == 0 and len(period_errors_ms([], 0.01)) == 0


@pytest.mark.parametrize("period", [0.0, -0.01, float("nan"), float("inf")])
def test_period_errors_refuse_a_bad_period(period: float) -> None:
    with pytest.raises(ValueError, match="period_s"):
        period_errors_ms([0.0, 0.01], period)


def test_figures_one_name_for_every_robot_and_judged_p99() -> None:
    errors = np.concatenate([np.zeros(98), [3.0, 5.0]])
    f = {fig.name: fig for fig in command_period_figures(errors, what="frames", limit_ms=2.0)}
    assert list(f) == ["command_period_error_p50", "command_period_error_p99", "command_period_error_max"]
    assert f["command_period_error_p50"].value == 0.0 and f["command_period_error_max"].value == 5.0
    assert f["command_period_error_p99"].value == pytest.approx(np.percentile(errors, 99))
    assert f["command_period_error_p99"].judged and not f["command_period_error_p99"].passed
    assert not f["command_period_error_p50"].judged and f["command_period_error_p50"].source == "judge"
    ok = {fig.name: fig for fig in command_period_figures(np.full(50, 0.5), what="frames", limit_ms=2.0)}
    assert ok["command_period_error_p99"].passed


def test_too_few_intervals_fail_a_judged_p99() -> None:
    f = command_period_figures(np.zeros(MIN_PERIOD_SAMPLES - 1), what="frames", limit_ms=2.0)
    assert all(fig.value is None for fig in f)
    assert not f[1].passed
    assert not command_period_figures(np.zeros(3), what="frames", limit_ms=None)[1].judged
