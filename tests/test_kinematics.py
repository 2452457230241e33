"""Kinematics with the pivot constraint: closed forms, derivatives, inverse, pivot error."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning import jet
from planning.evaluation import sample_valid_tips
from planning.jet import Jet
from planning.kinematics import (
    ArmSetup,
    Branch,
    IKStatus,
    SaroaKinematics,
    UnreachableError,
)
from planning.robot import RobotDescription, load_robot
from planning.scene import AnalyticScene


def _valid_q(kin: SaroaKinematics, scene: AnalyticScene, n: int, seed: int) -> np.ndarray:
    tips = sample_valid_tips(kin, scene, n, np.random.default_rng(seed), margin_mm=2.0)
    return kin.ik(tips).q5d_rad[:, :3]


def _fd_grad_hess(fun, q: np.ndarray, h: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of a scalar function of (N, 3) -> (N,)."""
    n = q.shape[0]
    grad = np.zeros((n, 3))
    hess = np.zeros((n, 3, 3))
    eye = np.eye(3) * h
    for i in range(3):
        grad[:, i] = (fun(q + eye[i]) - fun(q - eye[i])) / (2 * h)
        for j in range(3):
            hess[:, i, j] = (
                fun(q + eye[i] + eye[j])
                - fun(q + eye[i] - eye[j])
                - fun(q - eye[i] + eye[j])
                + fun(q - eye[i] - eye[j])
            ) / (4 * h * h)
    return grad, hess


def test_robot_description_limits_are_the_papers(robot: RobotDescription) -> None:
    assert np.allclose(np.degrees(robot.q_min_rad), [-150, 0, -90, -90, -14])
    assert np.allclose(np.degrees(robot.q_max_rad), [150, 90, 0, 90, 104])
    assert np.all(robot.qd_max_rad_s > 0) and np.all(robot.qdd_max_rad_s2 > 0)


def test_robot_description_rejects_inverted_limits(tmp_path) -> None:
    from importlib import resources

    text = resources.files("planning").joinpath("data/saroa.toml").read_text()
    bad = text.replace("min_deg = -150.0", "min_deg = 151.0", 1)
    p = tmp_path / "bad.toml"
    p.write_text(bad)
    with pytest.raises(ValueError, match=r"min_deg 151\.0 must be below max_deg 150\.0"):
        load_robot(p)


def test_jet_matches_finite_differences() -> None:
    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, size=(20, 3))

    def expr(a: Jet, b: Jet, c: Jet) -> Jet:
        return jet.atan2(jet.sin(a) * b + 2.0, jet.sqrt(c * c + 1.5)) / (1.0 + a * a) - jet.cos(b)

    x = Jet.variables(q)
    out = expr(*x)

    def f(qq: np.ndarray) -> np.ndarray:
        v = Jet.variables(qq)
        return expr(*v).val

    g, h = _fd_grad_hess(f, q)
    assert np.allclose(out.grad, g, atol=1e-6)
    assert np.allclose(out.hess, h, atol=1e-4)


def test_f_g_gradients_and_hessians_match_finite_differences(
    kin: SaroaKinematics, scene: AnalyticScene
) -> None:
    q = _valid_q(kin, scene, 50, 1)
    fj, gj = kin.wrist_angle_jets(q)
    q4, q5 = kin.wrist_angles_rad(q)
    assert np.allclose(fj.val, q4) and np.allclose(gj.val, q5)
    for j, idx in ((fj, 0), (gj, 1)):
        errs = []
        for h in (9e-5, 3e-5):
            grad, hess = _fd_grad_hess(lambda qq, i=idx: kin.wrist_angles_rad(qq)[i], q, h=h)
            errs.append(
                (
                    np.max(np.abs(j.grad - grad) / (np.abs(grad) + 1.0)),
                    np.max(np.abs(j.hess - hess) / (np.abs(hess) + 1.0)),
                )
            )
        # central differences converge to the analytic values as h^2 (9x per 3x in h)
        for coarse, fine in zip(errs[0], errs[1], strict=True):
            assert fine < 1e-4
            assert fine < coarse / 4.0


def test_first_order_gradients_equal_the_jets(kin: SaroaKinematics, scene) -> None:
    q = _valid_q(kin, scene, 40, 3)
    fj, gj = kin.wrist_angle_jets(q)
    gf, gg = kin.wrist_angle_gradients(q)
    assert np.allclose(gf, fj.grad, rtol=1e-10, atol=1e-12)
    assert np.allclose(gg, gj.grad, rtol=1e-10, atol=1e-12)


def test_tip_jacobian_and_hessian_match_finite_differences(
    kin: SaroaKinematics, scene: AnalyticScene
) -> None:
    q = _valid_q(kin, scene, 30, 2)
    jets = kin.tip_jets(q)
    tips = kin.tip_mm(q)
    for k, jk in enumerate(jets):
        assert np.allclose(jk.val, tips[:, k])
        grad, hess = _fd_grad_hess(lambda qq, kk=k: kin.tip_mm(qq)[:, kk], q, h=1e-4)
        assert np.allclose(jk.grad, grad, rtol=1e-6, atol=1e-4)
        assert np.allclose(jk.hess, hess, rtol=1e-4, atol=5e-2)


