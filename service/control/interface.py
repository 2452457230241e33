"""The control process as the service sees it: one abstract class, :class:`ArmControl`, and
its value types.

What is behind it
-----------------
A **control process** (``python -m service.control``) owns the CAN bus, the CANopen driver's
SYNC cycle, the streaming loop (:class:`service.streamer.Execution`), the safety shell
(:class:`service.safety_shell.SafetyShell`) and the stop ramps, and nothing else: no zenoh,
no rerun, no journal, no planning, no pydantic on the hot path. It runs at real-time
priority where the OS allows it (:class:`RealtimeStatus` says what is in force) and keeps
the arm safe on its own when the service dies or goes quiet (see *The link* below). The
service talks to it only through this interface; :class:`service.control.client.ProcessArmControl`
is the implementation (it starts or finds the control process, and on the embedded default
the simulated arm in a process of its own).

Clock
-----
Every time here (``t_s``, ``*_t_s``) is ``time.monotonic()`` seconds. On Linux that is
CLOCK_MONOTONIC, shared by every process of the machine: one clock for the service, the
control process and the recordings.

Units and shapes
----------------
Joint vectors are all five joints, rad (``q_rad`` (5,), trajectories (K, 5)); velocities
rad/s; accelerations rad/s^2; lengths mm; times s. Arrays are ``numpy.float64``, batched
first.

Results
-------
Every command returns a :class:`ControlResult`: ``ok``, a ``code`` (:class:`ResultCode`),
a ``reason`` that names the quantity, the value and the limit, and ``next_step``, what the
user can do now. Commands never raise for anything the arm, the drives, the bus or the
control process can do (an enable timeout, a bus error, a dead control process): those come
back as a not-ok result naming the drive and its reason. They raise only for a programming
error on the caller's side (a closed or never-started object is a ``CLOSED`` result, not an
exception; a spec of the wrong type is ``TypeError``).

Thread-safety and blocking
--------------------------
Every method may be called from any thread. Commands are carried out by the control process
one at a time, in the order they reach it; a command never waits for a motion to end. How
long each call can block is in its docstring; the bound includes the round trip to the
control process (:data:`COMMAND_TIMEOUT_S` when the control process does not answer, then
a ``LINK`` result). :meth:`ArmControl.quick_stop`, :meth:`ArmControl.status`,
:meth:`ArmControl.events` and :meth:`ArmControl.telemetry` never block.

The link
--------
The implementation keeps a keepalive link to the control process (a status poll every
:data:`LINK_POLL_PERIOD_S`). If the service process dies (its sockets close: seen at once) or
the link is silent for :data:`LINK_TIMEOUT_S`, the control process

1. ends a streaming segment with a controlled stop along its path (outcome
   ``stopped_by_safety``, reason ``service link lost: ...``), then
2. holds the arm, drives enabled, under the safety monitor (a trip while holding quick-stops
   the drives as it does with a service), for :data:`ORPHAN_HOLD_S`; a service that starts
   with the same ``run_dir`` finds the control process (its Unix socket lives there), takes
   the arm over as it is, and gets every event it missed (:meth:`ArmControl.events`);
3. after :data:`ORPHAN_HOLD_S` without a service it commands a CiA 402 quick stop (the
   drives hold position on their own, QUICK STOP ACTIVE) and keeps the bus up for a later
   takeover; after :data:`ORPHAN_EXIT_S` it exits, and the drives' host-heartbeat consumers
   (0x1016) keep their quick-stop hold. Never a limp arm.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.base import Lifecycle
from safety.config import CONTROL_RATE_HZ, TIP_SPEED_MAX_MM_S
from service.streamer import Outcome

FloatArray = NDArray[np.float64]

__all__ = [
    "COMMAND_TIMEOUT_S",
    "LINK_POLL_PERIOD_S",
    "LINK_TIMEOUT_S",
    "ORPHAN_EXIT_S",
    "ORPHAN_HOLD_S",
    "SEGMENT_ID_MAX_CHARS",
    "SERVO_DEADMAN_MAX_S",
    "SERVO_LIMIT_FRACTION",
    "SERVO_SESSION_MAX_S",
    "SERVO_TARGET_MAX_MM",
    "SERVO_TARGET_MAX_RAD",
    "SERVO_WRIST_TOLERANCE_RAD",
    "SIM_ORPHAN_EXIT_S",
    "SIM_ORPHAN_HOLD_S",
    "ArmControl",
    "ControlEvent",
    "ControlResult",
    "ControlStatus",
    "EventKind",
    "Lifecycle",
    "MonitorSpec",
    "Outcome",
    "RealtimeStatus",
    "ResultCode",
    "SegmentSpec",
    "SegmentStatus",
    "ServoSpec",
    "SimArmHandle",
    "TelemetryBatch",
]

LINK_POLL_PERIOD_S = 0.02
"""The client polls the control process's status this often; the poll is the keepalive."""
LINK_TIMEOUT_S = 5.0
"""No message from the service for this long (and its sockets still open): the link is
lost, as if the service had died (a dead one is seen at once: its sockets close). 5 s is
250 missed polls: a hung service, not a busy one (1 s was tried: a service process busy
recording at normal priority beside two CPU-bound processes missed its polls for a second,
and its motions were stopped for it; the control process guards the motion on its own
meanwhile)."""
ORPHAN_HOLD_S = 30.0
"""After the link is lost, the control process holds the arm under the monitor this long,
drives enabled, waiting for a service to take over; then a CiA 402 quick stop."""
ORPHAN_EXIT_S = 600.0
"""After the link is lost and no service took over for this long, the control process
exits; the drives keep their quick-stop hold (their host-heartbeat consumer 0x1016)."""
SIM_ORPHAN_HOLD_S = 10.0
SIM_ORPHAN_EXIT_S = 20.0
"""The same two timeouts when the arm is the simulated one this control started (a
simulated arm with no service has nobody to hold for: it must not load the machine for
ten minutes); the simulated arm exits 5 s after its control process."""
COMMAND_TIMEOUT_S = 2.0
"""A command's round trip is abandoned after this long plus the command's own bound (e.g.
``enable``'s ``timeout_s``); the result is then ``LINK``."""
SEGMENT_ID_MAX_CHARS = 32
"""Segment ids: 1 to 32 characters of ``[A-Za-z0-9_.:-]`` (they travel in every telemetry
slot)."""


