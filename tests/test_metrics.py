"""Prometheus metrics (``onboard.runtime.metrics``): histogram buckets on known ticks, the server on
loopback scraped and parsed, port 0 serving nothing, a non-loopback host refused, a port in use
leaving the daemon running, and the MWOR daemon's metrics scraped while it drives the simulated
OpenCR."""

from __future__ import annotations

import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from prometheus_client import generate_latest
from prometheus_client.parser import text_string_to_metric_families

from core.clock import SimClock
from onboard.daemons.mwor import MworConfig, MworDaemon, OpenCRLinkConfig, OutputConfig, SafetyConfig, TrajectoryConfig
from onboard.runtime import lifecycle
from onboard.runtime.config import ConfigError, config_from_dict
from onboard.runtime.lifecycle import LifecycleDaemon
from onboard.runtime.loop import FixedRateLoop, LoopTick
from onboard.runtime.metrics import (
    JITTER_BUCKETS_S,
    BucketCounts,
    DaemonMetrics,
    LoopMetrics,
    MetricsConfig,
    MetricsSample,
    period_buckets,
)
from onboard.runtime.realtime import RealtimeConfig, RealtimeStatus
from sim_backends.mwor_sim import LockstepMworSimulator

Families = dict[str, Any]


def _parse(text: str) -> Families:
    return {f.name: f for f in text_string_to_metric_families(text)}


def _scrape(url: str) -> Families:
    with urllib.request.urlopen(url, timeout=5.0) as response:
        assert response.status == 200
        return _parse(response.read().decode())


def _value(families: Families, sample_name: str, **labels: str) -> float:
    family = families[sample_name.removesuffix("_total").removesuffix("_count").removesuffix("_sum")]
    found = [s.value for s in family.samples
             if s.name == sample_name and all(s.labels.get(k) == v for k, v in labels.items())]
    assert len(found) == 1, f"{sample_name}{labels}: {found}"
    return found[0]


def _buckets(families: Families, name: str) -> dict[float, float]:
    return {float(s.labels["le"]): s.value for s in families[name].samples if s.name == f"{name}_bucket"}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _metrics_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.endswith("-metrics")]


# ------------------------------------------------------------------------------ the histograms
def test_bucket_counts_follow_the_le_rule() -> None:
    counts = BucketCounts((1.0, 2.0, 5.0))
    for v in (0.5, 1.0, 1.0001, 2.0, 4.9, 7.0, 100.0):
        counts.observe(v)
    assert counts.counts == [2, 2, 1, 2]  # ≤1, (1,2], (2,5], +Inf
    assert counts.cumulative() == [("1.0", 2.0), ("2.0", 4.0), ("5.0", 5.0), ("+Inf", 7.0)]
    assert counts.count == 7 and counts.sum == pytest.approx(116.4001)
    with pytest.raises(ValueError, match="strictly increasing"):
        BucketCounts((1.0, 1.0))


def test_period_buckets_sit_around_the_nominal_period() -> None:
    bounds = period_buckets(0.01)
    assert bounds[0] == 0.005 and 0.01 in bounds and bounds[-1] == 0.11
    assert all(b > 0 for b in period_buckets(0.004))  # T − 5 ms would be negative: left out
    with pytest.raises(ValueError):
        period_buckets(0.0)


def test_loop_histograms_of_hand_made_ticks_give_known_bucket_counts() -> None:
    metrics = DaemonMetrics("mwor")
    loop = metrics.loop = LoopMetrics(0.01)
    # (dt, missed): the first tick has no period; then on time, 0.3 ms late, 1.2 ms early, and one
    # after a skipped deadline 0.2 ms late (a missed tick, not 10 ms of jitter)
    for index, (dt, missed) in enumerate([(0.01, 0), (0.01, 0), (0.0103, 0), (0.0088, 0), (0.0202, 1)]):
        loop.observe(LoopTick(index=index, deadline=0.0, start=0.0, dt=dt, missed=missed))
    families = _parse(generate_latest(metrics.registry).decode())
    period = _buckets(families, "jetbridge_loop_period_seconds")
    assert period[0.008] == 0 and period[0.009] == 1 and period[0.01] == 2 and period[0.0105] == 3
    assert period[0.02] == 3 and period[0.035] == 4 and period[float("inf")] == 4
    assert _value(families, "jetbridge_loop_period_seconds_sum", robot="mwor") == pytest.approx(0.0493)
    jitter = _buckets(families, "jetbridge_loop_jitter_seconds")
    assert set(jitter) == {*JITTER_BUCKETS_S, float("inf")}
    assert jitter[25e-6] == 1 and jitter[100e-6] == 1 and jitter[250e-6] == 2 and jitter[500e-6] == 3
    assert jitter[1e-3] == 3 and jitter[2e-3] == 4 and jitter[float("inf")] == 4
    assert _value(families, "jetbridge_loop_jitter_seconds_count", robot="mwor") == 4