def test_metric_is_identity_plus_wrist_outer_products(kin: SaroaKinematics, scene) -> None:
    q = _valid_q(kin, scene, 10, 4)
    g = kin.metric_q(q)
    f, gg = kin.wrist_angle_jets(q)
    dq = np.random.default_rng(0).normal(size=(10, 3))
    # dq^T G dq = |dq|^2 + (grad f . dq)^2 + (grad g . dq)^2  (paper Eq. metric)
    lhs = np.einsum("ni,nij,nj->n", dq, g, dq)
    rhs = (dq**2).sum(1) + (f.grad * dq).sum(1) ** 2 + (gg.grad * dq).sum(1) ** 2
    assert np.allclose(lhs, rhs)
    assert np.all(np.linalg.eigvalsh(g) >= 1.0 - 1e-12)


def test_inverse_round_trip_and_pivot_error_zero(kin: SaroaKinematics, scene) -> None:
    tips = sample_valid_tips(kin, scene, 300, np.random.default_rng(5), margin_mm=0.0)
    res = kin.ik(tips)
    assert np.all(res.ok)
    tip_back, wrist, direction = kin.forward5(res.q5d_rad)
    assert np.allclose(tip_back, tips, atol=1e-8)
    assert np.allclose(kin.tip_mm(res.q5d_rad[:, :3]), tips, atol=1e-8)
    assert np.max(kin.pivot_error_mm(res.q5d_rad)) < 1e-8
    assert np.allclose(np.linalg.norm(direction, axis=1), 1.0)
    # the wrist is outside the body, on the far side of the port from the tip
    assert np.all(wrist[:, 2] > scene.port_mm[2])


def test_pivot_error_grows_with_wrist_deviation(kin: SaroaKinematics, scene) -> None:
    q = kin.ik(sample_valid_tips(kin, scene, 20, np.random.default_rng(6), 0.0)).q5d_rad
    bumped = q.copy()
    bumped[:, 4] += np.radians(1.0)
    _, wrist, _ = kin.forward5(q)
    lever = np.linalg.norm(scene.port_mm - wrist, axis=1)
    err = kin.pivot_error_mm(bumped)
    # a 1 deg pitch error moves the axis by lever * sin(1 deg) at the port
    assert np.allclose(err, lever * np.sin(np.radians(1.0)), rtol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    q1=st.floats(-2.5, 2.5),
    q2=st.floats(0.05, 1.5),
    q3=st.floats(-1.5, -0.05),
)
def test_wrist_inverse_is_exact_on_the_negative_branch(q1: float, q2: float, q3: float) -> None:
    robot = load_robot()
    kin = SaroaKinematics(
        robot, ArmSetup(port_mm_patient=(750, 0, -300), base_mm_patient=(0, 0, 0))
    )
    q = np.array([[q1, q2, q3]])
    back, ok = kin.q_from_wrist(kin.wrist_mm(q), Branch.NEGATIVE)
    assert ok[0]
    assert np.allclose(back, q, atol=1e-7)
    other, ok2 = kin.q_from_wrist(kin.wrist_mm(q), Branch.POSITIVE)
    assert ok2[0] and other[0, 2] > 0  # the mirrored elbow reaches the same wrist point
    assert np.allclose(kin.wrist_mm(other), kin.wrist_mm(q), atol=1e-6)


def test_unreachable_points_get_a_reason(bladder_kin: SaroaKinematics) -> None:
    res = bladder_kin.ik(
        np.array(
            [
                [750.0, 0.0, -250.0],  # above the port
                [750.0, 0.0, -305.0],  # 5 mm deep: below the minimum insertion
                [750.0, 0.0, -900.0],  # deeper than the forceps
                [705.0, -26.0, -330.0],  # the paper's start: wrist out of reach here
            ]
        )
    )
    assert list(res.status) == [
        IKStatus.ABOVE_PORT,
        IKStatus.TOO_SHALLOW,
        IKStatus.TOO_DEEP,
        IKStatus.WRIST_OUT_OF_REACH,
    ]
    assert np.all(np.isnan(res.q5d_rad))
    with pytest.raises(UnreachableError, match=r"tip \(705.0, -26.0, -330.0\) mm: wrist"):
        bladder_kin.ik_one(np.array([705.0, -26.0, -330.0]))


def test_joint_limit_violation_names_the_joint(bladder_kin: SaroaKinematics) -> None:
    msg = bladder_kin.limit_violation(np.radians([0, 95, -10, 0, 50]))
    assert msg == "q2 = 95.0 deg outside [0, 90] deg"
