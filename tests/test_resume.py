"""Resuming a paused motion (planning.resume): the remainder of the trajectory's own path,
from where the pause ramp (safety.stop_ramp) came to rest, re-timed rest to rest. Checked
on the paper scenes' default moves, paused anywhere along them."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planning.metrics import distance_to_polyline
from planning.resume import ResumeStatus, plan_resume, remaining_path
from planning.timing import Trajectory
from safety.checks import preflight
from safety.stop_ramp import controlled_stop
from service.planning_job import PlanningContext
from service.run_job import prepare_default_move
from service.safety_shell import timing_limits

SCENES = ("bladder", "cholecystectomy")
PROPS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.cache
def paused_move(name: str) -> tuple[PlanningContext, Trajectory]:
    ctx = PlanningContext.open(name)
    return ctx, prepare_default_move(ctx)


def pause_at(traj: Trajectory, frac: float) -> tuple[float, np.ndarray]:
    """Where a pause asked for at ``frac`` of the trajectory comes to rest: (tau, q)."""
    k = int(frac * (len(traj.t_s) - 1))
    qdd = np.asarray([lim.qdd_max_rad_s2 for lim in traj.limits_used])
    ramp = controlled_stop(traj, float(traj.t_s[k]), qdd)
    assert ramp.ok, ramp.reason
    return float(ramp.tau_s[-1]), np.asarray(ramp.q_rad[-1])


@PROPS
@given(name=st.sampled_from(SCENES), frac=st.floats(0.02, 0.9))
def test_a_resumed_move_continues_the_same_path_from_rest_to_the_goal(
    name: str, frac: float
) -> None:
    ctx, traj = paused_move(name)
    tau, q_p = pause_at(traj, frac)
    plan = plan_resume(
        traj,
        tau,
        q_p,
        ctx.robot,
        ctx.kin,
        velocity_scaling=1.0,
        acceleration_scaling=1.0,
        tip_speed_max_mm_s=20.0,
    )
    assert plan.status is ResumeStatus.READY, plan.reason
    r = plan.trajectory
    assert r is not None and r.ok
    # from exactly where the arm rests, to exactly the goal, at rest at both ends
    np.testing.assert_array_equal(r.q_rad[0], q_p)
    np.testing.assert_array_equal(r.q_rad[-1], traj.q_rad[-1])
    assert np.all(r.qd_rad_s[0] == 0.0) and np.all(r.qd_rad_s[-1] == 0.0)
    # along the same path: every resumed sample lies on the original trajectory's polyline
    orig = np.asarray(traj.q_rad)
    worst = max(distance_to_polyline(p, orig) for p in r.q_rad[:: max(len(r.q_rad) // 200, 1)])
    assert worst < 1e-4, worst  # rad; measured: 1e-6 or less
    # within the motion's limits, and the safety preflight passes it from the pause point
    assert r.limit_ratios is not None
    assert max(r.limit_ratios.qd) <= 1 + 1e-6 and max(r.limit_ratios.qdd) <= 1 + 1e-6
    assert r.limit_ratios.tip_speed <= 1 + 1e-6
    rep = preflight(r, ctx.kin, ctx.scene, timing_limits(0.004, 20.0), q_p, 0.0)
    assert rep.ok, rep.reason
    # and it takes no longer than the rest of the original (plus one start ramp)
    assert r.duration_s <= traj.duration_s - tau + 1.5


def test_paused_at_the_goal_there_is_nothing_to_resume() -> None:
    ctx, traj = paused_move("bladder")
    plan = plan_resume(
        traj,
        float(traj.t_s[-1]),
        traj.q_rad[-1],
        ctx.robot,
        ctx.kin,
        velocity_scaling=1.0,
        acceleration_scaling=1.0,
        tip_speed_max_mm_s=20.0,
    )
    assert plan.status is ResumeStatus.AT_GOAL and plan.trajectory is None
    assert "nothing left" in plan.reason


def test_bad_resume_inputs_are_named_and_change_nothing() -> None:
    ctx, traj = paused_move("bladder")
    before = traj.q_rad.copy()
    kw = dict(velocity_scaling=1.0, acceleration_scaling=1.0, tip_speed_max_mm_s=20.0)
    late = plan_resume(traj, traj.duration_s + 1.0, traj.q_rad[-1], ctx.robot, ctx.kin, **kw)  # type: ignore[arg-type]
    assert late.status is ResumeStatus.INVALID_INPUT and "tau_s" in late.reason
    nan = plan_resume(traj, 1.0, [np.nan] * 5, ctx.robot, ctx.kin, **kw)  # type: ignore[arg-type]
    assert nan.status is ResumeStatus.INVALID_INPUT and "q_from_rad" in nan.reason
    scale = plan_resume(
        traj,
        1.0,
        traj.q_rad[250],
        ctx.robot,
        ctx.kin,
        velocity_scaling=1.5,
        acceleration_scaling=1.0,
        tip_speed_max_mm_s=20.0,
    )
    assert scale.status is ResumeStatus.INVALID_INPUT and "velocity_scaling" in scale.reason
    np.testing.assert_array_equal(traj.q_rad, before)


def test_the_remaining_path_is_thinned_by_length_and_keeps_both_ends() -> None:
    _, traj = paused_move("cholecystectomy")
    tau = 0.3 * traj.duration_s
    q_p = traj.q_rad[int(tau / traj.control_period_s)]
    path = remaining_path(traj.t_s, traj.q_rad, tau, q_p, max_points=100)
    assert path.shape[0] <= 102 and path.shape[1] == 5
    np.testing.assert_array_equal(path[0], q_p)
    np.testing.assert_array_equal(path[-1], traj.q_rad[-1])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert np.all(seg > 0)
    whole = remaining_path(traj.t_s, traj.q_rad, tau, q_p, max_points=10**6)
    assert whole.shape[0] == 1 + int(np.sum(traj.t_s > tau + 1e-9))
    with pytest.raises(ValueError, match="max_points"):
        remaining_path(traj.t_s, traj.q_rad, tau, q_p, max_points=1)
