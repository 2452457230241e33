"""Joining a convergence onto the pivot with the planned move (``planning.compose``)."""

from __future__ import annotations

import numpy as np
import pytest

from planning.compose import join
from planning.kinematics import SaroaKinematics
from planning.realign import plan_realignment
from planning.scene import AnalyticScene
from planning.timing import time_parameterize
from safety.checks import preflight
from safety.config import production_limits


def test_a_small_pivot_error_is_absorbed_by_the_start_of_the_move(
    bladder_kin: SaroaKinematics, bladder: AnalyticScene
) -> None:
    """A quick stop left the wrist 0.4 mm off the pivot: the realignment then the move, as
    one trajectory, starts at the measured configuration, passes preflight, and its pivot
    error only falls from there until it is on the constraint."""
    kin = bladder_kin
    q_on = np.asarray(kin.ik_one(np.array([810.0, 0.0, -360.0])))
    q_meas = q_on.copy()
    q_meas[4] += 0.0012  # about 0.4 mm at the port
    e0 = float(kin.pivot_error_mm(q_meas[None, :])[0])
    assert 0.1 < e0 < 1.0, e0
    rp = plan_realignment(q_meas, kin, kin.robot)
    assert rp.ok and rp.trajectory is not None, rp.reason
    start = rp.trajectory.q_rad[-1]
    goal = np.asarray(kin.ik_one(np.array([795.0, 20.0, -365.0])))
    path = np.linspace(start, kin.full_config(goal[None, :3])[0], 200)
    path = kin.full_config(path[:, :3])
    path[0] = start
    move = time_parameterize(path, kin.robot, kin)
    assert move.ok, move.reason
    both = join(rp.trajectory, move)
    assert both.ok and both.q_rad.shape[0] == rp.trajectory.q_rad.shape[0] + move.q_rad.shape[0] - 1
    np.testing.assert_allclose(both.q_rad[0], q_meas)
    np.testing.assert_allclose(both.q_rad[-1], move.q_rad[-1])
    np.testing.assert_allclose(np.diff(both.t_s), both.control_period_s)
    pivot = kin.pivot_error_mm(both.q_rad)
    k = rp.trajectory.q_rad.shape[0]
    assert np.all(np.diff(pivot[:k]) <= 1e-9)  # the convergence only falls
    assert float(np.max(pivot[k:])) < 1e-4  # then the move runs on the constraint
    rep = preflight(both, kin, bladder, production_limits(), q_meas, 0.0)
    assert rep.ok, rep.reason


def test_join_refuses_a_gap_or_another_period(bladder_kin: SaroaKinematics) -> None:
    kin = bladder_kin
    a = np.asarray(kin.ik_one(np.array([810.0, 0.0, -360.0])))
    b = np.asarray(kin.ik_one(np.array([800.0, 30.0, -370.0])))
    p = kin.full_config(np.linspace(a, b, 100)[:, :3])
    t1 = time_parameterize(p, kin.robot, kin)
    t2 = time_parameterize(p[::-1], kin.robot, kin)
    with pytest.raises(ValueError, match="starts"):
        join(t1, t1)
    t3 = time_parameterize(p[::-1], kin.robot, kin, control_period_s=0.002)
    with pytest.raises(ValueError, match="periods"):
        join(t1, t3)
    assert join(t1, t2).ok