SERVO_TARGET_MAX_MM = 20.0
"""A servo target (the first, and every later one) must put the tip within this distance of
the tip of the current setpoint (for the first: of the measured position, on the pivot
constraint), mm. A target farther away is refused (``start_servo``: START_MISMATCH; a later
``servo_target``: dropped, the previous target stays, a ``SERVO_TARGET_REFUSED`` event): the
setpoints run along a straight line in joint space that nobody planned, so it must stay
short. A stream of increments at the servo's own speed keeps the target within a
millimetre or so of the setpoint; a stream faster than the servo may move (its tip speed is
:data:`SERVO_LIMIT_FRACTION` of the monitor's limit) gains on it and is refused once
ahead by this much: the sender must not run ahead of ``last_setpoint_rad``."""
SERVO_TARGET_MAX_RAD = 0.35
"""The same bound per joint (q1..q3), rad: near a singular configuration a short tip move
can take a long joint move (in the bladder set-up 20 mm of tip travel already takes up to
0.3 rad of q3: the tip is far nearer the port than the wrist is)."""
SERVO_WRIST_TOLERANCE_RAD = 0.01
"""A target's q4, q5 must be within this of the pivot constraint's f, g of its q1..q3 (the
servo sends f, g themselves: the target's wrist is only checked)."""
SERVO_LIMIT_FRACTION = 0.95
"""The servo keeps its setpoints within this fraction of every limit the monitor checks per
step (joint velocity and acceleration, of ``ServoSpec`` or the robot, whichever is lower;
the monitor's tip speed), so that a servo never trips the monitor for rate by itself."""
SERVO_DEADMAN_MAX_S = 1.0
"""``ServoSpec.deadman_s`` is at most this (a longer deadman is no deadman)."""
SERVO_SESSION_MAX_S = 120.0
"""A servo segment ends by itself (as the deadman ends it, outcome ``succeeded``) after this
long: its per-cycle log is bounded. A jog opens a new servo after each pause anyway."""


class ResultCode(enum.Enum):
    """Why a command did (not) do what was asked."""

    OK = "ok"
    LATCHED = "latched"
    """The safety monitor is latched; ``reset`` first (its cause is in the reason)."""
    NOT_ENABLED = "not_enabled"
    """The drives are not OPERATION ENABLED (lifecycle is not ACTIVE); ``enable`` first."""
    BUSY = "busy"
    """A segment runs (or its stop ramp does); wait for its ``SEGMENT_ENDED`` or cancel it."""
    START_MISMATCH = "start_mismatch"
    """A segment's first setpoint is not within the hold tolerance of the measured state."""
    NOT_AT_REST = "not_at_rest"
    """The arm did not come to rest in time (``reset``)."""
    NOT_FOUND = "not_found"
    """No running segment has this id; nothing changed."""
    INPUTS_NOT_CLEAN = "inputs_not_clean"
    """``reset``/``configure_monitor``: the monitor's inputs still hold a finding."""
    DRIVE_ERROR = "drive_error"
    """A drive or the bus failed the command (enable timeout, SDO abort, bus error)."""
    BAD_INPUT = "bad_input"
    """The request itself is malformed (shape, NaN, period, id, unknown scene)."""
    LINK = "link"
    """The control process did not answer (dead, or not started); see ``reason``."""
    CLOSED = "closed"
    """:meth:`ArmControl.close` was called (or :meth:`ArmControl.start` never was)."""


