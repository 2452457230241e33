"""The fault-injection matrix on the virtual bus: each row runs the whole ``saroa run`` path
(plan, time, preflight, stream through the safety shell to the simulated arm) and checks the
reaction, the cycles until it, that nothing of the interrupted trajectory reached the bus
after the trip (counted on the bus by a sniffer), and that the arm ends at rest.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planning.timing import preload
from service.arm_rig import open_rig
from service.planning_job import PlanningContext
from service.run_job import Fault, Injector, _run_on, prepare, run

preload()

CTX = PlanningContext.open("bladder")
START = np.asarray(CTX.scene.export()["default_start_mm"], dtype=float)
GOAL = np.asarray(CTX.scene.export()["default_goal_mm"], dtype=float)

# row: fault -> (acceptable first-trip checks, severity, max cycles from injection)
ROWS = {
    Fault.EMCY: ({"emcy", "drive_fault"}, "HARD", 3),
    Fault.NAN_SETPOINT: ({"non_finite"}, "HARD", 1),
    Fault.DROP_FEEDBACK: ({"feedback_age"}, "HARD", 15),
    Fault.DELAY_FEEDBACK: ({"feedback_age"}, "HARD", 15),
    Fault.HEARTBEAT_LOSS: ({"heartbeat"}, "HARD", 70),
    Fault.STUCK_JOINT: ({"following_error", "pivot_error"}, "HARD", 40),
    Fault.PIVOT_DRIFT: ({"pivot_error"}, "HARD", 60),
    # the stall is the cause, not what the drives' own quick stops did to the pivot meanwhile
    Fault.HOST_STALL: ({"deadline"}, "HARD", 2),
}


# what a stalled host trips on (a shared 2-core machine can pause the process for 100 ms)
HOST_TIMING = {"deadline", "feedback_age"}


def run_row(fault: Fault, at_s: float) -> dict:  # type: ignore[type-arg]
    """Run one row. A run that did not test the fault is run again, at most twice: its trip
    came before the fault was injected, or it was a host-timing trip (a late cycle, stale
    feedback) that the row does not expect, i.e. the host stalled first. Every assertion
    then holds for the run that did."""
    for _ in range(3):
        d = run(CTX, START, GOAL, inject=fault, inject_at_s=at_s).data
        inj, trip = d.get("injected_cycle"), d.get("trip_cycle")
        ev = d.get("safety_event") or {}
        expected = ROWS[fault][0] if fault in ROWS else {"organ_clearance"}
        stalled = ev.get("check") in HOST_TIMING - expected
        if inj is not None and (trip is None or trip >= inj) and not stalled:
            return d
    return d


def run_clean(**kwargs: float) -> dict:  # type: ignore[type-arg]
    """A run with no fault. One stopped by a host-timing trip (the shared machine stalled the
    process) is run again, at most twice; any other outcome is the result."""
    for _ in range(3):
        d = run(CTX, START, GOAL, **kwargs).data  # type: ignore[arg-type]
        if (d.get("safety_event") or {}).get("check") not in HOST_TIMING:
            break
    return d


def _assert_ended_at_rest(d: dict) -> None:
    assert np.all(np.abs(d["final_joint_velocities_rad_s"]) < 1e-3), d[
        "final_joint_velocities_rad_s"
    ]


def test_clean_run_succeeds_and_sends_every_setpoint() -> None:
    d = run_clean()
    assert d["status"] == "succeeded", d.get("reason")
    assert d["safety_event"] is None and d["trip_cycle"] is None
    assert d["trajectory_setpoints_after_trip"] == 0
    assert abs(d["achieved_duration_s"] - d["planned_duration_s"]) < 0.5
    assert max(d["tracking_error_max_rad"]) < 0.02  # within the drives' following window
    assert d["frames"]["rpdo"] >= 5 * d["planned_duration_s"] * 250 * 0.99
    _assert_ended_at_rest(d)


@pytest.mark.parametrize("fault", list(ROWS), ids=lambda f: f.value)
def test_fault_row(fault: Fault) -> None:
    checks, severity, max_cycles = ROWS[fault]
    d = run_row(fault, 1.5)
    assert d["status"] == "stopped_by_safety", (fault, d.get("reason"))
    ev = d["safety_event"]
    assert ev is not None and ev["check"] in checks, ev
    assert ev["severity"] == severity
    assert ev["reason"] and ev["t_s"] is not None
    assert d["injected_cycle"] is not None and d["trip_cycle"] is not None
    assert 0 <= d["cycles_to_reaction"] <= max_cycles, d["cycles_to_reaction"]
    assert d["trajectory_setpoints_after_trip"] == 0
    _assert_ended_at_rest(d)
    if fault is Fault.HOST_STALL:
        # the drives did not wait for the host: each quick-stopped on its own, on SYNC loss
        # (EMCY 0x8100) or host-heartbeat loss (0x1016 consumer, EMCY 0x8130)
        for drv in d["sim_drives"]:
            assert {"0x8100", "0x8130"} & set(drv["emcy_codes"]), drv
            assert drv["state"] != "OPERATION ENABLED", drv


def test_organ_bound_setpoint_is_blocked_at_the_first_violating_sample() -> None:
    """The stream bends toward the bladder; the first setpoint whose exact clearance (tip or
    shaft) is under the 2 mm hard limit is never sent, and the arm quick-stops."""
    d = run_row(Fault.ORGAN_SETPOINT, 0.5)
    assert d["status"] == "stopped_by_safety"
    assert d["safety_event"]["check"] == "organ_clearance"
    assert d["safety_event"]["surface"] == "bladder"
    # recompute the stream independently and find its first sample under the limit
    _, traj = prepare(
        CTX,
        START,
        GOAL,
        planner="joint",
        seed=0,
        rate_hz=250.0,
        tip_speed_max_mm_s=20.0,
        velocity_scaling=0.5,
        acceleration_scaling=0.5,
    )
    inj = Injector(Fault.ORGAN_SETPOINT, 0.5, None, CTX.kin, CTX.scene, traj.q_rad, 0.004)  # type: ignore[arg-type]
    q = inj.mutate_trajectory()
    tips = CTX.kin.forward5(q)[0]
    first_bad = int(np.argmax(CTX.scene.clearance_mm(tips)["bladder"] < 2.0))
    assert first_bad > 0
    # one sample per cycle from cycle 0: the trip is on the violating sample's own cycle
    assert d["trip_cycle"] - first_bad in (0, 1)
    assert d["trajectory_setpoints_after_trip"] == 0
    _assert_ended_at_rest(d)


def test_preflight_rejects_a_trajectory_over_a_limit_and_sends_nothing() -> None:
    _, traj = prepare(
        CTX, START, GOAL, planner="joint", seed=0, rate_hz=250.0, tip_speed_max_mm_s=20.0
    )
    q = np.array(traj.q_rad)
    k = q.shape[0] // 2
    q[k : k + 50, 1] = np.radians(91.0)  # q2 over its 90 deg limit for 0.2 s
    bad = dataclasses.replace(traj, q_rad=q)
    rig = open_rig(CTX.robot, rate_hz=250.0, q0_rad=traj.q_rad[0])
    try:
        plan = type(
            "P", (), {"result": type("R", (), {"planner": "joint"})(), "planning_time_s": 0.0}
        )()
        d = _run_on(rig, CTX, plan, bad, None, 0.0, 20.0).data
        rpdo_targets = rig.sniffer.rpdo_targets_counts(rig.config.node_ids[1])
    finally:
        rig.close()
    assert d["status"] == "rejected" and d["reason"]
    assert not d["preflight"]["ok"]
    pos = [e for e in d["preflight"]["events"] if e["check"] == "joint_position"]
    assert pos and pos[0]["joint"] == "q2" and pos[0]["severity"] == "HARD"
    assert np.isclose(pos[0]["value"], np.radians(91.0)) and np.isclose(pos[0]["limit"], np.pi / 2)
    # the event's time is the first violating sample's (trajectory time k T after t0)
    t_first = min(e["t_s"] for e in pos)
    assert t_first > 0
    # nothing but the held start position went out for q2
    start_counts = rig.config.scales[1].rad_to_counts(float(traj.q_rad[0, 1]), quantity="q2")
    targets = [c for _, c in rpdo_targets]
    first = targets.index(start_counts)  # before enable the drives are disabled (target 0)
    assert set(targets[:first]) <= {0}
    assert set(targets[first:]) == {start_counts}


def test_500_hz_works() -> None:
    d = run_clean(rate_hz=500.0)
    assert d["status"] == "succeeded", d.get("reason")
    assert d["rate_hz"] == 500.0
    _assert_ended_at_rest(d)
