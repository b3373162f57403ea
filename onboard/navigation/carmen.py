"""Reader of CARMEN log files (the classic 2-D laser SLAM data sets), plain or gzip-compressed.

Messages read (one per line, fields separated by white space):

* ``ODOM x y theta tv rv accel ipc_ts host logger_ts`` — odometry pose (m, m, rad) and velocities.
* ``FLASER n r1 … rn x y theta odom_x odom_y odom_theta ipc_ts host logger_ts`` — a front laser
  scan: ``n`` ranges in metres spread evenly from −90° to +90° of the heading, both ends included
  (``np.linspace(-pi/2, pi/2, n)``); ``x y theta`` the laser's pose, ``odom_*`` the odometry pose.
* ``ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode n r1 … rn
  n_rem rem1 … rem_n_rem laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv fwd_safety
  side_safety turn_axis ipc_ts host logger_ts`` — beam ``i`` at ``start_angle + i·angular_res``.

A range at or above the scanner's maximum (81.91 m in FLASER logs, ``max_range`` in ROBOTLASER1),
zero or below the minimum is "no return" (``valid`` false). Empty lines, ``#`` comments (some
files carry ``# message formats defined: FLASER …``) and ``PARAM`` lines are skipped; so is any
other message type (``NEFF``, ``SYNC``, ``TRUEPOS``, ``RLASER`` …), counted in ``skipped``. A
malformed line of a known message raises :class:`CarmenFormatError` naming the file and line.
"""

from __future__ import annotations

import gzip
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "FLASER_NO_RETURN_M",
    "CarmenFormatError",
    "CarmenLog",
    "LaserScan",
    "OdomRecord",
    "flaser_angles",
    "parse_line",
    "read_carmen",
]

#: The reading that FLASER logs write for "no return" (the SICK's maximum, 8191 cm).
FLASER_NO_RETURN_M = 81.91
#: Readings below this are treated as no return (0 is how many loggers write a dropout).
MIN_RANGE_M = 0.01


class CarmenFormatError(ValueError):
    """A malformed CARMEN line; the message names the source and the 1-based line number."""


@dataclass(frozen=True)
class OdomRecord:
    """One ``ODOM`` message: pose (m, m, rad), translational (m/s) and rotational (rad/s) velocity."""

    x: float
    y: float
    theta: float
    tv: float
    rv: float
    accel: float
    timestamp: float


@dataclass(frozen=True)
class LaserScan:
    """One planar scan. ``angles`` (rad, sensor frame, counter-clockwise from the heading) and
    ``ranges`` (m) have one entry per beam; ``valid`` is false where the beam gave no return.
    ``pose`` is the laser's pose (x m, y m, theta rad) as the log gives it, ``odom`` the odometry
    pose, ``timestamp`` the ipc timestamp (s)."""

    timestamp: float
    angles: np.ndarray
    ranges: np.ndarray
    valid: np.ndarray
    pose: tuple[float, float, float]
    odom: tuple[float, float, float]
    kind: str = "FLASER"
    line: int = 0

    def points(self) -> np.ndarray:
        """The valid returns as (k, 2) points in the sensor frame (m)."""
        r, a = self.ranges[self.valid], self.angles[self.valid]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))


@dataclass
class CarmenLog:
    """The scans and odometry messages of one log, in file order."""

    source: str
    scans: list[LaserScan] = field(default_factory=list)
    odometry: list[OdomRecord] = field(default_factory=list)
    skipped: Counter = field(default_factory=Counter)

    def poses(self) -> np.ndarray:
        """The scans' laser poses as an (n, 3) array (x, y, theta)."""
        return np.array([s.pose for s in self.scans], dtype=float).reshape(-1, 3)

    def timestamps(self) -> np.ndarray:
        return np.array([s.timestamp for s in self.scans], dtype=float)


def flaser_angles(n: int) -> np.ndarray:
    """Beam angles (rad) of an ``n``-beam FLASER scan: −90° to +90°, both ends included."""
    if n < 2:
        raise ValueError(f"a FLASER scan needs at least 2 beams, got {n}")
    return np.linspace(-math.pi / 2, math.pi / 2, n)


