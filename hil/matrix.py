"""The HIL matrix as data: a TOML file of cells (robot × scenario × fault × seed, parameters, criteria).

File format::

    name = "quick"                       # optional; default: the file's stem
    description = "CI-sized run"

    [defaults]                           # every key a cell may have, except name
    timeout_s = 240
    [defaults.mwor]                      # defaults for one robot's cells only
    params = { duration_s = 20.0 }

    [[cell]]
    robot = "mwor"
    scenario = "figure-eight"            # a list expands: one cell per scenario
    fault = "none"                       # (or a list)
    seed = 0                             # (or seeds = [0, 1, 2])
    params = { rate_hz = 50.0 }          # RunSpec fields to override
    fault_params = { start_s = 5.0 }     # the catalogue fault's timing/parameters
    criteria = { rms_position_error = { max = 0.02 } }   # max → "<=", min → ">="
    timeout_s = 120                      # s, the runner kills the cell after this
    tags = ["tracking"]
    name = "{robot}-{scenario}-{fault}"  # optional; placeholders robot, scenario, fault, seed
    control = "idle"                     # optional: a negative control replaces the daemon
    expect = "fail"                      # optional ("pass"): a negative control, passed when it
    expect_failed = ["progress"]         #   fails on every figure named here (and does not crash)

One ``[[cell]]`` entry expands to the product of its scenarios, faults and seeds. Tables merge
defaults < robot defaults < cell, key by key; tags are joined. Every cell is checked against
its robot module (``SCENARIO_NAMES``, ``FAULT_NAMES`` and ``cell_spec``) when the file is read,
so a bad file fails before anything starts, with a message naming the file, the cell and the key;
a scenario × fault pair that cannot apply is refused with the harness's reason.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import string
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.engine import HARNESSES, CellSpec, RobotHarness, load_harness
from hil.report import CellResult, Figure

#: Robot name → its harness ("module:Class"); the engine's registry.
ROBOT_MODULES = HARNESSES

#: The matrices that ship with the project, by name.
MATRIX_FOLDER = Path(__file__).with_name("matrices")

CRITERION_OPS = {"max": "<=", "min": ">="}
_CELL_KEYS = {"name", "robot", "scenario", "scenarios", "fault", "faults", "seed", "seeds", "params",
              "fault_params", "criteria", "timeout_s", "tags", "control", "expect", "expect_failed"}
_TOP_KEYS = {"name", "description", "defaults", "cell"}
DEFAULT_TIMEOUT_S = 300.0
_TWINS = {"scenario": "scenarios", "fault": "faults", "seed": "seeds",
          "scenarios": "scenario", "faults": "fault", "seeds": "seed"}


class MatrixError(ValueError):
    """A matrix file that cannot be run; the message names the file, the cell and the key."""


@dataclass(frozen=True)
class Criterion:
    """A pass criterion from the matrix: ``figure <op> limit`` (op "<=" for max, ">=" for min)."""

    figure: str
    op: str
    limit: float


@dataclass(frozen=True)
class Cell:
    """One HIL cell: which robot module runs what, with which fault and seed, judged by which criteria."""

    name: str
    robot: str
    scenario: str
    fault: str = "none"
    seed: int = 0
    params: Mapping[str, Any] = field(default_factory=dict)
    fault_params: Mapping[str, Any] = field(default_factory=dict)
    criteria: tuple[Criterion, ...] = ()
    timeout_s: float = DEFAULT_TIMEOUT_S
    tags: tuple[str, ...] = ()
    control: str = "none"
    expect: str = "pass"
    expect_failed: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "robot": self.robot, "scenario": self.scenario, "fault": self.fault,
                "seed": self.seed, "params": dict(self.params), "fault_params": dict(self.fault_params),
                "criteria": {c.figure: {_op_key(c.op): c.limit} for c in self.criteria},
                "timeout_s": self.timeout_s, "tags": list(self.tags), "control": self.control,
                "expect": self.expect, "expect_failed": list(self.expect_failed)}

    def spec(self, harness: RobotHarness | None = None) -> CellSpec:
        """The engine's CellSpec of this cell (CellSpecError when the harness refuses it)."""
        harness = harness or load_harness(self.robot)
        return harness.cell_spec(self.scenario, self.fault, self.seed, self.params, self.fault_params, name=self.name,
                                 control=self.control, expect=self.expect, expect_failed=self.expect_failed)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Cell:
        criteria = tuple(Criterion(fig, CRITERION_OPS[op], float(limit))
                         for fig, rule in data.get("criteria", {}).items() for op, limit in rule.items())
        return cls(name=data["name"], robot=data["robot"], scenario=data["scenario"], fault=data.get("fault", "none"),
                   seed=int(data.get("seed", 0)), params=dict(data.get("params", {})),
                   fault_params=dict(data.get("fault_params", {})), criteria=criteria,
                   timeout_s=float(data.get("timeout_s", DEFAULT_TIMEOUT_S)), tags=tuple(data.get("tags", ())),
                   control=data.get("control", "none"), expect=data.get("expect", "pass"),
                   expect_failed=tuple(data.get("expect_failed", ())))

    def fingerprint(self) -> str:
        """Hash of what the cell runs (not its criteria, which are applied afterwards): a finished cell
        is reused on resume only when this is unchanged."""
        what = {k: v for k, v in self.to_dict().items() if k not in ("criteria", "tags")}
        return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Matrix:
    """A named list of cells, as read from one file."""

    name: str
    description: str
    cells: tuple[Cell, ...]
    source: str = ""

    def select(self, patterns: Sequence[str]) -> Matrix:
        """The cells whose name matches any of the fnmatch ``patterns`` (all cells when none)."""
        from fnmatch import fnmatchcase

        if not patterns:
            return self
        cells = tuple(c for c in self.cells if any(fnmatchcase(c.name, p) for p in patterns))
        return dataclasses.replace(self, cells=cells)


