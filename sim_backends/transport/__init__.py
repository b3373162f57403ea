"""Transports of simulated devices: how a device emulator is reached by an unmodified host.

``pty``: a serial device on a pseudo-terminal (:class:`~sim_backends.transport.pty.PtySerialEndpoint`),
used by the simulated OpenCR (DYNAMIXEL Protocol 2.0) and the simulated USB-CAN adapter (slcan).
"""

from sim_backends.transport.pty import PtySerialEndpoint

__all__ = ["PtySerialEndpoint"]