@dataclass(frozen=True)
class ControlResult:
    """A command's outcome: ``ok``, ``code``, a ``reason`` that names the quantity, the value
    and the limit (``"q2 start 0.1200 rad is 0.0150 rad from the measured 0.1050 rad > hold
    tolerance 0.0100 rad"``), ``next_step`` for the user (``"send reset"``, ``""`` when
    nothing is needed) and, for drive errors, the ``node_id`` of the drive."""

    ok: bool
    code: ResultCode
    reason: str
    next_step: str = ""
    node_id: int | None = None

    @classmethod
    def success(cls, reason: str, next_step: str = "") -> ControlResult:
        return cls(True, ResultCode.OK, reason, next_step)

    @classmethod
    def refused(
        cls, code: ResultCode, reason: str, next_step: str = "", node_id: int | None = None
    ) -> ControlResult:
        return cls(False, code, reason, next_step, node_id)

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "code": self.code.value,
            "reason": self.reason,
            "next_step": self.next_step,
            "node_id": self.node_id,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ControlResult:
        node = d.get("node_id")
        return cls(
            bool(d["ok"]),
            ResultCode(d["code"]),
            str(d["reason"]),
            str(d.get("next_step", "")),
            int(node) if node is not None else None,
        )


@dataclass(frozen=True)
class MonitorSpec:
    """Which safety monitor the control process runs (``configure_monitor``).

    ``scene``: a built-in scene name (``"bladder"``, ``"cholecystectomy"``) or the path of a
    scene file, as :func:`planning.mesh.load_scene` takes it; the monitor checks clearance
    against it. ``tip_speed_max_mm_s``: the tip-speed limit the trajectories were timed with
    (the default is :data:`safety.config.TIP_SPEED_MAX_MM_S`). The timing limits come from
    :func:`safety.config.production_limits` at the control process's period.

    ``realignment_pivot_error_start_mm``: None for the normal monitor; a value (mm, the
    measured pivot error where the realignment starts) for a realignment's monitor, whose
    pivot limit is widened to that error plus ``realign_pivot_slack_mm``
    (:func:`safety.realign.realignment_limits`, as ``SafetyShell(realignment=True)`` was).
    Only a segment with ``realignment=True`` runs under it, and when that segment ends (any
    outcome) the control process puts the normal monitor for the same scene back by itself
    (carrying the latch over: latched if the realignment's monitor ended latched, else reset
    if the inputs are clean under the normal limits; :meth:`ArmControl.status` tells).
    """

    scene: str
    tip_speed_max_mm_s: float = TIP_SPEED_MAX_MM_S
    realignment_pivot_error_start_mm: float | None = None

    @property
    def realignment(self) -> bool:
        return self.realignment_pivot_error_start_mm is not None


@dataclass(frozen=True, eq=False)
class SegmentSpec:
    """One timed trajectory to stream (``start_segment``).

    ``segment_id``: chosen by the service (unique per segment; :data:`SEGMENT_ID_MAX_CHARS`).
    ``q_rad``: (K, 5), K >= 1, finite, one row per control period: row 0 goes out with the
    first SYNC after the start, row k with the k-th after it. ``qd_rad_s``: (K, 5) the timed
    trajectory's velocities (the stop ramp's path is the cubic Hermite interpolant of
    positions and velocities); None: central differences of ``q_rad``. ``qdd_max_rad_s2``:
    (5,) > 0, the joint acceleration limits the trajectory was timed under; the controlled
    stop ramps (cancel, pause, a SOFT trip, the link lost) decelerate within them.
    ``control_period_s`` must equal the control process's period (1e-9 s); it is there so a
    trajectory timed at another rate is refused, not streamed too fast.
    ``settle_tolerance_rad`` / ``settle_timeout_s``: after the last setpoint, the arm must be
    within this of it, at rest, within the timeout (else ``failed``).
    ``realignment``: True for a realignment move (runs only under a realignment monitor,
    and a normal segment never runs under one).
    """

    segment_id: str
    q_rad: FloatArray
    qdd_max_rad_s2: FloatArray
    control_period_s: float
    qd_rad_s: FloatArray | None = None
    realignment: bool = False
    settle_tolerance_rad: float = 0.005
    settle_timeout_s: float = 1.0


