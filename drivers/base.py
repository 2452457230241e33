"""The arm-driver interface: one small abstract class, its result values and an injectable clock.

``ArmDriver`` is what the streamer and the safety monitor talk to. A backend (the CANopen one in
``drivers.canopen_driver``) implements the abstract methods; the public ``send_setpoint`` and
``shutdown`` here own input validation and idempotence, the way python-can's ``BusABC`` owns
``recv`` and leaves ``_recv_internal`` to backends.

Results are values with a status and a reason, never None. Bad input raises
``InvalidInputError`` naming the quantity, the value and the limit. Time comes from a ``Clock``
passed in, so the logic can be tested by stepping a ``ManualClock`` instead of sleeping.
"""

from __future__ import annotations

import errno
import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from types import TracebackType
from typing import Any, Protocol, Self

import can
import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.cia402 import Cia402State, NmtState
from drivers.errors import BusUnavailableError, DriverClosedError, InvalidInputError

FloatArray = NDArray[np.float64]

N_JOINTS = 5
"""The Saroa arm has five joints, one drive (CANopen node) each."""

LOG = logging.getLogger(__name__)


class Clock(Protocol):
    """A monotonic time source, seconds. Inject one to make time-dependent logic testable."""

    def monotonic(self) -> float: ...


class MonotonicClock:
    """The real clock: ``time.monotonic()``."""

    def monotonic(self) -> float:
        return time.monotonic()


class ManualClock:
    """A clock that moves only when told to (like trio's ``MockClock``); thread-safe."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t_s = start_s
        self._lock = threading.Lock()

    def monotonic(self) -> float:
        with self._lock:
            return self._t_s

    def advance(self, dt_s: float) -> float:
        """Move time forward by ``dt_s`` >= 0 seconds; returns the new time."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise InvalidInputError(f"clock advance {dt_s} s must be finite and >= 0")
        with self._lock:
            self._t_s += dt_s
            return self._t_s


# --- result values ---------------------------------------------------------------------------


class CommandStatus(Enum):
    """Outcome of a driver command."""

    OK = "ok"
    REJECTED = "rejected"
    """Not carried out in the current state (e.g. a setpoint while not enabled)."""
    TIMEOUT = "timeout"
    """Sent, but the drives did not confirm within the timeout."""


@dataclass(frozen=True)
class CommandResult:
    """Outcome of ``enable``/``disable``/``quick_stop``/``send_setpoint``, with the reason."""

    status: CommandStatus
    reason: str

    @property
    def ok(self) -> bool:
        return self.status is CommandStatus.OK


class FeedbackStatus(Enum):
    """Quality of a ``MeasuredState``."""

    OK = "ok"
    """Every joint reported within the feedback timeout."""
    STALE = "stale"
    """Some joint's last feedback is older than the feedback timeout."""
    NO_FEEDBACK = "no_feedback"
    """Some joint never reported; its position is NaN."""


@dataclass(frozen=True, eq=False)
class MeasuredState:
    """The arm's measured state.

    ``t_s``: clock time (the driver's ``Clock``) at which the newest of the joint samples
    arrived; NaN if none has. ``q_rad``: (5,) positions from 0x6064, rad, NaN for a joint never
    heard from. ``qd_rad_s``: (5,) velocities, rad/s, by finite difference over the last four
    samples, one SYNC period apart; ``qd_known`` is False (and the values 0) until every joint
    has two samples. ``statusword``: (5,) last 0x6041 per joint, 0 if none. ``age_s``: (5,) time
    since each joint's last sample at the moment of the read, s, inf if never.
    """

    status: FeedbackStatus
    reason: str
    t_s: float
    q_rad: FloatArray
    qd_rad_s: FloatArray
    qd_known: bool
    statusword: tuple[int, ...]
    cia402_state: tuple[Cia402State, ...]
    age_s: FloatArray

    @property
    def ok(self) -> bool:
        return self.status is FeedbackStatus.OK


@dataclass(frozen=True)
class EmcyRecord:
    """One received EMCY (COB-ID 0x080 + node): when, from whom, and its three fields."""

    t_s: float
    node_id: int
    error_code: int
    error_register: int
    manufacturer_data: bytes

    def describe(self) -> str:
        return (
            f"node {self.node_id} EMCY 0x{self.error_code:04X} "
            f"(register 0x{self.error_register:02X}) at t={self.t_s:.3f} s"
        )


