"""The one daemon lifecycle: hook order, health states at each transition, errors and exit codes,
SIGTERM, [realtime] applied between configure and activate, and the shared OutputConfig."""

from __future__ import annotations

import json
import os
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from core.clock import SimClock
from onboard.runtime import lifecycle
from onboard.runtime.config import load_config
from onboard.runtime.daemon import OutputConfig
from onboard.runtime.health import HEALTH_STATES
from onboard.runtime.lifecycle import LifecycleDaemon, LifecycleError
from onboard.runtime.loop import LoopTick
from onboard.runtime.realtime import RealtimeConfig, RealtimeStatus
from onboard.runtime.telemetry import read_telemetry


@dataclass(frozen=True)
class ToyConfig:
    rate_hz: float = 100.0
    ticks: int = 5
    fail_in: str = ""
    realtime: RealtimeConfig | None = None
    output: OutputConfig = field(default_factory=OutputConfig)


class Toy(LifecycleDaemon[ToyConfig]):
    name = "toy"
    config_type = ToyConfig

    def __init__(self, config: ToyConfig, clock: SimClock | None = None) -> None:
        super().__init__(config, clock=clock or SimClock())
        self.calls: list[str] = []
        self.ticks: list[LoopTick | None] = []

    def _hook(self, name: str) -> None:
        self.calls.append(name)
        if self.config.fail_in == name:
            raise LifecycleError(f"{name} broke", code=3) if name == "configure" else RuntimeError(f"{name} broke")

    def loop_rate_hz(self) -> float | None:
        return self.config.rate_hz or None

    def on_configure(self) -> None:
        self._hook("configure")

    def on_activate(self) -> None:
        self._hook("activate")

    def step(self, tick: LoopTick | None) -> bool | None:
        self.ticks.append(tick)
        if len(self.ticks) == 3:
            self._hook("step")
            if self.config.fail_in == "safe":
                self.set_safe("sensor stale")
        return len(self.ticks) < self.config.ticks

    def on_deactivate(self) -> None:
        self._hook("deactivate")

    def on_finalize(self) -> None:
        self._hook("finalize")

    def health_fields(self) -> dict[str, Any]:
        return {"ticks": len(self.ticks)}


def _states(docs: list[dict]) -> list[str]:
    out: list[str] = []
    for d in docs:
        if not out or out[-1] != d["state"]:
            out.append(d["state"])
    return out


def _cfg(tmp_path: Path, **kw: Any) -> ToyConfig:
    return ToyConfig(output=OutputConfig(telemetry=tmp_path / "t" / "toy.mcap", health=tmp_path / "h" / "health.json"),
                     **kw)


def test_clean_run_goes_through_every_state(tmp_path: Path, published: list[dict]) -> None:
    toy = Toy(_cfg(tmp_path))
    assert toy.run() == 0
    assert toy.calls == ["configure", "activate", "step", "deactivate", "finalize"]
    assert len(toy.ticks) == 5 and all(isinstance(t, LoopTick) for t in toy.ticks)
    assert toy.ticks[1].start - toy.ticks[0].start == pytest.approx(0.01)  # 100 Hz on the sim clock
    assert _states(published) == ["configuring", "inactive", "active", "deactivating", "finalized"]
    assert set(_states(published)) <= set(HEALTH_STATES)
    final = json.loads((tmp_path / "h" / "health.json").read_text())
    assert final["state"] == "finalized" and final["ticks"] == 5 and final["loop"]["ticks"] == 5
    recs = list(read_telemetry(tmp_path / "t" / "toy.mcap"))
    assert [r.payload["state"] for r in recs if r.topic == "/toy/lifecycle"] == \
        ["inactive", "active", "deactivating", "finalized"]
    assert any(r.topic == "/toy/loop" for r in recs)


def test_free_running_daemon_steps_back_to_back(tmp_path: Path) -> None:
    toy = Toy(_cfg(tmp_path, rate_hz=0.0, ticks=4))
    assert toy.run() == 0 and toy.ticks == [None] * 4 and toy.loop is None


def test_configure_error_is_fault_with_its_code(tmp_path: Path, published: list[dict]) -> None:
    toy = Toy(_cfg(tmp_path, fail_in="configure"))
    assert toy.run() == 3
    assert toy.calls == ["configure", "finalize"]  # never activated: nothing to bring to rest
    assert _states(published) == ["configuring", "fault"]
    assert "configure broke" in published[-1]["last_error"]


def test_step_error_is_fault_and_still_brings_the_robot_to_rest(tmp_path: Path, published: list[dict]) -> None:
    toy = Toy(_cfg(tmp_path, fail_in="step"))
    assert toy.run() == 1
    assert toy.calls == ["configure", "activate", "step", "deactivate", "finalize"]
    assert _states(published) == ["configuring", "inactive", "active", "fault"]
    assert published[-1]["last_error"] == "RuntimeError: step broke"


