"""One daemon lifecycle for every onboard daemon (in the style of ros2_control's lifecycle nodes).

A daemon derives from :class:`LifecycleDaemon` and fills in its hooks; :meth:`LifecycleDaemon.run`
is the one scaffold that drives them and writes each transition to the health file
(``onboard.runtime.health.HEALTH_STATES``)::

    configuring ──on_configure()──▶ inactive ──[realtime]── on_activate() ──▶ active
        active: step(tick) at loop_rate_hz() (FixedRateLoop), or back to back when it is None,
                until SIGTERM/SIGINT, request_stop() or step() returning False
    active ──▶ deactivating ──on_deactivate()──▶ on_finalize() ──▶ finalized

* ``on_configure``: open the links and the daemon's own outputs (the telemetry log and the health
  file of :class:`~onboard.runtime.daemon.OutputConfig` are opened before it, as ``self.telemetry``
  and ``self.health``);
* ``[realtime]``: when the configuration has a ``realtime`` table (:class:`RealtimeConfig`), it is
  applied between configure and activate to every thread of the process (threads started in
  ``on_configure``, readers and the telemetry flusher, included; threads started later inherit
  it); the achieved :class:`RealtimeStatus` goes to the log and the health file (``realtime``);
* ``on_activate``: start driving (enable the motors, arm, start the readers); after it, the
  first-call costs of what every step uses are paid (numpy's percentile imports ``numpy.ma``, 20–40
  ms) and every object made so far goes to the collector's permanent generation (``gc.freeze``), so
  a full collection never walks the start-up's modules and configuration and stalls a period;
* ``step``: one period of work; ``set_safe(reason)`` marks the daemon "safe" (it keeps stepping
  and holds the robot safe), ``set_active()`` back;
* ``on_deactivate``: bring the robot to rest (runs whenever activation was attempted, also after
  an error); ``on_finalize``: close everything (runs always).

An exception from a hook puts the daemon in "fault" at once (health published, ``last_error``);
deactivate and finalize still run, and :meth:`on_error` gives the exit code (default: the code of
a :class:`LifecycleError`, 2 for an OSError of the outputs, 1 for anything else, logged with its
traceback). A clean stop exits 0. The health fields of :meth:`health_fields` (and the loop's
statistics under ``loop``) are published every ``output.health_period_s`` s and at each transition.

Under systemd (``Type=notify``, ``$NOTIFY_SOCKET``; :mod:`onboard.runtime.sdnotify`) the scaffold
tells the manager how it stands: ``STATUS=`` with the state at each change (with the reason of
"safe" and the error of "fault"), ``READY=1`` on entering "active", ``STOPPING=1`` before
``on_deactivate`` runs (the manager's watchdog stops; ``TimeoutStopSec=`` bounds the rest). With
``WatchdogSec=`` (``$WATCHDOG_USEC``) the loop pings ``WATCHDOG=1`` itself, after a step has
returned and at most every half period, so a step that stalls stops the pings and the manager
kills the daemon, even though its process and threads are alive. A step that runs its own long
timed loop (a mission phase) calls :meth:`LifecycleDaemon.watchdog_alive` in it. Without
``$NOTIFY_SOCKET`` none of this costs anything.

With ``[metrics] port`` (:class:`~onboard.runtime.metrics.MetricsConfig`) the scaffold serves the
daemon's Prometheus metrics (:mod:`onboard.runtime.metrics`) on 127.0.0.1 from before
``on_configure`` to after ``on_finalize``: the lifecycle state, errors by kind (``<phase>_failed``
for a hook's exception, and what the daemon counts with :meth:`LifecycleDaemon.count_error`), the
loop histograms (each tick observed after ``step``), and what :meth:`LifecycleDaemon.metrics_sample`
reports at each scrape. A port that cannot be bound is logged and written to the health file
(``metrics``), and the daemon runs on without metrics.
"""

from __future__ import annotations

import faulthandler
import gc
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any, ClassVar, Generic, Literal, TypeVar