def test_overruns_and_missed_ticks_come_from_the_loop_itself() -> None:
    clock = SimClock()
    metrics = DaemonMetrics("sphere")

    def body(tick: LoopTick) -> bool:
        if tick.index == 3:
            clock.advance(0.025)  # ends 2.5 periods late: one overrun, two deadlines skipped
        return tick.index < 8

    loop = FixedRateLoop(100.0, clock, body)
    tracked = metrics.track_loop(loop)
    loop.body = lambda tick: (tracked.observe(tick), body(tick))[1]
    loop.run()
    families = _parse(generate_latest(metrics.registry).decode())
    assert loop.stats.overruns == 1 and loop.stats.missed == 2
    assert _value(families, "jetbridge_loop_overruns_total", robot="sphere") == 1
    assert _value(families, "jetbridge_loop_missed_ticks_total", robot="sphere") == 2
    assert _value(families, "jetbridge_loop_nominal_period_seconds", robot="sphere") == 0.01
    # ticks 0-3 and 6-8 ran (4 and 5 skipped): 6 periods; the one across the skip is 3 T long and,
    # starting on its deadline, no jitter
    period = _buckets(families, "jetbridge_loop_period_seconds")
    assert period[0.0101] == 5 and period[0.02] == 5 and period[0.035] == 6 and period[float("inf")] == 6
    assert _buckets(families, "jetbridge_loop_jitter_seconds")[25e-6] == 6


# ------------------------------------------------------------------------------ the server
def test_served_on_loopback_scraped_and_parsed_then_closed() -> None:
    def sample(s: MetricsSample) -> None:
        s.link("opencr", True, 2)
        s.commands_sent(41, "body_velocity")
        s.sensor_age("opencr_state", 0.012)
        s.sensor_age("imu", None)

    metrics = DaemonMetrics("mwor", sample=sample)
    metrics.set_state("active")
    metrics.error("opencr_transaction")
    metrics.error("opencr_transaction")
    metrics.observe_latency("model", 0.030)
    port = metrics.start(0)
    try:
        assert metrics.url == f"http://127.0.0.1:{port}/metrics"
        families = _scrape(metrics.url)
    finally:
        metrics.stop()
    assert _value(families, "jetbridge_lifecycle_state", robot="mwor", jetbridge_lifecycle_state="active") == 1
    assert _value(families, "jetbridge_lifecycle_state", robot="mwor", jetbridge_lifecycle_state="safe") == 0
    assert _value(families, "jetbridge_errors_total", robot="mwor", kind="opencr_transaction") == 2
    assert _value(families, "jetbridge_link_up", robot="mwor", link="opencr") == 1
    assert _value(families, "jetbridge_link_losses_total", robot="mwor", link="opencr") == 2
    assert _value(families, "jetbridge_commands_sent_total", robot="mwor", kind="body_velocity") == 41
    assert _value(families, "jetbridge_sensor_age_seconds", robot="mwor", sensor="opencr_state") == 0.012
    assert _value(families, "jetbridge_sensor_age_seconds", robot="mwor", sensor="imu") == float("inf")
    latency = {float(s.labels["le"]): s.value for s in families["jetbridge_inference_latency_seconds"].samples
               if s.name.endswith("_bucket") and s.labels["stage"] == "model"}
    assert latency[0.02] == 0 and latency[0.035] == 1
    assert "jetbridge_loop_period_seconds" not in families  # no loop tracked
    assert metrics.port is None and not _metrics_threads()
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2.0)


def test_a_failing_sample_still_serves_the_fixed_metrics() -> None:
    def broken(_s: MetricsSample) -> None:
        raise RuntimeError("driver gone")

    metrics = DaemonMetrics("quad", sample=broken)
    families = _parse(generate_latest(metrics.registry).decode())
    assert _value(families, "jetbridge_lifecycle_state", robot="quad", jetbridge_lifecycle_state="configuring") == 1