def _op_key(op: str) -> str:
    return next(k for k, v in CRITERION_OPS.items() if v == op)


# ----------------------------------------------------------------------------------------------- robots


def register_robot(name: str, target: str) -> None:
    """Add (or replace) a robot: ``target`` is its harness, "module:HarnessClass"."""
    HARNESSES[name] = target


# ----------------------------------------------------------------------------------------------- parsing


def matrix_path(name_or_file: str | Path) -> Path:
    """A shipped matrix by name (``quick``, ``full``) or a file path."""
    text = str(name_or_file)
    shipped = MATRIX_FOLDER / f"{text}.toml"
    if "/" not in text and not text.endswith(".toml") and shipped.exists():
        return shipped
    return Path(text)


def shipped_matrices() -> list[str]:
    return sorted(p.stem for p in MATRIX_FOLDER.glob("*.toml"))


def load_matrix(name_or_file: str | Path, validate: bool = True) -> Matrix:
    """Read and expand a matrix; MatrixError naming file, cell and key for anything wrong."""
    path = matrix_path(name_or_file)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        known = ", ".join(shipped_matrices())
        raise MatrixError(f"{path}: no such matrix file (shipped matrices: {known})") from None
    except OSError as exc:
        raise MatrixError(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise MatrixError(f"{path}: not valid TOML: {exc}") from None
    return parse_matrix(data, str(path), default_name=path.stem, validate=validate)


def parse_matrix(data: Mapping[str, Any], source: str = "<matrix>", default_name: str = "matrix",
                 validate: bool = True) -> Matrix:
    """A Matrix from the parsed TOML document ``data``; ``source`` names it in errors."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise MatrixError(f"{source}: unknown top-level key(s) {', '.join(sorted(unknown))}; "
                          f"known: {', '.join(sorted(_TOP_KEYS))}")
    name = _typed(data.get("name", default_name), str, f"{source}: name")
    description = _typed(data.get("description", ""), str, f"{source}: description")
    defaults = _typed(data.get("defaults", {}), dict, f"{source}: [defaults]")
    general = {k: v for k, v in defaults.items() if k in _CELL_KEYS}
    per_robot: dict[str, dict] = {}
    for key, value in defaults.items():
        if key in _CELL_KEYS:
            if key == "name":
                raise MatrixError(f"{source}: [defaults]: 'name' cannot have a default (cell names must be unique)")
            continue
        if key not in ROBOT_MODULES:
            raise MatrixError(f"{source}: [defaults]: unknown key {key!r}; a cell key "
                              f"({', '.join(sorted(_CELL_KEYS - {'name'}))}) or a robot table "
                              f"({', '.join(sorted(ROBOT_MODULES))})")
        table = _typed(value, dict, f"{source}: [defaults.{key}]")
        bad = set(table) - (_CELL_KEYS - {"name", "robot"})
        if bad:
            raise MatrixError(f"{source}: [defaults.{key}]: unknown key(s) {', '.join(sorted(bad))}")
        per_robot[key] = table
    entries = data.get("cell", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise MatrixError(f"{source}: 'cell' must be an array of tables ([[cell]] entries)")
    if not entries:
        raise MatrixError(f"{source}: no [[cell]] entries")
    cells: list[Cell] = []
    seen: dict[str, int] = {}
    apis: dict[str, RobotHarness] = {}
    for index, entry in enumerate(entries, start=1):
        where = f"{source}: cell #{index}" + (f" ({entry['name']})" if isinstance(entry.get("name"), str) else "")
        unknown = set(entry) - _CELL_KEYS
        if unknown:
            raise MatrixError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; "
                              f"known: {', '.join(sorted(_CELL_KEYS))}")
        robot = entry.get("robot", general.get("robot"))
        if robot is None:
            raise MatrixError(f"{where}: 'robot' is required")
        robot = _typed(robot, str, f"{where}: robot")
        if robot not in ROBOT_MODULES:
            raise MatrixError(f"{where}: robot: unknown robot {robot!r}; known: {', '.join(sorted(ROBOT_MODULES))}")
        for table in (entry, general, per_robot.get(robot, {})):
            for one, many in (("scenario", "scenarios"), ("fault", "faults"), ("seed", "seeds")):
                if one in table and many in table:
                    place = where if table is entry else f"{source}: [defaults]"
                    raise MatrixError(f"{place}: give either {one!r} or {many!r}, not both")
        merged = _merge(general, per_robot.get(robot, {}), entry)
        for expanded in _expand(merged, where):
            cell = _make_cell(expanded, robot, where)
            if cell.name in seen:
                raise MatrixError(f"{where}: name: duplicate cell name {cell.name!r} (also cell #{seen[cell.name]}); "
                                  "give the cells different names")
            seen[cell.name] = index
            if validate:
                if robot not in apis:
                    try:
                        apis[robot] = load_harness(robot)
                    except (ImportError, ValueError) as exc:
                        raise MatrixError(f"{where}: robot {robot!r}: cannot load its harness: {exc}") from None
                _validate(cell, apis[robot], where)
            cells.append(cell)
    return Matrix(name=name, description=description, cells=tuple(cells), source=source)


def _typed(value: Any, kind: type, where: str) -> Any:
    ok = isinstance(value, kind) and not (kind in (int, float) and isinstance(value, bool))
    if kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok:
        raise MatrixError(f"{where}: must be {_KIND_NAMES.get(kind, kind.__name__)}, got {value!r}")
    return value


_KIND_NAMES = {str: "a string", dict: "a table", list: "an array", int: "an integer", float: "a number"}


def _merge(*layers: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            # a singular key in a later layer replaces its plural in an earlier one, and vice versa
            if key in _TWINS:
                out.pop(_TWINS[key], None)
            if key in ("params", "fault_params", "criteria") and isinstance(value, dict):
                out[key] = {**out.get(key, {}), **value}
            elif key == "tags" and isinstance(value, list):
                out[key] = [*out.get(key, []), *(t for t in value if t not in out.get(key, []))]
            else:
                out[key] = value
    return out


def _choices(entry: Mapping[str, Any], one: str, many: str, kind: type, where: str, default: Any) -> list[Any]:
    if one in entry and many in entry:
        raise MatrixError(f"{where}: give either {one!r} or {many!r}, not both")
    if many in entry:
        values = _typed(entry[many], list, f"{where}: {many}")
    elif one in entry:
        values = entry[one] if isinstance(entry[one], list) else [entry[one]]
    else:
        if default is None:
            raise MatrixError(f"{where}: {one!r} is required")
        values = [default]
    if not values:
        raise MatrixError(f"{where}: {many if many in entry else one}: empty list")
    for value in values:
        _typed(value, kind, f"{where}: {many if many in entry else one}")
    return values


def _expand(entry: dict[str, Any], where: str) -> list[dict[str, Any]]:
    scenarios = _choices(entry, "scenario", "scenarios", str, where, None)
    faults = _choices(entry, "fault", "faults", str, where, "none")
    seeds = _choices(entry, "seed", "seeds", int, where, 0)
    for seed in seeds:
        if seed < 0:
            raise MatrixError(f"{where}: seed: must be >= 0, got {seed}")
    if "name" in entry and len(scenarios) * len(faults) * len(seeds) > 1 and "{" not in str(entry["name"]):
        raise MatrixError(f"{where}: name: {entry['name']!r} names {len(scenarios) * len(faults) * len(seeds)} "
                          "expanded cells; use placeholders such as '{scenario}', '{fault}' or '{seed}'")
    return [{**entry, "scenario": s, "fault": f, "seed": n} for s in scenarios for f in faults for n in seeds]


def default_cell_name(robot: str, scenario: str, fault: str, seed: int) -> str:
    """``robot-scenario[-fault][-sSEED]``: the fault and the seed only when they are not none/0."""
    name = f"{robot}-{scenario}"
    if fault != "none":
        name += f"-{fault}"
    if seed:
        name += f"-s{seed}"
    return name


def _make_cell(entry: dict[str, Any], robot: str, where: str) -> Cell:
    scenario, fault, seed = entry["scenario"], entry["fault"], entry["seed"]
    if "name" in entry:
        template = _typed(entry["name"], str, f"{where}: name")
        fields = {f for _, f, _, _ in string.Formatter().parse(template) if f is not None}
        bad = fields - {"robot", "scenario", "fault", "seed"}
        if bad:
            raise MatrixError(f"{where}: name: unknown placeholder(s) {', '.join(sorted(bad))}; "
                              "known: robot, scenario, fault, seed")
        name = template.format(robot=robot, scenario=scenario, fault=fault, seed=seed)
    else:
        name = default_cell_name(robot, scenario, fault, seed)
    if not name or any(c in name for c in "/\\\0") or name.startswith("."):
        raise MatrixError(f"{where}: name: {name!r} cannot name a folder")
    params = _typed(entry.get("params", {}), dict, f"{where}: params")
    fault_params = _typed(entry.get("fault_params", {}), dict, f"{where}: fault_params")
    timeout = float(_typed(entry.get("timeout_s", DEFAULT_TIMEOUT_S), float, f"{where}: timeout_s"))
    if not (timeout > 0 and math.isfinite(timeout)):
        raise MatrixError(f"{where}: timeout_s: must be a finite number > 0, got {timeout!r}")
    tags = _typed(entry.get("tags", []), list, f"{where}: tags")
    for tag in tags:
        _typed(tag, str, f"{where}: tags")
    criteria = _criteria(_typed(entry.get("criteria", {}), dict, f"{where}: criteria"), where)
    control = _typed(entry.get("control", "none"), str, f"{where}: control")
    expect = _typed(entry.get("expect", "pass"), str, f"{where}: expect")
    if expect not in ("pass", "fail"):
        raise MatrixError(f"{where}: expect: must be \"pass\" or \"fail\", got {expect!r}")
    expect_failed = _typed(entry.get("expect_failed", []), list, f"{where}: expect_failed")
    for figure in expect_failed:
        _typed(figure, str, f"{where}: expect_failed")
    if expect == "fail" and not expect_failed:
        raise MatrixError(f"{where}: expect = \"fail\" needs expect_failed, the figures that must fail")
    if expect == "pass" and expect_failed:
        raise MatrixError(f"{where}: expect_failed is only for cells with expect = \"fail\"")
    return Cell(name=name, robot=robot, scenario=scenario, fault=fault, seed=seed, params=dict(params),
                fault_params=dict(fault_params), criteria=criteria, timeout_s=timeout, tags=tuple(tags),
                control=control, expect=expect, expect_failed=tuple(expect_failed))


def _criteria(table: Mapping[str, Any], where: str) -> tuple[Criterion, ...]:
    out = []
    for figure, rule in table.items():
        at = f"{where}: criteria.{figure}"
        if not isinstance(rule, dict) or len(rule) != 1:
            raise MatrixError(f"{at}: must be a table with one of {', '.join(CRITERION_OPS)}, "
                              f"e.g. {{ max = 0.02 }}; got {rule!r}")
        (op, limit), = rule.items()
        if op not in CRITERION_OPS:
            raise MatrixError(f"{at}: unknown op {op!r}; known: {', '.join(CRITERION_OPS)} "
                              "(max: value <= limit, min: value >= limit)")
        limit = _typed(limit, float, f"{at}.{op}")
        if not math.isfinite(limit):
            raise MatrixError(f"{at}.{op}: must be a finite number, got {limit!r}")
        out.append(Criterion(figure, CRITERION_OPS[op], float(limit)))
    return tuple(out)


def _validate(cell: Cell, harness: RobotHarness, where: str) -> None:
    if cell.scenario not in harness.scenarios:
        raise MatrixError(f"{where}: scenario: unknown {cell.robot} scenario {cell.scenario!r}; "
                          f"known: {', '.join(harness.scenarios)}")
    if cell.fault not in harness.fault_names():
        raise MatrixError(f"{where}: fault: unknown {cell.robot} fault {cell.fault!r}; "
                          f"known: {', '.join(harness.fault_names())}")
    try:
        cell.spec(harness)
    except (ValueError, TypeError) as exc:
        raise MatrixError(f"{where}: {exc}") from None


# ----------------------------------------------------------------------------------------------- criteria


def apply_criteria(result: CellResult, criteria: Sequence[Criterion]) -> CellResult:
    """A copy of ``result`` whose figures carry the matrix's criteria (limit and op set by figure name);
    a criterion on a figure the cell did not produce fails the cell with an error that names it."""
    figures = list(result.figures)
    by_name = {f.name: i for i, f in enumerate(figures)}
    missing = []
    daemon_figures = []
    for c in criteria:
        if c.figure in by_name and figures[by_name[c.figure]].source == "daemon":
            daemon_figures.append(c.figure)
        elif c.figure in by_name:
            i = by_name[c.figure]
            figures[i] = dataclasses.replace(figures[i], limit=c.limit, op=c.op)
        else:
            missing.append(c.figure)
            figures.append(Figure(c.figure, None, limit=c.limit, op=c.op,
                                  description="criterion from the matrix; the cell did not produce this figure"))
    error = result.error
    if daemon_figures and error is None:
        error = (f"criteria name figure(s) that are the daemon's own report, which never decides a verdict: "
                 f"{', '.join(daemon_figures)}")
    if missing and error is None:
        produced = ", ".join(f.name for f in result.figures) or "none"
        error = (f"criteria name figure(s) the cell did not produce: {', '.join(missing)} "
                 f"(it produced: {produced})")
    return dataclasses.replace(result, figures=figures, error=error)
