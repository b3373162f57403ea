"""HIL reports: a failing criterion shows up in every format."""

import json
from pathlib import Path
from xml.etree import ElementTree as ET

import pytest

from hil.report import CellResult, Figure, write_reports


def test_pass_fail_and_error_cells_in_every_format(tmp_path: Path) -> None:
    ok = CellResult("a", "mwor", "track", figures=[Figure("rms", 0.01, "m", 0.02)])
    bad = CellResult("b", "mwor", "track", figures=[Figure("rms", 0.03, "m", 0.02), Figure("info", None)])
    broken = CellResult("c", "mwor", "track", error="ProcessFailedError: simulator exited with 1")
    assert ok.passed and not bad.passed and not broken.passed
    assert bad.failures() == ["rms = 0.03 m, must be <= 0.02 m"]
    paths = write_reports(tmp_path, [ok, bad, broken], "t")
    suite = ET.parse(paths["junit"]).getroot()
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("3", "1", "1")
    cases = {c.get("name"): c for c in suite.iter("testcase")}
    assert cases["a"].find("failure") is None and cases["b"].find("failure") is not None
    assert cases["c"].find("error") is not None
    results = json.loads(paths["json"].read_text())
    assert results["passed"] is False
    assert [c["passed"] for c in results["cells"]] == [True, False, False]
    assert results["cells"][1]["figures"]["rms"]["passed"] is False
    html = paths["html"].read_text()
    assert html.count("class='fail'>FAIL") >= 2 and "simulator exited with 1" in html
    assert "FAILED" in paths["markdown"].read_text()


def test_figure_criteria() -> None:
    assert Figure("x", 5.0, limit=4.0, op=">=").passed
    assert not Figure("x", 3.0, limit=4.0, op=">=").passed
    assert not Figure("x", None, limit=4.0).passed  # a missing judged figure fails
    assert Figure("x", None).passed  # an informative figure never fails


# ------------------------------------------------------------------------------ verdict semantics


def test_a_cell_without_a_judged_figure_fails() -> None:
    from hil.report import CellResult, Figure

    empty = CellResult("c", "mwor", "line")
    info_only = CellResult("c", "mwor", "line", figures=[Figure("cpu", 12.0, "%", source="daemon")])
    assert not empty.passed and not info_only.passed
    assert "no judged figure" in info_only.failures()[0]
    judged = CellResult("c", "mwor", "line", figures=[Figure("err", 0.01, "m", 0.02)])
    assert judged.passed


def test_a_daemon_figure_cannot_carry_a_limit_nor_take_a_matrix_criterion() -> None:
    from hil.matrix import Criterion, apply_criteria
    from hil.report import CellResult, Figure

    with pytest.raises(ValueError, match="daemon's own report"):
        Figure("loop_period_error_p99", 0.3, "ms", 2.0, source="daemon")
    raw = CellResult("c", "mwor", "line", figures=[Figure("err", 0.01, "m", 0.02),
                                                   Figure("link_restored_events", 1.0, source="daemon")])
    judged = apply_criteria(raw, [Criterion("link_restored_events", ">=", 1.0)])
    assert not judged.passed and "daemon's own report" in judged.error


def test_expected_failure_passes_only_when_the_named_figures_fail_without_error() -> None:
    from hil.report import CellResult, Figure

    figures = [Figure("path_progress", 0.02, "", 0.9, ">="), Figure("rms_position_error", 0.4, "m", 0.02),
               Figure("simulator_exit_code", 0.0, "", 0.0, "==")]
    control = CellResult("c", "mwor", "line", figures=figures, expect="fail",
                         expect_failed=("path_progress", "rms_position_error"))
    assert not control.verdict_without_expectation and control.passed
    wrong_reason = CellResult("c", "mwor", "line", figures=figures, expect="fail",
                              expect_failed=("simulator_exit_code",))
    assert not wrong_reason.passed and "simulator_exit_code" in wrong_reason.failures()[0]
    crashed = CellResult("c", "mwor", "line", figures=figures, error="OSError: boom", expect="fail",
                         expect_failed=("path_progress",))
    assert not crashed.passed
    absent = CellResult("c", "mwor", "line", figures=figures, expect="fail", expect_failed=("no_such_figure",))
    assert not absent.passed


def test_exact_comparison_op() -> None:
    from hil.report import Figure

    assert Figure("daemon_exit_code", 4.0, "", 4.0, "==").passed
    assert not Figure("daemon_exit_code", 5.0, "", 4.0, "==").passed
    with pytest.raises(ValueError, match="unknown op"):
        Figure("x", 1.0, "", 1.0, "~")
