"""Prometheus metrics of a daemon, served on the robot's loopback (TOML table ``[metrics]``).

Each daemon process has its own :class:`DaemonMetrics`: its own ``CollectorRegistry`` (never the
process-wide default one, so several daemons can run in one process, as the tests do) and, when
``[metrics] port`` is not 0, an HTTP server on ``127.0.0.1:port`` answering ``GET /metrics`` in the
Prometheus text format. The lifecycle scaffold (:mod:`onboard.runtime.lifecycle`) starts the
server before ``on_configure`` and stops it after ``on_finalize``. Every sample is labelled
``robot``; the metrics (docs/deploy.md, "Metrics and status", lists them with their units):

* ``jetbridge_lifecycle_state{jetbridge_lifecycle_state=...}``: 1 for the current lifecycle state
  (:data:`onboard.runtime.health.HEALTH_STATES`), 0 for the others;
* ``jetbridge_loop_period_seconds`` and ``jetbridge_loop_jitter_seconds``: histograms of each
  tick's period (s, start to start) and of ``|period − T·(1 + missed)|`` (s; the same period error
  as :class:`~onboard.runtime.loop.LoopStats`: a skipped deadline counts as missed, not as jitter);
  ``jetbridge_loop_nominal_period_seconds``; ``jetbridge_loop_overruns_total`` and
  ``jetbridge_loop_missed_ticks_total`` (the loop's own counters): daemons on a fixed-rate loop only;
* ``jetbridge_errors_total{kind=...}``: errors counted by the scaffold (``<phase>_failed``) and by
  the daemon (:meth:`DaemonMetrics.error`);
* ``jetbridge_inference_latency_seconds{stage=...}``: histogram, where the daemon runs a model;
* what the daemon reports at each scrape (:class:`MetricsSample`): ``jetbridge_link_up{link=...}``
  (1 up, 0 lost), ``jetbridge_link_losses_total{link=...}``, ``jetbridge_commands_sent_total{kind=...}``,
  ``jetbridge_sensor_age_seconds{sensor=...}`` (+Inf before the first reading) and counters of its own.

Cost in the loop: the loop histograms are two bucket increments per tick without a lock (one
writer, the loop's thread; a scrape copies the counts), so the real-time loop never waits for the
server's thread; everything a daemon already counts (links, commands, sensor ages, overruns) is
read at the scrape, on the server's thread, and costs the loop nothing. With ``port = 0`` there is
no server and no :class:`DaemonMetrics` at all: the loop pays one ``is None`` check.

The server's threads inherit the daemon's scheduling (SCHED_FIFO when ``[realtime]`` applied it;
:mod:`onboard.runtime.realtime` explains why every thread of a daemon runs at its priority); a
scrape costs about a millisecond of one of them.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from bisect import bisect_left
from collections.abc import Callable, Iterator, Sequence
from itertools import pairwise
from pathlib import Path
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, make_server

from prometheus_client import CollectorRegistry, Enum, make_wsgi_app
from prometheus_client.exposition import ThreadingWSGIServer
from prometheus_client.metrics_core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.utils import floatToGoString

from onboard.runtime.config import bounded
from onboard.runtime.health import HEALTH_STATES
from onboard.runtime.loop import FixedRateLoop, LoopStats, LoopTick

__all__ = [
    "JITTER_BUCKETS_S",
    "LATENCY_BUCKETS_S",
    "LOOPBACK",
    "BucketCounts",
    "DaemonMetrics",
    "LoopMetrics",
    "MetricsConfig",
    "MetricsSample",
    "period_buckets",
]

_log = logging.getLogger(__name__)

#: The only address the metrics are served on: the robot's metrics are not served off-board.
LOOPBACK = "127.0.0.1"
#: Upper bounds (s) of the loop jitter histogram: 25 µs to 100 ms (the control loops' target is 2 ms).
JITTER_BUCKETS_S: tuple[float, ...] = (25e-6, 50e-6, 100e-6, 250e-6, 500e-6, 1e-3, 2e-3, 5e-3, 10e-3, 25e-3,
                                       50e-3, 100e-3)
#: Offsets (s) from the nominal period T of the loop period histogram's upper bounds.
_PERIOD_OFFSETS_S = (-5e-3, -2e-3, -1e-3, -500e-6, -250e-6, -100e-6, 0.0, 100e-6, 250e-6, 500e-6, 1e-3, 2e-3,
                     5e-3, 10e-3, 25e-3, 50e-3, 100e-3)
#: Upper bounds (s) of the inference latency histogram: 1 ms to 2.5 s.
LATENCY_BUCKETS_S: tuple[float, ...] = (1e-3, 2.5e-3, 5e-3, 10e-3, 20e-3, 35e-3, 50e-3, 75e-3, 100e-3, 150e-3,
                                        250e-3, 500e-3, 1.0, 2.5)
_POLL_S = 0.1  # the server thread's poll period: how long stop() waits at most (s)


@dataclasses.dataclass(frozen=True)
class MetricsConfig:
    """A daemon's Prometheus endpoint (TOML table ``[metrics]``): ``port`` on 127.0.0.1 (0: no
    metrics: no server and no work in the loop); ``host`` is 127.0.0.1 and nothing else;
    ``runtime_choice``: the JSON file that ``jetbridge bench --select`` writes with the model runtime
    chosen for this machine, shown by ``jetbridge status`` (unset: none)."""

    port: int = bounded(0, ge=0, le=65535, doc="Prometheus port on 127.0.0.1 (0: no metrics)")
    host: str = dataclasses.field(default=LOOPBACK, metadata={"doc": "always 127.0.0.1 (loopback only)"})
    runtime_choice: Path | None = None

    def __post_init__(self) -> None:
        if self.host != LOOPBACK:
            raise ValueError(f"host must be {LOOPBACK!r}, got {self.host!r}: the robot's metrics are served on "
                             "its loopback only (reach them from another machine through an SSH tunnel)")

    @property
    def enabled(self) -> bool:
        """Whether the daemon serves metrics (``port`` not 0)."""
        return self.port != 0


def period_buckets(period_s: float) -> tuple[float, ...]:
    """Upper bounds (s) of the loop period histogram of a loop of nominal period ``period_s`` (s):
    T − 5 ms … T + 100 ms, the positive ones, rounded to the nanosecond."""
    if not (period_s > 0.0 and math.isfinite(period_s)):
        raise ValueError(f"period must be a positive finite number of seconds, got {period_s}")
    return tuple(sorted({round(period_s + o, 9) for o in _PERIOD_OFFSETS_S if period_s + o > 0.0}))


class BucketCounts:
    """The counts of one histogram (``le`` upper bounds in ``bounds``, a last +Inf bucket) and the
    sum of the observed values, kept without a lock: one thread observes, a scrape copies.

    A copy is consistent between buckets (one list copy); the sum may lag the counts by the one
    observation in progress. Values must be finite.
    """

    __slots__ = ("bounds", "counts", "sum")

    def __init__(self, bounds: Sequence[float]) -> None:
        b = tuple(float(x) for x in bounds)
        if not b or not all(math.isfinite(x) for x in b) or any(x >= y for x, y in pairwise(b)):
            raise ValueError(f"bucket bounds must be finite and strictly increasing, got {bounds!r}")
        self.bounds = b
        self.counts = [0] * (len(b) + 1)
        self.sum = 0.0

    def observe(self, value: float) -> None:
        """Count ``value`` in the first bucket whose bound is ≥ it (+Inf beyond the last)."""
        self.counts[bisect_left(self.bounds, value)] += 1
        self.sum += value

    @property
    def count(self) -> int:
        """The number of observations."""
        return sum(self.counts)

    def cumulative(self) -> list[tuple[str, float]]:
        """``(le, cumulative count)`` for every bound and ``+Inf``, as Prometheus exposes them."""
        counts = list(self.counts)
        out: list[tuple[str, float]] = []
        total = 0
        for bound, n in zip((*self.bounds, math.inf), counts, strict=True):
            total += n
            out.append((floatToGoString(bound), float(total)))
        return out


class LoopMetrics:
    """The loop histograms of a fixed-rate loop of nominal period ``period_s`` (s); ``stats``: its
    :class:`LoopStats`, whose overrun and missed-tick counters are read at each scrape."""

    def __init__(self, period_s: float, stats: LoopStats | None = None) -> None:
        self.period_s = float(period_s)
        self.period = BucketCounts(period_buckets(self.period_s))
        self.jitter = BucketCounts(JITTER_BUCKETS_S)
        self.stats = stats

    def observe(self, tick: LoopTick) -> None:
        """Count one tick: its period (``tick.dt``, s) and its jitter ``|dt − T·(1 + missed)|`` (s).
        The first tick of a run has no period of its own (its ``dt`` is T) and is not counted."""
        if tick.index == 0:
            return
        dt = tick.dt
        self.period.observe(dt)
        self.jitter.observe(abs(dt - (1 + tick.missed) * self.period_s))


class MetricsSample:
    """What a daemon reports at a scrape (:meth:`LifecycleDaemon.metrics_sample`, on the server's
    thread): read the values the daemon already keeps, never block. A family nothing was reported
    to is left out of the scrape."""

    def __init__(self, robot: str) -> None:
        self.robot = robot
        self._link_up = GaugeMetricFamily("jetbridge_link_up", "Whether the link is up (1) or lost (0).",
                                          labels=["robot", "link"])
        self._link_losses = CounterMetricFamily("jetbridge_link_losses", "Times the link was lost.",
                                                labels=["robot", "link"])
        self._commands = CounterMetricFamily("jetbridge_commands_sent", "Commands sent to the robot, by kind.",
                                             labels=["robot", "kind"])
        self._ages = GaugeMetricFamily("jetbridge_sensor_age_seconds",
                                       "Age of the newest reading of each sensor (s; +Inf: none yet).",
                                       labels=["robot", "sensor"])
        self._extra: list[Metric] = []

    def link(self, link: str, up: bool, losses: int | None = None) -> None:
        """Link ``link``: up or lost, and how many times it was lost (when the daemon counts it)."""
        self._link_up.add_metric([self.robot, link], 1.0 if up else 0.0)
        if losses is not None:
            self._link_losses.add_metric([self.robot, link], float(losses))

    def commands_sent(self, count: int, kind: str = "command") -> None:
        """Commands of ``kind`` sent since the start."""
        self._commands.add_metric([self.robot, kind], float(count))

    def sensor_age(self, sensor: str, age_s: float | None) -> None:
        """Age (s) of ``sensor``'s newest reading; None or inf: nothing received yet (+Inf)."""
        self._ages.add_metric([self.robot, sensor], math.inf if age_s is None else float(age_s))

    def counter(self, name: str, documentation: str, value: float) -> None:
        """A counter of the daemon's own, exposed as ``jetbridge_<name>_total``."""
        family = CounterMetricFamily(f"jetbridge_{name}", documentation, labels=["robot"])
        family.add_metric([self.robot], float(value))
        self._extra.append(family)

    def gauge(self, name: str, documentation: str, value: float) -> None:
        """A gauge of the daemon's own, exposed as ``jetbridge_<name>``."""
        family = GaugeMetricFamily(f"jetbridge_{name}", documentation, labels=["robot"])
        family.add_metric([self.robot], float(value))
        self._extra.append(family)

    def families(self) -> list[Metric]:
        """The families that got at least one sample."""
        fixed = [self._link_up, self._link_losses, self._commands, self._ages]
        return [f for f in (*fixed, *self._extra) if f.samples]


