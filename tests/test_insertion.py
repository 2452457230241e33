"""Insertion and retraction along the forceps axis (``planning.insertion``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.insertion import InsertionStatus, plan_insertion
from planning.kinematics import SaroaKinematics
from planning.scene import AnalyticScene
from planning.timing import time_parameterize
from safety.checks import preflight
from safety.config import production_limits

START_MM = (810.0, 0.0, -360.0)


@pytest.fixture(scope="module")
def q0(bladder_kin: SaroaKinematics) -> np.ndarray:
    return np.asarray(bladder_kin.ik_one(np.asarray(START_MM)))


def _axis(kin: SaroaKinematics, q: np.ndarray) -> np.ndarray:
    tip = kin.tip_mm(q[None, :3])[0]
    d = tip - kin.port_mm
    return np.asarray(d / np.linalg.norm(d))


@settings(max_examples=40, deadline=None)
@given(depth=st.floats(-30.0, 30.0).filter(lambda d: abs(d) > 0.1))
def test_the_tip_moves_along_the_axis_on_the_pivot(
    bladder_kin: SaroaKinematics, bladder: AnalyticScene, q0: np.ndarray, depth: float
) -> None:
    plan = plan_insertion(q0, depth, bladder_kin, bladder)
    if not plan.ok:  # only a named limit may refuse it
        assert plan.status in (InsertionStatus.BLOCKED, InsertionStatus.UNREACHABLE), plan.reason
        return
    tips = bladder_kin.tip_mm(plan.q_rad[:, :3])
    u = _axis(bladder_kin, q0)
    rel = tips - bladder_kin.port_mm
    along = rel @ u
    off_axis = np.linalg.norm(rel - along[:, None] * u, axis=1)
    assert float(np.max(off_axis)) < 1e-6  # a straight line along the shaft
    assert along[-1] - along[0] == pytest.approx(depth, abs=1e-6)
    assert np.all(np.diff(along) * np.sign(depth) > 0)  # monotonic
    assert float(np.max(bladder_kin.pivot_error_mm(plan.q_rad))) < 1e-6
    np.testing.assert_allclose(plan.q_rad[0], q0)


def test_an_insertion_is_timed_and_passes_preflight(
    bladder_kin: SaroaKinematics, bladder: AnalyticScene, q0: np.ndarray
) -> None:
    plan = plan_insertion(q0, 10.0, bladder_kin, bladder)
    assert plan.ok, plan.reason
    traj = time_parameterize(plan.q_rad, bladder_kin.robot, bladder_kin)
    assert traj.ok, traj.reason
    rep = preflight(traj, bladder_kin, bladder, production_limits(), q0, 0.0)
    assert rep.ok, rep.reason


def test_an_insertion_into_the_bladder_is_refused_naming_how_far_it_may_go(
    bladder_kin: SaroaKinematics, bladder: AnalyticScene, q0: np.ndarray
) -> None:
    plan = plan_insertion(q0, 400.0, bladder_kin, bladder)
    assert plan.status in (InsertionStatus.BLOCKED, InsertionStatus.UNREACHABLE)
    assert "mm" in plan.reason and plan.q_rad.shape == (0, 5)
    deep = plan_insertion(q0, 200.0, bladder_kin, bladder)
    assert deep.status is InsertionStatus.BLOCKED, deep.reason
    assert "insert at most" in deep.reason


def test_a_retraction_out_of_the_trocar_is_refused(
    bladder_kin: SaroaKinematics, bladder: AnalyticScene, q0: np.ndarray
) -> None:
    plan = plan_insertion(q0, -500.0, bladder_kin, bladder)
    assert plan.status is InsertionStatus.UNREACHABLE and "retract at most" in plan.reason


def test_bad_input_and_nothing_to_do(
    bladder_kin: SaroaKinematics, bladder: AnalyticScene, q0: np.ndarray
) -> None:
    assert plan_insertion(q0, float("nan"), bladder_kin, bladder).status is (
        InsertionStatus.BAD_INPUT
    )
    assert plan_insertion(q0[:4], 1.0, bladder_kin, bladder).status is (InsertionStatus.BAD_INPUT)
    assert plan_insertion(q0, 0.01, bladder_kin, bladder).status is (InsertionStatus.NOTHING_TO_DO)
    off = q0.copy()
    off[4] += 0.01
    r = plan_insertion(off, 5.0, bladder_kin, bladder)
    assert r.status is InsertionStatus.OFF_PIVOT and "recover" in r.reason
