"""One cell engine for every robot: :func:`run_cell` drives a :class:`RobotHarness` through one cell.

A robot plugs into the harness by one module with a :class:`RobotHarness` subclass (registered in
:data:`HARNESSES`), the shape of python-can's ``BusABC``: the engine owns the sequence, the harness
fills small hooks.

    simulator ──endpoints file──► connect (relays for link faults) ──► daemon config ──► daemon
        │                                                                               │
        └──────────── wait_active (health "active") ── start_scenario ── run_scenario ──┘
                                            stop (exit codes) ── judge (simulator record + scenario) ── plot

Every cell, whatever the robot:
- the simulator runs under SCHED_FIFO below the daemons (``hil.cpu_load.device_realtime_prefix``)
  where the machine permits it, with the kernel's unbound (pty) workers above the load
  (``hil.cpu_layout``: one cell at a time), gets the device faults of the plan (``--fault-plan``) and a SIGUSR1
  at the scenario's start (the plan clock's t = 0, recorded by the simulator);
- the host faults (``cpu_load``) start before the daemon and run until the cell ends;
- a negative control (``CellSpec.control``) replaces the daemon by one that must fail the cell;
- the judge reads only what the simulator recorded and what the scenario defines. Figures the
  daemon reports about itself are information (``Figure.source == "daemon"``) and carry no limit;
- a cell with no judged figure fails (:attr:`hil.report.CellResult.passed`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import math
import os
import shutil
import signal
import sys
import threading
import time
import traceback
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from faults.catalogue import CatalogueFault, fault_plan, robot_faults
from faults.plans import DEVICE_FAULTS, HOST_FAULTS, LINK_FAULTS, NO_FAULT, FaultPlan
from hil.cpu_layout import KernelWorkers, claim_kernel_workers
from hil.cpu_load import device_realtime_prefix
from hil.process import (
    ManagedProcess,
    ProcessFailedError,
    check_alive,
    read_json,
    stop_all,
    wait_for_endpoints,
    wait_for_health_state,
)
from hil.report import CellResult, Figure

#: Robot name → "module:HarnessClass" (imported when first needed).
HARNESSES: dict[str, str] = {
    "mwor": "hil.robots.mwor:MworHarness",
    "quad": "hil.robots.quad:QuadHarness",
    "sphere": "hil.robots.sphere:SphereHarness",
}

#: Negative controls every harness offers: name → what the substituted daemon does.
GENERIC_CONTROLS: dict[str, str] = {
    "idle": "a daemon that reports itself active and does nothing (no link opened, no command sent)",
}
EXPECTATIONS = ("pass", "fail")


class CellSpecError(ValueError):
    """A cell that cannot run as specified; the message names the robot and the bad item."""


@dataclass(frozen=True)
class CellSpec:
    """Everything one cell runs: robot × scenario × fault × seed, the harness's parameters
    (``params``, a frozen dataclass of the robot's ``Params`` type, limits included), an optional
    negative ``control`` in place of the daemon, and whether the cell is expected to fail
    (``expect = "fail"``: it passes only when every figure in ``expect_failed`` is judged and fails)."""

    robot: str
    scenario: str
    fault: str
    plan: FaultPlan
    seed: int
    params: Any
    name: str
    control: str = "none"
    expect: str = "pass"
    expect_failed: tuple[str, ...] = ()

    @property
    def link_plan(self) -> FaultPlan:
        return self.plan.only(LINK_FAULTS)

    @property
    def device_plan(self) -> FaultPlan:
        return self.plan.only(DEVICE_FAULTS)

    @property
    def host_plan(self) -> FaultPlan:
        return self.plan.only(HOST_FAULTS)


# ------------------------------------------------------------------------------------------- parameters


def build_params(params_type: type, overrides: Mapping[str, Any] | None, where: str,
                 fixed: Sequence[str] = ()) -> Any:
    """``params_type`` (a frozen dataclass) with ``overrides`` applied, checked the same way for
    every robot: unknown keys, a number that is not finite (inf, nan) or not a number, a string,
    bool or list of the wrong type are refused (CellSpecError naming ``where`` and the key).
    A field whose default is None takes None or a finite number. ``fixed``: fields a cell cannot set."""
    overrides = dict(overrides or {})
    fields = {f.name: f for f in dataclasses.fields(params_type) if f.name not in fixed}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise CellSpecError(f"{where}: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    hints = typing.get_type_hints(params_type)
    for key, value in overrides.items():
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        _check_value(key, value, default, hints.get(key), where)
        if isinstance(value, list):
            overrides[key] = tuple(value)
    try:
        return params_type(**overrides)
    except (TypeError, ValueError) as exc:
        raise CellSpecError(f"{where}: {exc}") from None


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_value(key: str, value: Any, default: Any, hint: Any, where: str) -> None:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise CellSpecError(f"{where}: parameter {key} must be true or false, got {value!r}")
    elif _is_number(default) or (default is None and value is not None):
        if default is None and not _is_number(value) and not isinstance(value, str):
            raise CellSpecError(f"{where}: parameter {key} must be a finite number, got {value!r}")
        if _is_number(value) and not math.isfinite(value):
            raise CellSpecError(f"{where}: parameter {key} must be a finite number, got {value!r}")
        if _is_number(default) and not _is_number(value):
            raise CellSpecError(f"{where}: parameter {key} must be a finite number, got {value!r}")
        if isinstance(default, int) and not isinstance(default, bool) and hint is int and not isinstance(value, int):
            raise CellSpecError(f"{where}: parameter {key} must be an integer, got {value!r}")
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise CellSpecError(f"{where}: parameter {key} must be a string, got {value!r}")
    elif isinstance(default, tuple):
        if not isinstance(value, list | tuple):
            raise CellSpecError(f"{where}: parameter {key} must be an array, got {value!r}")
        for item in value:
            if _is_number(item) and not math.isfinite(item):
                raise CellSpecError(f"{where}: parameter {key} must hold finite numbers, got {value!r}")


# ------------------------------------------------------------------------------------------- the harness


@dataclass
class CellRun:
    """The state of one running cell, handed to every harness hook."""

    out_dir: Path
    spec: CellSpec
    harness: RobotHarness
    progress: Callable[[str], None] = print
    sim: ManagedProcess | None = None
    daemon: ManagedProcess | None = None
    endpoints: dict[str, Any] = field(default_factory=dict)
    daemon_endpoints: dict[str, Any] = field(default_factory=dict)
    relays: list[Any] = field(default_factory=list)
    loads: list[ManagedProcess] = field(default_factory=list)
    #: the kernel's pty workers raised above the load while the cell runs (hil.cpu_layout)
    kernel_workers: KernelWorkers | None = None
    #: monotonic and wall-clock time of the scenario's start (the plan's t = 0), when it started
    t_start: float | None = None
    t_start_wall: float | None = None
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    #: anything a harness keeps between its hooks
    extra: dict[str, Any] = field(default_factory=dict)
    _topics: dict[str, dict[str, list]] = field(default_factory=dict)

    @property
    def params(self) -> Any:
        return self.spec.params

    @property
    def health_path(self) -> Path:
        return self.out_dir / "health.json"

    @property
    def sim_record(self) -> Path:
        return self.out_dir / "sim.mcap"

    @property
    def daemon_record(self) -> Path:
        return self.out_dir / "daemon.mcap"

    def processes(self) -> tuple[ManagedProcess, ...]:
        return tuple(p for p in (self.sim, self.daemon) if p is not None)

    def check_alive(self) -> None:
        check_alive(*self.processes())

    def health(self) -> dict:
        """The daemon's health file (information for progress lines; never judged)."""
        return read_json(self.health_path)

    def sim_topics(self) -> dict[str, list]:
        """Every record of the simulator's telemetry, by topic (read once, after the processes stopped)."""
        return self._read("sim", self.sim_record)

    def daemon_topics(self) -> dict[str, list]:
        """The daemon's own telemetry, by topic: information for the report, never for a criterion."""
        return self._read("daemon", self.daemon_record)

    def _read(self, key: str, path: Path) -> dict[str, list]:
        if key not in self._topics:
            from onboard.runtime.telemetry import read_telemetry

            out: dict[str, list] = {}
            if path.exists():
                for record in read_telemetry(path):
                    out.setdefault(record.topic, []).append(record)
            self._topics[key] = out
        return self._topics[key]

    def sleep_until(self, t_monotonic: float, report_every_s: float = 5.0,
                    status: Callable[[], str] | None = None) -> None:
        """Wait until ``t_monotonic``, checking both processes are alive; a progress line every
        ``report_every_s`` s (``status()`` adds to it)."""
        next_report = time.monotonic() + report_every_s
        while (now := time.monotonic()) < t_monotonic:
            self.check_alive()
            if now >= next_report:
                since = 0.0 if self.t_start is None else now - self.t_start
                line = f"[{self.spec.name}] {since:5.1f} s"
                if status is not None:
                    with contextlib.suppress(OSError, ValueError, KeyError):
                        line += "  " + status()
                self.progress(line)
                next_report += report_every_s
            time.sleep(min(0.1, max(0.0, t_monotonic - now)))


def jetbridge_command() -> list[str]:
    """The installed ``jetbridge`` console script beside this interpreter (as deployed)."""
    script = Path(sys.executable).with_name("jetbridge")
    if script.exists():
        return [str(script)]
    found = shutil.which("jetbridge")
    if found:
        return [found]
    return [sys.executable, "-m", "onboard.cli"]


#: A ``jetbridge`` executable the cells run the daemons from instead of this install's (e.g. the
#: robot's base install in another virtual environment); ``jetbridge hil run --daemon-command``.
DAEMON_COMMAND_ENV = "JETBRIDGE_HIL_DAEMON"


def daemon_command() -> list[str]:
    """The ``jetbridge`` that runs the daemons: ``$JETBRIDGE_HIL_DAEMON`` when set, else this install's."""
    override = os.environ.get(DAEMON_COMMAND_ENV)
    return [override] if override else jetbridge_command()


class RobotHarness:
    """What the engine needs of one robot. Subclasses set the class attributes and fill the hooks
    ``simulator_argv``, ``daemon_config``, ``run_scenario`` and ``judge`` (the rest have defaults)."""

    robot: ClassVar[str]
    #: frozen dataclass of a cell's parameters (scenario settings and limits)
    Params: ClassVar[type]
    #: scenario name → one line on what it does and what is judged
    scenarios: ClassVar[Mapping[str, str]]
    #: robot-specific negative controls: name → what the substituted daemon does
    controls: ClassVar[Mapping[str, str]] = {}
    #: the name of the daemon's config file in the cell's folder
    config_name: ClassVar[str] = "daemon.toml"

    # ---- the catalogue side
    def faults(self) -> dict[str, CatalogueFault]:
        return robot_faults(self.robot)

    def fault_names(self) -> tuple[str, ...]:
        return ("none", *self.faults())

    def control_names(self) -> tuple[str, ...]:
        return ("none", *GENERIC_CONTROLS, *self.controls)

    def not_applicable(self, scenario: str, fault: str) -> str | None:
        """Why ``fault`` cannot apply to ``scenario`` (None: it can). Matrix validation shows it."""
        return None

    def make_params(self, scenario: str, overrides: Mapping[str, Any] | None) -> Any:
        """The cell's parameters for ``scenario`` (the default: ``Params`` with the overrides)."""
        return build_params(self.Params, overrides, self.robot)

    def cell_spec(self, scenario: str, fault: str = "none", seed: int = 0, params: Mapping[str, Any] | None = None,
                  fault_params: Mapping[str, Any] | None = None, *, name: str | None = None, control: str = "none",
                  expect: str = "pass", expect_failed: Sequence[str] = ()) -> CellSpec:
        """One cell of this robot; CellSpecError names the bad scenario, fault, key or value."""
        r = self.robot
        if scenario not in self.scenarios:
            raise CellSpecError(f"{r}: unknown scenario {scenario!r}; known: {', '.join(self.scenarios)}")
        if fault not in self.fault_names():
            raise CellSpecError(f"{r}: unknown fault {fault!r}; known: {', '.join(self.fault_names())}")
        why = self.not_applicable(scenario, fault)
        if why:
            raise CellSpecError(f"{r}: fault {fault!r} cannot apply to scenario {scenario!r}: {why}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise CellSpecError(f"{r}: seed must be an integer >= 0, got {seed!r}")
        if control not in self.control_names():
            raise CellSpecError(f"{r}: unknown control {control!r}; known: {', '.join(self.control_names())}")
        if expect not in EXPECTATIONS:
            raise CellSpecError(f"{r}: expect must be one of {', '.join(EXPECTATIONS)}, got {expect!r}")
        if expect == "fail" and not expect_failed:
            raise CellSpecError(f"{r}: expect = 'fail' needs expect_failed: the figures that must fail")
        if expect == "pass" and expect_failed:
            raise CellSpecError(f"{r}: expect_failed given for a cell expected to pass")
        try:
            if fault == "none":
                plan = fault_plan(r, "none", seed, fault_params)
            else:
                plan = self.faults()[fault].plan(seed, fault_params)
        except ValueError as exc:
            raise CellSpecError(str(exc)) from None
        p = self.make_params(scenario, params)
        if name is None:
            name = f"{r}-{scenario}" + ("" if fault == "none" else f"-{fault}") + (f"-s{seed}" if seed else "")
            name += "" if control == "none" else f"-control-{control}"
        return CellSpec(r, scenario, fault, plan, seed, p, name, control, expect, tuple(expect_failed))

    # ---- the cell's hooks, in the order the engine calls them
    def simulator_argv(self, run: CellRun) -> list[str]:
        """The simulator's command line (the engine adds ``--fault-plan`` for device faults);
        it must write its endpoints to ``run.out_dir / "endpoints.json"`` and record to ``run.sim_record``."""
        raise NotImplementedError

    def connect(self, run: CellRun, endpoints: dict[str, Any]) -> dict[str, Any]:
        """The endpoints the daemon is given: the simulator's, or a fault relay's placed between
        (append relays to ``run.relays``; each has ``set_t0``, ``stop`` and ``stats``)."""
        return dict(endpoints)

    def daemon_config(self, run: CellRun, endpoints: dict[str, Any]) -> str:
        """The daemon's configuration (TOML text, the deployed format) naming ``endpoints``."""
        raise NotImplementedError

    def daemon_argv(self, run: CellRun, config_path: Path) -> list[str]:
        return [*daemon_command(), "daemon", self.robot, "--config", str(config_path)]

    def control_argv(self, run: CellRun, control: str, config_path: Path) -> list[str]:
        """The command line of a negative control daemon (``controls``; "idle" is generic)."""
        if control == "idle":
            return [sys.executable, "-m", "hil.controls", "idle", "--health", str(run.health_path)]
        raise CellSpecError(f"{self.robot}: control {control!r} has no command")

    def wait_active(self, run: CellRun, timeout_s: float = 60.0) -> None:
        """Until the daemon's health file reports "active" (the one state every daemon reaches)."""
        wait_for_health_state(run.health_path, "active", run.processes(), timeout_s)

    def start_scenario(self, run: CellRun) -> None:
        """The plan's t = 0: the relays' clocks start and the simulator gets SIGUSR1 (it records the
        moment). The default starts now; a harness may wait for its own start condition first."""
        run.t_start = time.monotonic()
        run.t_start_wall = time.time()
        for relay in run.relays:
            relay.set_t0(run.t_start)
        if run.sim is not None and run.sim.alive():
            os.kill(run.sim.pid, signal.SIGUSR1)

    def run_scenario(self, run: CellRun) -> None:
        """Block until the scenario is over (``run.sleep_until`` checks the processes on the way)."""
        raise NotImplementedError

    def stop(self, run: CellRun) -> None:
        """Stop the daemon (SIGTERM), the relays, then the simulator; record their exit codes."""
        if run.daemon is not None:
            run.exit_codes["daemon"] = run.daemon.terminate(10.0)
        for relay in run.relays:
            relay.stop()
        if run.sim is not None:
            run.exit_codes["simulator"] = run.sim.terminate(10.0)

    def judge(self, run: CellRun) -> list[Figure]:
        """The cell's figures from ``run.sim_topics()`` and the scenario's definition."""
        raise NotImplementedError

    def plot(self, run: CellRun) -> list[Path]:
        return []


def load_harness(robot: str) -> RobotHarness:
    """The registered harness of ``robot``; ValueError for an unknown robot."""
    target = HARNESSES.get(robot)
    if target is None:
        raise ValueError(f"unknown robot {robot!r}; known: {', '.join(sorted(HARNESSES))}")
    module_name, _, class_name = target.partition(":")
    harness_type = getattr(importlib.import_module(module_name), class_name, None)
    if harness_type is None:
        raise ValueError(f"robot {robot!r}: {module_name} has no {class_name or 'harness class'} "
                         "(the HIL cell contract)")
    harness = harness_type()
    if not isinstance(harness, RobotHarness):
        raise ValueError(f"robot {robot!r}: {target} is not a RobotHarness")
    return harness


def register_harness(robot: str, target: str) -> None:
    """Add (or replace) a robot: ``target`` is "module:HarnessClass"."""
    HARNESSES[robot] = target


# ------------------------------------------------------------------------------------------- the engine


def run_cell(out_dir: Path, spec: CellSpec, progress: Callable[[str], None] = print,
             harness: RobotHarness | None = None) -> CellResult:
    """Run one cell in ``out_dir`` and judge it; never leaves a process behind."""
    harness = harness or load_harness(spec.robot)
    out_dir = Path(out_dir).absolute()
    out_dir.mkdir(parents=True, exist_ok=True)
    result = CellResult(name=spec.name, robot=spec.robot, scenario=spec.scenario, fault=spec.fault,
                        expect=spec.expect, expect_failed=spec.expect_failed, control=spec.control)
    run = CellRun(out_dir, spec, harness, progress)
    t0 = time.monotonic()
    restore_scheduling: Callable[[], None] = _nothing
    try:
        for stale in ("endpoints.json", "health.json", "faults.json"):
            (out_dir / stale).unlink(missing_ok=True)
        argv = harness.simulator_argv(run)
        if spec.device_plan.windows:
            argv += ["--fault-plan", str(spec.device_plan.save(out_dir / "fault_plan.json"))]
        # the device the simulator stands for has its own processor: the onboard computer's load does not
        # slow it; the kernel's pty workers run above the load, so it does not hold a byte back
        run.kernel_workers = claim_kernel_workers(out_dir)
        progress(f"[{spec.name}] kernel workers: {run.kernel_workers.note}")
        argv = device_realtime_prefix() + argv
        run.sim = ManagedProcess("simulator", argv, out_dir / "sim.log")
        run.endpoints = wait_for_endpoints(out_dir / "endpoints.json", run.sim, 60.0)
        progress(f"[{spec.name}] simulator up: {', '.join(f'{k} {v}' for k, v in run.endpoints.items())}")
        if spec.host_plan.windows:
            from hil.cpu_load import start_cpu_load

            run.loads = start_cpu_load(out_dir, spec.host_plan)
            progress(f"[{spec.name}] cpu load: {len(run.loads)} perception process(es) beside the daemon")
        run.daemon_endpoints = harness.connect(run, run.endpoints)
        config_path = out_dir / harness.config_name
        config_path.write_text(harness.daemon_config(run, run.daemon_endpoints))
        daemon_argv = (harness.daemon_argv(run, config_path) if spec.control == "none"
                       else harness.control_argv(run, spec.control, config_path))
        run.daemon = ManagedProcess("daemon", daemon_argv, out_dir / "daemon.log")
        if any(getattr(relay, "realtime_priority", None) is not None for relay in run.relays):
            restore_scheduling = _harness_thread_realtime()  # after the daemon's start: it must not inherit it
        harness.wait_active(run)
        progress(f"[{spec.name}] daemon active" + ("" if spec.control == "none" else f" (control: {spec.control})"))
        harness.start_scenario(run)
        cpu0, wall0 = run.daemon.cpu_seconds(), time.monotonic()
        harness.run_scenario(run)
        cpu1, wall1 = run.daemon.cpu_seconds(), time.monotonic()
        if run.daemon.exited_at is not None:  # a daemon that ends its mission: its CPU over its life
            wall1 = min(wall1, run.daemon.exited_at)
        harness.stop(run)
        restore_scheduling()
        restore_scheduling = _nothing
        _stop_loads(run)
        result.figures = harness.judge(run)
        if not any(f.name == "daemon_cpu_measured" for f in result.figures):
            result.figures.append(Figure(
                "daemon_cpu_measured", None if cpu0 is None or cpu1 is None or wall1 <= wall0
                else 100.0 * (cpu1 - cpu0) / (wall1 - wall0), "% of one core",
                description="the daemon process's CPU time over the scenario / its wall time (the harness's "
                "measure from /proc)"))
        if spec.host_plan.windows:
            from hil.cpu_load import cpu_load_figures

            result.figures += cpu_load_figures(out_dir)
        try:
            result.plots = harness.plot(run)
        except Exception:  # a picture that cannot be drawn never changes the verdict; the log says why
            result.logs["plot"] = traceback.format_exc()
    except (ProcessFailedError, OSError, KeyError, ValueError) as exc:
        result.error = f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, ProcessFailedError):  # a fault of the harness or its judge: where it came from
            result.logs["harness_traceback"] = traceback.format_exc()
    finally:
        restore_scheduling()
        _stop_loads(run)
        for relay in run.relays:
            try:
                relay.stop()
            except Exception as exc:  # a relay that fails to stop must not hide the cell's result
                result.logs["relay"] = f"stopping the relay failed: {exc}"
        stop_all((run.sim, run.daemon), result.logs)
        if run.kernel_workers is not None:
            run.kernel_workers.release()
        result.duration_s = time.monotonic() - t0
    return result


#: SCHED_FIFO priority of the harness's threads while a tap runs: above the simulator (40) and
#: the load, below the wire taps' threads (45) and the daemon (50).
HARNESS_PRIORITY = 44
#: The interpreter's switch interval (s) while a cell runs: a tap's thread waits at most this long
#: for the harness's thread to hand over the GIL.
HARNESS_SWITCH_INTERVAL_S = 2e-4


def _nothing() -> None:
    """Nothing to restore."""


def _harness_thread_realtime() -> Callable[[], None]:
    """Put the harness's threads under SCHED_FIFO :data:`HARNESS_PRIORITY` (where the machine allows
    it) with a short switch interval, for the scenario: the wire taps' threads share the interpreter,
    and any thread preempted by the perception load while it holds the GIL (an ordinary thread waits
    for the next scheduler tick, up to 4 ms) would hold their stamps back. Threads already under a
    real-time policy (the taps) keep theirs. Returns what restores all of it."""
    interval = sys.getswitchinterval()
    before: dict[int, tuple[int, os.sched_param]] = {}
    for tid in _own_threads():
        try:
            policy = os.sched_getscheduler(tid)
            if policy in (os.SCHED_FIFO, os.SCHED_RR):
                continue
            param = os.sched_getparam(tid)
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(HARNESS_PRIORITY))
        except (OSError, AttributeError):
            continue
        before[tid] = (policy, param)
    sys.setswitchinterval(HARNESS_SWITCH_INTERVAL_S)

    def restore() -> None:
        sys.setswitchinterval(interval)
        for tid, (policy, param) in before.items():
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, policy, param)

    return restore


