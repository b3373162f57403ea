"""Lane-departure warning from the lateral offset and its rate.

Inputs per frame: the offset (m) of the vehicle from the lane centre, positive to the right (as
in ``LaneFrame.offset_m``), and the frame's time (s). The rate (m/s) is the finite difference of
successive offsets through a first-order low-pass filter of time constant ``rate_time_constant_s``
(α = dt / (τ + dt)); it restarts after a gap longer than ``max_gap_s`` or a missing offset.

Time to line crossing: the vehicle's side reaches a boundary when |offset| reaches
``margin = (lane_width_m − vehicle_width_m) / 2``; moving towards the right line at rate r > 0,
TTLC = (margin − offset) / r (towards the left, r < 0: (margin + offset) / −r); rates slower than
``min_rate_mps`` give no TTLC.

States NONE, LEFT, RIGHT with hysteresis. A side warns when its offset passes ``on_offset_m``
(offset > on for RIGHT, offset < −on for LEFT) or its TTLC drops below ``ttlc_on_s``. A warning
clears only when the offset is back inside ``off_offset_m`` and the TTLC (if any) is at least
``ttlc_off_s``; while it stands, the other side's on-condition switches it over. Without an offset
(no lane found) the state is NONE.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from onboard.runtime.config import bounded


class DepartureState(enum.Enum):
    NONE = "none"
    LEFT = "left"
    RIGHT = "right"


@dataclass(frozen=True)
class DepartureConfig:
    """Thresholds: offsets (m), times (s), widths (m); ``off_offset_m`` < ``on_offset_m`` and
    ``ttlc_off_s`` ≥ ``ttlc_on_s`` give the hysteresis."""

    on_offset_m: float = bounded(0.6, gt=0.0, doc="warn beyond this offset from the lane centre (m)")
    off_offset_m: float = bounded(0.4, ge=0.0, doc="clear inside this offset (m)")
    ttlc_on_s: float = bounded(1.0, ge=0.0, doc="warn when the time to line crossing falls below (s)")
    ttlc_off_s: float = bounded(1.5, ge=0.0, doc="clear only when the time to line crossing is at least (s)")
    lane_width_m: float = bounded(3.7, gt=0.0, le=10.0, doc="lane width (m)")
    vehicle_width_m: float = bounded(1.8, gt=0.0, le=5.0, doc="vehicle width (m)")
    rate_time_constant_s: float = bounded(0.3, ge=0.0, le=10.0, doc="τ of the offset-rate low-pass (s)")
    min_rate_mps: float = bounded(0.05, ge=0.0, doc="slower lateral motion gives no TTLC (m/s)")
    max_gap_s: float = bounded(0.5, gt=0.0, doc="the rate restarts after a longer gap between offsets (s)")

    def __post_init__(self) -> None:
        if self.off_offset_m >= self.on_offset_m:
            raise ValueError(f"off_offset_m ({self.off_offset_m:g}) must be below on_offset_m ({self.on_offset_m:g})")
        if self.ttlc_off_s < self.ttlc_on_s:
            raise ValueError(f"ttlc_off_s ({self.ttlc_off_s:g}) must be at least ttlc_on_s ({self.ttlc_on_s:g})")
        if self.vehicle_width_m >= self.lane_width_m:
            raise ValueError(f"vehicle_width_m ({self.vehicle_width_m:g}) must be below lane_width_m "
                             f"({self.lane_width_m:g})")

    @property
    def margin_m(self) -> float:
        """Offset (m) at which the vehicle's side reaches a boundary."""
        return (self.lane_width_m - self.vehicle_width_m) / 2.0


@dataclass(frozen=True)
class DepartureStatus:
    """The warning of one frame: state, the offset (m), the filtered rate (m/s, positive to the
    right; None before two offsets) and the TTLC (s; None when not moving towards a line)."""

    state: DepartureState
    offset_m: float | None
    rate_mps: float | None
    ttlc_s: float | None
    changed: bool = False

    def as_dict(self) -> dict[str, object]:
        return {"state": self.state.value, "offset_m": self.offset_m, "rate_mps": self.rate_mps,
                "ttlc_s": self.ttlc_s, "changed": self.changed}


def time_to_line_crossing(offset_m: float, rate_mps: float | None, margin_m: float,
                          min_rate_mps: float = 0.0) -> tuple[float | None, DepartureState]:
    """(TTLC in s, the side being approached); (None, NONE) when slower than ``min_rate_mps``.
    Past the line already, the TTLC is 0."""
    if rate_mps is None or abs(rate_mps) <= min_rate_mps or rate_mps == 0.0:
        return None, DepartureState.NONE
    if rate_mps > 0:
        return max(margin_m - offset_m, 0.0) / rate_mps, DepartureState.RIGHT
    return max(margin_m + offset_m, 0.0) / -rate_mps, DepartureState.LEFT


class DepartureWarning:
    """Feed it every frame's offset and time (``update``)."""

    def __init__(self, config: DepartureConfig | None = None) -> None:
        self.config = config or DepartureConfig()
        self.state = DepartureState.NONE
        self._last: tuple[float, float] | None = None  # (t, offset)
        self._rate: float | None = None

    def reset(self) -> None:
        self.state = DepartureState.NONE
        self._last = None
        self._rate = None

    def _update_rate(self, offset_m: float, t_s: float) -> None:
        cfg = self.config
        if self._last is None:
            self._last = (t_s, offset_m)
            return
        dt = t_s - self._last[0]
        if dt <= 0.0:
            return  # same (or an older) timestamp: no new information on the rate
        if dt > cfg.max_gap_s:
            self._rate = None
            self._last = (t_s, offset_m)
            return
        raw = (offset_m - self._last[1]) / dt
        if self._rate is None:
            self._rate = raw
        else:
            alpha = dt / (cfg.rate_time_constant_s + dt)
            self._rate += alpha * (raw - self._rate)
        self._last = (t_s, offset_m)

    def update(self, offset_m: float | None, t_s: float) -> DepartureStatus:
        """The warning after the offset (m, None when no lane) at time ``t_s`` (s)."""
        cfg = self.config
        previous = self.state
        if offset_m is None or not math.isfinite(offset_m):
            self._last, self._rate = None, None
            self.state = DepartureState.NONE
            return DepartureStatus(self.state, None, None, None, self.state != previous)
        self._update_rate(offset_m, t_s)
        ttlc, towards = time_to_line_crossing(offset_m, self._rate, cfg.margin_m, cfg.min_rate_mps)

        def warns(side: DepartureState) -> bool:
            beyond = offset_m > cfg.on_offset_m if side is DepartureState.RIGHT else offset_m < -cfg.on_offset_m
            closing = towards is side and ttlc is not None and ttlc < cfg.ttlc_on_s
            return beyond or closing

        if self.state is DepartureState.NONE:
            for side in (DepartureState.RIGHT, DepartureState.LEFT):
                if warns(side):
                    self.state = side
                    break
        else:
            other = DepartureState.LEFT if self.state is DepartureState.RIGHT else DepartureState.RIGHT
            if warns(other):
                self.state = other
            else:
                inside = abs(offset_m) < cfg.off_offset_m
                closing_here = towards is self.state and ttlc is not None and ttlc < cfg.ttlc_off_s
                if inside and not closing_here:
                    self.state = DepartureState.NONE
        return DepartureStatus(self.state, offset_m, self._rate, ttlc, self.state != previous)