def test_deactivate_error_after_a_clean_stop_is_a_fault(tmp_path: Path, published: list[dict]) -> None:
    toy = Toy(_cfg(tmp_path, fail_in="deactivate"))
    assert toy.run() == 1
    assert toy.calls[-1] == "finalize" and _states(published)[-1] == "fault"


def test_safe_state_is_published(tmp_path: Path, published: list[dict]) -> None:
    toy = Toy(_cfg(tmp_path, fail_in="safe"))
    assert toy.run() == 0
    assert "safe" in _states(published)
    assert next(d for d in published if d["state"] == "safe")["safe_reason"] == "sensor stale"


def test_sigterm_stops_cleanly_and_handlers_are_restored(tmp_path: Path, published: list[dict]) -> None:
    class Killed(Toy):
        def step(self, tick: LoopTick | None) -> bool | None:
            self.ticks.append(tick)
            if len(self.ticks) == 3:
                os.kill(os.getpid(), signal.SIGTERM)
            return True

    before = signal.getsignal(signal.SIGTERM)
    toy = Killed(_cfg(tmp_path, ticks=10**9))
    assert toy.run() == 0
    assert 3 <= len(toy.ticks) <= 4
    assert _states(published)[-2:] == ["deactivating", "finalized"]
    assert signal.getsignal(signal.SIGTERM) is before


def test_stop_during_configure_skips_activation(tmp_path: Path, published: list[dict]) -> None:
    class Early(Toy):
        def on_configure(self) -> None:
            super().on_configure()
            self.request_stop()

    toy = Early(_cfg(tmp_path))
    assert toy.run() == 0 and toy.calls == ["configure", "finalize"] and toy.ticks == []
    assert _states(published) == ["configuring", "inactive", "finalized"]


def test_realtime_applied_between_configure_and_activate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         published: list[dict]) -> None:
    order: list[str] = []

    def fake(cfg: RealtimeConfig) -> RealtimeStatus:
        order.append(f"realtime {cfg.policy}/{cfg.priority}")
        return RealtimeStatus("other", 0, False, "SCHED_FIFO refused: EPERM (test)")

    class Tracked(Toy):
        def _hook(self, name: str) -> None:
            order.append(name)
            super()._hook(name)

    monkeypatch.setattr(lifecycle, "apply_realtime", fake)
    toy = Tracked(_cfg(tmp_path, realtime=RealtimeConfig(priority=60)))
    assert toy.run() == 0
    assert order[:3] == ["configure", "realtime fifo/60", "activate"]
    assert toy.realtime_status is not None and not toy.realtime_status.realtime
    assert published[-1]["realtime"]["fallback_reason"].startswith("SCHED_FIFO refused")


def test_no_realtime_table_leaves_scheduling_alone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lifecycle, "apply_realtime", lambda cfg: pytest.fail("applied without [realtime]"))
    toy = Toy(_cfg(tmp_path))
    assert toy.run() == 0 and toy.realtime_status is None


def test_main_loads_the_config_and_runs(tmp_path: Path) -> None:
    good = tmp_path / "toy.toml"
    good.write_text(f'ticks = 2\n[output]\nhealth = "{tmp_path}/hh.json"\nhealth_period_s = 0.5\n'
                    '[realtime]\npolicy = "other"\nlock_memory = false\n')
    assert Toy.main(good, log_format="text") == 0
    doc = json.loads((tmp_path / "hh.json").read_text())
    assert doc["state"] == "finalized" and doc["realtime"]["policy"] == "other"
    bad = tmp_path / "bad.toml"
    bad.write_text("[output]\nhealth_period_s = -1\n")
    assert Toy.main(bad, log_format="text") == 2


def test_output_config_from_toml_and_extended(tmp_path: Path) -> None:
    from onboard.daemons.lanes import LanesOutputConfig

    p = tmp_path / "o.toml"
    p.write_text('telemetry = "a.mcap"\nhealth = "h.json"\njsonl = "f.jsonl"\nhealth_period_s = 2\n')
    out = load_config(p, LanesOutputConfig)
    assert isinstance(out, OutputConfig)
    assert (out.telemetry, out.health, out.jsonl, out.health_period_s) == (
        tmp_path / "a.mcap", tmp_path / "h.json", tmp_path / "f.jsonl", 2.0)


def test_an_unwritable_health_file_is_exit_2_not_a_crash(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the health file's folder should be")
    cfg = ToyConfig(output=OutputConfig(telemetry=None, health=blocker / "health.json"))
    toy = Toy(cfg)
    assert toy.run() == 2
    assert toy.calls == ["finalize"]  # never configured, never activated