@dataclass(frozen=True, eq=False)
class ServoSpec:
    """A servo segment (``start_servo``, CRTK ``servo_cr``): the setpoint follows a stream of
    targets at once, rate- and acceleration-limited, under the pivot constraint and the same
    per-cycle monitor as a segment, until the deadman ends it.

    ``segment_id``: as a segment's (unique; the telemetry's id). ``q_target_rad`` (5,): the
    first target (q1..q3 are followed; q4, q5 must agree with the pivot constraint's f, g
    within :data:`SERVO_WRIST_TOLERANCE_RAD`: every setpoint's q4, q5 are f, g of its q1..q3).
    ``qd_max_rad_s`` / ``qdd_max_rad_s2`` (5,) > 0: the servo's joint velocity and
    acceleration limits (the robot's limits bound them too; the q4, q5 entries bound the
    wrist joints that follow); the tip speed stays under the monitor's limit as well.
    ``deadman_s``: no ``servo_target`` for this long (at most :data:`SERVO_DEADMAN_MAX_S`)
    decelerates to rest within the limits and ends the segment (``SEGMENT_ENDED``, outcome
    ``succeeded``, the reason naming the deadman). ``settle_tolerance_rad`` /
    ``settle_timeout_s``: as a segment's, after that stop.

    How each cycle's setpoint is made (:mod:`service.control.servo`): q1..q3 move along the
    straight joint-space line toward the latest target at the highest speed that keeps every
    joint's velocity, the wrist's (through the constraint's Jacobian) and the tip's under
    :data:`SERVO_LIMIT_FRACTION` of the limits and can still brake to the target; the change
    of velocity per cycle stays within the accelerations, wrist included.
    """

    segment_id: str
    q_target_rad: FloatArray
    qd_max_rad_s: FloatArray
    qdd_max_rad_s2: FloatArray
    deadman_s: float = 0.1
    settle_tolerance_rad: float = 0.005
    settle_timeout_s: float = 1.0


class SegmentStatus(enum.Enum):
    """Where the running segment is (``ControlStatus.segment_phase``)."""

    IDLE = "idle"
    """No segment: holding (or disabled)."""
    RUNNING = "running"
    STOP_RAMP = "stop_ramp"
    SETTLING = "settling"


