"""TOML config loading: every error class names file and dotted key; paths; dump round trip."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.runtime.config import ConfigError, bounded, config_from_dict, dump_config, load_config


@dataclass(frozen=True)
class LoopCfg:
    rate_hz: float = bounded(100.0, gt=0, le=200, doc="control rate, Hz")
    max_catch_up: int = bounded(0, ge=0)


@dataclass(frozen=True)
class Gains:
    kp: tuple[float, ...] = bounded((1.0, 1.0, 1.0), ge=0.0)
    ki: tuple[float, float] = (0.1, 0.2)


@dataclass(frozen=True)
class ControlCfg:
    mode: Literal["pi", "ff"] = "pi"
    gains: Gains = field(default_factory=Gains)
    kp: tuple[float, ...] = (1.0, 2.0)
    enabled: bool = True


@dataclass(frozen=True)
class Sensor:
    name: str
    rate_hz: float = bounded(50.0, gt=0)


@dataclass(frozen=True)
class RobotCfg:
    robot: str
    model: Path = Path("/opt/models/policy.onnx")
    log_dir: Path | None = None
    serial: str | None = None
    loop: LoopCfg = field(default_factory=LoopCfg)
    control: ControlCfg = field(default_factory=ControlCfg)
    sensors: tuple[Sensor, ...] = ()
    ids: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.robot == "bad":
            raise ValueError("robot must not be 'bad'")


GOOD = """
robot = "mwor"
model = "models/policy.onnx"
log_dir = "/var/log/jetbridge"
ids = [1, 2]
sensors = [{name = "imu", rate_hz = 200}, {name = "cam"}]

[loop]
rate_hz = 100          # an integer is fine for a float field

[control]
mode = "ff"
kp = [1, 2.5]

