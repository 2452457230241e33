"""Per-cycle checks, table-driven: each case injects one fault and states the exact event
(check, severity, value, limit, units, time, joint / surface / node). Property tests: NaN
anywhere is HARD; a setpoint outside the limits or inside an organ is always HARD."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from drivers.base import DriveHealth, EmcyRecord, FeedbackStatus
from drivers.cia402 import Cia402State
from safety.checks import at_rest, check_measured, check_setpoint, safety_model
from safety.config import SafetyLimits
from safety.events import SEVERITY_TABLE, Check, SafetyEvent, Severity
from tests.test_safety_common import (
    LIMITS,
    drive_status,
    measured,
    node,
    pose_near_organ,
    world,
)

SCENE, KIN = world("bladder")
Q0 = KIN.ik_one(np.asarray(SCENE.spec.default_start_mm))  # clean pose, ~60 mm from organs
T = 12.345
DT = 0.004
HARD, SOFT, WARNING = Severity.HARD, Severity.SOFT, Severity.WARNING
QMIN, QMAX = KIN.q_min_rad, KIN.q_max_rad
QD_MAX = KIN.robot.qd_max_rad_s
PROPS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _only(events: list[SafetyEvent], check: Check) -> SafetyEvent:
    found = [e for e in events if e.check is check]
    assert len(found) == 1, events
    return found[0]


def _q(**changes: float) -> np.ndarray:
    q = Q0.copy()
    for k, v in changes.items():
        q[int(k[1]) - 1] += v
    return q


def test_clean_pose_is_clean() -> None:
    assert check_setpoint(Q0, Q0, DT, KIN, SCENE, LIMITS, T) == []
    assert check_setpoint(Q0, None, DT, KIN, SCENE, LIMITS, T) == []
    assert check_measured(measured(Q0), Q0, drive_status(), KIN, SCENE, LIMITS, T, 0.0) == []


def test_every_check_has_a_policy_line() -> None:
    assert set(SEVERITY_TABLE) == set(Check)


# --------------------------------------------------------------------------- setpoint table

PIVOT_HARD_Q = _q(q5=0.006)
PIVOT_WARN_Q = _q(q5=0.003)
NEAR_1MM = pose_near_organ("bladder", "bladder", 1.0)
NEAR_3MM = pose_near_organ("bladder", "bladder", 3.5)
INSIDE = pose_near_organ("bladder", "bladder", -4.0)


def _pivot(q: np.ndarray) -> float:
    return float(KIN.pivot_error_mm(q)[0])


def _tip_step_q() -> np.ndarray:
    tip, _, _ = KIN.forward5(Q0)
    return KIN.ik_one(tip[0] + np.array([0.2, 0.0, 0.0]))  # 0.2 mm in 4 ms: 50 mm/s


SETPOINT_CASES: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    (
        "q2 over its max",
        {"q": _q(q2=QMAX[1] - Q0[1] + 0.01)},
        {"check": Check.JOINT_POSITION, "severity": HARD, "joint": 1, "limit": QMAX[1],
         "value": QMAX[1] + 0.01, "units": "rad",
         "reason": "setpoint q2 = 1.5808 rad (90.57 deg) > max 1.5708 rad (90.00 deg) at t=12.345"},
    ),
    (
        "q5 under its min",
        {"q": _q(q5=QMIN[4] - Q0[4] - 0.02)},
        {"check": Check.JOINT_POSITION, "severity": HARD, "joint": 4, "limit": QMIN[4],
         "value": QMIN[4] - 0.02, "reason": "< min"},
    ),
    (
        "NaN in q4",
        {"q": _q(q4=math.nan)},
        {"check": Check.NON_FINITE, "severity": HARD, "joint": 3, "reason": "setpoint q4 = nan"},
    ),
    (
        "velocity implied by the step on q3",
        {"prev": _q(q3=-0.01)},
        {"check": Check.JOINT_VELOCITY, "severity": HARD, "joint": 2, "value": 2.5,
         "limit": QD_MAX[2], "units": "rad/s", "reason": "q3 velocity 2.5000 rad/s exceeds"},
    ),
    (
        "pivot drift on q5 past the hard limit",
        {"q": PIVOT_HARD_Q, "prev": PIVOT_HARD_Q},
        {"check": Check.PIVOT_ERROR, "severity": HARD, "value": _pivot(PIVOT_HARD_Q),
         "limit": 2.0, "units": "mm", "reason": "setpoint pivot error"},
    ),
    (
        "pivot drift on q5 in the warning band",
        {"q": PIVOT_WARN_Q, "prev": PIVOT_WARN_Q},
        {"check": Check.PIVOT_ERROR, "severity": WARNING, "value": _pivot(PIVOT_WARN_Q),
         "limit": 1.0},
    ),
    (
        "1 mm from the bladder",
        {"q": NEAR_1MM, "prev": NEAR_1MM},
        {"check": Check.ORGAN_CLEARANCE, "severity": HARD, "surface": "bladder", "value": 1.0,
         "limit": 2.0, "units": "mm",
         "reason": "setpoint organ clearance to bladder 1.00 mm < 2.00 mm at t=12.345 s"},
    ),
    (
        "inside the bladder",
        {"q": INSIDE, "prev": INSIDE},
        {"check": Check.ORGAN_CLEARANCE, "severity": HARD, "surface": "bladder", "value": -4.0,
         "limit": 2.0},
    ),
    (
        "3.5 mm from the bladder",
        {"q": NEAR_3MM, "prev": NEAR_3MM},
        {"check": Check.ORGAN_CLEARANCE, "severity": WARNING, "surface": "bladder",
         "value": 3.5, "limit": 5.0},
    ),
    (
        "tip speed",
        {"prev": _tip_step_q()},
        {"check": Check.TIP_SPEED, "severity": SOFT, "value": 50.0, "limit": 20.0,
         "units": "mm/s", "reason": "setpoint tip speed 50.00 mm/s > 20.00 mm/s"},
    ),
    (
        "acceleration against the previous step's velocity",
        {"prev_qd": np.array([0.0, 0.0, 0.0, 0.0, 0.1])},
        {"check": Check.JOINT_ACCELERATION, "severity": SOFT, "joint": 4, "value": -25.0,
         "units": "rad/s^2"},
    ),
    (
        "time step not positive",
        {"dt": 0.0},
        {"check": Check.CLOCK, "severity": HARD, "value": 0.0, "units": "s"},
    ),
    (
        "time step NaN",
        {"dt": math.nan},
        {"check": Check.NON_FINITE, "severity": HARD, "units": "s"},
    ),
    (
        "previous setpoint inf",
        {"prev": _q(q1=math.inf)},
        {"check": Check.NON_FINITE, "severity": HARD, "reason": "previous setpoint"},
    ),
    (
        "wrong shape",
        {"q": np.zeros(4)},
        {"check": Check.TRAJECTORY_FORMAT, "severity": HARD, "reason": "5 joint values"},
    ),
]  # fmt: skip


def _assert_event(ev: SafetyEvent, want: dict[str, Any], t_s: float, source: str) -> None:
    for key, value in want.items():
        got = getattr(ev, key)
        if key == "reason":
            assert value in got, got
        elif isinstance(value, float) and isinstance(got, float):
            assert got == pytest.approx(value, abs=1e-3, rel=1e-3), key
        else:
            assert got == value, key
    assert ev.t_s == t_s
    assert ev.source == source
    assert ev.reason and "\n" not in ev.reason


@pytest.mark.parametrize(
    ("case", "inputs", "want"), SETPOINT_CASES, ids=[c[0] for c in SETPOINT_CASES]
)
def test_setpoint_check_reports_the_fault(
    case: str, inputs: dict[str, Any], want: dict[str, Any]
) -> None:
    events = check_setpoint(
        inputs.get("q", Q0),
        inputs.get("prev", Q0),
        inputs.get("dt", DT),
        KIN,
        SCENE,
        LIMITS,
        T,
        prev_qd_rad_s=inputs.get("prev_qd"),
    )
    _assert_event(_only(events, want["check"]), want, T, "setpoint")


def test_nan_setpoint_skips_geometry() -> None:
    events = check_setpoint(_q(q4=math.nan), Q0, DT, KIN, SCENE, LIMITS, T)
    assert [e.check for e in events] == [Check.NON_FINITE]


def test_nan_time_is_hard_and_reported_as_nan() -> None:
    events = check_setpoint(Q0, Q0, DT, KIN, SCENE, LIMITS, math.nan)
    ev = _only(events, Check.NON_FINITE)
    assert ev.severity is HARD and math.isnan(ev.t_s)


# --------------------------------------------------------------------------- measured table


def _nodes(i: int, **kw: Any) -> tuple[Any, ...]:
    return tuple(node(k + 1, **kw) if k == i else node(k + 1) for k in range(5))


EMCY = EmcyRecord(12.3, 4, 0x8611, 0x81, b"\x00" * 5)

MEASURED_CASES: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    (
        "NaN measured q2",
        {"meas": measured(_q(q2=math.nan))},
        {"check": Check.NON_FINITE, "severity": HARD, "joint": 1, "reason": "measured q2 = nan"},
    ),
    (
        "stale feedback on q3",
        {"meas": measured(Q0, age_s=[0.002, 0.002, 0.02, 0.002, 0.002])},
        {"check": Check.FEEDBACK_AGE, "severity": HARD, "joint": 2, "value": 0.02,
         "limit": 0.012, "units": "s", "reason": "q3 feedback 20.0 ms old > 12.0 ms"},
    ),
    (
        "negative feedback age (clock fault)",
        {"meas": measured(Q0, age_s=[0.002, -0.001, 0.002, 0.002, 0.002])},
        {"check": Check.CLOCK, "severity": HARD, "joint": 1, "value": -0.001},
    ),
    (
        "feedback status not OK",
        {"meas": measured(Q0, status=FeedbackStatus.NO_FEEDBACK)},
        {"check": Check.FEEDBACK_AGE, "severity": HARD, "reason": "feedback not OK"},
    ),
    (
        "following error on q2 beyond the window",
        {"sp": _q(q2=0.03)},
        {"check": Check.FOLLOWING_ERROR, "severity": WARNING, "joint": 1, "value": -0.03,
         "limit": 0.02, "units": "rad", "reason": "following error on q2 -0.0300 rad"},
    ),
    (
        "gross following error on q1",
        {"sp": _q(q1=-0.2)},
        {"check": Check.FOLLOWING_ERROR, "severity": HARD, "joint": 0, "value": 0.2,
         "limit": 0.1},
    ),
    (
        "drive reports a following error (statusword bit 13)",
        {"drive": drive_status(nodes=_nodes(2, following_error=True))},
        {"check": Check.FOLLOWING_ERROR, "severity": HARD, "joint": 2, "node_id": 3,
         "units": "flag", "reason": "node 3 reports a following error"},
    ),
    (
        "heartbeat lost on node 3",
        {"drive": drive_status(nodes=_nodes(2, heartbeat_lost=True, heartbeat_age_s=0.31))},
        {"check": Check.HEARTBEAT, "severity": HARD, "joint": 2, "node_id": 3, "value": 0.31,
         "limit": 0.2, "units": "s", "reason": "node 3 heartbeat lost (last 310 ms ago"},
    ),
    (
        "heartbeat old though not flagged",
        {"drive": drive_status(nodes=_nodes(0, heartbeat_age_s=0.5))},
        {"check": Check.HEARTBEAT, "severity": HARD, "node_id": 1, "value": 0.5},
    ),
    (
        "heartbeat never received",
        {"drive": drive_status(nodes=_nodes(4, heartbeat_age_s=math.inf))},
        {"check": Check.HEARTBEAT, "severity": HARD, "node_id": 5},
    ),
    (
        "a drive missing",
        {"drive": drive_status(nodes=tuple(node(k + 1) for k in range(4)))},
        {"check": Check.HEARTBEAT, "severity": HARD, "value": 4.0, "limit": 5.0,
         "units": "count"},
    ),
    (
        "EMCY active",
        {"drive": drive_status(nodes=_nodes(3, emcy_active=True))},
        {"check": Check.EMCY, "severity": HARD, "node_id": 4, "joint": 3},
    ),
    (
        "EMCY active, with its code",
        {"drive": drive_status(nodes=_nodes(3, emcy_active=True), emcy=(EMCY,))},
        {"check": Check.EMCY, "severity": HARD, "node_id": 4, "joint": 3,
         "reason": "node 4 EMCY active (last 0x8611)"},
    ),
    (
        "new EMCY record",
        {"drive": drive_status(emcy=(EMCY,)), "prev": drive_status()},
        {"check": Check.EMCY, "severity": HARD, "node_id": 4, "value": float(0x8611),
         "reason": "new EMCY: node 4 EMCY 0x8611"},
    ),
    (
        "drive fault",
        {"drive": drive_status(nodes=_nodes(1, fault=True, cia402_state=Cia402State.FAULT))},
        {"check": Check.DRIVE_FAULT, "severity": HARD, "node_id": 2, "joint": 1,
         "reason": "node 2 drive fault (state FAULT)"},
    ),
    (
        "drive quick-stopped (not OPERATION ENABLED)",
        {"drive": drive_status(nodes=_nodes(0, cia402_state=Cia402State.QUICK_STOP_ACTIVE))},
        {"check": Check.DRIVE_FAULT, "severity": HARD, "node_id": 1,
         "reason": "not OPERATION ENABLED (state QUICK_STOP_ACTIVE)"},
    ),
    (
        "driver watchdog tripped",
        {"drive": drive_status(watchdog_tripped=True, status=DriveHealth.FAULT,
                               reason="watchdog: node 2 TPDO1 60 ms old")},
        {"check": Check.DRIVE_FAULT, "severity": HARD, "reason": "driver watchdog tripped"},
    ),
    (
        "driver fault flag with no specific cause",
        {"drive": drive_status(status=DriveHealth.FAULT, reason="SYNC producer stopped")},
        {"check": Check.DRIVE_FAULT, "severity": HARD, "reason": "SYNC producer stopped"},
    ),
    (
        "CAN errors increasing",
        {"drive": drive_status(rx_errors=3, last_error="bus off"),
         "prev": drive_status(rx_errors=1)},
        {"check": Check.BUS_ERROR, "severity": SOFT, "value": 2.0, "units": "count",
         "reason": "CAN rx errors +2 (to 3): bus off"},
    ),
    (
        "receive thread dead",
        {"drive": drive_status(receive_thread_alive=False)},
        {"check": Check.BUS_ERROR, "severity": HARD, "units": "flag"},
    ),
    (
        "cycle late (warning)",
        {"late": 0.005},
        {"check": Check.DEADLINE, "severity": WARNING, "value": 0.005, "limit": 0.004},
    ),
    (
        "cycle late beyond the maximum overrun",
        {"late": 0.009},
        {"check": Check.DEADLINE, "severity": SOFT, "value": 0.009, "limit": 0.008,
         "reason": "control cycle 9.00 ms late > 8.00 ms"},
    ),
    (
        "cycle late beyond the feedback watchdog (the loop was blind)",
        {"late": 0.013},
        {"check": Check.DEADLINE, "severity": HARD, "value": 0.013, "limit": 0.012,
         "reason": "control cycle 13.00 ms late > 12.00 ms (the feedback watchdog)"},
    ),
    (
        "lateness NaN",
        {"late": math.nan},
        {"check": Check.NON_FINITE, "severity": HARD, "reason": "cycle lateness nan"},
    ),
    (
        "measured pivot drift",
        {"meas": measured(PIVOT_HARD_Q), "sp": PIVOT_HARD_Q},
        {"check": Check.PIVOT_ERROR, "severity": HARD, "value": _pivot(PIVOT_HARD_Q),
         "limit": 2.0, "reason": "measured pivot error"},
    ),
    (
        "measured 1 mm from the bladder",
        {"meas": measured(NEAR_1MM), "sp": NEAR_1MM},
        {"check": Check.ORGAN_CLEARANCE, "severity": HARD, "surface": "bladder", "value": 1.0,
         "limit": 2.0, "reason": "measured organ clearance to bladder 1.00 mm"},
    ),
    (
        "measured q1 past its limit and the measurement tolerance",
        {"meas": measured(_q(q1=QMAX[0] - Q0[0] + 0.01)), "sp": None},
        {"check": Check.JOINT_POSITION, "severity": HARD, "joint": 0, "limit": QMAX[0]},
    ),
    (
        "measured velocity over the limit",
        {"meas": measured(Q0, qd_rad_s=[0, 0, 0, 0, 1.0])},
        {"check": Check.JOINT_VELOCITY, "severity": HARD, "joint": 4, "value": 1.0,
         "limit": KIN.robot.qd_max_rad_s[4]},
    ),
    (
        "measured velocity NaN",
        {"meas": measured(Q0, qd_rad_s=[0, math.nan, 0, 0, 0])},
        {"check": Check.NON_FINITE, "severity": HARD, "joint": 1, "units": "rad/s"},
    ),
    (
        "commanded setpoint NaN",
        {"sp": _q(q3=math.nan)},
        {"check": Check.NON_FINITE, "severity": HARD, "reason": "commanded setpoint"},
    ),
]  # fmt: skip


@pytest.mark.parametrize(
    ("case", "inputs", "want"), MEASURED_CASES, ids=[c[0] for c in MEASURED_CASES]
)
def test_measured_check_reports_the_fault(
    case: str, inputs: dict[str, Any], want: dict[str, Any]
) -> None:
    events = check_measured(
        inputs.get("meas", measured(Q0)),
        inputs.get("sp", Q0),
        inputs.get("drive", drive_status()),
        KIN,
        SCENE,
        LIMITS,
        T,
        inputs.get("late", 0.0),
        prev_drive=inputs.get("prev"),
    )
    _assert_event(_only(events, want["check"]), want, T, "measured")


def test_measured_position_within_the_measurement_tolerance_is_accepted() -> None:
    q = _q(q1=QMAX[0] - Q0[0] + 0.004)  # 4 mrad past the limit: encoder / overshoot
    events = check_measured(measured(q), None, drive_status(), KIN, SCENE, LIMITS, T, 0.0)
    assert not [e for e in events if e.check is Check.JOINT_POSITION]


def test_old_emcy_history_without_prev_is_not_a_new_fault() -> None:
    events = check_measured(
        measured(Q0), Q0, drive_status(emcy=(EMCY,)), KIN, SCENE, LIMITS, T, 0.0
    )
    assert events == []
    same = drive_status(emcy=(EMCY,))
    assert check_measured(measured(Q0), Q0, same, KIN, SCENE, LIMITS, T, 0.0, prev_drive=same) == []


def test_not_enabled_drives_pass_when_not_required() -> None:
    lim = SafetyLimits(require_operation_enabled=False)
    drive = drive_status(nodes=tuple(node(k + 1, cia402_state=Cia402State.SWITCH_ON_DISABLED)
                                     for k in range(5)))  # fmt: skip
    assert check_measured(measured(Q0), None, drive, KIN, SCENE, lim, T, 0.0) == []
    assert len(check_measured(measured(Q0), None, drive, KIN, SCENE, LIMITS, T, 0.0)) == 5


def test_measured_shaft_clearance_is_reduced_by_the_pivot_error() -> None:
    # 2.6 mm from the bladder and a 1 mm pivot error: the real shaft may be 1.6 mm away
    q = pose_near_organ("bladder", "bladder", 2.6).copy()
    base = float(KIN.pivot_error_mm(q)[0])
    q[4] += 0.0023
    pe = float(KIN.pivot_error_mm(q)[0]) - base
    assert 0.5 < pe < 1.5
    events = check_measured(measured(q), q, drive_status(), KIN, SCENE, LIMITS, T, 0.0)
    ev = _only(events, Check.ORGAN_CLEARANCE)
    tip, _, _ = KIN.forward5(q)
    modelled = float(SCENE.clearance_mm(tip)["bladder"][0])
    assert ev.value == pytest.approx(modelled - pe - base, abs=1e-6)
    assert ev.severity is (HARD if ev.value < 2.0 else WARNING)


def test_at_rest() -> None:
    assert at_rest(measured(Q0), LIMITS)
    assert not at_rest(measured(Q0, qd_rad_s=[0, 0, 0.01, 0, 0]), LIMITS)
    assert not at_rest(measured(Q0, qd_known=False), LIMITS)


def test_model_is_memoised_by_identity() -> None:
    assert safety_model(KIN, SCENE) is safety_model(KIN, SCENE)


# --------------------------------------------------------------------------- properties

finite = st.floats(-3.0, 3.0, allow_nan=False)
bad_value = st.sampled_from([math.nan, math.inf, -math.inf])


@PROPS
@given(slot=st.integers(0, 16), bad=bad_value)
def test_nan_anywhere_in_a_setpoint_check_is_hard(slot: int, bad: float) -> None:
    q, prev, qd = Q0.copy(), Q0.copy(), np.zeros(5)
    dt, t = DT, T
    if slot < 5:
        q[slot] = bad
    elif slot < 10:
        prev[slot - 5] = bad
    elif slot < 15:
        qd[slot - 10] = bad
    elif slot == 15:
        dt = bad
    else:
        t = bad
    events = check_setpoint(q, prev, dt, KIN, SCENE, LIMITS, t, prev_qd_rad_s=qd)
    assert any(e.severity is HARD for e in events), events


def _mutate_measured(slot: int, bad: float) -> tuple[Any, ...]:
    q, sp, age, qd = Q0.copy(), Q0.copy(), np.full(5, 0.002), np.zeros(5)
    late, t = 0.0, T
    nodes = [node(k + 1) for k in range(5)]
    if slot < 5:
        q[slot] = bad
    elif slot < 10:
        sp[slot - 5] = bad
    elif slot < 15:
        age[slot - 10] = abs(bad) if slot % 2 else bad  # NaN or inf ages
    elif slot < 20:
        qd[slot - 15] = bad
    elif slot < 25:
        nodes[slot - 20] = node(slot - 19, heartbeat_age_s=bad)
    elif slot == 25:
        late = bad
    else:
        t = bad
    return measured(q, age_s=age, qd_rad_s=qd), sp, drive_status(nodes=tuple(nodes)), t, late


@PROPS
@given(slot=st.integers(0, 26), bad=bad_value)
def test_nan_anywhere_in_a_measured_check_is_hard(slot: int, bad: float) -> None:
    meas, sp, drive, t, late = _mutate_measured(slot, bad)
    if slot == 25 and bad == -math.inf:
        bad = math.nan  # an early cycle (negative lateness) is fine; -inf is still not finite
        meas, sp, drive, t, late = _mutate_measured(slot, bad)
    events = check_measured(meas, sp, drive, KIN, SCENE, LIMITS, t, late)
    assert any(e.severity is HARD for e in events), (slot, bad, events)


@PROPS
@given(q=st.tuples(*[finite] * 5))
def test_a_setpoint_outside_the_limits_is_always_hard(q: tuple[float, ...]) -> None:
    qa = np.asarray(q)
    events = check_setpoint(qa, None, DT, KIN, SCENE, LIMITS, T)
    tol = LIMITS.joint_limit_tolerance_rad
    outside = {j for j in range(5) if not QMIN[j] - tol <= qa[j] <= QMAX[j] + tol}
    flagged = {e.joint for e in events if e.check is Check.JOINT_POSITION}
    assert flagged == outside
    assert all(e.severity is HARD for e in events if e.check is Check.JOINT_POSITION)


tip_offsets = st.tuples(st.floats(-60, 60), st.floats(-60, 60), st.floats(-160, -40))


@PROPS
@given(offset=tip_offsets)
def test_a_setpoint_near_or_inside_an_organ_is_flagged_by_its_clearance(
    offset: tuple[float, float, float],
) -> None:
    res = KIN.ik((SCENE.port_mm + np.asarray(offset))[None])
    assume(bool(res.ok[0]))
    q = res.q5d_rad[0]
    tip, _, _ = KIN.forward5(q)
    pe = float(KIN.pivot_error_mm(q)[0])
    clearance = float(SCENE.clearance_mm(tip)["bladder"][0]) - pe
    events = check_setpoint(q, None, DT, KIN, SCENE, LIMITS, T)
    organ = [e for e in events if e.check is Check.ORGAN_CLEARANCE and e.surface == "bladder"]
    if clearance < LIMITS.organ_clearance_hard_mm:
        assert [e.severity for e in organ] == [HARD]
    elif clearance < LIMITS.organ_clearance_warning_mm:
        assert [e.severity for e in organ] == [WARNING]
    else:
        assert organ == []
    if organ:
        assert organ[0].value == pytest.approx(clearance, abs=1e-9)


def test_events_are_frozen_values_with_json() -> None:
    ev = check_setpoint(NEAR_1MM, None, DT, KIN, SCENE, LIMITS, T)[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        ev.value = 0.0  # type: ignore[misc]
    data = ev.to_json()
    assert data["check"] == "organ_clearance" and data["surface"] == "bladder"
    assert data["severity"] == "HARD"
    nan_ev = check_setpoint(Q0, Q0, DT, KIN, SCENE, LIMITS, math.nan)[0]
    assert nan_ev.to_json()["t_s"] == "nan"