@dataclass(frozen=True)
class RealtimeStatus:
    """The real-time policy actually in force in the control process.

    ``policy``: ``"SCHED_FIFO"`` or ``"SCHED_OTHER"``; ``priority``: the FIFO priority (1-99)
    or the nice value under SCHED_OTHER. ``mlocked``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``
    succeeded. ``gc``: the garbage-collector policy (``"frozen; automatic off; young
    generations collected between segments"``). ``requested``: what was asked for.
    ``fallback_reason``: empty when in force as asked; else why not (``"sched_setscheduler
    SCHED_FIFO 20: PermissionError [Errno 1] (not root); running SCHED_OTHER nice 0"``).
    ``switch_interval_s``: CPython's GIL hand-over interval in that process.
    """

    policy: str
    priority: int
    mlocked: bool
    gc: str
    requested: str
    fallback_reason: str
    switch_interval_s: float

    @property
    def in_force(self) -> bool:
        return not self.fallback_reason

    def to_json(self) -> dict[str, Any]:
        return {
            "policy": self.policy,
            "priority": self.priority,
            "mlocked": self.mlocked,
            "gc": self.gc,
            "requested": self.requested,
            "fallback_reason": self.fallback_reason,
            "switch_interval_s": self.switch_interval_s,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RealtimeStatus:
        return cls(
            str(d["policy"]),
            int(d["priority"]),
            bool(d["mlocked"]),
            str(d["gc"]),
            str(d["requested"]),
            str(d["fallback_reason"]),
            float(d["switch_interval_s"]),
        )


@dataclass(frozen=True, eq=False)
class ControlStatus:
    """A snapshot of the control process (``status()``), as of ``t_s``.

    ``alive``: the control process answered the latest poll (False: ``reason`` says why; the
    other fields are then the last ones known). ``lifecycle``: the driver's
    (:class:`drivers.base.Lifecycle`). ``measured_q_rad`` / ``measured_qd_rad_s`` (5,),
    ``measured_t_s``, ``feedback_ok`` and ``feedback_reason``: the latest measured state
    (``qd_known`` False until every joint has two samples). ``at_rest``: every joint slower
    than the monitor's rest velocity. ``pivot_error_mm``: of the measured configuration.
    ``drive_fault`` / ``drive_reason`` / ``drive_states`` (the five CiA 402 state names):
    the drives' status summary. ``monitor_latched`` and ``monitor_cause`` (the root cause as
    ``SafetyEvent.to_json()``, None when not latched), ``monitor_scene``,
    ``monitor_realignment``, ``monitor_state`` (:class:`safety.monitor.MonitorState` value).
    ``segment_id`` (None when idle), ``segment_phase``, ``segment_progress`` (0..1, the
    fraction of its setpoints sent), ``last_setpoint_rad`` (5,) or None. ``realtime``: the
    policy in force. ``telemetry_dropped``: slots the ring dropped since the control process
    started. ``control_period_s``, ``pid`` (of the control process), ``link_orphaned_s``:
    how long it was without a service before this one attached (0 if never).
    ``quick_stops``: quick stops the control process received (datagram or command).
    """

    t_s: float
    alive: bool
    reason: str
    lifecycle: Lifecycle
    measured_t_s: float
    measured_q_rad: FloatArray
    measured_qd_rad_s: FloatArray
    qd_known: bool
    feedback_ok: bool
    feedback_reason: str
    at_rest: bool
    pivot_error_mm: float
    drive_fault: bool
    drive_reason: str
    drive_states: tuple[str, ...]
    monitor_latched: bool
    monitor_cause: dict[str, Any] | None
    monitor_state: str
    monitor_scene: str
    monitor_realignment: bool
    segment_id: str | None
    segment_phase: SegmentStatus
    segment_progress: float
    last_setpoint_rad: FloatArray | None
    realtime: RealtimeStatus
    telemetry_dropped: int
    control_period_s: float
    pid: int
    link_orphaned_s: float = 0.0
    quick_stops: int = 0
    sync_source: str = ""
    """Who sends SYNC, at what period (``thread SYNC every 4 ms``, ``kernel BCM SYNC ...``)."""


class EventKind(enum.Enum):
    """What an :class:`ControlEvent` reports."""

    SEGMENT_ENDED = "segment_ended"
    """A segment ended: ``outcome``, ``reason``, ``summary``, the trip if any."""
    SAFETY_WARNING = "safety_warning"
    """A WARNING finding (motion goes on): ``findings``."""
    SAFETY_TRIP = "safety_trip"
    """The monitor latched: ``trip`` (root cause) and ``findings``; ``while_idle`` True when
    no segment ran (the drives were quick-stopped if the trip was HARD)."""
    MONITOR_CHANGED = "monitor_changed"
    """The control process put a monitor in place by itself (the normal one after a
    realignment): ``reason`` says which and whether it is latched."""
    LINK_LOST = "link_lost"
    """Reported to the service that takes over: the previous service's link was lost
    (``reason``), and what the control process did about it."""
    ORPHAN_QUICK_STOP = "orphan_quick_stop"
    """No service took over within ``ORPHAN_HOLD_S``: quick stop commanded."""
    CONTROL_LOST = "control_lost"
    """Made by the client: the control process died or stopped answering (``reason``)."""
    SERVO_TARGET_REFUSED = "servo_target_refused"
    """A ``servo_target`` was dropped (``reason``: too far from the current setpoint, off
    the constraint, outside the joint limits, or malformed); the previous target stays.
    At most one per servo segment per second (``findings`` is empty)."""


@dataclass(frozen=True, eq=False)
class ControlEvent:
    """One event of the control process, in order (``seq`` increases by one per event).

    ``t_s``: when it happened. For ``SEGMENT_ENDED``: ``segment_id``, ``outcome``
    (:class:`service.streamer.Outcome`: succeeded, cancelled, paused, stopped_by_safety,
    failed), ``reason``, ``summary`` (:meth:`service.streamer.ExecutionResult.summary`, plain
    data), ``stop_from_index`` (the trajectory index the controlled-stop ramp started from,
    for pause/cancel/a soft trip; None if none ran), ``stop_tau_s`` / ``stop_q_rad`` (where
    that ramp came to rest: trajectory time on the path, and its last setpoint (5,)),
    ``trip`` / ``findings`` (the first trip of the segment as ``SafetyEvent.to_json()``, and
    every finding of the trip's severity in that step), ``first_sync_index`` (the driver's
    SYNC count at the segment's first cycle, for frame-order counting on the bus).
    """

    seq: int
    kind: EventKind
    t_s: float
    reason: str
    segment_id: str | None = None
    outcome: Outcome | None = None
    summary: dict[str, Any] | None = None
    stop_from_index: int | None = None
    stop_tau_s: float | None = None
    stop_q_rad: FloatArray | None = None
    trip: dict[str, Any] | None = None
    findings: tuple[dict[str, Any], ...] = ()
    while_idle: bool = False
    first_sync_index: int | None = None
    trip_cycle: int | None = None


@dataclass(frozen=True, eq=False)
class TelemetryBatch:
    """Cycles drained from the per-cycle ring, oldest first (N rows; N may be 0).

    ``t_s`` (N,) the cycle's start; ``segment_id`` (N,) str, ``""`` for cycles while no
    segment runs (those are written every ``IDLE_TELEMETRY_PERIOD_S`` only); ``cycle`` (N,)
    int64, the cycle's index in its segment (idle: -1); ``sync_index`` (N,) int64, the
    driver's SYNC count; ``kind`` (N,) int8 (0 none/quick stop, 1 trajectory, 2 stop ramp,
    3 hold/settle, 4 idle: :data:`service.streamer.KIND_TRAJECTORY` ...); ``setpoint_rad``
    (N, 5), NaN where nothing was sent; ``measured_rad`` (N, 5) and ``measured_qd_rad_s``
    (N, 5); ``pivot_error_mm`` (N,) of the measured configuration; ``clearance_mm`` (N,) the
    smallest tip/shaft clearance the monitor found below its warning band, +inf when every
    surface is farther than that band (exact clearance along the path is the recorder's
    work, in the service, from ``measured_rad``); ``lateness_s`` (N,); ``severity`` (N,)
    int8, the worst finding of the cycle (0 none, 1 WARNING, 2 SOFT, 3 HARD).
    ``dropped``: slots the producer dropped (ring full) since the previous drain; ``torn``:
    slots skipped because a read raced a write (the sequence numbers disagreed).
    """

    t_s: FloatArray
    segment_id: NDArray[np.str_]
    cycle: NDArray[np.int64]
    sync_index: NDArray[np.int64]
    kind: NDArray[np.int8]
    setpoint_rad: FloatArray
    measured_rad: FloatArray
    measured_qd_rad_s: FloatArray
    pivot_error_mm: FloatArray
    clearance_mm: FloatArray
    lateness_s: FloatArray
    severity: NDArray[np.int8]
    dropped: int = 0
    torn: int = 0

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


class SimArmHandle(ABC):
    """Fault injection on the simulated arm, across processes (tests, ``saroa run --inject``).

    Each call is carried out by the simulated arm's process before it returns (at most
    :data:`COMMAND_TIMEOUT_S`; raises ``ConnectionError`` if that process is gone: this is a
    test handle, not the product's path). ``node_id`` is the CANopen node (1..5 by default).
    """

    @abstractmethod
    def inject_emcy(self, node_id: int, error_code: int, error_register: int = 0x01) -> None:
        """The drive faults with this EMCY (e.g. 0x2310 continuous over-current)."""

    @abstractmethod
    def stick_joint(self, node_id: int, stuck: bool = True) -> None:
        """The joint stops following its target (a seized gearbox)."""

    @abstractmethod
    def silence(self, node_id: int, silent: bool = True) -> None:
        """The node sends nothing at all (cable cut)."""

    @abstractmethod
    def drop_feedback(self, node_id: int, count: int = 1, probability: float = 0.0) -> None:
        """Drop the node's next ``count`` TPDOs, and after them each with ``probability``
        (``count=0, probability=0`` ends it)."""

    @abstractmethod
    def delay_feedback(self, node_id: int, delay_s: float) -> None:
        """Send the node's TPDOs ``delay_s`` late (0 ends it)."""

    @abstractmethod
    def silence_heartbeat(self, node_id: int, silent: bool = True) -> None:
        """The node stops sending its heartbeat."""

    @abstractmethod
    def drift_joint(self, node_id: int, rate_rad_s: float) -> None:
        """The joint's encoder reading drifts at this rate from where it is driven."""

    @abstractmethod
    def encoder_jump(self, node_id: int, delta_rad: float) -> None:
        """The joint's encoder reading jumps by ``delta_rad``."""

    @abstractmethod
    def safe_torque_off(self, node_id: int, active: bool = True) -> None:
        """Safe torque off on the drive (STO input)."""

    @abstractmethod
    def true_q_rad(self) -> FloatArray:
        """(5,) the simulated joints' true positions, rad."""

    @abstractmethod
    def states(self) -> tuple[str, ...]:
        """The five drives' CiA 402 state names."""

    @abstractmethod
    def report(self) -> dict[str, Any]:
        """``SimArm.report()``: per drive state, host heartbeat lost, EMCYs sent, ..."""

    @abstractmethod
    def frames(self) -> list[tuple[float, int, bytes]]:
        """Every frame the simulated arm saw on the bus, both ways, oldest first: (time,
        COB-ID, data); the bus-frame counts of ``saroa run`` come from it."""

    @abstractmethod
    def clear_frames(self) -> None:
        """Forget the frames seen so far."""

    @property
    @abstractmethod
    def last_applied_t_s(self) -> float:
        """When the latest call took effect in the simulated arm (its ``time.monotonic()``;
        NaN before any): the injection time of a fault, to the cycle."""


class ArmControl(ABC):
    """The arm, as the service commands it: one control process behind a narrow interface.

    Lifecycle: construct, :meth:`start` (brings the control process up, or finds the one
    already running for the same ``run_dir`` and takes the arm over as it is), commands,
    :meth:`close`. Both are idempotent; ``with`` calls them.
    """

    # ------------------------------------------------------------------ lifecycle
    @abstractmethod
    def start(self) -> ControlResult:
        """Start (or find and take over) the control process, and on the embedded default
        the simulated arm; open the telemetry ring. The drives are configured and cyclic
        traffic runs (lifecycle INACTIVE), not enabled; a new control process's monitor comes
        up latched (STARTUP) for the scene of ``MonitorSpec`` given at construction.
        Blocks up to about 15 s (process start-up, drive configuration); a failure (bus
        unavailable, configuration refused) is a not-ok result, nothing left running."""

    @abstractmethod
    def close(self) -> None:
        """A controlled stop of any motion (along its path), then disable the drives, stop
        the control process and the simulated arm it started. Idempotent. Blocks until the
        stop ramp ends (a few s at most), then up to a few s for the processes to exit."""

    # ------------------------------------------------------------------ commands
    @abstractmethod
    def enable(self, timeout_s: float = 2.0) -> ControlResult:
        """Every drive to OPERATION ENABLED, holding its current position (the monitor stays
        as it is: latched until ``reset``). Blocks up to ``timeout_s`` plus the round trip.
        DRIVE_ERROR names the node and its state (``node 3 stuck in SWITCH_ON_DISABLED,
        statusword 0x0250, after 2.0 s``), never raised. BUSY while a segment runs."""

    @abstractmethod
    def disable(self) -> ControlResult:
        """Power stages off (CiA 402 shutdown). A running segment is quick-stopped first
        (outcome ``cancelled``). Blocks up to about 1 s."""

    @abstractmethod
    def reset(self) -> ControlResult:
        """Clear the latched monitor: enable the drives if they are not (quick stop active
        after an estop), wait for the arm to rest (every joint under the rest velocity for
        ``AT_REST_HOLD_S``, at most ``RESET_REST_WAIT_S``), then reset the monitor only if its
        inputs are clean. NOT_AT_REST / INPUTS_NOT_CLEAN / DRIVE_ERROR name what blocks
        (``pivot error 3.1 mm > 2.0 mm: send recover``). BUSY while a segment runs. Blocks up
        to about 4 s plus ``enable``'s timeout."""

    @abstractmethod
    def configure_monitor(self, spec: MonitorSpec) -> ControlResult:
        """Put the monitor for ``spec`` in place (the monitor follows the scene of the
        motion; a realignment gets its own, widened one). The latch carries over: a latched
        monitor is replaced by a latched one; a clean one by one reset under the new limits
        if its inputs are clean now (else latched, and not ok, naming the finding). A
        realignment monitor is instead reset at once if its inputs are clean under its own
        limits and the arm is at rest (what a realignment needs to start). BUSY while a
        segment runs; BAD_INPUT for an unknown scene. Blocks up to about 4 s (scene load,
        the wait for rest)."""

    @abstractmethod
    def start_segment(self, spec: SegmentSpec) -> ControlResult:
        """Stream a timed trajectory from the next SYNC on; returns once it is accepted
        (never waits for the motion: its end is a ``SEGMENT_ENDED`` event). Refused, with
        the reason and nothing sent, if the monitor is latched (LATCHED: its cause), a quick
        stop was requested since (the quick stop's datagram is read before any start), the
        drives are not enabled (NOT_ENABLED), a segment runs (BUSY), the spec is malformed
        or at another period (BAD_INPUT), a realignment flag does not match the monitor
        (BAD_INPUT), or its first setpoint is farther than the hold tolerance
        (``SafetyLimits.start_state_tolerance_rad``) from the measured position on some
        joint (START_MISMATCH, naming the joint). Blocks for the transfer of ``q_rad``
        (about 1 ms per 10 000 rows) plus the round trip."""

    @abstractmethod
    def start_servo(self, spec: ServoSpec) -> ControlResult:
        """Start a servo segment (see :class:`ServoSpec`) from the next SYNC on; returns once
        it is accepted. Refused, with the reason and nothing sent, like ``start_segment``:
        LATCHED (or a quick stop since), NOT_ENABLED, BUSY, BAD_INPUT (malformed spec, a
        realignment monitor in place, a target outside the joint limits or off the pivot
        constraint), START_MISMATCH (no valid measured state; the measured wrist farther
        from the constraint's f, g of the measured q1..q3 than half a period at the wrist's
        velocity cap, since the first setpoint puts it there in one step: send recover; the
        first target farther than :data:`SERVO_TARGET_MAX_MM` of tip travel or
        :data:`SERVO_TARGET_MAX_RAD` on a joint from the measured position). The setpoint
        starts at the measured q1..q3 at rest. ``pause`` is refused for a servo (BAD_INPUT);
        ``cancel`` and ``quick_stop`` work as for a segment. Blocks for the round trip."""

    @abstractmethod
    def servo_target(self, segment_id: str, q_target_rad: FloatArray) -> ControlResult:
        """The servo's next target (5,) rad (q4, q5 as in :class:`ServoSpec`); it replaces the
        previous one at the next cycle and restarts the deadman. Never blocks long: one
        datagram, like the quick stop's (ok once handed to the kernel). NOT_FOUND (nothing
        sent) when ``segment_id`` is not the servo this object started and still runs (as
        far as the events tell); BAD_INPUT for a malformed target. A target the control
        process cannot take (too far: :data:`SERVO_TARGET_MAX_MM`) is dropped there and
        reported by a ``SERVO_TARGET_REFUSED`` event."""

    @abstractmethod
    def pause(self, segment_id: str) -> ControlResult:
        """Controlled stop along the path that ends the segment ``paused`` (the arm holds at
        the ramp's rest point, the event says where). NOT_FOUND for another id (nothing
        changes); BUSY (not ok) once the trajectory's last setpoint is out or a stop ramp
        already runs. Blocks only for the round trip."""

    @abstractmethod
    def cancel(self, segment_id: str) -> ControlResult:
        """Controlled stop along the path that ends the segment ``cancelled`` (a pause ramp
        already running becomes the cancel). NOT_FOUND for another id; nothing changes.
        Blocks only for the round trip."""

    @abstractmethod
    def quick_stop(self, reason: str) -> ControlResult:
        """Emergency stop. Never blocks, never refused, callable from any thread (and from a
        signal handler's thread). Sent as one datagram that the control process handles on
        a thread of its own, at once: it latches the monitor (cause ``emergency_stop``, HARD)
        so that no segment can start until ``reset``, ends a streaming segment (outcome
        ``cancelled``) with no later trajectory setpoint, and commands the drives' CiA 402
        quick stop. ``reason`` is any text (truncated to 200 characters). The result is ok
        when the datagram was handed to the kernel; otherwise it says so (the control
        process is gone: the drives' host-heartbeat consumers quick-stop on their own)."""

    # ------------------------------------------------------------------ observation
    @abstractmethod
    def status(self) -> ControlStatus:
        """The latest snapshot (at most ``LINK_POLL_PERIOD_S`` plus one round trip old: see
        its ``t_s``). Never blocks."""

    @abstractmethod
    def events(self) -> list[ControlEvent]:
        """Every event since the previous call, oldest first (a service that took over gets
        the ones it missed first). Never blocks."""

    @abstractmethod
    def telemetry(self) -> TelemetryBatch:
        """Drain the per-cycle ring (every cycle of a segment; idle cycles every
        ``IDLE_TELEMETRY_PERIOD_S``). Drain at least every ``RING_SLOTS`` x period seconds
        (about 33 s at 500 Hz), or slots are dropped (counted in ``dropped``). Never blocks
        (copies at most the ring's content). One consumer at a time."""

    @property
    @abstractmethod
    def sim(self) -> SimArmHandle | None:
        """The simulated arm's fault-injection handle; None when the arm is not a simulated
        one this control manages (a real arm, or ``saroa sim-arm`` started elsewhere)."""

    @property
    @abstractmethod
    def control_period_s(self) -> float:
        """The SYNC period, s (1 / rate)."""

    def __enter__(self) -> ArmControl:
        res = self.start()
        if not res.ok:
            self.close()
            raise RuntimeError(f"control process did not start: {res.reason}")
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class ControlConfig:
    """How to bring the control process up (``ProcessArmControl(config)``).

    ``run_dir``: the service's data directory for this arm; the control process's Unix
    sockets live in a private directory named by a hash of it
    (:func:`service.control.server.control_dir`: ``/dev/shm/saroa-ctl-<hash>``, mode 0700),
    so a restarted service with the same ``run_dir`` finds it. ``rate_hz``: the control
    rate (default :data:`safety.config.CONTROL_RATE_HZ`). ``interface`` / ``channel``:
    ``"unixcan"`` (the embedded default: the simulated arm in its own process on the
    inter-process CAN transport :mod:`drivers.unixcan`, channel a directory in the control
    directory), ``"socketcan"``
    + ``"vcan0"`` (the HIL rig, a real arm), or ``"virtual"`` (the simulated arm inside the
    control process: tests of the control process only). ``simulated_arm``: start the
    simulated arm (``unixcan``: its own process; ``virtual``: in the control process).
    ``q0_rad``: where the simulated arm starts (5,). ``monitor``: the first monitor.
    ``realtime``: ask for SCHED_FIFO at ``rt_priority`` and mlockall (the fallback is
    reported). ``robot_file``: the robot description (None: the packaged one).
    ``takeover``: take the arm over from a control process whose link is still alive
    (otherwise refused while another service holds it). ``driver_options``: extra
    ``CanopenConfig`` fields (``feedback_timeout_s``, ...). ``sim_sync_loss_timeout_s``: the
    simulated drives' SYNC-loss reaction time.
    """

    run_dir: str
    monitor: MonitorSpec
    rate_hz: float = CONTROL_RATE_HZ
    interface: str = "unixcan"
    channel: str | None = None
    simulated_arm: bool = True
    q0_rad: tuple[float, ...] | None = None
    node_ids: tuple[int, int, int, int, int] = (1, 2, 3, 4, 5)
    bitrate_bps: int = 1_000_000
    max_bus_load: float = 0.7
    realtime: bool = True
    rt_priority: int = 20
    robot_file: str | None = None
    takeover: bool = False
    sim_sync_loss_timeout_s: float = 0.05
    driver_options: dict[str, Any] = field(default_factory=dict)
    link_timeout_s: float | None = None
    """None: :data:`LINK_TIMEOUT_S` (tests shorten these three)."""
    orphan_hold_s: float | None = None
    """None: :data:`ORPHAN_HOLD_S` (:data:`SIM_ORPHAN_HOLD_S` for a simulated arm)."""
    orphan_exit_s: float | None = None
    """None: :data:`ORPHAN_EXIT_S` (:data:`SIM_ORPHAN_EXIT_S` for a simulated arm)."""
