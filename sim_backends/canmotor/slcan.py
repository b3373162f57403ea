"""A USB-CAN adapter speaking the serial-line CAN (slcan / Lawicel) protocol, on a pty.

The host side is python-can's own ``slcan`` interface (``can.Bus(interface="slcan",
channel=<pty path>, bitrate=1_000_000)``), exactly as it would open a real adapter at
``/dev/ttyACM0``. The adapter bridges that line to a python-can bus in the simulator process
(the ``virtual`` bus on which the simulated motor controllers sit).

Protocol subset (every line ends with ``\\r``; the adapter answers ``\\r`` for OK and ``\\a``
(bell) for an error):

======================  ================================================  =============
host → adapter          meaning                                           answer
======================  ================================================  =============
``S0`` … ``S8``         bit rate 10 k … 1 M (only while closed)           ``\\r``
``sXXYY``               BTR0/BTR1 bit timing (only while closed)          ``\\r``
``O`` / ``L`` / ``C``   open / open listen-only / close (repeat: no-op)   ``\\r``
``V`` / ``N``           hardware+software version / serial number         ``V1013\\r`` …
``F``                   status flags                                      ``F00\\r``
``tIIIL<data>``         11-bit data frame, L = 0..8 bytes in hex          ``z\\r``
``TIIIIIIIIL<data>``    29-bit data frame                                 ``Z\\r``
``rIIIL`` / ``RIII…L``  remote (RTR) frame                                ``z\\r`` / ``Z\\r``
(empty line)            ignored (python-can sends one on open)            ``\\r``
======================  ================================================  =============

Frames received from the bus go to the host as ``tIIIL<data>\\r`` (``T``/``r``/``R`` alike)
while the channel is open. Anything malformed is answered with a bell and counted, never sent
on the bus.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import can

from sim_backends.transport.pty import PtySerialEndpoint

BITRATES = {0: 10_000, 1: 20_000, 2: 50_000, 3: 100_000, 4: 125_000, 5: 250_000, 6: 500_000, 7: 800_000,
            8: 1_000_000}
OK = b"\r"
BELL = b"\a"
#: Longest line the adapter accepts (a 29-bit frame with 8 bytes is 26 characters).
MAX_LINE = 64
_HEX = frozenset("0123456789abcdefABCDEF")


class SlcanError(ValueError):
    """A line that is not a valid slcan command."""


@dataclass(frozen=True)
class SlcanFrame:
    """A CAN frame as the slcan line carries it."""

    arbitration_id: int
    extended: bool
    remote: bool
    data: bytes
    dlc: int


@dataclass(frozen=True)
class SlcanCommand:
    """A non-frame command: ``code`` is its letter (``"S"``, ``"O"``, …), ``argument`` the rest."""

    code: str
    argument: str = ""


def _hex_field(text: str, what: str) -> int:
    if not text or not set(text) <= _HEX:
        raise SlcanError(f"{what} {text!r} is not hexadecimal")
    return int(text, 16)


def parse_line(line: bytes) -> SlcanFrame | SlcanCommand:
    """One line (without its ``\\r``) → a frame or a command; ``SlcanError`` for anything else."""
    if len(line) > MAX_LINE:
        raise SlcanError(f"line of {len(line)} bytes is longer than {MAX_LINE}")
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise SlcanError("line is not ASCII") from None
    if not text:
        return SlcanCommand("")
    code, rest = text[0], text[1:]
    if code in "tTrR":
        extended = code in "TR"
        remote = code in "rR"
        id_len = 8 if extended else 3
        if len(rest) < id_len + 1:
            raise SlcanError(f"frame line {text!r} is too short")
        arbitration_id = _hex_field(rest[:id_len], "identifier")
        if arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
            raise SlcanError(f"identifier 0x{arbitration_id:X} out of range for a {'29' if extended else '11'}-bit id")
        if not rest[id_len].isdigit() or int(rest[id_len]) > 8:
            raise SlcanError(f"length {rest[id_len]!r} is not 0..8")
        dlc = int(rest[id_len])
        payload = rest[id_len + 1:]
        if remote:
            if payload:
                raise SlcanError("a remote frame carries no data")
            return SlcanFrame(arbitration_id, extended, True, b"", dlc)
        if len(payload) != 2 * dlc:
            raise SlcanError(f"length {dlc} needs {2 * dlc} hex digits, got {len(payload)}")
        if not set(payload) <= _HEX:
            raise SlcanError("data is not hexadecimal")
        return SlcanFrame(arbitration_id, extended, False, bytes.fromhex(payload), dlc)
    if code == "S":
        if len(rest) != 1 or not rest.isdigit() or int(rest) not in BITRATES:
            raise SlcanError(f"bit rate code {rest!r} is not 0..8")
        return SlcanCommand("S", rest)
    if code == "s":
        if len(rest) != 4:
            raise SlcanError("BTR needs four hex digits")
        _hex_field(rest, "BTR")
        return SlcanCommand("s", rest)
    if code in "OLCVNF" and not rest:
        return SlcanCommand(code)
    raise SlcanError(f"unknown command {text!r}")


def format_frame(message: can.Message) -> bytes:
    """A received CAN frame as the line the adapter sends to the host (with its ``\\r``)."""
    if message.is_extended_id:
        head = f"{'R' if message.is_remote_frame else 'T'}{message.arbitration_id:08X}"
    else:
        head = f"{'r' if message.is_remote_frame else 't'}{message.arbitration_id:03X}"
    body = "" if message.is_remote_frame else bytes(message.data).hex().upper()
    return f"{head}{message.dlc:d}{body}\r".encode("ascii")


@dataclass
class AdapterCounters:
    """lines: complete lines received; frames_to_bus / frames_to_host; errors: lines answered
    with a bell; dropped_closed: frames that arrived while the channel was closed."""

    lines: int = 0
    frames_to_bus: int = 0
    frames_to_host: int = 0
    errors: int = 0
    dropped_closed: int = 0
    last_errors: list[str] = field(default_factory=list)


class SlcanAdapter:
    """The adapter's firmware: slcan lines in from the host ⇄ frames on ``bus``.

    ``handle(data, now)`` takes raw bytes from the host and returns the answer bytes; frames
    the bus delivers are passed to ``to_host`` (set by :class:`SlcanPtyAdapter`).
    """

    VERSION = "V1013"
    SERIAL = "NJB01"

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.open = False
        self.listen_only = False
        self.bitrate: int | None = None
        self.counters = AdapterCounters()
        self._buffer = bytearray()

    def handle(self, data: bytes, now: float = 0.0) -> bytes:
        reply = bytearray()
        self._buffer.extend(data)
        while True:
            end = self._buffer.find(b"\r")
            if end < 0:
                if len(self._buffer) > MAX_LINE:  # no terminator in sight: drop the garbage
                    self._error(f"{len(self._buffer)} bytes without a line end")
                    self._buffer.clear()
                    reply += BELL
                break
            line = bytes(self._buffer[:end]).lstrip(b"\n")
            del self._buffer[:end + 1]
            self.counters.lines += 1
            reply += self._line(line)
        return bytes(reply)

    def _error(self, why: str) -> bytes:
        self.counters.errors += 1
        self.counters.last_errors = [*self.counters.last_errors[-9:], why]
        return BELL

    def _line(self, line: bytes) -> bytes:
        try:
            parsed = parse_line(line)
        except SlcanError as exc:
            return self._error(str(exc))
        if isinstance(parsed, SlcanFrame):
            if not self.open or self.listen_only:
                return self._error("frame sent while the channel is closed or listen-only")
            message = can.Message(arbitration_id=parsed.arbitration_id, is_extended_id=parsed.extended,
                                  is_remote_frame=parsed.remote, dlc=parsed.dlc, data=parsed.data)
            try:
                self.bus.send(message)
            except can.CanError as exc:
                return self._error(f"bus refused the frame: {exc}")
            self.counters.frames_to_bus += 1
            return b"Z\r" if parsed.extended else b"z\r"
        code = parsed.code
        if code == "":
            return OK
        if code in "Ss":
            if self.open:
                return self._error("bit rate change while open")
            self.bitrate = BITRATES[int(parsed.argument)] if code == "S" else None
            return OK
        if code in "OL":
            # python-can sends O twice (after S8, and again at the end of its set-up); a repeat
            # of the same open is accepted as CANable-style firmware does, a change of mode is not.
            if self.open and self.listen_only != (code == "L"):
                return self._error("channel already open in the other mode")
            self.open, self.listen_only = True, code == "L"
            return OK
        if code == "C":
            self.open = self.listen_only = False
            return OK
        if code == "V":
            return f"{self.VERSION}\r".encode()
        if code == "N":
            return f"{self.SERIAL}\r".encode()
        return b"F00\r"  # code == "F": no error flags

    def frame_from_bus(self, message: can.Message) -> bytes:
        """The line for a frame the bus delivered, or b"" while the channel is closed."""
        if not self.open or message.is_error_frame or message.is_fd:
            self.counters.dropped_closed += 1
            return b""
        self.counters.frames_to_host += 1
        return format_frame(message)


class SlcanPtyAdapter:
    """:class:`SlcanAdapter` on a pty: the host opens :attr:`path` with python-can's slcan interface.

    ``bus`` is the simulator's side of the CAN bus (e.g. ``can.Bus(interface="virtual",
    channel="sphere")``); a python-can ``Notifier`` forwards its frames to the host.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.adapter = SlcanAdapter(bus)
        self._lock = threading.Lock()
        self.endpoint = PtySerialEndpoint(self.adapter.handle, lock=self._lock, name="slcan-pty")
        self._notifier: can.Notifier | None = None

    @property
    def path(self) -> str:
        return self.endpoint.path

    def start(self) -> SlcanPtyAdapter:
        self.endpoint.start()
        self._notifier = can.Notifier(self.adapter.bus, [self._to_host], timeout=0.1)
        return self

    def _to_host(self, message: can.Message) -> None:
        with self._lock:
            line = self.adapter.frame_from_bus(message)
        if line:
            self.endpoint.send(line)

    def stop(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        self.endpoint.stop()

    def __enter__(self) -> SlcanPtyAdapter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
