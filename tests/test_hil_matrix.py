"""The HIL matrix file: parsing, expansion, defaults, errors that name the problem, criteria."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from hil.matrix import (
    Cell,
    Criterion,
    MatrixError,
    apply_criteria,
    load_matrix,
    parse_matrix,
    shipped_matrices,
)
from hil.report import CellResult, Figure


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "m.toml"
    path.write_text(textwrap.dedent(text))
    return path


def test_expansion_defaults_and_names(tmp_path: Path) -> None:
    path = _write(tmp_path, """
        name = "mine"
        description = "expansion"
        [defaults]
        timeout_s = 99
        tags = ["all"]
        [defaults.sphere]
        params = { speed_mps = 0.25 }
        criteria = { rms_trajectory_error = { max = 0.05 } }

        [[cell]]
        robot = "sphere"
        scenario = ["line-centre", "line-centre-motion"]
        seeds = [0, 2]
        params = { length_m = 3.0 }
        criteria = { bus_load = { max = 20 } }
        tags = ["sphere"]

        [[cell]]
        robot = "mwor"
        scenario = "circle"
        name = "{robot}-round-{seed}"
        timeout_s = 50
        criteria = { tracked_time = { min = 10 } }
    """)
    m = load_matrix(path)
    assert (m.name, m.description, m.source) == ("mine", "expansion", str(path))
    assert [c.name for c in m.cells] == ["sphere-line-centre", "sphere-line-centre-s2", "sphere-line-centre-motion",
                                         "sphere-line-centre-motion-s2", "mwor-round-0"]
    first = m.cells[0]
    assert first.params == {"speed_mps": 0.25, "length_m": 3.0}  # robot defaults merged under the cell's
    assert set(first.criteria) == {Criterion("rms_trajectory_error", "<=", 0.05), Criterion("bus_load", "<=", 20.0)}
    assert (first.timeout_s, first.tags, first.fault) == (99.0, ("all", "sphere"), "none")
    assert m.cells[1].seed == 2
    mwor = m.cells[-1]
    assert mwor.params == {} and mwor.timeout_s == 50.0  # sphere defaults do not reach mwor
    assert mwor.criteria == (Criterion("tracked_time", ">=", 10.0),)
    assert Cell.from_dict(mwor.to_dict()) == mwor
    assert m.select(["*-s2"]).cells == (m.cells[1], m.cells[3])
    assert m.select(["mwor-*", "sphere-line-centre"]).cells == (m.cells[0], m.cells[4])


def test_fingerprint_follows_what_runs_not_the_criteria() -> None:
    a = Cell("a", "mwor", "line", params={"duration_s": 5.0}, criteria=(Criterion("x", "<=", 1.0),))
    assert a.fingerprint() == Cell("a", "mwor", "line", params={"duration_s": 5.0}).fingerprint()
    assert a.fingerprint() != Cell("a", "mwor", "line", params={"duration_s": 6.0}).fingerprint()
    assert a.fingerprint() != Cell("a", "mwor", "line", params={"duration_s": 5.0}, seed=1).fingerprint()


def test_shipped_matrices_load_and_cover_every_robot() -> None:
    assert {"quick", "full"} <= set(shipped_matrices())
    for name in ("quick", "full"):
        m = load_matrix(name)
        assert {c.robot for c in m.cells} == {"mwor", "quad", "sphere"}, name
        assert len({c.name for c in m.cells}) == len(m.cells)
    assert len(load_matrix("full").cells) > len(load_matrix("quick").cells)


_CELL = 'robot = "mwor"\nscenario = "line"\n'


@pytest.mark.parametrize(("body", "expected"), [
    ("[[cell]]\nrobot = \"tank\"\nscenario = \"line\"\n", ["cell #1", "robot", "unknown robot 'tank'", "mwor"]),
    ("[[cell]]\nrobot = \"mwor\"\nscenario = \"zigzag\"\n", ["cell #1", "scenario", "'zigzag'", "figure-eight"]),
    ("[[cell]]\n" + _CELL + "fault = \"meteor\"\n", ["cell #1", "fault", "unknown mwor fault 'meteor'", "none"]),
    ("[[cell]]\n" + _CELL + "colour = 3\n", ["cell #1", "unknown key(s) colour"]),
    ("[[cell]]\n" + _CELL + "params = { warp = 9 }\n", ["cell #1", "unknown parameter", "warp"]),
    ("[[cell]]\n" + _CELL + "params = { duration_s = \"long\" }\n", ["cell #1", "duration_s", "'long'"]),
    ("[[cell]]\n" + _CELL + "timeout_s = \"soon\"\n", ["cell #1", "timeout_s", "must be a number"]),
    ("[[cell]]\n" + _CELL + "timeout_s = -1\n", ["cell #1", "timeout_s", "> 0"]),
    ("[[cell]]\n" + _CELL + "seed = 1.5\n", ["cell #1", "seed", "integer"]),
    ("[[cell]]\n" + _CELL + "seed = true\n", ["cell #1", "seed", "integer"]),
    ("[[cell]]\n" + _CELL + "seed = -2\n", ["cell #1", "seed", ">= 0"]),
    ("[[cell]]\n" + _CELL + "tags = \"a\"\n", ["cell #1", "tags", "array"]),
    ("[[cell]]\n" + _CELL + "criteria = { rms_position_error = { below = 1 } }\n",
     ["cell #1", "criteria.rms_position_error", "unknown op 'below'", "max"]),
    ("[[cell]]\n" + _CELL + "criteria = { rms_position_error = { max = 1, min = 0 } }\n",
     ["criteria.rms_position_error", "one of max, min"]),
    ("[[cell]]\n" + _CELL + "criteria = { rms_position_error = { max = \"x\" } }\n",
     ["criteria.rms_position_error.max", "must be a number"]),
    ("[[cell]]\n" + _CELL + "criteria = { rms_position_error = 0.02 }\n",
     ["criteria.rms_position_error", "max = 0.02"]),
    ("[[cell]]\n" + _CELL + "[[cell]]\n" + _CELL, ["cell #2", "duplicate cell name 'mwor-line'", "cell #1"]),
    ("[[cell]]\n" + _CELL + "scenarios = [\"circle\"]\n", ["cell #1", "either 'scenario' or 'scenarios'"]),
    ("[[cell]]\nrobot = \"mwor\"\nscenarios = []\n", ["cell #1", "scenarios", "empty"]),
    ("[[cell]]\nrobot = \"mwor\"\n", ["cell #1", "'scenario' is required"]),
    ("[[cell]]\nscenario = \"line\"\n", ["cell #1", "'robot' is required"]),
    ("[[cell]]\n" + _CELL + "name = \"x\"\nseeds = [0, 1]\n", ["cell #1 (x)", "names 2 expanded cells", "{seed}"]),
    ("[[cell]]\n" + _CELL + "name = \"{robot}-{colour}\"\n", ["cell #1", "unknown placeholder(s) colour"]),
    ("[[cell]]\n" + _CELL + "name = \"a/b\"\n", ["cell #1 (a/b)", "cannot name a folder"]),
    ("[defaults]\nspeed = 3\n[[cell]]\n" + _CELL, ["[defaults]", "unknown key 'speed'"]),
    ("[defaults]\nname = \"n\"\n[[cell]]\n" + _CELL, ["[defaults]", "'name' cannot have a default"]),
    ("[defaults.mwor]\nrobot = \"quad\"\n[[cell]]\n" + _CELL, ["[defaults.mwor]", "robot"]),
    ("colour = 1\n[[cell]]\n" + _CELL, ["unknown top-level key(s) colour"]),
    ("name = \"q\"\n", ["no [[cell]] entries"]),
    ("cell = 3\n", ["array of tables"]),
    ("[[cell]\n", ["not valid TOML"]),
])
def test_bad_files_name_file_cell_and_key(tmp_path: Path, body: str, expected: list[str]) -> None:
    path = _write(tmp_path, body)
    with pytest.raises(MatrixError) as info:
        load_matrix(path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    for part in expected:
        assert part in message, f"{part!r} not in {message!r}"


def test_missing_file_names_the_shipped_matrices(tmp_path: Path) -> None:
    with pytest.raises(MatrixError, match=r"no such matrix file \(shipped matrices: .*quick"):
        load_matrix(tmp_path / "absent.toml")
    with pytest.raises(MatrixError, match="no such matrix file"):
        load_matrix("quik")


def test_validation_can_be_skipped_for_structure_only() -> None:
    m = parse_matrix({"cell": [{"robot": "mwor", "scenario": "no-such"}]}, validate=False)
    assert m.cells[0].name == "mwor-no-such"


def test_criteria_set_limits_by_figure_name_and_missing_figures_fail() -> None:
    raw = CellResult("c", "mwor", "line", figures=[Figure("rms", 0.03, "m", 0.05), Figure("lag", 2.0, "s"),
                                                   Figure("kept", 1.0, limit=2.0)])
    assert raw.passed
    judged = apply_criteria(raw, [Criterion("rms", "<=", 0.02), Criterion("lag", ">=", 1.0)])
    by_name = {f.name: f for f in judged.figures}
    assert (by_name["rms"].limit, by_name["rms"].op, by_name["rms"].passed) == (0.02, "<=", False)
    assert (by_name["lag"].limit, by_name["lag"].op, by_name["lag"].passed) == (1.0, ">=", True)
    assert by_name["kept"].limit == 2.0  # a figure without a matrix criterion keeps the module's
    assert not judged.passed and judged.error is None
    assert judged.failures() == ["rms = 0.03 m, must be <= 0.02 m"]
    assert raw.figures[0].limit == 0.05  # the raw result is not changed

    missing = apply_criteria(raw, [Criterion("reaction_s", "<=", 0.6)])
    assert not missing.passed
    assert "reaction_s" in missing.error and "did not produce" in missing.error and "rms" in missing.error
    assert apply_criteria(raw, []).passed


def test_a_robot_module_without_the_cell_contract_is_refused(tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from hil import matrix

    monkeypatch.setitem(matrix.ROBOT_MODULES, "bare", "json:Harness")
    path = _write(tmp_path, '[[cell]]\nrobot = "bare"\nscenario = "x"\n')
    with pytest.raises(MatrixError, match=r"cell #1: robot 'bare': .*json has no Harness \(the HIL cell contract\)"):
        load_matrix(path)
