"""The fault-injection matrix on the embedded default: each row runs the whole ``saroa run``
path (plan, time, preflight, stream through the control process, at real-time priority, to
the simulated arm in its own process on the unixcan bus) and checks the reaction, the
cycles until it, that nothing of the interrupted trajectory reached the bus after the trip
(counted on the wire as the simulated arm saw it), and that the arm ends at rest.

Each row runs once: the loop no longer shares an interpreter with the simulated drives or
the test, so a host-timing stop is a failure here, not the load (the rerun rule that this
file had for such stops is gone). The timing faults (feedback dropped or delayed, heartbeat
loss, host stall) run at the product's 50 ms feedback watchdog; the others (EMCY, stuck
joint, pivot drift, the organ-bound setpoint, the clean run) test another check, and run
the test rig's timing profile (``tests/rig.py``): on CI, with the user-mode Linux guest
beside the suite, the organ row was once stopped by ``feedback_age`` before its organ.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.cia402 import PositionScale, rpdo1_cob_id
from planning.timing import preload
from service.planning_job import PlanningContext
from service.run_job import Fault, Injector, prepare, run, run_prepared
from tests.rig import PRODUCTION_FEEDBACK_TIMEOUT_S, RIG_FEEDBACK_TIMEOUT_S

preload()

CTX = PlanningContext.open("bladder")


@pytest.fixture(autouse=True, scope="module")
def _no_control_process_outlives_the_module() -> Iterator[None]:
    """A test that fails before ``close()`` must not leave a control process and a simulated
    arm running at real-time priority (the dead-service tests' own processes are closed by
    their takeover)."""
    yield
    from service.control.client import stop_spawned

    stop_spawned()


START = np.asarray(CTX.scene.export()["default_start_mm"], dtype=float)
GOAL = np.asarray(CTX.scene.export()["default_goal_mm"], dtype=float)

# row: fault -> (acceptable first-trip checks, severity, max cycles from injection)
ROWS = {
    Fault.EMCY: ({"emcy", "drive_fault"}, "HARD", 3),
    Fault.DROP_FEEDBACK: ({"feedback_age"}, "HARD", 15),
    Fault.DELAY_FEEDBACK: ({"feedback_age"}, "HARD", 15),
    Fault.HEARTBEAT_LOSS: ({"heartbeat"}, "HARD", 70),
    Fault.STUCK_JOINT: ({"following_error", "pivot_error"}, "HARD", 40),
    Fault.PIVOT_DRIFT: ({"pivot_error"}, "HARD", 60),
    # the stall is the cause, not what the drives' own quick stops did to the pivot meanwhile
    Fault.HOST_STALL: ({"deadline"}, "HARD", 2),
}


#: the rows whose fault is the timing itself: at the product's feedback watchdog
TIMING_FAULTS = {Fault.DROP_FEEDBACK, Fault.DELAY_FEEDBACK, Fault.HEARTBEAT_LOSS, Fault.HOST_STALL}


def run_row(fault: Fault, at_s: float) -> dict:  # type: ignore[type-arg]
    """Run one row, once, under the timing it tests (see the module docstring)."""
    timeout = PRODUCTION_FEEDBACK_TIMEOUT_S if fault in TIMING_FAULTS else RIG_FEEDBACK_TIMEOUT_S
    return run(CTX, START, GOAL, inject=fault, inject_at_s=at_s, feedback_timeout_s=timeout).data


def run_clean(**kwargs: float) -> dict:  # type: ignore[type-arg]
    """A run with no fault, once."""
    return run(CTX, START, GOAL, feedback_timeout_s=RIG_FEEDBACK_TIMEOUT_S, **kwargs).data  # type: ignore[arg-type]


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
    assert d["telemetry"]["dropped"] == 0 and d["telemetry"]["torn"] == 0
    assert d["telemetry"]["cycles"] >= d["planned_duration_s"] * 250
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


def test_nan_setpoint_never_reaches_the_loop() -> None:
    """A stream with NaN from sample k on is refused by the control process before its first
    setpoint (it used to be caught by the per-cycle check in cycle k): nothing moves."""
    d = run_row(Fault.NAN_SETPOINT, 1.5)
    assert d["status"] == "rejected", d
    k = round(1.5 / 0.004)
    assert f"q_rad[{k}, 1] = nan is not finite" in d["reason"], d["reason"]
    assert d["trajectory_setpoints_sent"] == 0


def test_preflight_rejects_a_trajectory_over_a_limit_and_sends_nothing() -> None:
    plan, traj = prepare(
        CTX, START, GOAL, planner="joint", seed=0, rate_hz=250.0, tip_speed_max_mm_s=20.0
    )
    q = np.array(traj.q_rad)
    k = q.shape[0] // 2
    q[k : k + 50, 1] = np.radians(91.0)  # q2 over its 90 deg limit for 0.2 s
    bad = dataclasses.replace(traj, q_rad=q)
    rep = run_prepared(CTX, plan, bad)
    d = rep.data
    assert d["status"] == "rejected" and d["reason"]
    assert not d["preflight"]["ok"]
    pos = [e for e in d["preflight"]["events"] if e["check"] == "joint_position"]
    assert pos and pos[0]["joint"] == "q2" and pos[0]["severity"] == "HARD"
    assert np.isclose(pos[0]["value"], np.radians(91.0)) and np.isclose(pos[0]["limit"], np.pi / 2)
    # the event's time is the first violating sample's (trajectory time k T after t0)
    t_first = min(e["t_s"] for e in pos)
    assert t_first > 0
    # nothing but the held start position went out for q2 (on the wire, as the arm saw it)
    assert rep.frames is not None
    start_counts = PositionScale().rad_to_counts(float(traj.q_rad[0, 1]), quantity="q2")
    cob = rpdo1_cob_id(2)
    targets = [int.from_bytes(dt[:4], "little", signed=True) for _, c, dt in rep.frames if c == cob]
    first = targets.index(start_counts)  # before enable the drives are disabled (target 0)
    assert set(targets[:first]) <= {0}
    assert set(targets[first:]) == {start_counts}


def test_500_hz_works() -> None:
    d = run_clean(rate_hz=500.0)
    assert d["status"] == "succeeded", d.get("reason")
    assert d["rate_hz"] == 500.0
    _assert_ended_at_rest(d)
