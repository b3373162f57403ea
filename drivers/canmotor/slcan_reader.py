"""python-can's ``slcan`` interface with a reader that takes every byte available per read.

python-can 4.x's ``slcanBus._read`` reads the serial port one byte per call and, with nothing to
read, polls every ``timeout`` (1 ms): about 10 000 interpreter round trips a second for the
spherical robot's ~500 frames/s, and 1 000 wake-ups a second on an idle bus, all competing for the
interpreter with the control loop and the Set_Input_Vel stream. :class:`SlcanBus` waits on the
port's file descriptor (``select``), reads all that is there in one ``os.read`` and splits the
adapter's answers itself (:class:`SlcanAnswerSplitter`: an answer ends with CR, a refusal is a
BELL); python-can's frame parsing, sending and set-up are unchanged. A port without a file
descriptor (a pyserial URL such as ``loop://``) falls back to python-can's reader.

:meth:`SlcanBus.send_many` writes several frames in one write (python-can writes and drains the
port once per frame): a control tick's Set_Input_Vel to both axes leaves in one system call (one
USB transfer on the robot's adapter), so the receive thread, which takes the interpreter at every
system call the sender makes, cannot hold the second frame back behind the first.

The splitter takes any bytes (it is fuzzed): an answer longer than :data:`MAX_ANSWER` bytes without
a terminator is dropped, and bytes that are not ASCII become U+FFFD, which python-can's parser
refuses like any other malformed line.
"""

from __future__ import annotations

import collections
import os
import re
import select
import time
from collections.abc import Sequence
from typing import Any

from can import CanOperationError, Message
from can.interfaces.slcan import slcanBus
from serial import SerialException

#: Longest answer kept without a terminator (bytes): the longest slcan line (an extended CAN FD
#: frame with 64 data bytes and a timestamp: 1 + 8 + 1 + 128 + 4) with room to spare.
MAX_ANSWER = 256
CR, BELL = 0x0D, 0x07
_TERMINATOR = re.compile(rb"[\r\a]")


class SlcanAnswerSplitter:
    """Bytes from the adapter → complete answers, each with its terminator (CR, or BELL alone)."""

    def __init__(self, max_answer: int = MAX_ANSWER) -> None:
        self.max_answer = max_answer
        self._buffer = bytearray()
        #: answers dropped for running past ``max_answer`` without a terminator
        self.overflows = 0

    def feed(self, data: bytes) -> list[bytes]:
        """The answers completed by ``data`` (in order); the rest waits for more bytes."""
        out: list[bytes] = []
        start = 0
        buf = self._buffer
        for match in _TERMINATOR.finditer(data):
            end = match.end()
            buf += data[start:end]
            out.append(bytes(buf))
            buf.clear()
            start = end
        rest = data[start:]
        if len(buf) + len(rest) > self.max_answer:
            self.overflows += 1
            buf.clear()
            rest = rest[-self.max_answer:] if len(rest) > self.max_answer else b""
        buf += rest
        return out

    def clear(self) -> None:
        self._buffer.clear()

    @property
    def pending(self) -> int:
        """Bytes waiting for a terminator."""
        return len(self._buffer)


class SlcanBus(slcanBus):
    """``slcanBus`` whose reads wait on the port and take every available byte at once."""

    def __init__(self, channel: Any, *args: Any, **kwargs: Any) -> None:
        self._splitter = SlcanAnswerSplitter()
        self._answers: collections.deque[str] = collections.deque()
        self.reads = 0  # os.read calls (for the tests and the daemon's statistics)
        self._collecting: list[str] | None = None  # send_many's lines while it encodes them
        super().__init__(channel, *args, **kwargs)

    def _fd(self) -> int | None:
        try:
            return int(self.serialPortOrig.fileno())
        except (AttributeError, OSError, ValueError, TypeError):
            return None

    def _read(self, timeout: float | None) -> str | None:
        if self._answers:
            return self._answers.popleft()
        fd = self._fd()
        if fd is None:
            return super()._read(timeout)
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([fd], [], [], wait)
                data = os.read(fd, 65536) if ready else b""
            except OSError as exc:
                raise CanOperationError(f"Could not read from serial device: {exc}") from exc
            if ready:
                self.reads += 1
                if not data:
                    raise CanOperationError("Could not read from serial device: end of file (closed)")
                for answer in self._splitter.feed(data):
                    self._answers.append(answer.decode("ascii", errors="replace"))
                if self._answers:
                    return self._answers.popleft()
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _write(self, string: str) -> None:
        if self._collecting is not None:
            self._collecting.append(string)
            return
        super()._write(string)

    def send_many(self, msgs: Sequence[Message], timeout: float | None = None) -> None:
        """Send ``msgs`` in order in one write to the port (python-can's encoding of each frame);
        CanOperationError when the write fails (then none of them counts as sent)."""
        lines: list[str] = []
        self._collecting = lines
        try:
            for msg in msgs:
                super().send(msg, timeout)
        finally:
            self._collecting = None
        if not lines:
            return
        data = b"".join(line.encode() + self.LINE_TERMINATOR for line in lines)
        try:
            self.serialPortOrig.write(data)
            self.serialPortOrig.flush()
        except (OSError, SerialException, ValueError) as exc:
            raise CanOperationError(f"Could not write to serial device: {exc}") from exc

    def flush(self) -> None:
        self._answers.clear()
        self._splitter.clear()
        super().flush()


__all__ = ["MAX_ANSWER", "SlcanAnswerSplitter", "SlcanBus"]