class _QuietHandler(WSGIRequestHandler):
    """A request handler that does not write a line to stderr per scrape."""

    def log_message(self, format: str, *args: Any) -> None:
        pass


class DaemonMetrics:
    """The metrics of one daemon (``robot``: the ``robot`` label); ``sample``: called at each scrape
    to add the daemon's own values (:class:`MetricsSample`). :meth:`start` serves them."""

    def __init__(self, robot: str, sample: Callable[[MetricsSample], None] | None = None) -> None:
        self.robot = robot
        self.registry = CollectorRegistry()
        self._sample = sample
        self._state = Enum("jetbridge_lifecycle_state", "The daemon's lifecycle state (HEALTH_STATES).",
                           ["robot"], states=list(HEALTH_STATES), registry=self.registry).labels(robot)
        self._errors: dict[str, int] = {}
        self._errors_lock = threading.Lock()
        self.loop: LoopMetrics | None = None
        self._latency: dict[str, BucketCounts] = {}
        self._latency_lock = threading.Lock()
        self._sample_failed = False
        self._server: ThreadingWSGIServer | None = None
        self._thread: threading.Thread | None = None
        self.registry.register(_DaemonCollector(self))

    # ---------------------------------------------------------------------------- updating
    def set_state(self, state: str) -> None:
        """The lifecycle state (one of HEALTH_STATES)."""
        self._state.state(state)

    def error(self, kind: str) -> None:
        """Count one error of ``kind`` (a short fixed name, e.g. ``opencr_transaction``)."""
        with self._errors_lock:
            self._errors[kind] = self._errors.get(kind, 0) + 1

    def track_loop(self, loop: FixedRateLoop) -> LoopMetrics:
        """The loop histograms of ``loop`` (its period and its statistics); observe each tick."""
        self.loop = LoopMetrics(loop.period, loop.stats)
        return self.loop

    def observe_latency(self, stage: str, seconds: float) -> None:
        """One inference latency of ``stage`` (s)."""
        buckets = self._latency.get(stage)
        if buckets is None:
            with self._latency_lock:
                buckets = self._latency.setdefault(stage, BucketCounts(LATENCY_BUCKETS_S))
        buckets.observe(seconds)

    # ---------------------------------------------------------------------------- serving
    @property
    def port(self) -> int | None:
        """The port served on (None: not serving)."""
        return None if self._server is None else int(self._server.server_port)

    @property
    def url(self) -> str | None:
        """``http://127.0.0.1:PORT/metrics`` while serving."""
        return None if self.port is None else f"http://{LOOPBACK}:{self.port}/metrics"

    def start(self, port: int, host: str = LOOPBACK) -> int:
        """Serve on ``host:port`` (127.0.0.1 only; port 0: one the system picks) from a daemon
        thread; the port served on. OSError when it cannot be bound (e.g. in use)."""
        if host != LOOPBACK:
            raise ValueError(f"metrics are served on {LOOPBACK} only, not {host!r}")
        if self._server is not None:
            raise RuntimeError(f"the {self.robot} metrics are already served on port {self.port}")
        server = make_server(host, port, make_wsgi_app(self.registry), ThreadingWSGIServer,
                             handler_class=_QuietHandler)
        thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": _POLL_S},
                                  name=f"{self.robot}-metrics", daemon=True)
        thread.start()
        self._server, self._thread = server, thread
        return int(server.server_port)

    def stop(self) -> None:
        """Stop serving and close the socket (waits at most about 0.1 s); nothing when not serving."""
        server, thread = self._server, self._thread
        self._server = self._thread = None
        if server is None:
            return
        server.shutdown()
        server.server_close()
        if thread is not None:
            thread.join(timeout=1.0)

    # ---------------------------------------------------------------------------- scraping
    def collect(self) -> Iterator[Metric]:
        """The families of the loop, the errors, the latencies and the daemon's sample (the
        lifecycle state comes from its own collector)."""
        robot = [self.robot]
        loop = self.loop
        if loop is not None:
            for name, doc, counts in (
                    ("jetbridge_loop_period_seconds", "Loop period, start to start (s).", loop.period),
                    ("jetbridge_loop_jitter_seconds", "Loop period error |period - T*(1+missed)| (s).", loop.jitter)):
                family = HistogramMetricFamily(name, doc, labels=["robot"])
                family.add_metric(robot, counts.cumulative(), sum_value=counts.sum)
                yield family
            nominal = GaugeMetricFamily("jetbridge_loop_nominal_period_seconds", "The loop's nominal period T (s).",
                                        labels=["robot"])
            nominal.add_metric(robot, loop.period_s)
            yield nominal
            stats = loop.stats
            for name, doc, value in (
                    ("jetbridge_loop_overruns", "Ticks whose body ended after the next deadline.",
                     0 if stats is None else stats.overruns),
                    ("jetbridge_loop_missed_ticks", "Deadlines skipped after overruns.",
                     0 if stats is None else stats.missed)):
                family = CounterMetricFamily(name, doc, labels=["robot"])
                family.add_metric(robot, float(value))
                yield family
        with self._errors_lock:
            errors = sorted(self._errors.items())
        if errors:
            family = CounterMetricFamily("jetbridge_errors", "Errors by kind.", labels=["robot", "kind"])
            for kind, count in errors:
                family.add_metric([self.robot, kind], float(count))
            yield family
        with self._latency_lock:
            latency = list(self._latency.items())
        if latency:
            family = HistogramMetricFamily("jetbridge_inference_latency_seconds", "Inference latency by stage (s).",
                                           labels=["robot", "stage"])
            for stage, counts in latency:
                family.add_metric([self.robot, stage], counts.cumulative(), sum_value=counts.sum)
            yield family
        if self._sample is not None:
            sample = MetricsSample(self.robot)
            try:
                self._sample(sample)
            except Exception:  # a scrape must not fail on the daemon's values; the fixed ones still go out
                if not self._sample_failed:
                    _log.warning("the daemon's metrics sample failed", exc_info=True)
                self._sample_failed = True
            yield from sample.families()


class _DaemonCollector:
    """The registry's view of :meth:`DaemonMetrics.collect` (no ``describe``: collected at scrapes only)."""

    def __init__(self, metrics: DaemonMetrics) -> None:
        self._metrics = metrics

    def collect(self) -> Iterator[Metric]:
        return self._metrics.collect()
