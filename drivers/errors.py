"""The drivers package's whole error tree, in one place::

    Exception
     +-- DriverError                 every error this package raises on purpose
         +-- InvalidInputError       (also ValueError) an argument out of range: the message
         |    |                      names the quantity, the value and the limit
         |    +-- BusLoadError       a cyclic configuration would load the bus above the threshold
         +-- BusUnavailableError     the CAN interface/channel cannot be opened
         +-- SdoError                an SDO configuration write was aborted or timed out
         +-- EnableTimeoutError      a drive did not reach OPERATION ENABLED in time; carries the
         |                           node id, its last statusword (0x6041) and the timeout
         +-- DriverClosedError       the driver was used after shutdown()

Foreign exceptions (python-can's ``CanError``, ``OSError``, canopen's ``SdoAbortedError``) are
converted to these at the boundary where they occur, with the original chained as ``__cause__``.
Faults reported *by the drives* (EMCY, heartbeat loss, following error) are not exceptions:
they are values in ``DriveStatus``.
"""

from __future__ import annotations


class DriverError(Exception):
    """Base class of every error raised on purpose by ``drivers``."""


class InvalidInputError(DriverError, ValueError):
    """An argument is out of range; the message names quantity, value and limit."""


class BusLoadError(InvalidInputError):
    """The cyclic traffic would load the CAN bus above the allowed fraction."""


class BusUnavailableError(DriverError):
    """The CAN interface or channel cannot be opened (missing device, no AF_CAN, ...)."""


class SdoError(DriverError):
    """An SDO transfer to a drive was aborted by the drive or timed out."""

    def __init__(self, node_id: int, index: int, subindex: int, reason: str) -> None:
        self.node_id = node_id
        self.index = index
        self.subindex = subindex
        self.reason = reason
        super().__init__(f"node {node_id}: SDO write 0x{index:04X}:{subindex:02X} failed: {reason}")


class EnableTimeoutError(DriverError):
    """A drive did not reach OPERATION ENABLED within the timeout."""

    def __init__(self, node_id: int, statusword: int | None, state: str, timeout_s: float) -> None:
        self.node_id = node_id
        self.statusword = statusword
        self.state = state
        self.timeout_s = timeout_s
        sw = "none received" if statusword is None else f"0x{statusword:04X}"
        super().__init__(
            f"node {node_id} did not reach OPERATION ENABLED within {timeout_s:.3f} s: "
            f"last statusword (0x6041) {sw}, state {state}"
        )


class DriverClosedError(DriverError):
    """The driver was used after ``shutdown()``."""
