"""CAN fault proxy: a relay on the slcan line between a daemon's USB-CAN adapter port and the
simulator's adapter (``sim_backends.canmotor.slcan``), acting on whole frames.

The relay splits each direction into slcan lines (:class:`SlcanLineSplitter`: host → adapter lines
end with ``\\r``; adapter → host lines with ``\\r`` or a bell ``\\a``) and classifies each with the
adapter's own parser (:func:`sim_backends.canmotor.slcan.parse_line`). Frame lines (``t``, ``T``,
``r``, ``R``) get the frame faults; every other line (set-up commands, ``z`` acknowledgements,
bells) passes unchanged. Fault kinds (parameter ``direction`` as in :mod:`hil.proxies.pty_relay`):

* ``frame_loss`` — ``rate``: probability per frame that it vanishes.
* ``error_frames`` — ``rate``: probability per frame that it is destroyed by an error on the way:
  the line is replaced by a garbled copy (:func:`garble_frame_line`: one character of the
  identifier replaced by a non-hexadecimal letter) that the receiving end must reject. CAN's CRC
  (and the USB link's) mean a damaged frame is never delivered as a valid frame with other
  contents; the garbled line is always invalid for the adapter's parser and for python-can's.
* ``bus_off`` — the adapter's controller is bus-off for the window: no frame passes either way,
  and each frame the host sends is answered with a bell (the adapter could not transmit it);
  afterwards traffic resumes (automatic recovery).
* ``delay`` — ``delay_ms`` + uniform [0, ``jitter_ms``) per frame line; the order of lines is kept
  (a line behind a delayed frame waits for it).
"""

from __future__ import annotations

import logging
from typing import Any

from faults.plans import FaultPlan, FaultWindow
from hil.proxies.pty_relay import TO_DEVICE, TO_HOST, PtyRelay, check_rate, delay_of
from sim_backends.canmotor.slcan import BELL, SlcanError, SlcanFrame, parse_line

CAN_FAULTS = frozenset({"frame_loss", "error_frames", "bus_off", "delay"})
#: Frame line letters: 11-bit data, 29-bit data, 11-bit remote, 29-bit remote.
FRAME_CODES = b"tTrR"
#: A line longer than this without its end is passed on as it is (the receiver resynchronises).
MAX_PENDING = 128
#: Letters that are not hexadecimal and that Python's int(…, 16) never accepts (no x, no _ or space).
NON_HEX_LETTERS = b"GHIJKLMNOPQRSUVWYZ"


class SlcanLineSplitter:
    """Splits a byte stream into slcan lines, each with its terminator.

    ``feed(data)`` returns the complete lines so far; bytes without a terminator wait, unless
    more than ``max_pending`` pile up, which are then returned as one chunk (garbage passes on).
    The concatenation of everything returned plus :attr:`pending` is always the input.
    """

    def __init__(self, terminators: bytes = b"\r", max_pending: int = MAX_PENDING) -> None:
        if not terminators:
            raise ValueError("at least one terminator byte is needed")
        self.terminators = frozenset(terminators)
        self.max_pending = max_pending
        self.pending = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        out: list[bytes] = []
        start = 0
        for i, byte in enumerate(data):
            if byte in self.terminators:
                self.pending += data[start:i + 1]
                out.append(bytes(self.pending))
                self.pending.clear()
                start = i + 1
        self.pending += data[start:]
        if len(self.pending) > self.max_pending:
            out.append(bytes(self.pending))
            self.pending.clear()
        return out


def split_terminator(line: bytes) -> tuple[bytes, bytes]:
    """(body, terminator) of a line; the terminator is b"" for an overflow chunk."""
    if line and line[-1:] in (b"\r", BELL):
        return line[:-1], line[-1:]
    return line, b""


def frame_of(line: bytes) -> SlcanFrame | None:
    """The frame a line (with or without its terminator) carries, or None (a command, an answer,
    or an invalid frame line)."""
    body, _ = split_terminator(line)
    if not body or body[0] not in FRAME_CODES:
        return None
    try:
        parsed = parse_line(body.lstrip(b"\n"))
    except SlcanError:
        return None
    return parsed if isinstance(parsed, SlcanFrame) else None