@dataclass(frozen=True)
class NodeStatus:
    """One drive's communication and fault status.

    ``heartbeat_age_s`` and ``feedback_age_s`` are inf if nothing was ever received.
    ``nmt_state`` is None until the first heartbeat. ``following_error`` is statusword bit 13;
    ``fault`` is True for FAULT / FAULT REACTION ACTIVE or an EMCY not yet cleared.
    """

    node_id: int
    nmt_state: NmtState | None
    heartbeat_age_s: float
    heartbeat_lost: bool
    feedback_age_s: float
    feedback_stale: bool
    statusword: int | None
    cia402_state: Cia402State
    following_error: bool
    fault: bool
    emcy_active: bool


class DriveHealth(Enum):
    """Overall drive status."""

    OK = "ok"
    FAULT = "fault"


@dataclass(frozen=True)
class DriveStatus:
    """All drives' status at time ``t_s``: per-node detail, EMCY history, and one fault flag.

    ``reason`` lists every cause when ``status`` is FAULT (heartbeat lost, feedback stale,
    following error, drive fault, EMCY, watchdog trip). ``rx_errors``/``tx_errors`` count
    exceptions caught in the receive path and failed sends; ``last_error`` is the latest.
    """

    status: DriveHealth
    reason: str
    t_s: float
    nodes: tuple[NodeStatus, ...]
    emcy: tuple[EmcyRecord, ...]
    rx_errors: int = 0
    tx_errors: int = 0
    last_error: str = ""
    watchdog_tripped: bool = False
    receive_thread_alive: bool = True

    @property
    def fault(self) -> bool:
        return self.status is DriveHealth.FAULT


# --- the interface -----------------------------------------------------------------------------


class Lifecycle(Enum):
    """The driver's lifecycle, after ros2_control's hardware lifecycle."""

    UNCONFIGURED = "unconfigured"
    """Constructed; receiving (heartbeats, EMCY) but nothing sent."""
    INACTIVE = "inactive"
    """Configured, NMT operational, SYNC running; drives not (or no longer) enabled."""
    ACTIVE = "active"
    """Every drive OPERATION ENABLED; setpoints accepted."""
    FINALIZED = "finalized"


