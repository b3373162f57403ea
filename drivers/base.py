"""The one driver contract: a shared error root and the lifecycle of a client.

Errors: every exception a driver raises for its device or link derives from :class:`DriverError`
(a driver keeps its own base, e.g. ``OpenCRError(DriverError)``, and its own subclasses); a link
that is gone (a serial port unplugged or hung up, a bus down, a peer silent past its timeout)
raises a :class:`LinkLostError`, whatever the driver, so a daemon can tell "reopen or go safe" from
any other failure with one ``except``. Argument errors stay ``ValueError``/``TypeError``.

Clients derive from :class:`DriverClient`:

* ``open()`` opens the link and returns the client itself (a no-op when already open), raising a
  DriverError (a LinkLostError when the endpoint cannot be reached);
* ``close()`` closes it (a no-op when closed; never raises for a link already gone);
* ``is_open``: True between a successful ``open()`` and ``close()``;
* the client is a context manager: ``with Client(endpoint) as c:`` opens and always closes;
* an operation on a client that is not open raises a DriverError.

The endpoint (a device path, a URL, a bus name) is the only thing that tells hardware from a
simulator; the contract is the same for both.
"""

from __future__ import annotations

from types import TracebackType
from typing import Self

__all__ = ["DriverClient", "DriverError", "LinkLostError"]


class DriverError(Exception):
    """Root of every error a driver raises for its device or its link."""


class LinkLostError(DriverError):
    """The link to the device is gone (unplugged, hung up, bus off, silent past its timeout):
    reopen it or go safe."""


class DriverClient:
    """Base of a driver's client: ``open() -> self``, ``close()``, ``is_open``, context manager.

    Subclasses implement ``open``, ``close`` and ``is_open``; the context manager comes from here.
    """

    def open(self) -> Self:
        """Open the link (no-op when open) and return the client."""
        raise NotImplementedError

    def close(self) -> None:
        """Close the link (no-op when closed)."""
        raise NotImplementedError

    @property
    def is_open(self) -> bool:
        """True while the link is open."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