[control.gains]
kp = [0.5, 0.5, 0.25]
"""


def _write(tmp_path: Path, text: str, name: str = "mwor.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _error(tmp_path: Path, text: str, cls: type = RobotCfg) -> str:
    with pytest.raises(ConfigError) as ei:
        load_config(_write(tmp_path, text), cls)
    return str(ei.value)


def test_load_good_file_types_and_path_resolution(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, GOOD), RobotCfg)
    assert cfg.robot == "mwor"
    assert cfg.model == tmp_path / "models" / "policy.onnx"  # relative to the file's folder
    assert cfg.log_dir == Path("/var/log/jetbridge")  # absolute kept
    assert cfg.serial is None
    assert cfg.loop.rate_hz == 100.0 and isinstance(cfg.loop.rate_hz, float)
    assert cfg.control.mode == "ff" and cfg.control.kp == (1.0, 2.5)
    assert cfg.control.gains.kp == (0.5, 0.5, 0.25) and cfg.control.gains.ki == (0.1, 0.2)
    assert cfg.sensors == (Sensor("imu", 200.0), Sensor("cam", 50.0))
    assert cfg.ids == [1, 2]
    # relative path via config_from_dict: base_dir, or kept relative without one
    assert config_from_dict({"robot": "x", "model": "a.onnx"}, RobotCfg, base_dir=Path("/cfg")).model == \
        Path("/cfg/a.onnx")
    assert config_from_dict({"robot": "x", "model": "a.onnx"}, RobotCfg).model == Path("a.onnx")


R = 'robot = "m"\n'


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (R + '[control]\nkp = [1, "fast"]', "control.kp[1]: expected a number, got 'fast'"),
        (R + "[loop]\nrate_hz = 500", "loop.rate_hz: 500 is out of range (must be > 0 and <= 200)"),
        (R + '[contrl]\nmode = "pi"', "unknown key 'contrl' (did you mean 'control'?)"),
        (R + '[control]\nmdoe = "pi"', "unknown key 'control.mdoe' (did you mean 'control.mode'?)"),
        ("[loop]\nrate_hz = 50", "missing required key 'robot'"),
        ("robot = 3", "robot: expected a string, got 3"),
        (R + "[loop]\nmax_catch_up = 1.5", "loop.max_catch_up: expected an integer, got 1.5"),
        (R + "[loop]\nmax_catch_up = -1", "loop.max_catch_up: -1 is out of range (must be >= 0)"),
        (R + "[control]\nenabled = 1", "control.enabled: expected a boolean, got 1"),
        (R + '[control]\nmode = "PI"', "control.mode: expected one of 'pi', 'ff', got 'PI'"),
        (R + "[control.gains]\nki = [1.0]", "control.gains.ki: expected an array of 2 elements, got 1"),
        (R + "[control.gains]\nkp = [1.0, -2.0]", "control.gains.kp[1]: -2.0 is out of range (must be >= 0)"),
        (R + "control = 3", "control: expected a table, got 3"),
        (R + "model = 3", "model: expected a path (string), got 3"),
        (R + "sensors = [{rate_hz = 5}]", "missing required key 'sensors[0].name'"),
        (R + 'sensors = [{name = "a", rate_hz = 0}]', "sensors[0].rate_hz: 0 is out of range (must be > 0)"),
        (R + "[loop]\nrate_hz = nan", "loop.rate_hz: nan is out of range"),
        ('robot = "bad"', "(top level): robot must not be 'bad'"),
    ],
)
def test_every_error_names_file_and_key(tmp_path: Path, text: str, expected: str) -> None:
    msg = _error(tmp_path, text)
    assert f"mwor.toml: {expected}" in msg, msg


def test_all_problems_reported_at_once(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(_write(tmp_path, '[loop]\nrate_hz = 0\nrat = 1\n[control]\nmode = "x"'), RobotCfg)
    assert len(ei.value.problems) == 4, ei.value.problems
    assert all(line.startswith(str(tmp_path / "mwor.toml") + ": ") for line in str(ei.value).splitlines())


def test_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    msg = _error(tmp_path, 'robot = "m"\n[loop]\nrate_hz = = 3\n')
    assert "mwor.toml: TOML syntax error" in msg and "line 3" in msg


def test_missing_file_and_non_dataclass(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read"):
        load_config(tmp_path / "nope.toml", RobotCfg)
    with pytest.raises(TypeError):
        config_from_dict({}, dict)


def test_dict_source_name_in_message() -> None:
    with pytest.raises(ConfigError, match=r"^<dict>: missing required key 'robot'$"):
        config_from_dict({}, RobotCfg)


def test_dump_round_trip(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, GOOD), RobotCfg)
    text = dump_config(cfg)
    assert "# control rate, Hz; range > 0 and <= 200" in text and "[control.gains]" in text
    (tmp_path / "deployed").mkdir()
    assert load_config(_write(tmp_path / "deployed", text), RobotCfg) == cfg  # paths were absolute
    assert config_from_dict(tomllib.loads(text), RobotCfg) == cfg


@dataclass(frozen=True)
class Scalars:
    s: str
    f: float
    i: int
    b: bool
    v: tuple[float, ...]


@settings(max_examples=150, deadline=None)
@given(
    s=st.text(),
    f=st.floats(allow_nan=False),
    i=st.integers(min_value=-(2**63), max_value=2**63 - 1),
    b=st.booleans(),
    v=st.lists(st.floats(allow_nan=False, allow_infinity=True), max_size=5).map(tuple),
)
def test_dump_round_trip_property(s: str, f: float, i: int, b: bool, v: tuple[float, ...]) -> None:
    obj = Scalars(s, f, i, b, v)
    back = config_from_dict(tomllib.loads(dump_config(obj)), Scalars)
    assert back == obj
    assert math.copysign(1.0, back.f) == math.copysign(1.0, f)  # -0.0 survives


def test_bounded_rejects_mutable_default() -> None:
    with pytest.raises(TypeError):
        bounded([1.0])