def _floats(tokens: list[str], what: str) -> list[float]:
    out = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise ValueError(f"{what}: {tok!r} is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"{what}: {tok!r} is not finite")
        out.append(v)
    return out


def _count(tok: str, what: str) -> int:
    try:
        n = int(tok)
    except ValueError:
        raise ValueError(f"{what}: {tok!r} is not a count") from None
    if n < 0:
        raise ValueError(f"{what}: negative count {n}")
    return n


def _ranges(values: list[float], max_range: float) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(values, dtype=float)
    if np.any(r < 0):
        raise ValueError(f"negative range {float(r[r < 0][0])!r}")
    valid = (r >= MIN_RANGE_M) & (r < max_range)
    return r, valid


def _parse_flaser(t: list[str], line: int, max_range: float) -> LaserScan:
    if len(t) < 2:
        raise ValueError("FLASER: missing the beam count")
    n = _count(t[1], "FLASER beam count")
    if n < 2:
        raise ValueError(f"FLASER: {n} beams (need at least 2)")
    expected = 2 + n + 6 + 3
    if len(t) != expected:
        raise ValueError(f"FLASER: {n} beams need {expected} fields, got {len(t)}")
    r, valid = _ranges(_floats(t[2:2 + n], "FLASER range"), max_range)
    x, y, th, ox, oy, oth = _floats(t[2 + n:8 + n], "FLASER pose")
    (ts,) = _floats([t[8 + n]], "FLASER ipc timestamp")
    return LaserScan(ts, flaser_angles(n), r, valid, (x, y, th), (ox, oy, oth), "FLASER", line)


def _parse_robotlaser(t: list[str], line: int) -> LaserScan:
    if len(t) < 9:
        raise ValueError(f"ROBOTLASER1: expected at least 9 fields before the ranges, got {len(t)}")
    _type, start, _fov, res, max_range, _acc, _mode = _floats(t[1:8], "ROBOTLASER1 header")
    if not max_range > 0:
        raise ValueError(f"ROBOTLASER1: max_range {max_range} must be positive")
    n = _count(t[8], "ROBOTLASER1 beam count")
    if len(t) < 9 + n + 1:
        raise ValueError(f"ROBOTLASER1: {n} beams but only {len(t) - 9} fields follow the count")
    r, valid = _ranges(_floats(t[9:9 + n], "ROBOTLASER1 range"), max_range)
    n_rem = _count(t[9 + n], "ROBOTLASER1 remission count")
    rest = t[10 + n + n_rem:]
    if len(rest) != 6 + 5 + 3:
        raise ValueError(f"ROBOTLASER1: {n} beams and {n_rem} remissions need {10 + n + n_rem + 14} fields, "
                         f"got {len(t)}")
    _floats(t[10 + n:10 + n + n_rem], "ROBOTLASER1 remission")
    lx, ly, lth, rx, ry, rth = _floats(rest[:6], "ROBOTLASER1 pose")
    _floats(rest[6:11], "ROBOTLASER1 velocities and safety margins")
    (ts,) = _floats([rest[11]], "ROBOTLASER1 ipc timestamp")
    angles = start + res * np.arange(n, dtype=float)
    return LaserScan(ts, angles, r, valid, (lx, ly, lth), (rx, ry, rth), "ROBOTLASER1", line)


def _parse_odom(t: list[str]) -> OdomRecord:
    if len(t) != 10:
        raise ValueError(f"ODOM: expected 10 fields, got {len(t)}")
    x, y, th, tv, rv, acc, ts = _floats(t[1:8], "ODOM")
    return OdomRecord(x, y, th, tv, rv, acc, ts)


def parse_line(text: str, line: int = 0, source: str = "<line>",
               flaser_max_range: float = FLASER_NO_RETURN_M) -> LaserScan | OdomRecord | str | None:
    """Parse one line: a :class:`LaserScan`, an :class:`OdomRecord`, the name of a skipped message
    type (``"PARAM"``, ``"NEFF"`` …), or None for an empty or comment line."""
    stripped = text.strip()
    if not stripped or stripped.startswith("#"):
        return None
    t = stripped.split()
    kind = t[0]
    try:
        if kind == "FLASER":
            return _parse_flaser(t, line, flaser_max_range)
        if kind == "ROBOTLASER1":
            return _parse_robotlaser(t, line)
        if kind == "ODOM":
            return _parse_odom(t)
    except ValueError as exc:
        raise CarmenFormatError(f"{source}:{line}: {exc}") from None
    if not kind.replace("_", "").isalnum():
        raise CarmenFormatError(f"{source}:{line}: not a CARMEN message (starts with {kind[:20]!r})")
    return kind


def _lines(path: Path) -> Iterator[str]:
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", encoding="ascii", errors="strict") as fh:
            yield from fh
    except (OSError, EOFError) as exc:  # gzip.BadGzipFile is an OSError
        raise CarmenFormatError(f"{path}: cannot read: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise CarmenFormatError(f"{path}: not a text log: {exc}") from exc


def read_carmen(path: str | Path, flaser_max_range: float = FLASER_NO_RETURN_M) -> CarmenLog:
    """Read a CARMEN log (``.gz`` accepted). Raises CarmenFormatError (with the line number) on a
    malformed line, FileNotFoundError-like CarmenFormatError when unreadable."""
    path = Path(path)
    if not path.is_file():
        raise CarmenFormatError(f"{path}: no such file")
    log = CarmenLog(str(path))
    for i, text in enumerate(_lines(path), start=1):
        rec = parse_line(text, i, str(path), flaser_max_range)
        if isinstance(rec, LaserScan):
            log.scans.append(rec)
        elif isinstance(rec, OdomRecord):
            log.odometry.append(rec)
        elif isinstance(rec, str):
            log.skipped[rec] += 1
    return log