def is_frame_line(line: bytes) -> bool:
    """Whether the line starts like a frame (valid or not)."""
    body, _ = split_terminator(line)
    body = body.lstrip(b"\n")
    return bool(body) and body[0] in FRAME_CODES


def garble_frame_line(line: bytes, position: int, letter_index: int) -> bytes:
    """``line`` (a frame line) with the identifier character ``position`` (mod its width) replaced
    by ``NON_HEX_LETTERS[letter_index]``: rejected by every slcan parser."""
    body, end = split_terminator(line)
    lead = len(body) - len(body.lstrip(b"\n"))
    code = body[lead:lead + 1]
    if not code or code[0] not in FRAME_CODES:
        raise ValueError(f"not a frame line: {line!r}")
    width = 8 if code in (b"T", b"R") else 3
    at = lead + 1 + position % width
    letter = NON_HEX_LETTERS[letter_index % len(NON_HEX_LETTERS)]
    padded = body.ljust(at + 1, b"0")
    return bytes(padded[:at]) + bytes([letter]) + bytes(padded[at + 1:]) + end


class SlcanRelay(PtyRelay):
    """``SlcanRelay(upstream_path, plan, t0, log)``: the simulator's adapter pty upstream, the
    daemon's python-can ``slcan`` channel at ``.endpoint``; ``.stats`` counts frames per direction
    and what each fault did (``lost``, ``garbled``, ``bus_off_dropped``, ``bells``)."""

    link_faults = CAN_FAULTS

    def __init__(self, upstream_path: str, plan: FaultPlan, t0: float | None = None,
                 log: logging.Logger | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("name", "slcan-relay")
        super().__init__(upstream_path, plan, t0, log, **kwargs)
        for window in self.plan.windows:
            if window.kind in ("frame_loss", "error_frames"):
                check_rate(window)
        self._splitters = {TO_DEVICE: SlcanLineSplitter(b"\r"), TO_HOST: SlcanLineSplitter(b"\r\a")}

    def _process(self, direction: int, data: bytes, now: float) -> None:
        stats = self.directions[direction]
        for line in self._splitters[direction].feed(data):
            self._tap_line(direction, line, now)
            frame_like = is_frame_line(line)
            if frame_like:
                stats.count("frames")
                if frame_of(line) is None:
                    stats.count("invalid_frame_lines")
            out = self._frame_faults(direction, line, now) if frame_like else (line, 0.0)
            if out is not None:
                self._emit(direction, out[0], now, out[1])

    def _tap_line(self, direction: int, line: bytes, now: float) -> None:
        """Every whole line as it came off one side at ``now``, before any fault (a subclass records)."""

    def _frame_faults(self, direction: int, line: bytes, now: float) -> tuple[bytes, float] | None:
        """The line to pass on and its delay (s), or None when the frame is gone."""
        windows = self.active(now, direction)
        if not windows:
            return line, 0.0
        rng = self.rngs[direction]
        stats = self.directions[direction]
        kinds = {w.kind: (i, w) for i, w in windows}
        if "bus_off" in kinds:
            index = kinds["bus_off"][0]
            self._count(index, "dropped")
            stats.count("bus_off_dropped")
            if direction == TO_DEVICE:  # the adapter answers the frame it could not send with a bell
                self._emit(TO_HOST, BELL, now)
                self._count(index, "bells")
                stats.count("bells")
            return None
        for index, window in windows:
            if window.kind == "frame_loss" and rng.random() < window.param("rate", 0.0):
                self._count(index, "lost")
                stats.count("lost")
                return None
        delay = 0.0
        for index, window in windows:
            if window.kind == "error_frames" and rng.random() < window.param("rate", 0.0):
                line = garble_frame_line(line, int(rng.integers(0, 8)), int(rng.integers(0, len(NON_HEX_LETTERS))))
                self._count(index, "garbled")
                stats.count("garbled")
            elif window.kind == "delay":
                delay += delay_of(window, rng)
                self._count(index, "delayed")
        return line, delay

    def _on_window_edge(self, index: int, window: FaultWindow, starting: bool, now: float) -> None:
        if window.kind == "bus_off":
            self._event("bus off" if starting else "bus off recovered", now)


__all__ = ["CAN_FAULTS", "SlcanLineSplitter", "SlcanRelay", "frame_of", "garble_frame_line", "is_frame_line"]
