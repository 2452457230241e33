"""Safety events: what a check found, how bad it is, and a one-line reason.

Every check returns a list of :class:`SafetyEvent` (empty when clean), never None, never a
print. An event names the check, its :class:`Severity`, the value and the limit it broke (in
``units``), when (``t_s``, the caller's clock), and where: a joint index (0..4, ``q1..q5``)
or a surface (organ or cavity wall) name.

Severity decides the monitor's action (``safety.monitor``):

=========  =================  ======================================================
Severity   Monitor action     Meaning
=========  =================  ======================================================
WARNING    CONTINUE           inside the warning band; logged, state WARNING, no latch
SOFT       CONTROLLED_STOP    decelerate along the path within the acceleration limits,
                              then hold; latched
HARD       QUICK_STOP         CiA 402 quick stop (0x605A option code; 0x6085 ramp); the
                              setpoint carrying it is never sent; latched
=========  =================  ======================================================

Which check raises which severity is listed in :data:`SEVERITY_TABLE` (the single place the
policy is written down; the checks implement it and the tests hold them to it).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from planning.robot import JOINT_NAMES


class Check(enum.Enum):
    """What was checked."""

    JOINT_POSITION = "joint_position"
    JOINT_VELOCITY = "joint_velocity"
    JOINT_ACCELERATION = "joint_acceleration"
    JOINT_JERK = "joint_jerk"
    PIVOT_ERROR = "pivot_error"
    ORGAN_CLEARANCE = "organ_clearance"
    TIP_SPEED = "tip_speed"
    NON_FINITE = "non_finite"
    START_STATE = "start_state"
    END_STATE = "end_state"
    TRAJECTORY_FORMAT = "trajectory_format"
    FOLLOWING_ERROR = "following_error"
    FEEDBACK_AGE = "feedback_age"
    HEARTBEAT = "heartbeat"
    EMCY = "emcy"
    DRIVE_FAULT = "drive_fault"
    BUS_ERROR = "bus_error"
    DEADLINE = "deadline"
    CLOCK = "clock"
    STARTUP = "startup"
    EMERGENCY_STOP = "emergency_stop"
    SERVICE_LINK = "service_link"


class Severity(enum.IntEnum):
    """How bad; ordered, so ``max()`` of severities is the escalation."""

    WARNING = 1
    SOFT = 2
    HARD = 3


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """One finding of one check.

    ``value`` and ``limit`` are in ``units`` (``rad``, ``rad/s``, ``rad/s^2``, ``mm``,
    ``mm/s``, ``s``, ``count``); ``t_s`` is the time the finding is about, s, on the caller's
    clock (preflight: ``t0_s`` plus the trajectory time of the sample). ``joint`` is the joint
    index 0..4 (``q1..q5``) or None; ``surface`` the scene surface (organ or cavity wall) or
    None; ``node_id`` the CANopen node for drive findings. ``source`` is where the check ran:
    ``"preflight"``, ``"setpoint"``, ``"measured"`` or ``"monitor"``.
    """

    check: Check
    severity: Severity
    value: float
    limit: float
    units: str
    t_s: float
    reason: str
    joint: int | None = None
    surface: str | None = None
    node_id: int | None = None
    source: str = ""

    @property
    def joint_name(self) -> str | None:
        """``q1``..``q5`` or None."""
        return None if self.joint is None else JOINT_NAMES[self.joint]

    def to_json(self) -> dict[str, object]:
        """Plain data (NaN and inf become strings, so the result is strict JSON)."""

        def num(x: float) -> float | str:
            return x if math.isfinite(x) else repr(x)

        return {
            "check": self.check.value,
            "severity": self.severity.name,
            "value": num(self.value),
            "limit": num(self.limit),
            "units": self.units,
            "t_s": num(self.t_s),
            "joint": self.joint_name,
            "surface": self.surface,
            "node_id": self.node_id,
            "source": self.source,
            "reason": self.reason,
        }


SEVERITY_TABLE: dict[Check, str] = {
    Check.EMERGENCY_STOP: "HARD: an emergency stop (quick stop) was requested (latched until "
    "reset)",
    Check.SERVICE_LINK: "SOFT: the control process lost its link to the service (died, or "
    "silent past the link timeout): controlled stop along the path, then hold",
    Check.NON_FINITE: "HARD: NaN or inf in any input (setpoint, measurement, time, trajectory)",
    Check.JOINT_POSITION: "HARD: outside the robot's position limits (+ tolerance)",
    Check.JOINT_VELOCITY: "HARD: planned, commanded (step / dt) or measured speed over the limit",
    Check.JOINT_ACCELERATION: "HARD in preflight; SOFT on a setpoint stream (CONTROLLED_STOP)",
    Check.JOINT_JERK: "HARD in preflight: planned (acceleration steps over the period) or "
    "implied (position third differences over the period cubed) jerk over the limit",
    Check.PIVOT_ERROR: "HARD above the hard limit; WARNING above the warning limit",
    Check.ORGAN_CLEARANCE: "HARD below the hard limit (the setpoint is never sent); WARNING "
    "below the warning limit",
    Check.TIP_SPEED: "SOFT: tip speed over the limit (CONTROLLED_STOP; preflight rejects)",
    Check.START_STATE: "HARD: trajectory start not within tolerance of the measured state, or "
    "not at rest",
    Check.END_STATE: "HARD: trajectory does not end at rest",
    Check.TRAJECTORY_FORMAT: "HARD: malformed trajectory (shapes, times, limits_used)",
    Check.FOLLOWING_ERROR: "WARNING beyond the window (0x6065); HARD when beyond it longer "
    "than the timeout (0x6066, escalated by the monitor), beyond the gross limit, or flagged "
    "by the drive (statusword bit 13)",
    Check.FEEDBACK_AGE: "HARD: feedback older than the watchdog, or not OK",
    Check.HEARTBEAT: "HARD: a drive's heartbeat lost or older than the timeout, or a drive missing",
    Check.EMCY: "HARD: an EMCY active or newly received",
    Check.DRIVE_FAULT: "HARD: a drive in FAULT / FAULT REACTION ACTIVE / not OPERATION "
    "ENABLED, the driver's watchdog tripped, or its receive thread dead",
    Check.BUS_ERROR: "SOFT: CAN rx/tx error counters increased since the last cycle",
    Check.DEADLINE: "WARNING late by more than the warning; SOFT late by more than the "
    "maximum overrun; HARD late by more than the feedback watchdog (the loop was blind)",
    Check.CLOCK: "HARD: time not increasing at the monitor, a setpoint step not positive, or "
    "a negative feedback age",
    Check.STARTUP: "HARD (latched): a freshly constructed monitor holds until reset",
}
