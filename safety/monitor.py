"""The safety monitor: a pure state machine over the checks' findings, with latched faults.

Shaped after PX4's failsafe (``src/modules/commander/failsafe``): the monitor owns no clock
and does no I/O. The streaming loop passes it, once per control cycle, the findings of
:func:`~safety.checks.check_setpoint` (the setpoint about to be sent) and
:func:`~safety.checks.check_measured` (the feedback just read) with the time, and acts on the
:class:`Verdict`. Tests step it with chosen inputs and times; no sleeps.

States (:class:`MonitorState`) and actions (:class:`Action`)::

    NORMAL --WARNING--> WARNING --clean--> NORMAL              action CONTINUE
    NORMAL/WARNING --SOFT--> STOPPING --at_rest--> HOLDING_FAULT
                             CONTROLLED_STOP                      HOLD
    any --HARD--> QUICK_STOPPED                                   QUICK_STOP
    HOLDING_FAULT / QUICK_STOPPED --reset() with clean inputs, at rest--> NORMAL

* **Escalation is monotonic**: the step's action is that of its most severe finding (HARD ->
  QUICK_STOP dominates SOFT -> CONTROLLED_STOP dominates WARNING -> CONTINUE), and a state
  never moves to a milder one by itself: STOPPING does not return to NORMAL, QUICK_STOPPED
  does not become STOPPING or HOLDING_FAULT. Only :meth:`SafetyMonitor.reset` clears.
* **Faults latch**: after a SOFT or HARD finding nothing moves again (except the stop ramp of
  a controlled stop) until :meth:`~SafetyMonitor.reset`, which succeeds only if the latest
  inputs are fresh, contain a feedback check, have no SOFT or HARD finding, and report the
  arm at rest; otherwise it is refused with the reason.
* **Comes up holding**: a freshly constructed monitor (e.g. after a service restart) is in
  HOLDING_FAULT with a STARTUP cause, never NORMAL, until reset.
* **QUICK_STOP** means: the drives must be in CiA 402 QUICK STOP ACTIVE (controlword quick
  stop command; the drive decelerates on its 0x6085 ramp as its 0x605A quick stop option code
  says) or disabled; it is repeated every step while QUICK_STOPPED (commanding it again is
  harmless). A drive fault's own reaction (0x605E fault reaction option code) is the drive's.
* **CONTROLLED_STOP** means: stream :func:`safety.stop_ramp.controlled_stop`'s setpoints,
  each through ``check_setpoint`` and :meth:`~SafetyMonitor.gate_setpoint`, then report
  ``at_rest`` (ramp finished and :func:`safety.checks.at_rest` of the measurement).
* **HOLD** means: send no new setpoints; the drives hold their last target (cyclic
  synchronous position holds 0x607A).

:meth:`SafetyMonitor.gate_setpoint` is the last word before a send: a setpoint goes out only
if it is exactly the one checked in the latest step, that check found nothing HARD, and the
state allows motion (NORMAL, WARNING, or STOPPING for the ramp). So a setpoint outside the
limits or inside an organ is never sent, including the setpoints of a stop ramp. A setpoint
whose own findings are SOFT (tip speed, acceleration) may go out: the step has entered
STOPPING, and blocking it (or the first ramp setpoints, which start at the same speed) would
freeze the arm mid-motion, which is a quick stop, not a controlled one.

The loop, per cycle (read -> check -> step -> gate -> write)::

    meas, drive = driver.read_state(), driver.drive_status()
    m_ev = check_measured(meas, last_sent_q, drive, kin, scene, limits, now, lateness,
                          prev_drive=prev_drive)
    q = next setpoint (trajectory sample, or stop-ramp row while STOPPING)
    s_ev = check_setpoint(q, last_sent_q, dt, kin, scene, limits, now)
    v = monitor.step(MonitorInputs(s_ev, q, m_ev, at_rest=...), now)
    if v.action is Action.QUICK_STOP and v.entered: driver.quick_stop()
    if v.action is Action.CONTROLLED_STOP and v.entered: ramp = controlled_stop(traj, tau, ...)
    if monitor.gate_setpoint(q): driver.send_setpoint(q, now)

Following error persistence (0x6066 following error time out): ``check_measured`` reports a
joint beyond the window (0x6065) as a WARNING; the monitor escalates it to HARD when the
same joint has been beyond the window, in every feedback check, for at least
``following_error_timeout_s``.

**The cause of a trip** is its root, not the first finding listed: when one step holds several
findings of the trip's severity, :data:`CAUSE_RANK` picks the one whose failure makes the
others' inputs suspect. Corrupt inputs (NaN, clock, format) come first; then a broken link
between host and drives (a late cycle, stale feedback, a lost heartbeat, the bus); then what
the drives report of themselves (drive fault, EMCY); then the host's own checks of the
geometry and limits, in the order the checks list them. After a host stall, say, the drives
have quick-stopped each on its own ramp, so the measured wrist is off the pivot: the stall is
the cause, the pivot error its consequence. Every finding stays in ``Verdict.events``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from planning.robot import JOINT_NAMES
from safety.config import SafetyLimits
from safety.events import Check, SafetyEvent, Severity

__all__ = [
    "Action",
    "MonitorInputs",
    "MonitorState",
    "ResetResult",
    "SafetyMonitor",
    "Verdict",
]

HISTORY_MAX = 256
"""Trips kept in :attr:`SafetyMonitor.trips` (oldest dropped first)."""
TIME_EPS_S = 1e-6
"""Durations within this of a timeout count as reaching it (times are sums of float periods:
three 4 ms periods after t = 10 s can come out a few ns short of 12 ms)."""

# lower rank = closer to the root; checks not listed rank last, in their listed order
CAUSE_RANK: dict[Check, int] = {
    Check.EMERGENCY_STOP: 0,
    Check.NON_FINITE: 0,
    Check.CLOCK: 0,
    Check.TRAJECTORY_FORMAT: 0,
    Check.DEADLINE: 1,
    Check.FEEDBACK_AGE: 1,
    Check.HEARTBEAT: 1,
    Check.BUS_ERROR: 1,
    Check.SERVICE_LINK: 1,
    Check.DRIVE_FAULT: 2,
    Check.EMCY: 2,
}
_RANK_LAST = 3


def root_cause(findings: Sequence[SafetyEvent]) -> SafetyEvent:
    """The finding of ``findings`` (non-empty, one severity) that caused the others: the
    lowest :data:`CAUSE_RANK`, ties to the first listed."""
    return min(findings, key=lambda e: CAUSE_RANK.get(e.check, _RANK_LAST))


class MonitorState(enum.Enum):
    """Where the monitor is."""

    NORMAL = "normal"
    WARNING = "warning"
    """A warning-level finding this step; motion continues; not latched."""
    STOPPING = "stopping"
    """Controlled stop in progress (latched)."""
    QUICK_STOPPED = "quick_stopped"
    """A HARD finding: quick stop commanded (latched)."""
    HOLDING_FAULT = "holding_fault"
    """At rest after a controlled stop, or freshly started (latched)."""


class Action(enum.IntEnum):
    """What the streaming loop must do; ordered by severity."""

    CONTINUE = 0
    HOLD = 1
    CONTROLLED_STOP = 2
    QUICK_STOP = 3


LATCHED = frozenset({MonitorState.STOPPING, MonitorState.QUICK_STOPPED, MonitorState.HOLDING_FAULT})
MOVING_ALLOWED = frozenset({MonitorState.NORMAL, MonitorState.WARNING, MonitorState.STOPPING})

_STATE_ACTION = {
    MonitorState.NORMAL: Action.CONTINUE,
    MonitorState.WARNING: Action.CONTINUE,
    MonitorState.STOPPING: Action.CONTROLLED_STOP,
    MonitorState.QUICK_STOPPED: Action.QUICK_STOP,
    MonitorState.HOLDING_FAULT: Action.HOLD,
}


@dataclass(frozen=True)
class MonitorInputs:
    """One control cycle's findings.

    ``setpoint_events``: ``check_setpoint``'s findings for ``setpoint_q_rad`` (5,), or None
    when no setpoint was checked this cycle. ``measured_events``: ``check_measured``'s
    findings, or None when no feedback was read this cycle. ``other_events``: anything else
    (e.g. the lead's own findings, a preflight). ``at_rest``: the arm is at rest (for the
    end of a controlled stop and for reset): :func:`safety.checks.at_rest` of the
    measurement, and no stop ramp still to stream.
    """

    setpoint_events: Sequence[SafetyEvent] | None = None
    setpoint_q_rad: ArrayLike | None = None
    measured_events: Sequence[SafetyEvent] | None = None
    other_events: Sequence[SafetyEvent] = ()
    at_rest: bool = False

    def all_events(self) -> tuple[SafetyEvent, ...]:
        """Every finding, setpoint first."""
        return (
            *(self.setpoint_events or ()),
            *(self.measured_events or ()),
            *self.other_events,
        )


@dataclass(frozen=True)
class Verdict:
    """The monitor's answer to one step.

    ``action``: what to do now. ``state``: the state after the step. ``events``: this step's
    findings, including the monitor's own (escalations, clock). ``cause``: the finding that
    latched the current fault (None when not latched). ``entered``: the state changed in this
    step (e.g. command quick stop once on entering QUICK_STOPPED). ``reason``: one line.
    """

    action: Action
    state: MonitorState
    events: tuple[SafetyEvent, ...]
    cause: SafetyEvent | None
    entered: bool
    reason: str
    t_s: float

    @property
    def allows_motion(self) -> bool:
        """Setpoints may be streamed (subject to :meth:`SafetyMonitor.gate_setpoint`)."""
        return self.action in (Action.CONTINUE, Action.CONTROLLED_STOP)


@dataclass(frozen=True)
class ResetResult:
    """Whether :meth:`SafetyMonitor.reset` cleared the latch, and why (not)."""

    ok: bool
    reason: str
    state: MonitorState


def _monitor_event(
    check: Check, value: float, limit: float, units: str, t_s: float, reason: str, **kw: object
) -> SafetyEvent:
    joint = kw.get("joint")
    return SafetyEvent(
        check,
        Severity.HARD,
        float(value),
        float(limit),
        units,
        t_s,
        reason,
        joint=joint if isinstance(joint, int) else None,
        source="monitor",
    )


def _as_key(q_rad: ArrayLike) -> list[float] | None:
    """Five finite floats as a list (for exact comparison), or None."""
    try:
        if isinstance(q_rad, np.ndarray):
            q: list[float] = q_rad.astype(np.float64, copy=False).reshape(-1).tolist()
        else:
            q = [float(v) for v in np.asarray(q_rad, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError):
        return None
    if len(q) != len(JOINT_NAMES) or not all(v - v == 0.0 for v in q):
        return None
    return q


class SafetyMonitor:
    """The pure safety state machine; see the module docstring.

    ``limits``: the thresholds (``following_error_timeout_s``, ``feedback_age_max_s`` for the
    freshness of reset's evidence). ``t_s``: the construction time, s, for the STARTUP cause.
    """

    def __init__(self, limits: SafetyLimits, *, t_s: float) -> None:
        self.limits = limits
        self._state = MonitorState.HOLDING_FAULT
        self._cause: SafetyEvent | None = SafetyEvent(
            Check.STARTUP,
            Severity.HARD,
            0.0,
            0.0,
            "",
            float(t_s),
            "monitor started: holding until an explicit reset with clean inputs",
            source="monitor",
        )
        self.trips: list[SafetyEvent] = [self._cause]
        self._last_t_s = float(t_s) if math.isfinite(t_s) else -math.inf
        self._last_inputs: MonitorInputs | None = None
        self._last_inputs_t_s = -math.inf
        self._last_events: tuple[SafetyEvent, ...] = ()
        self._gate_q: list[float] | None = None
        self._fe_since: list[float | None] = [None] * len(JOINT_NAMES)

    @property
    def _fe_pending(self) -> bool:
        return any(s is not None for s in self._fe_since)

    # ------------------------------------------------------------------ queries
    @property
    def state(self) -> MonitorState:
        return self._state

    @property
    def last_t_s(self) -> float:
        """The latest time the monitor was stepped with, s (-inf before the first step)."""
        return self._last_t_s

    @property
    def latched(self) -> bool:
        """A fault is latched (STOPPING, QUICK_STOPPED or HOLDING_FAULT)."""
        return self._state in LATCHED

    @property
    def cause(self) -> SafetyEvent | None:
        """The finding that latched the current fault, or None."""
        return self._cause

    def gate_setpoint(self, q_rad: ArrayLike) -> bool:
        """May ``q_rad`` (5,) be sent now? The last word before ``send_setpoint``.

        True only if the latest step checked exactly this setpoint (bit-for-bit), its
        findings (and the step's) held nothing HARD, and the state allows motion: NORMAL,
        WARNING, or STOPPING (the stop ramp's setpoints).
        """
        if self._gate_q is None or self._state not in MOVING_ALLOWED:
            return False
        return _as_key(q_rad) == self._gate_q

    # ------------------------------------------------------------------ step
    def step(self, inputs: MonitorInputs, t_s: float) -> Verdict:
        """Advance by one control cycle at time ``t_s`` (s, the loop's clock)."""
        events = list(inputs.all_events())
        before = self._state
        if not math.isfinite(t_s):
            events.append(
                _monitor_event(
                    Check.NON_FINITE, t_s, 0.0, "s", math.nan, f"monitor time t_s = {t_s}"
                )
            )
        elif t_s < self._last_t_s:
            events.append(
                _monitor_event(
                    Check.CLOCK,
                    t_s,
                    self._last_t_s,
                    "s",
                    t_s,
                    f"monitor time went backwards: t={t_s:.6f} s < previous {self._last_t_s:.6f} s",
                )
            )
        else:
            self._last_t_s = t_s
        measured = inputs.measured_events
        if measured is not None and math.isfinite(t_s) and (measured or self._fe_pending):
            events.extend(self._following_error_persistence(measured, t_s))

        worst: Severity | None = None
        hard: list[SafetyEvent] = []
        soft: list[SafetyEvent] = []
        for e in events:
            sev = e.severity
            if sev is Severity.HARD:
                hard.append(e)
            elif sev is Severity.SOFT:
                soft.append(e)
            if worst is None or sev > worst:
                worst = sev
        if hard:
            if self._state is not MonitorState.QUICK_STOPPED:
                self._latch(MonitorState.QUICK_STOPPED, root_cause(hard))
        elif soft:
            if self._state in (MonitorState.NORMAL, MonitorState.WARNING):
                self._latch(MonitorState.STOPPING, root_cause(soft))
        elif self._state in (MonitorState.NORMAL, MonitorState.WARNING):
            self._state = MonitorState.WARNING if worst is Severity.WARNING else MonitorState.NORMAL
        if self._state is MonitorState.STOPPING and inputs.at_rest and not hard:
            # the controlled stop is over (SOFT findings may persist): hold, latched
            self._state = MonitorState.HOLDING_FAULT

        # the gate: only the setpoint checked in this step, only if nothing was HARD
        self._gate_q = None
        if not hard and inputs.setpoint_events is not None and inputs.setpoint_q_rad is not None:
            self._gate_q = _as_key(inputs.setpoint_q_rad)

        self._last_inputs = inputs
        self._last_inputs_t_s = t_s if math.isfinite(t_s) else -math.inf
        self._last_events = tuple(events)
        action = _STATE_ACTION[self._state]
        return Verdict(
            action=action,
            state=self._state,
            events=tuple(events),
            cause=self._cause if self.latched else None,
            entered=self._state is not before,
            reason=self._reason(action, events),
            t_s=t_s,
        )

    def _latch(self, state: MonitorState, cause: SafetyEvent) -> None:
        if self._state not in LATCHED or self._cause is None:
            self._cause = cause
        self._state = state
        self.trips.append(cause)
        if len(self.trips) > HISTORY_MAX:
            del self.trips[0]

    def _following_error_persistence(
        self, measured: Sequence[SafetyEvent], t_s: float
    ) -> list[SafetyEvent]:
        out: list[SafetyEvent] = []
        over: dict[int, SafetyEvent] = {}
        for ev in measured:
            if ev.check is Check.FOLLOWING_ERROR and ev.joint is not None and ev.units == "rad":
                over.setdefault(ev.joint, ev)
        timeout = self.limits.following_error_timeout_s
        for j in range(len(self._fe_since)):
            e = over.get(j)
            if e is None:
                self._fe_since[j] = None
                continue
            since = self._fe_since[j]
            if since is None:
                since = self._fe_since[j] = t_s
            lasted = t_s - since
            if e.severity is not Severity.HARD and lasted >= timeout - TIME_EPS_S:
                out.append(
                    SafetyEvent(
                        Check.FOLLOWING_ERROR,
                        Severity.HARD,
                        e.value,
                        e.limit,
                        "rad",
                        t_s,
                        f"following error on {JOINT_NAMES[j]} {e.value:+.4f} rad beyond "
                        f"{e.limit:.4f} rad for {lasted * 1e3:.1f} ms >= {timeout * 1e3:.1f} ms "
                        "(0x6066 following error time out)",
                        joint=j,
                        source="monitor",
                    )
                )
        return out

    def _reason(self, action: Action, events: Sequence[SafetyEvent]) -> str:
        if self.latched and self._cause is not None:
            return f"{action.name}: {self._state.value}: {self._cause.reason}"
        warn = [e for e in events if e.severity is Severity.WARNING]
        if warn:
            more = f" (+{len(warn) - 1} more)" if len(warn) > 1 else ""
            return f"CONTINUE: warning: {warn[0].reason}{more}"
        return "CONTINUE: all checks clean"

    # ------------------------------------------------------------------ reset
    def reset(self, t_s: float) -> ResetResult:
        """Clear a latched fault at time ``t_s``; refused (state unchanged) unless safe.

        Succeeds only if the state is HOLDING_FAULT or QUICK_STOPPED (a controlled stop in
        progress must finish first), the latest step was at most ``feedback_age_max_s``
        before ``t_s`` and included a feedback check, its findings held nothing SOFT or HARD
        (warnings are allowed), no following error is pending, and it reported the arm at
        rest. In NORMAL or WARNING there is nothing to reset (ok).
        """
        if not self.latched:
            return ResetResult(True, "nothing latched", self._state)
        refuse: list[str] = []
        if self._state is MonitorState.STOPPING:
            refuse.append("controlled stop in progress: wait until at rest")
        inputs = self._last_inputs
        if not math.isfinite(t_s):
            refuse.append(f"reset time t_s = {t_s} is not finite")
        if inputs is None:
            refuse.append("no inputs seen since start: step the monitor with fresh checks first")
        else:
            age = t_s - self._last_inputs_t_s
            if not (0.0 <= age <= self.limits.feedback_age_max_s):
                refuse.append(
                    f"latest checks are {age * 1e3:.1f} ms old (limit "
                    f"{self.limits.feedback_age_max_s * 1e3:.1f} ms): step with fresh checks"
                )
            if inputs.measured_events is None:
                refuse.append("latest step had no feedback check (check_measured)")
            bad = [e for e in self._last_events if e.severity >= Severity.SOFT]
            if bad:
                more = f" (+{len(bad) - 1} more)" if len(bad) > 1 else ""
                refuse.append(f"fault condition persists: {bad[0].reason}{more}")
            if not inputs.at_rest:
                refuse.append("arm not reported at rest")
        if self._fe_pending:
            refuse.append("a following error is pending")
        if refuse:
            return ResetResult(False, "reset refused: " + "; ".join(refuse), self._state)
        cleared = self._cause.reason if self._cause is not None else ""
        self._state = MonitorState.NORMAL
        self._cause = None
        self._gate_q = None
        return ResetResult(True, f"reset at t={t_s:.3f} s; cleared: {cleared}", self._state)