def test_a_non_loopback_host_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"metrics: host must be '127\.0\.0\.1', got '0\.0\.0\.0'"):
        config_from_dict({"metrics": {"port": 9101, "host": "0.0.0.0"}}, MworConfig)
    with pytest.raises(ConfigError, match=r"metrics\.port"):
        config_from_dict({"metrics": {"port": 70000}}, MworConfig)
    assert config_from_dict({"metrics": {"port": 9101}}, MworConfig).metrics == MetricsConfig(port=9101)
    with pytest.raises(ValueError, match=r"127\.0\.0\.1"):
        DaemonMetrics("mwor").start(0, "0.0.0.0")


# ------------------------------------------------------------------------------ in the lifecycle
@dataclass(frozen=True)
class TickConfig:
    output: OutputConfig = field(default_factory=OutputConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)


class TickDaemon(LifecycleDaemon[TickConfig]):
    """100 Hz in simulated time; ``on_tick(daemon, tick)`` runs in each step; stops after 60 ticks."""

    name = "ticker"
    config_type = TickConfig

    def __init__(self, config: TickConfig, on_tick: Callable[[TickDaemon, LoopTick], None]) -> None:
        super().__init__(config, clock=SimClock())
        self.on_tick = on_tick
        self.ticks = 0

    def loop_rate_hz(self) -> float:
        return 100.0

    def step(self, tick: LoopTick | None) -> bool:
        assert tick is not None
        self.ticks += 1
        self.on_tick(self, tick)
        return self.ticks < 60

    def metrics_sample(self, sample: MetricsSample) -> None:
        sample.link("bus", True, 0)
        sample.commands_sent(self.ticks)


def test_the_scaffold_serves_state_loop_and_errors_while_active() -> None:
    port = _free_port()
    seen: dict[str, Families] = {}

    def on_tick(daemon: TickDaemon, tick: LoopTick) -> None:
        if daemon.ticks == 5:
            daemon.count_error("bus_timeout")
        if daemon.ticks == 50:
            seen["scrape"] = _scrape(f"http://127.0.0.1:{port}/metrics")

    daemon = TickDaemon(TickConfig(metrics=MetricsConfig(port=port)), on_tick)
    assert daemon.run() == 0
    families = seen["scrape"]
    assert _value(families, "jetbridge_lifecycle_state", robot="ticker", jetbridge_lifecycle_state="active") == 1
    assert _value(families, "jetbridge_commands_sent_total", robot="ticker", kind="command") == 50
    assert _value(families, "jetbridge_errors_total", robot="ticker", kind="bus_timeout") == 1
    # ticks 2..49 observed (each after its step; the first has no period of its own)
    assert _value(families, "jetbridge_loop_period_seconds_count", robot="ticker") == 48
    assert _buckets(families, "jetbridge_loop_jitter_seconds")[25e-6] == 48  # simulated time: exact periods
    assert daemon.health.fields["metrics"] == f"http://127.0.0.1:{port}/metrics"
    assert daemon.metrics is None and not _metrics_threads()  # stopped after finalize
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2.0)


def test_port_zero_starts_nothing() -> None:
    seen: list[tuple[Any, list[str]]] = []
    daemon = TickDaemon(TickConfig(), lambda d, _t: seen.append((d.metrics, _metrics_threads())))
    assert daemon.config.metrics.port == 0 and not daemon.config.metrics.enabled
    assert daemon.run() == 0
    assert seen and all(m is None and threads == [] for m, threads in seen)
    assert "metrics" not in daemon.health.fields


def test_a_port_in_use_leaves_the_daemon_running_without_metrics() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        daemon = TickDaemon(TickConfig(metrics=MetricsConfig(port=port)), lambda d, _t: None)
        assert daemon.run() == 0
    assert daemon.ticks == 60
    assert daemon.health.fields["metrics"].startswith(f"off: cannot serve the metrics on 127.0.0.1:{port}")