class ArmDriver(ABC):
    """The five-joint arm as the streamer and the safety monitor see it.

    Lifecycle (after ros2_control, :class:`Lifecycle`): construct (UNCONFIGURED), ``start()``
    (configure the drives, start cyclic traffic: INACTIVE), ``enable()`` (every drive to
    OPERATION ENABLED: ACTIVE), ``send_setpoint()`` each cycle from the cycle hook,
    ``quick_stop()`` or ``disable()``, and finally ``shutdown()`` (FINALIZED; idempotent; also
    via ``with``).

    The cycle: the backend owns the fixed-rate SYNC cycle and calls the hook set with
    :meth:`set_cycle_hook` at the start of each, so a setpoint set in cycle k goes out with
    the same SYNC.
    """

    n_joints: int = N_JOINTS
    syncs_skipped: int = 0
    """SYNC cycles the backend skipped because a newer SYNC was already due (a late host:
    missed cycles are skipped, never caught up); 0 for backends that never skip."""

    def __init__(self, *, clock: Clock | None = None) -> None:
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self._closed = False
        self._last_setpoint_t_s = -math.inf
        self._shutdown_lock = threading.Lock()

    @abstractmethod
    def start(self) -> CommandResult:
        """Configure the drives and start cyclic traffic (UNCONFIGURED -> INACTIVE);
        idempotent."""

    @property
    @abstractmethod
    def lifecycle(self) -> Lifecycle:
        """Where the driver is in its lifecycle."""

    @abstractmethod
    def set_cycle_hook(self, hook: Callable[[float], None] | None) -> None:
        """Run ``hook(now_s)`` at the start of every SYNC cycle (``now_s`` on :attr:`clock`),
        before that cycle's setpoints go out; None removes it. A hook that raises commands
        quick stop and is removed."""

    @property
    def sync_cycles(self) -> int | None:
        """SYNCs sent since cyclic traffic started, when the SYNC source counts them (a
        thread does, the kernel's broadcast manager does not: None)."""
        return None

    @property
    def sync_description(self) -> str:
        """Who sends SYNC, and at what period (for reports)."""
        return ""

    @abstractmethod
    def enable(self, *, timeout_s: float = 2.0) -> CommandResult:
        """Bring every drive to OPERATION ENABLED holding its current position.

        Raises ``EnableTimeoutError`` (node, last statusword, timeout) if one does not get there.
        """

    @abstractmethod
    def disable(self, *, timeout_s: float = 1.0) -> CommandResult:
        """Command 'shutdown' (power stage off, brakes on); TIMEOUT if not confirmed in time."""

    @abstractmethod
    def quick_stop(self) -> CommandResult:
        """Command quick stop: each drive decelerates to rest on its quick-stop ramp (0x6085)."""

    @abstractmethod
    def read_state(self) -> MeasuredState:
        """The latest measured positions, velocities and statuswords, with their age."""

    @abstractmethod
    def drive_status(self) -> DriveStatus:
        """Heartbeat age and NMT state per node, EMCY history, following-error and fault flags."""

    def send_setpoint(self, q_rad: ArrayLike, t_s: float) -> CommandResult:
        """Set the joint position targets (0x607A) sent after the next SYNC.

        ``q_rad``: (5,) finite joint angles, rad. ``t_s``: the clock time this setpoint is for,
        strictly increasing from call to call. REJECTED (not raised) when the drives are not
        enabled; raises ``InvalidInputError`` for bad shape, non-finite values, a ``t_s`` not
        after the previous one, or a position outside the drive's int32 count range.
        """
        self._check_open()
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape != (self.n_joints,):
            raise InvalidInputError(f"setpoint q_rad shape {q.shape} must be ({self.n_joints},)")
        bad = np.flatnonzero(~np.isfinite(q))
        if bad.size:
            j = int(bad[0])
            raise InvalidInputError(f"setpoint q_rad[{j}] = {q[j]} is not finite")
        if not math.isfinite(t_s):
            raise InvalidInputError(f"setpoint t_s {t_s} is not finite")
        if t_s <= self._last_setpoint_t_s:
            raise InvalidInputError(
                f"setpoint t_s {t_s:.6f} s must be after the previous setpoint's "
                f"t_s {self._last_setpoint_t_s:.6f} s"
            )
        result = self._send_setpoint(q.copy(), t_s)
        if result.ok:
            self._last_setpoint_t_s = t_s
        return result

    @abstractmethod
    def _send_setpoint(self, q_rad: FloatArray, t_s: float) -> CommandResult:
        """Backend part of ``send_setpoint``; ``q_rad`` is validated, shape (5,), finite."""

    def shutdown(self, *, hold: bool = False) -> None:
        """Disable the drives, stop all traffic and release the bus. Safe to call any number
        of times. ``hold=True``: do not command the drives at all (no disable): cyclic
        traffic and the host heartbeat just stop, and the drives' own reactions (SYNC loss,
        the host-heartbeat consumer 0x1016) hold them, quick-stopped; for a control process
        that leaves an arm no service took over."""
        with self._shutdown_lock:
            if self._closed:
                return
            self._closed = True
        self._shutdown(hold=hold)

    @abstractmethod
    def _shutdown(self, *, hold: bool = False) -> None:
        """Backend part of ``shutdown``; called exactly once."""

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise DriverClosedError(f"{type(self).__name__} was shut down")

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.shutdown()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            LOG.warning("%s was not shut down", type(self).__name__)
            try:
                self.shutdown()
            except Exception:  # best effort at interpreter teardown
                LOG.debug("shutdown from __del__ failed", exc_info=True)


# --- opening a bus -----------------------------------------------------------------------------

_ERRNO_HINTS = {
    errno.EAFNOSUPPORT: "this kernel has no SocketCAN (AF_CAN) support",
    errno.ENODEV: "no such interface; a virtual one: ip link add dev {channel} type vcan",
}


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """Open a python-can bus; any failure becomes ``BusUnavailableError`` naming the channel.

    ``kwargs`` go to ``can.Bus`` (e.g. ``bitrate``). The caller owns the bus and must
    ``shutdown()`` it.
    """
    try:
        if interface == "unixcan":  # ours; also registered as a python-can entry point
            from drivers.unixcan import UnixCanBus

            return UnixCanBus(channel, **kwargs)
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        err = getattr(exc, "errno", None) or getattr(exc, "error_code", None)
        hint = _ERRNO_HINTS.get(err, "") if isinstance(err, int) else ""
        suffix = f" ({hint.format(channel=channel)})" if hint else ""
        raise BusUnavailableError(
            f"cannot open CAN bus interface={interface!r} channel={channel!r}: "
            f"{type(exc).__name__}: {exc}{suffix}"
        ) from exc
