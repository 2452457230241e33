"""The monitor stepped like PX4's failsafe tests: chosen inputs, explicit times, no sleeps.

Scenario tests for every transition, then hypothesis properties: faults stay latched until
reset whatever comes later; reset fails while the fault persists; QUICK_STOP dominates
CONTROLLED_STOP dominates WARNING; and no verdict lets a setpoint outside the limits or
inside an organ be sent.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from safety.checks import check_setpoint
from safety.config import SafetyLimits
from safety.events import Check, SafetyEvent, Severity
from safety.monitor import CAUSE_RANK, Action, MonitorInputs, MonitorState, SafetyMonitor
from tests.test_safety_common import LIMITS, pose_near_organ, world

S = MonitorState
HARD, SOFT, WARNING = Severity.HARD, Severity.SOFT, Severity.WARNING
DT = 0.004
SCENE, KIN = world("bladder")
Q0 = KIN.ik_one(np.asarray(SCENE.spec.default_start_mm))
PROPS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def ev(
    check: Check = Check.ORGAN_CLEARANCE,
    severity: Severity = HARD,
    *,
    joint: int | None = None,
    value: float = 1.0,
    limit: float = 2.0,
    units: str = "mm",
    t_s: float = 0.0,
) -> SafetyEvent:
    return SafetyEvent(
        check, severity, value, limit, units, t_s, f"{check.value} test", joint=joint
    )


def clean(*, at_rest: bool = True, q: np.ndarray | None = None) -> MonitorInputs:
    return MonitorInputs(
        setpoint_events=[] if q is not None else None,
        setpoint_q_rad=q,
        measured_events=[],
        at_rest=at_rest,
    )


def with_events(
    *events: SafetyEvent, q: np.ndarray | None = None, at_rest: bool = False, measured: bool = True
) -> MonitorInputs:
    sp = [e for e in events if e.source == "setpoint"]
    rest = [e for e in events if e.source != "setpoint"]
    return MonitorInputs(
        setpoint_events=sp if q is not None else None,
        setpoint_q_rad=q,
        measured_events=rest if measured else None,
        at_rest=at_rest,
    )


def running(t_s: float = 0.0, limits: SafetyLimits = LIMITS) -> SafetyMonitor:
    """A monitor brought up and reset into NORMAL at ``t_s``."""
    m = SafetyMonitor(limits, t_s=t_s)
    m.step(clean(), t_s)
    result = m.reset(t_s)
    assert result.ok, result.reason
    assert m.state is S.NORMAL
    return m


# --------------------------------------------------------------------------- start-up


def test_a_fresh_monitor_comes_up_holding_never_moving() -> None:
    m = SafetyMonitor(LIMITS, t_s=5.0)
    assert m.state is S.HOLDING_FAULT and m.latched
    assert m.cause is not None and m.cause.check is Check.STARTUP
    assert not m.gate_setpoint(Q0)
    v = m.step(clean(q=Q0), 5.004)  # clean inputs do not release it
    assert (v.action, v.state) == (Action.HOLD, S.HOLDING_FAULT)
    assert not m.gate_setpoint(Q0)
    assert v.cause is not None and "holding until an explicit reset" in v.reason


def test_reset_needs_evidence() -> None:
    m = SafetyMonitor(LIMITS, t_s=0.0)
    r = m.reset(0.0)
    assert not r.ok and "no inputs seen" in r.reason and m.state is S.HOLDING_FAULT
    m.step(MonitorInputs(at_rest=True), 0.004)  # no feedback check
    r = m.reset(0.004)
    assert not r.ok and "no feedback check" in r.reason
    m.step(clean(at_rest=False), 0.008)
    r = m.reset(0.008)
    assert not r.ok and "not reported at rest" in r.reason
    m.step(clean(), 0.012)
    r = m.reset(0.012 + LIMITS.feedback_age_max_s + 0.001)
    assert not r.ok and "old" in r.reason
    r = m.reset(0.016)
    assert r.ok and m.state is S.NORMAL and m.cause is None
    assert "cleared: monitor started" in r.reason


def test_reset_when_nothing_is_latched_is_a_no_op() -> None:
    m = running()
    r = m.reset(0.004)
    assert r.ok and r.reason == "nothing latched" and m.state is S.NORMAL


# --------------------------------------------------------------------------- transitions


def test_warning_continues_and_clears_without_latching() -> None:
    m = running()
    v = m.step(with_events(ev(severity=WARNING), q=Q0), 0.004)
    assert (v.action, v.state, v.entered) == (Action.CONTINUE, S.WARNING, True)
    assert m.gate_setpoint(Q0)
    assert v.reason.startswith("CONTINUE: warning: organ_clearance test")
    v = m.step(clean(q=Q0, at_rest=False), 0.008)
    assert (v.action, v.state) == (Action.CONTINUE, S.NORMAL)


def test_soft_finding_stops_along_the_path_then_holds_latched() -> None:
    m = running()
    deadline = ev(Check.DEADLINE, SOFT, value=0.009, limit=0.008, units="s")
    v = m.step(with_events(deadline, q=Q0), 0.004)
    assert (v.action, v.state, v.entered) == (Action.CONTROLLED_STOP, S.STOPPING, True)
    assert v.cause is deadline
    assert m.gate_setpoint(Q0)  # the stop ramp's setpoints go out, checked
    v = m.step(clean(q=Q0 + 1e-4, at_rest=False), 0.008)  # clean, still moving
    assert (v.action, v.state, v.entered) == (Action.CONTROLLED_STOP, S.STOPPING, False)
    assert m.gate_setpoint(Q0 + 1e-4) and not m.gate_setpoint(Q0)
    assert not m.reset(0.008).ok  # controlled stop in progress
    v = m.step(clean(at_rest=True), 0.012)
    assert (v.action, v.state, v.entered) == (Action.HOLD, S.HOLDING_FAULT, True)
    assert not m.gate_setpoint(Q0)
    for k in range(4, 50):  # clean forever after: still holding
        v = m.step(clean(q=Q0), k * DT)
        assert v.action is Action.HOLD and not m.gate_setpoint(Q0)
    assert m.reset(49 * DT).ok and m.state is S.NORMAL


def test_hard_finding_quick_stops_and_latches() -> None:
    m = running()
    bad = ev(Check.HEARTBEAT, HARD, value=0.3, limit=0.2, units="s")
    v = m.step(with_events(bad, q=Q0), 0.004)
    assert (v.action, v.state, v.entered) == (Action.QUICK_STOP, S.QUICK_STOPPED, True)
    assert not m.gate_setpoint(Q0)
    assert v.reason == "QUICK_STOP: quick_stopped: heartbeat test"
    v = m.step(with_events(ev(Check.BUS_ERROR, SOFT), q=Q0, at_rest=True), 0.008)
    assert (v.action, v.state, v.entered) == (Action.QUICK_STOP, S.QUICK_STOPPED, False)
    r = m.reset(0.008)
    assert not r.ok and "fault condition persists: bus_error test" in r.reason
    v = m.step(clean(at_rest=True), 0.012)
    assert v.state is S.QUICK_STOPPED  # clean does not release
    assert m.reset(0.012).ok


def test_the_cause_of_a_trip_is_the_root_finding_not_the_first_listed() -> None:
    """After a host stall the drives have quick-stopped on their own ramps: the measured
    wrist is off the pivot in the same step that shows the stall. The stall is the cause."""
    m = running()
    pivot = ev(Check.PIVOT_ERROR, HARD, value=4.9, limit=2.0)
    emcy = ev(Check.EMCY, HARD, value=0x8130, limit=0.0, units="code")
    stale = ev(Check.FEEDBACK_AGE, HARD, value=0.6, limit=0.04, units="s")
    v = m.step(with_events(pivot, emcy, stale, q=Q0), 0.004)
    assert v.state is S.QUICK_STOPPED and v.cause is stale
    assert {e.check for e in v.events} >= {Check.PIVOT_ERROR, Check.EMCY, Check.FEEDBACK_AGE}
    m2 = running()
    assert m2.step(with_events(pivot, emcy, q=Q0), 0.004).cause is emcy
    # ties keep the listed order; a cause is only ever chosen among the step's worst findings
    m3 = running()
    organ = ev(Check.ORGAN_CLEARANCE, HARD)
    v3 = m3.step(with_events(pivot, organ, ev(Check.DEADLINE, SOFT), q=Q0), 0.004)
    assert v3.cause is pivot


@PROPS
@given(
    st.lists(
        st.tuples(st.sampled_from(list(Check)), st.sampled_from([WARNING, SOFT, HARD])),
        min_size=1,
        max_size=8,
    )
)
def test_the_cause_is_a_worst_finding_of_minimal_rank(
    findings: list[tuple[Check, Severity]],
) -> None:
    events = [ev(c, sev) for c, sev in findings]
    worst = max(sev for _, sev in findings)
    v = running().step(with_events(*events, q=Q0), 0.004)
    if worst is WARNING:
        assert v.cause is None and v.state is S.WARNING
        return
    assert v.cause is not None and v.cause.severity is worst
    ranks = [CAUSE_RANK.get(e.check, 3) for e in events if e.severity is worst]
    assert CAUSE_RANK.get(v.cause.check, 3) == min(ranks)
    first = next(
        e for e in events if e.severity is worst and CAUSE_RANK.get(e.check, 3) == min(ranks)
    )
    assert v.cause is first


def test_hard_during_a_controlled_stop_escalates_to_quick_stop() -> None:
    m = running()
    m.step(with_events(ev(Check.BUS_ERROR, SOFT)), 0.004)
    assert m.state is S.STOPPING
    v = m.step(with_events(ev(Check.ORGAN_CLEARANCE, HARD)), 0.008)
    assert (v.action, v.state) == (Action.QUICK_STOP, S.QUICK_STOPPED)
    assert v.cause is not None and v.cause.check is Check.BUS_ERROR  # the first cause
    assert [t.check for t in m.trips][-2:] == [Check.BUS_ERROR, Check.ORGAN_CLEARANCE]


def test_hard_while_holding_quick_stops() -> None:
    m = SafetyMonitor(LIMITS, t_s=0.0)
    v = m.step(with_events(ev(Check.DRIVE_FAULT, HARD)), 0.004)
    assert (v.action, v.state) == (Action.QUICK_STOP, S.QUICK_STOPPED)


def test_a_hard_setpoint_is_never_gated_through_even_while_stopping() -> None:
    m = running()
    m.step(with_events(ev(Check.DEADLINE, SOFT)), 0.004)
    bad = SafetyEvent(Check.ORGAN_CLEARANCE, HARD, 1.0, 2.0, "mm", 0.008, "x", source="setpoint")
    v = m.step(with_events(bad, q=Q0), 0.008)
    assert v.action is Action.QUICK_STOP and not m.gate_setpoint(Q0)


def test_a_soft_setpoint_goes_out_as_the_stop_begins() -> None:
    m = running()
    fast = SafetyEvent(Check.TIP_SPEED, SOFT, 21.0, 20.0, "mm/s", 0.004, "x", source="setpoint")
    v = m.step(with_events(fast, q=Q0), 0.004)
    assert v.action is Action.CONTROLLED_STOP and m.gate_setpoint(Q0)


def test_gate_is_for_exactly_the_checked_setpoint() -> None:
    m = running()
    m.step(clean(q=Q0), 0.004)
    assert m.gate_setpoint(Q0) and m.gate_setpoint(list(Q0))
    assert not m.gate_setpoint(Q0 + 1e-12)
    assert not m.gate_setpoint(np.zeros(4)) and not m.gate_setpoint("q")
    m.step(clean(), 0.008)  # no setpoint checked this step
    assert not m.gate_setpoint(Q0)


# --------------------------------------------------------------------------- time


def test_time_going_backwards_is_hard() -> None:
    m = running(t_s=1.0)
    v = m.step(clean(q=Q0), 0.5)
    assert v.state is S.QUICK_STOPPED
    clock = [e for e in v.events if e.check is Check.CLOCK]
    assert clock and clock[0].value == 0.5 and clock[0].limit == 1.0
    assert "went backwards" in clock[0].reason


def test_nan_time_is_hard() -> None:
    m = running()
    v = m.step(clean(q=Q0), math.nan)
    assert v.state is S.QUICK_STOPPED
    assert any(e.check is Check.NON_FINITE and e.source == "monitor" for e in v.events)


# --------------------------------------------------------------------------- following error


def fe(joint: int, t_s: float, value: float = 0.03) -> SafetyEvent:
    return SafetyEvent(
        Check.FOLLOWING_ERROR,
        WARNING,
        value,
        0.02,
        "rad",
        t_s,
        "fe",
        joint=joint,
        source="measured",
    )


def test_following_error_beyond_the_window_for_the_timeout_trips_hard() -> None:
    m = running()
    t = 0.0
    for _ in range(3):  # 0, 4, 8 ms beyond the window: warnings
        t += DT
        v = m.step(with_events(fe(1, t), q=Q0), t)
        assert (v.action, v.state) == (Action.CONTINUE, S.WARNING)
    t += DT  # 12 ms later than the first: 0x6066 timeout (12 ms) reached
    v = m.step(with_events(fe(1, t), q=Q0), t)
    assert (v.action, v.state) == (Action.QUICK_STOP, S.QUICK_STOPPED)
    trip = next(e for e in v.events if e.source == "monitor")
    assert (trip.check, trip.severity, trip.joint, trip.value) == (
        Check.FOLLOWING_ERROR, HARD, 1, 0.03,
    )  # fmt: skip
    assert "for 12.0 ms >= 12.0 ms (0x6066 following error time out)" in trip.reason
    assert not m.reset(t).ok  # still beyond the window
    m.step(clean(), t + DT)
    assert m.reset(t + DT).ok


def test_following_error_timer_restarts_when_the_error_clears_or_moves_joint() -> None:
    m = running()
    steps = [fe(1, 0.004), fe(1, 0.008), None, fe(1, 0.016), fe(2, 0.020), fe(1, 0.024)]
    for k, e in enumerate(steps):
        t = (k + 1) * DT
        inputs = with_events(e) if e else clean(at_rest=False)
        assert m.step(inputs, t).action is Action.CONTINUE


def test_setpoint_only_steps_do_not_reset_the_following_error_timer() -> None:
    m = running()
    m.step(with_events(fe(0, 0.004)), 0.004)
    m.step(MonitorInputs(setpoint_events=[], setpoint_q_rad=Q0), 0.008)  # no feedback
    m.step(with_events(fe(0, 0.012)), 0.012)
    v = m.step(with_events(fe(0, 0.016)), 0.016)
    assert v.action is Action.QUICK_STOP


# --------------------------------------------------------------------------- properties

severities = st.sampled_from([None, WARNING, SOFT, HARD])
step_st = st.tuples(severities, severities, st.booleans())  # setpoint sev, measured sev, at rest
Step = tuple[Severity | None, Severity | None, bool]


def _inputs(sp: Severity | None, me: Severity | None, at_rest: bool) -> MonitorInputs:
    sp_ev = (
        []
        if sp is None
        else [
            SafetyEvent(
                Check.JOINT_VELOCITY, sp, 1.0, 0.5, "rad/s", 0.0, "sp", 0, source="setpoint"
            )
        ]
    )
    me_ev = (
        []
        if me is None
        else [SafetyEvent(Check.DEADLINE, me, 0.01, 0.008, "s", 0.0, "me", source="measured")]
    )
    return MonitorInputs(sp_ev, Q0, me_ev, at_rest=at_rest)  # fmt: skip


@PROPS
@given(steps=st.lists(step_st, min_size=1, max_size=40))
def test_escalation_is_monotonic_and_faults_latch(steps: list[Step]) -> None:
    m = running()
    latched = quick = False
    for k, (sp, me, rest) in enumerate(steps):
        before = m.state
        v = m.step(_inputs(sp, me, rest), (k + 1) * DT)
        worst = max((s for s in (sp, me) if s is not None), default=None)
        # the action of a step is at least that of its worst finding
        if worst is HARD:
            assert v.action is Action.QUICK_STOP
        elif worst is SOFT and not (quick or before is S.HOLDING_FAULT):
            # a controlled stop; complete at once if already at rest
            assert v.action is (Action.HOLD if rest else Action.CONTROLLED_STOP)
        elif worst is WARNING and not latched:
            assert (v.action, v.state) == (Action.CONTINUE, S.WARNING)
        quick |= worst is HARD
        latched |= worst in (SOFT, HARD)
        # once latched never NORMAL/WARNING; once quick-stopped always quick-stopped
        if latched:
            assert m.latched and v.action is not Action.CONTINUE
        if quick:
            assert v.state is S.QUICK_STOPPED
        # a setpoint goes out only if its own check had nothing HARD and motion is allowed
        if m.gate_setpoint(Q0):
            assert sp is not HARD and worst is not HARD
            assert v.state in (S.NORMAL, S.WARNING, S.STOPPING)


@PROPS
@given(
    fault=st.tuples(severities, severities, st.booleans()).filter(
        lambda s: SOFT in s[:2] or HARD in s[:2]
    ),
    later=st.lists(st.booleans(), min_size=0, max_size=30),
)
def test_a_fault_stays_latched_under_clean_inputs_until_reset(
    fault: Step,
    later: list[bool],
) -> None:
    m = running()
    m.step(_inputs(*fault), DT)
    assert m.latched
    for k, rest in enumerate(later):
        v = m.step(clean(q=Q0, at_rest=rest), (k + 2) * DT)
        assert m.latched and not (v.state is S.STOPPING and not m.gate_setpoint(Q0))
        assert v.action in (Action.CONTROLLED_STOP, Action.HOLD, Action.QUICK_STOP)


@PROPS
@given(sp=severities, me=severities, rest=st.booleans(), dt_reset=st.floats(0.0, 0.05))
def test_reset_succeeds_only_with_fresh_clean_evidence_at_rest(
    sp: Severity | None, me: Severity | None, rest: bool, dt_reset: float
) -> None:
    m = SafetyMonitor(LIMITS, t_s=0.0)
    m.step(_inputs(sp, me, rest), 0.004)
    r = m.reset(0.004 + dt_reset)
    clean_now = sp not in (SOFT, HARD) and me not in (SOFT, HARD)
    fresh = dt_reset <= LIMITS.feedback_age_max_s
    assert r.ok == (clean_now and rest and fresh), r.reason
    assert m.latched == (not r.ok)
    if not clean_now:
        assert "fault condition persists" in r.reason


tip_offsets = st.tuples(st.floats(-70, 70), st.floats(-70, 70), st.floats(-170, -30))
joint_box = st.tuples(*[st.floats(-3.0, 3.0)] * 5)


@PROPS
@given(
    offset=tip_offsets,
    q_raw=joint_box,
    use_raw=st.booleans(),
    stopping=st.booleans(),
)
def test_no_verdict_sends_a_setpoint_outside_the_limits_or_inside_an_organ(
    offset: tuple[float, float, float],
    q_raw: tuple[float, ...],
    use_raw: bool,
    stopping: bool,
) -> None:
    if use_raw:
        q = np.asarray(q_raw)
    else:
        res = KIN.ik((SCENE.port_mm + np.asarray(offset))[None])
        assume(bool(np.all(np.isfinite(res.q5d_rad[0]))))
        q = res.q5d_rad[0]
    m = running()
    if stopping:
        m.step(with_events(ev(Check.DEADLINE, SOFT)), DT)  # ramp setpoints must pass too
    events = check_setpoint(q, None, DT, KIN, SCENE, LIMITS, 2 * DT)
    m.step(MonitorInputs(events, q, [], at_rest=False), 2 * DT)
    tip, _, _ = KIN.forward5(q)
    pe = float(KIN.pivot_error_mm(q)[0])
    clearance = min(
        float(v[0]) - (pe if name == "bladder" else 0.0)
        for name, v in SCENE.clearance_mm(tip).items()
    )
    tol = LIMITS.joint_limit_tolerance_rad
    inside_limits = bool(np.all((q >= KIN.q_min_rad - tol) & (q <= KIN.q_max_rad + tol)))
    if not inside_limits or clearance < LIMITS.organ_clearance_hard_mm:
        assert not m.gate_setpoint(q)


def test_a_real_setpoint_inside_the_bladder_is_blocked_end_to_end() -> None:
    m = running()
    q = pose_near_organ("bladder", "bladder", -2.0)
    events = check_setpoint(q, None, DT, KIN, SCENE, LIMITS, DT)
    v = m.step(MonitorInputs(events, q, [], at_rest=False), DT)
    assert v.action is Action.QUICK_STOP and not m.gate_setpoint(q)
    assert v.cause is not None and v.cause.surface == "bladder"
    assert v.reason.startswith("QUICK_STOP: quick_stopped: setpoint organ clearance to bladder")


def test_verdict_allows_motion() -> None:
    m = running()
    assert m.step(clean(q=Q0), DT).allows_motion
    assert not m.step(with_events(ev()), 2 * DT).allows_motion


@pytest.mark.parametrize("state_events", [(), (ev(Check.DEADLINE, SOFT),)])
def test_history_is_bounded(state_events: tuple[SafetyEvent, ...]) -> None:
    m = running()
    for k in range(400):
        m.step(with_events(ev(), *state_events), (k + 1) * DT)
        m.step(clean(), (k + 1) * DT)
        m.reset((k + 1) * DT)
    assert len(m.trips) <= 256