import numpy as np

from core.clock import Clock, WallClock
from core.logging import get_logger
from onboard.runtime.daemon import OutputConfig, daemon_main
from onboard.runtime.health import HealthReporter, HealthState
from onboard.runtime.live import LiveServer, LiveServerError
from onboard.runtime.loop import FixedRateLoop, LoopTick
from onboard.runtime.metrics import DaemonMetrics, MetricsConfig, MetricsSample
from onboard.runtime.realtime import RealtimeConfig, RealtimeStatus, apply_realtime
from onboard.runtime.sdnotify import Notifier, Watchdog
from onboard.runtime.telemetry import TelemetryWriter

__all__ = ["LifecycleDaemon", "LifecycleError", "OutputConfig", "Phase"]

ConfigT = TypeVar("ConfigT")
Phase = Literal["configure", "activate", "active", "deactivate", "finalize"]
#: A daemon asked to stop and still alive this long later writes every thread's stack to stderr (s;
#: below the 10 s a supervisor waits before SIGKILL).
STOP_STACK_DUMP_S = 8.0


def _warm_up() -> None:
    """Pay the first-call costs the loop would otherwise pay in a period: numpy's percentile (the
    loop statistics of every health publication) imports ``numpy.ma`` on first use, 20–40 ms."""
    np.percentile(np.zeros(4), [50.0, 95.0, 99.0])


