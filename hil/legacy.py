"""Adapters that run a robot's former run module (``hil.<robot>_run``) under the one engine's API
until its harness module is in place."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from faults.catalogue import fault_plan
from faults.plans import NO_FAULT, FaultPlan
from hil.engine import CellSpec, CellSpecError, RobotHarness
from hil.report import CellResult


class LegacyHarness(RobotHarness):
    module: str = ""

    def _module(self) -> Any:
        return importlib.import_module(self.module)

    def fault_names(self) -> tuple[str, ...]:
        return tuple(self._module().FAULT_NAMES)

    @property
    def scenarios(self) -> dict[str, str]:  # type: ignore[override]
        return {name: "" for name in self._module().SCENARIO_NAMES}

    def cell_spec(self, scenario: str, fault: str = "none", seed: int = 0, params: Mapping[str, Any] | None = None,
                  fault_params: Mapping[str, Any] | None = None, *, name: str | None = None, control: str = "none",
                  expect: str = "pass", expect_failed: Sequence[str] = ()) -> CellSpec:
        if control != "none":
            raise CellSpecError(f"{self.robot}: controls need the robot's harness module")
        try:
            legacy = self._module().cell_spec(scenario, fault, seed, params, fault_params)
        except (ValueError, TypeError) as exc:
            raise CellSpecError(str(exc)) from None
        try:
            plan = fault_plan(self.robot, fault, seed, fault_params)
        except ValueError:
            plan = legacy.fault if isinstance(getattr(legacy, "fault", None), FaultPlan) else NO_FAULT
        return CellSpec(self.robot, scenario, fault, plan, seed, legacy, name or legacy.name, control, expect,
                        tuple(expect_failed))

    def run_legacy(self, out_dir: Path, spec: CellSpec, progress: Callable[[str], None]) -> CellResult:
        result = self._module().run_cell(out_dir, spec.params, progress)
        result.expect, result.expect_failed, result.control = spec.expect, spec.expect_failed, spec.control
        return result


class MworLegacy(LegacyHarness):
    robot = "mwor"
    module = "hil.mwor_run"


class QuadLegacy(LegacyHarness):
    robot = "quad"
    module = "hil.quad_run"


class SphereLegacy(LegacyHarness):
    robot = "sphere"
    module = "hil.sphere_run"
