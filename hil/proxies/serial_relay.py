"""Serial fault proxy: a relay on the serial line between a daemon and a simulated device.

Fault kinds (``faults.plans`` windows; parameter ``direction`` as in :mod:`hil.proxies.pty_relay`):

* ``bit_errors`` — ``rate``: probability per byte that the byte is hit; a hit byte has one bit,
  chosen uniformly among its 8, flipped (so the bit error rate is ``rate`` / 8 per bit).
* ``drop_bytes`` — ``rate``: probability per byte that it is lost.
* ``insert_bytes`` — ``rate``: probability per byte that one uniformly random byte is inserted
  after it (line noise).
* ``delay`` — ``delay_ms`` + uniform [0, ``jitter_ms``) per chunk read; the line's byte order is
  kept (a chunk never overtakes an earlier one), as on a real serial line.
* ``unplug`` — the USB cable comes out for the window: the daemon-side pty is closed and its path
  removed (the driver's reads fail, opening fails), then replugged under the same path; see
  :mod:`hil.proxies.pty_relay`. Nothing passes while unplugged.

Several windows may overlap; per chunk the order is drop, bit errors, insertion, delay.
:attr:`SerialRelay.stats` has, per direction, bytes in/out and what each fault did; each applied
window carries its own counts (``flipped``, ``dropped``, ``inserted``, ``delayed_chunks``,
``discarded``).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from faults.plans import FaultPlan, FaultWindow
from hil.proxies.pty_relay import TO_DEVICE, TO_HOST, PtyRelay, check_rate, delay_of

SERIAL_FAULTS = frozenset({"bit_errors", "drop_bytes", "insert_bytes", "delay", "unplug"})


def flip_bits(data: np.ndarray, rate: float, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Flip one random bit in each byte hit with probability ``rate``; returns (bytes, hits)."""
    hit = rng.random(len(data)) < rate
    n = int(hit.sum())
    if n:
        data = data.copy()
        data[hit] ^= (np.uint8(1) << rng.integers(0, 8, n).astype(np.uint8))
    return data, n


def drop_bytes(data: np.ndarray, rate: float, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Remove each byte with probability ``rate``; returns (bytes, dropped)."""
    keep = rng.random(len(data)) >= rate
    return data[keep], int(len(data) - keep.sum())


def insert_bytes(data: np.ndarray, rate: float, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """After each byte, with probability ``rate``, insert a uniformly random byte; returns (bytes, inserted)."""
    after = np.flatnonzero(rng.random(len(data)) < rate)
    if not len(after):
        return data, 0
    noise = rng.integers(0, 256, len(after)).astype(np.uint8)
    return np.insert(data, after + 1, noise), len(after)


class SerialRelay(PtyRelay):
    """``SerialRelay(upstream_path, plan, t0, log)``: ``.start()``, ``.endpoint`` (the daemon's
    path), ``.set_t0()``, ``.stop()``, ``.stats``, ``.events`` (unplug/replug with times)."""

    link_faults = SERIAL_FAULTS

    def __init__(self, upstream_path: str, plan: FaultPlan, t0: float | None = None,
                 log: logging.Logger | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("name", "serial-relay")
        super().__init__(upstream_path, plan, t0, log, **kwargs)
        for window in self.plan.windows:
            if window.kind in ("bit_errors", "drop_bytes", "insert_bytes"):
                check_rate(window)

    def _on_window_edge(self, index: int, window: FaultWindow, starting: bool, now: float) -> None:
        if window.kind != "unplug":
            return
        if starting:
            self.unplug(now)
        elif not any(w.kind == "unplug" for _, w in self.active(now)):
            self.replug(now)

    def _process(self, direction: int, data: bytes, now: float) -> None:
        windows = self.active(now, direction)
        if not windows:
            self._emit(direction, data, now)
            return
        rng = self.rngs[direction]
        stats = self.directions[direction]
        arr = np.frombuffer(data, dtype=np.uint8)
        delay = 0.0
        for kind in ("unplug", "drop_bytes", "bit_errors", "insert_bytes", "delay"):
            for index, window in windows:
                if window.kind != kind:
                    continue
                if kind == "unplug":  # bytes the daemon wrote as the cable came out
                    self._count(index, "discarded", len(arr))
                    stats.discarded_unplugged += len(arr)
                    return
                if kind == "drop_bytes":
                    arr, n = drop_bytes(arr, window.param("rate", 0.0), rng)
                    self._count(index, "dropped", n)
                    stats.count("dropped", n)
                elif kind == "bit_errors":
                    arr, n = flip_bits(arr, window.param("rate", 0.0), rng)
                    self._count(index, "flipped", n)
                    stats.count("flipped", n)
                elif kind == "insert_bytes":
                    arr, n = insert_bytes(arr, window.param("rate", 0.0), rng)
                    self._count(index, "inserted", n)
                    stats.count("inserted", n)
                else:
                    delay += delay_of(window, rng)
                    self._count(index, "delayed_chunks")
                    stats.count("delayed_chunks")
        self._emit(direction, arr.tobytes(), now, delay)


__all__ = ["SERIAL_FAULTS", "TO_DEVICE", "TO_HOST", "SerialRelay", "drop_bytes", "flip_bits", "insert_bytes"]