class LifecycleError(Exception):
    """A hook's failure with its exit code (e.g. 2: configuration or set-up, 3: a link or source lost)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


class LifecycleDaemon(Generic[ConfigT]):
    """Base of a daemon: hooks (override) and the one run scaffold (:meth:`run`).

    ``name``: the daemon's name (logger ``jetbridge.<name>``, telemetry ``/<name>/lifecycle`` and
    ``/<name>/loop``); ``config_type``: its configuration dataclass (for :meth:`main`).
    """

    name: ClassVar[str] = "daemon"
    config_type: ClassVar[type[Any]]

    def __init__(self, config: ConfigT, *, clock: Clock | None = None) -> None:
        self.config = config
        self.clock: Clock = clock if clock is not None else WallClock()
        self.log = get_logger(f"jetbridge.{self.name}")
        self.health: HealthReporter = HealthReporter(None, clock=self.clock)
        self.telemetry: TelemetryWriter | None = None
        self.realtime_status: RealtimeStatus | None = None
        self.loop: FixedRateLoop | None = None
        self.stop_requested = False
        self.last_error: str | None = None
        self.state: HealthState = "configuring"
        self.notifier: Notifier = Notifier(env={})  # the service manager's, set by run() from the environment
        self.watchdog: Watchdog | None = None
        #: The daemon's metrics while served (None: ``[metrics] port = 0``, or not running under run()).
        self.metrics: DaemonMetrics | None = None
        self._notified_status: str | None = None
        self._ready_sent = False

    # ------------------------------------------------------------------------------ the hooks
    def loop_rate_hz(self) -> float | None:
        """Rate of ``step`` (Hz); None: call it back to back (a daemon paced by its input)."""
        return None

    def on_configure(self) -> None:
        """Open the links and the daemon's own outputs."""

    def on_activate(self) -> None:
        """Start driving."""

    def step(self, tick: LoopTick | None) -> bool | None:
        """One period of work (``tick`` None when not on a fixed-rate loop); False stops the daemon."""
        raise NotImplementedError

    def on_deactivate(self) -> None:
        """Bring the robot to rest."""

    def on_finalize(self) -> None:
        """Close everything that on_configure opened (also after a failed configure)."""

    def health_fields(self) -> dict[str, Any]:
        """Fields merged into the health file at each publication."""
        return {}

    def on_error(self, exc: Exception, phase: Phase) -> int:
        """Log ``exc`` raised in ``phase`` and return the exit code (may set ``last_error``)."""
        if isinstance(exc, LifecycleError):
            self.log.error(f"{phase} failed: {exc}", extra={"error": str(exc), "phase": phase})
            return exc.code
        if isinstance(exc, OSError) and phase == "configure":
            self.log.error(f"cannot set up the daemon: {exc}", extra={"error": str(exc), "phase": phase})
            return 2
        self.log.exception(f"{phase} failed", extra={"phase": phase})
        return 1

    def output_config(self) -> OutputConfig | None:
        """The configuration's ``output`` table (an OutputConfig or a dataclass deriving from it)."""
        out = getattr(self.config, "output", None)
        return out if isinstance(out, OutputConfig) else None

    def realtime_config(self) -> RealtimeConfig | None:
        """The configuration's ``realtime`` table; None: scheduling left as it is."""
        rt = getattr(self.config, "realtime", None)
        return rt if isinstance(rt, RealtimeConfig) else None

    def metrics_config(self) -> MetricsConfig | None:
        """The configuration's ``metrics`` table; None: no metrics."""
        cfg = getattr(self.config, "metrics", None)
        return cfg if isinstance(cfg, MetricsConfig) else None

    def metrics_sample(self, sample: MetricsSample) -> None:
        """Report the daemon's own values at a scrape (on the metrics server's thread): its links,
        commands sent, sensor ages. Read what the daemon already keeps; never block."""

    # ------------------------------------------------------------------------------ for the hooks
    def count_error(self, kind: str) -> None:
        """Count one error of ``kind`` in ``jetbridge_errors_total`` (nothing without metrics)."""
        metrics = self.metrics
        if metrics is not None:
            metrics.error(kind)

    def request_stop(self) -> None:
        """Stop after the current step (thread- and signal-safe)."""
        self.stop_requested = True
        if self.loop is not None:
            self.loop.stop()

    def set_safe(self, reason: str) -> None:
        """Mark the daemon "safe" (stopped driving on purpose, still running); logged once."""
        if self.state != "safe":
            self.log.warning(f"safe: {reason}", extra={"reason": reason})
        self._set_state("safe", safe_reason=reason)

    def set_active(self) -> None:
        """Back to "active" after ``set_safe``."""
        self._set_state("active", safe_reason=None)

    def watchdog_alive(self) -> None:
        """Tell the service manager's watchdog the daemon progresses (sent at most every half
        period; one clock read otherwise, nothing without a watchdog). The scaffold calls it after
        every step; a step that runs its own long timed loop calls it in each of its periods."""
        watchdog = self.watchdog
        if watchdog is not None:
            watchdog.alive()

    def publish_health(self, *, force: bool = False) -> None:
        """Publish the health file now if due (or ``force``), with :meth:`health_fields`."""
        if not (force or self.health.due()):
            return
        fields = self.health_fields()
        if self.loop is not None and self.loop.stats.ticks:
            fields["loop"] = self.loop.stats.summary()
        self.health.update(**fields)
        line = self.health.maybe_publish(force=force)
        if line is not None:
            self.log.info(line)

    # ------------------------------------------------------------------------------ the scaffold
    def run(self) -> int:
        """Drive the lifecycle to its end; the exit code (0: stopped cleanly)."""
        previous = self._install_signals()
        self._open_notifier()
        code, final = 0, "finalized"
        activated = False
        phase: Phase = "configure"
        try:
            out = self.output_config()
            self.health = HealthReporter(out.health if out else None,
                                         period=out.health_period_s if out else 1.0, clock=self.clock)
            self._start_metrics()
            try:
                self._transition("configuring")
                self.telemetry = self._open_outputs(out)
                self.on_configure()
                self._transition("inactive")
                if not self.stop_requested:
                    phase, activated = "activate", True
                    self._apply_realtime()
                    self.on_activate()
                    _warm_up()
                    gc.collect()
                    gc.freeze()
                    self._transition("active")
                    phase = "active"
                    self._run_active()
            except Exception as exc:
                code, final = self._fail(exc, phase), "fault"
            if activated:
                if final != "fault":
                    self._transition("deactivating")
                self._notify("STOPPING=1")
                code, final = self._guarded(self.on_deactivate, "deactivate", code, final)
            code, final = self._guarded(self.on_finalize, "finalize", code, final)
        finally:
            self._finish(final)  # type: ignore[arg-type]
            self._stop_metrics()
            self._close_notifier()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if previous:
                faulthandler.cancel_dump_traceback_later()
        return code

    @classmethod
    def main(cls, config_path: str | Path, *, log_format: str = "json", log_level: str = "INFO") -> int:
        """Entry point of ``jetbridge daemon NAME --config FILE``: logging, configuration, run."""
        return daemon_main(config_path, cls.config_type, lambda config: cls(config).run(), f"jetbridge.{cls.name}",
                           log_format=log_format, log_level=log_level)

    # ------------------------------------------------------------------------------ internals
    def _install_signals(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}

        def _on_signal(signum: int, _frame: FrameType | None) -> None:
            if not self.stop_requested:  # still alive 8 s on (a hung shutdown): every stack into the log
                faulthandler.dump_traceback_later(STOP_STACK_DUMP_S, exit=False)
            self.log.info("signal received; stopping", extra={"signal": signal.Signals(signum).name})
            self.request_stop()  # flags only: a signal handler must take no lock the main thread may hold

        return {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}

    def _open_outputs(self, out: OutputConfig | None) -> TelemetryWriter | None:
        if out is None:
            return None
        for path in (out.telemetry, out.health):
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
        if out.telemetry is None:
            return None
        return TelemetryWriter(out.telemetry, rotation=out.rotation, live=self._open_live(out))

    def _open_live(self, out: OutputConfig) -> LiveServer | None:
        """The live view of the telemetry, if configured; one that cannot start is a warning, never a
        reason not to drive (the log is written either way)."""
        if out.live_port is None:
            return None
        try:
            live = LiveServer(out.live_port, out.live_host, name=f"jetbridge {self.name}")
        except LiveServerError as exc:
            self.log.warning("live view unavailable: %s", exc, extra={"live_port": out.live_port})
            self.health.update(live={"error": str(exc)})
            return None
        self.log.info("telemetry live on %s", live.url, extra={"live_url": live.url})
        self.health.update(live={"url": live.url})
        return live

    def _set_state(self, state: HealthState, **fields: Any) -> None:
        changed = state != self.state
        self.state = state
        if self.metrics is not None:
            self.metrics.set_state(state)
        self.health.update(state=state, **fields)
        self._notify_state(state, fields)
        if changed and self.telemetry is not None:
            self.telemetry.log(f"/{self.name}/lifecycle", {"state": state, **{k: v for k, v in fields.items()
                                                                             if v is not None}})

    def _transition(self, state: HealthState) -> None:
        self._set_state(state)
        self.publish_health(force=True)

    def _apply_realtime(self) -> None:
        cfg = self.realtime_config()
        if cfg is None:
            return
        self.realtime_status = apply_realtime(cfg)
        self.health.update(realtime=self.realtime_status.as_dict())
        status = self.realtime_status
        self.log.info(f"scheduling: {status.summary()}", extra={"realtime": status.as_dict()})

    def _run_active(self) -> None:
        rate = self.loop_rate_hz()
        if rate is None:
            while not self.stop_requested:
                if self.step(None) is False:
                    break
                self.watchdog_alive()
                self.publish_health()
            return

        def body(tick: LoopTick) -> bool | None:
            keep_going = self.step(tick)
            self.watchdog_alive()
            self.publish_health()
            if loop_metrics is not None:
                loop_metrics.observe(tick)
            return keep_going

        self.loop = FixedRateLoop(rate, self.clock, body, name=f"{self.name}-loop")
        loop_metrics = self.metrics.track_loop(self.loop) if self.metrics is not None else None
        if self.stop_requested:
            return
        try:
            self.loop.run()
        finally:
            summary = self.loop.stats.summary()
            self.log.info("loop statistics", extra={"loop": summary})
            if self.telemetry is not None:
                self.telemetry.log(f"/{self.name}/loop", summary)

    def _fail(self, exc: Exception, phase: Phase) -> int:
        self.count_error(f"{phase}_failed")
        code = self.on_error(exc, phase)
        if self.last_error is None:
            self.last_error = f"{type(exc).__name__}: {exc}"
        self._set_state("fault", last_error=self.last_error)
        try:
            self.publish_health(force=True)
        except Exception:  # a health file that cannot be written must not hide the fault
            self.log.exception("cannot publish the fault")
        return code

    def _guarded(self, hook: Callable[[], None], phase: Phase, code: int, final: str) -> tuple[int, str]:
        try:
            hook()
        except Exception as exc:
            if final == "fault":  # the first error decides the exit code; this one is logged
                self.log.exception(f"{phase} failed after an earlier fault", extra={"phase": phase})
                return code, final
            return self._fail(exc, phase), "fault"
        return code, final

    def _finish(self, final: HealthState) -> None:
        try:
            self._set_state(final, **({"last_error": self.last_error} if self.last_error else {}))
            self.publish_health(force=True)
        except OSError as exc:  # the health file cannot be written: the exit code already says why
            self.log.error(f"cannot publish the final health: {exc}", extra={"error": str(exc)})
        finally:
            if self.telemetry is not None:
                self.telemetry.close()
                self.telemetry = None

    def _start_metrics(self) -> None:
        """Serve the metrics when ``[metrics] port`` is set; a port that cannot be bound is logged
        and named in the health file, and the daemon runs on without metrics."""
        cfg = self.metrics_config()
        if cfg is None or not cfg.enabled:
            return
        metrics = DaemonMetrics(self.name, sample=self.metrics_sample)
        metrics.set_state(self.state)
        try:
            metrics.start(cfg.port, cfg.host)
        except OSError as exc:
            reason = f"cannot serve the metrics on {cfg.host}:{cfg.port}: {exc.strerror or exc}"
            self.log.error(reason, extra={"port": cfg.port, "error": str(exc)})
            self.health.update(metrics=f"off: {reason}")
            return
        self.metrics = metrics
        self.health.update(metrics=metrics.url)
        self.log.info(f"metrics on {metrics.url}", extra={"port": metrics.port})

    def _stop_metrics(self) -> None:
        metrics, self.metrics = self.metrics, None
        if metrics is not None:
            metrics.stop()

    # ------------------------------------------------------------------------------ the service manager
    def _open_notifier(self) -> None:
        """The service manager's socket and watchdog from the environment (none: no-ops)."""
        self.notifier = Notifier()
        self.watchdog = None
        self._notified_status, self._ready_sent = None, False
        if self.notifier.enabled:
            self._notify_state(self.state, {})

    def _close_notifier(self) -> None:
        self.watchdog = None
        self.notifier.close()

    def _notify(self, *fields: str) -> None:
        if self.notifier.enabled:
            self.notifier.notify(*fields)

    def _notify_state(self, state: HealthState, fields: dict[str, Any]) -> None:
        """STATUS= on a change of what it says; READY=1 (and the watchdog) on the first "active"."""
        if not self.notifier.enabled:
            return
        status = state
        if state == "safe" and fields.get("safe_reason"):
            status = f"safe: {fields['safe_reason']}"
        elif state == "fault" and self.last_error:
            status = f"fault: {self.last_error}"
        message = [f"STATUS={status}"]
        if state == "active" and not self._ready_sent:
            self._ready_sent = True
            self.watchdog = Watchdog.from_environment(self.notifier)
            message = ["READY=1", *message] + (["WATCHDOG=1"] if self.watchdog is not None else [])
            if self.watchdog is not None:
                self.watchdog.restart()
        elif status == self._notified_status:
            return
        self._notified_status = status
        self.notifier.notify(*message)