def _own_threads() -> list[int]:
    """The thread ids of this process (the calling one first)."""
    own = threading.get_native_id()
    try:
        others = [int(name) for name in os.listdir("/proc/self/task") if int(name) != own]
    except OSError:
        others = []
    return [own, *others]


def _stop_loads(run: CellRun) -> None:
    for proc in run.loads:
        proc.terminate(5.0)
    run.loads = []


def exit_code_figures(run: CellRun, daemon_expected: int | None = 0) -> list[Figure]:
    """The processes' exit codes as judged figures (each exactly the expected code; None: not judged)."""
    figures = [Figure("simulator_exit_code", _code(run, "simulator"), "", 0.0, "==", "0 = clean stop on SIGTERM")]
    if daemon_expected is not None:
        figures.append(Figure("daemon_exit_code", _code(run, "daemon"), "", float(daemon_expected), "==",
                              f"exactly {daemon_expected}"))
    return figures


def _code(run: CellRun, name: str) -> float | None:
    code = run.exit_codes.get(name)
    return None if code is None else float(code)


__all__ = ["EXPECTATIONS", "GENERIC_CONTROLS", "HARNESSES", "NO_FAULT", "CellRun", "CellSpec", "CellSpecError",
           "RobotHarness", "build_params", "exit_code_figures", "jetbridge_command", "load_harness",
           "register_harness", "run_cell"]