# ------------------------------------------------------------------------------ a real daemon
def test_mwor_metrics_scraped_while_it_drives_the_simulated_opencr(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    def no_realtime(_cfg: RealtimeConfig) -> RealtimeStatus:
        return RealtimeStatus("other", 0, False, "not applied in this test")

    monkeypatch.setattr(lifecycle, "apply_realtime", no_realtime)
    clock = SimClock()
    sim = LockstepMworSimulator(clock).start()
    port = _free_port()
    url = f"http://127.0.0.1:{port}/metrics"
    scrapes: list[tuple[float, Families]] = []

    def listener(_t_old: float, t_new: float) -> None:  # runs in the daemon's loop thread
        if len(scrapes) < 2 and t_new >= 0.8 * (len(scrapes) + 1):
            scrapes.append((t_new, _scrape(url)))

    try:
        config = MworConfig(
            opencr=OpenCRLinkConfig(port=sim.serial_path, response_timeout_s=0.2),  # a busy test machine
            trajectory=TrajectoryConfig(kind="line", duration=1.5, start_delay_s=0.2, speed=0.2),
            safety=SafetyConfig(when_done="exit"),
            output=OutputConfig(health=tmp_path / "health.json"),
            metrics=MetricsConfig(port=port),
        )
        daemon = MworDaemon(config, clock=clock)
        clock.add_listener(listener)
        assert daemon.run() == 0, daemon.last_error
    finally:
        sim.close()
    assert len(scrapes) == 2
    (_, first), (_, second) = scrapes
    for families in (first, second):
        assert _value(families, "jetbridge_lifecycle_state", robot="mwor", jetbridge_lifecycle_state="active") == 1
        assert _value(families, "jetbridge_link_up", robot="mwor", link="opencr") == 1
        assert _value(families, "jetbridge_link_losses_total", robot="mwor", link="opencr") == 0
        assert 0.0 <= _value(families, "jetbridge_sensor_age_seconds", robot="mwor", sensor="opencr_state") < 0.05
        assert _value(families, "jetbridge_loop_nominal_period_seconds", robot="mwor") == 0.02
    sent = [_value(f, "jetbridge_commands_sent_total", robot="mwor", kind="body_velocity") for f in (first, second)]
    ticks = [_value(f, "jetbridge_loop_period_seconds_count", robot="mwor") for f in (first, second)]
    assert 0 < sent[0] < sent[1] <= daemon.commands_sent
    assert 0 < ticks[0] < ticks[1] and ticks[1] - ticks[0] == pytest.approx(0.8 * 50, abs=2)


@pytest.mark.slow
@pytest.mark.hil
def test_metrics_of_the_daemon_process_under_hil(tmp_path: Path) -> None:
    """The deployed shape: ``jetbridge sim mwor`` and ``jetbridge daemon mwor`` as processes, the
    daemon's metrics scraped twice over loopback while it drives (about 15 s)."""
    from hil.engine import jetbridge_command
    from hil.process import ManagedProcess, wait_for_endpoints, wait_for_health_state
    from onboard.runtime.config import dump_config

    sim = ManagedProcess("simulator", [*jetbridge_command(), "sim", "mwor", "--no-lidar", "--endpoints",
                                       str(tmp_path / "endpoints.json")], tmp_path / "sim.log")
    daemon = None
    try:
        endpoints = wait_for_endpoints(tmp_path / "endpoints.json", sim, 60.0)
        port = _free_port()
        config = MworConfig(opencr=OpenCRLinkConfig(port=endpoints["opencr"]),
                            trajectory=TrajectoryConfig(kind="line", duration=20.0, start_delay_s=0.0, speed=0.2),
                            output=OutputConfig(health=tmp_path / "health.json"), metrics=MetricsConfig(port=port))
        (tmp_path / "mwor.toml").write_text(dump_config(config))
        daemon = ManagedProcess("daemon", [*jetbridge_command(), "daemon", "mwor", "--config",
                                           str(tmp_path / "mwor.toml")], tmp_path / "daemon.log")
        health = wait_for_health_state(tmp_path / "health.json", "active", (sim, daemon), 30.0)
        assert health["metrics"] == f"http://127.0.0.1:{port}/metrics"
        first = _scrape(health["metrics"])
        time.sleep(1.0)
        second = _scrape(health["metrics"])
    finally:
        if daemon is not None:
            assert daemon.terminate(10.0) == 0, daemon.log_tail()
        sim.terminate(10.0)
    for families in (first, second):
        assert _value(families, "jetbridge_lifecycle_state", robot="mwor", jetbridge_lifecycle_state="active") == 1
        assert _value(families, "jetbridge_link_up", robot="mwor", link="opencr") == 1
    ticks = [_value(f, "jetbridge_loop_period_seconds_count", robot="mwor") for f in (first, second)]
    sent = [_value(f, "jetbridge_commands_sent_total", robot="mwor", kind="body_velocity") for f in (first, second)]
    assert ticks[1] - ticks[0] > 0.5 * 50 and 0 < sent[0] < sent[1]
    with pytest.raises(urllib.error.URLError):  # the daemon has stopped: nothing listens
        urllib.request.urlopen(health["metrics"], timeout=2.0)
