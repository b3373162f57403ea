"""HIL reports: a failing criterion shows up in every format."""

import json
from pathlib import Path
from xml.etree import ElementTree as ET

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
