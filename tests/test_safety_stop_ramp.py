"""The controlled-stop ramp: on the path, within the acceleration limits, monotone, at rest.

Property tests over the stop time on both scenes' real trajectories, an analytic cruise
case, the case where a constant deceleration is infeasible (a joint braking at its limit),
and the ramp streamed through check_setpoint and the monitor's gate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.interpolate import CubicHermiteSpline

from safety.checks import check_measured, check_setpoint
from safety.events import Check, Severity
from safety.monitor import Action, MonitorInputs, MonitorState, SafetyMonitor
from safety.stop_ramp import (
    ACCEL_MARGIN,
    RampStatus,
    StopRamp,
    controlled_stop,
    controlled_stop_ramp,
)
from tests.test_safety_common import (
    DT,
    LIMITS,
    FakeTrajectory,
    drive_status,
    measured,
    timed,
    world,
)

SCENES = ("bladder", "cholecystectomy")
PROPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _amax(name: str) -> np.ndarray:
    return np.asarray(world(name)[1].robot.qdd_max_rad_s2)


def _polyline_distance(path: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (5-D, rad) of each point to the polyline through ``path``'s samples."""
    a, b = path[:-1], path[1:]
    ab = b - a
    den = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    out = np.empty(points.shape[0])
    for i, p in enumerate(points):
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / den, 0.0, 1.0)
        out[i] = np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1))
    return out


def _check_ramp(traj: FakeTrajectory, ramp: StopRamp, t_now: float, amax: np.ndarray) -> None:
    assert ramp.ok, ramp.reason
    n = ramp.t_s.size
    # sampled at the control period from t_now
    np.testing.assert_allclose(ramp.t_s, t_now + DT * np.arange(n), atol=1e-12)
    # monotone progress along the path, inside the trajectory
    assert np.all(np.diff(ramp.tau_s) >= -1e-12)
    assert ramp.tau_s[0] == pytest.approx(t_now) and ramp.tau_s[-1] <= traj.t_s[-1] + 1e-12
    # on the path: the trajectory's own C1 interpolant at tau, and near its polyline
    ref = CubicHermiteSpline(traj.t_s, traj.q_rad, traj.qd_rad_s)
    np.testing.assert_allclose(ramp.q_rad, ref(ramp.tau_s), atol=1e-12)
    lo = max(0, int(np.searchsorted(traj.t_s, t_now)) - 2)
    hi = int(np.searchsorted(traj.t_s, ramp.tau_s[-1])) + 2
    assert _polyline_distance(traj.q_rad[lo:hi], ramp.q_rad).max() < 1e-5
    # starts at the trajectory's velocity, ends at rest
    np.testing.assert_allclose(ramp.qd_rad_s[0], ref(t_now, 1), atol=1e-12)
    assert np.all(ramp.qd_rad_s[-1] == 0.0)
    # accelerations within the limits, of the samples as streamed (the trajectory's setpoint
    # before t_now, the ramp, then held): what the drive sees. The ramp's own model (the
    # Hermite path's q'') may exceed a limit by interpolation error only where the
    # trajectory itself runs at that limit (the first periods of a stop at tau-dot ~ 1).
    assert np.all(np.abs(ramp.qdd_rad_s2) <= amax * 1.01)
    if n > 1:
        before = ref(max(t_now - DT, traj.t_s[0]))
        stream = np.vstack([before, ramp.q_rad, ramp.q_rad[-1]])
        fd = np.diff(stream, 2, axis=0) / DT**2
        assert np.all(np.abs(fd) <= amax * (1 + 1e-6)), np.abs(fd).max(axis=0) / amax
        last_step = np.abs(ramp.q_rad[-1] - ramp.q_rad[-2]) / DT
        assert np.all(last_step <= amax * DT * (1 + 1e-6))  # the final step is a crawl


@pytest.mark.parametrize("name", SCENES)
@PROPS
@given(frac=st.floats(0.0, 1.0))
def test_ramp_properties_anywhere_on_real_trajectories(name: str, frac: float) -> None:
    traj = timed(name)
    t_now = float(frac * traj.t_s[-1])
    ramp = controlled_stop(traj, t_now, _amax(name))
    _check_ramp(traj, ramp, t_now, _amax(name))
    if ramp.status is RampStatus.OK:
        # a stop, not a detour: it ends before the trajectory would have
        assert ramp.tau_s[-1] <= traj.t_s[-1]
        assert ramp.duration_s <= 1.0  # at most ~1 s from these speeds (0.3-0.5 s typical)


@pytest.mark.parametrize("name", SCENES)
def test_ramp_on_the_control_grid_of_a_real_trajectory(name: str) -> None:
    traj = timed(name)
    amax = _amax(name)
    for k in range(1, traj.t_s.size - 1, 97):
        _check_ramp(traj, controlled_stop(traj, float(traj.t_s[k]), amax), float(traj.t_s[k]), amax)


def test_constant_deceleration_from_cruise_is_the_analytic_one() -> None:
    v = np.array([0.2, -0.1, 0.05, 0.3, 0.0])  # rad/s, constant
    t = np.arange(0, 2001) * DT
    q = v * t[:, None]
    qd = np.tile(v, (t.size, 1))
    amax = np.full(5, 0.6)
    ramp = controlled_stop_ramp(t, q, qd, 1.0, amax, control_period_s=DT)
    assert ramp.status is RampStatus.OK and "constant path deceleration" in ramp.reason
    # beta = margin * a / |v| for the binding joint (q4), rounded to whole periods
    n = math.ceil(0.3 / (ACCEL_MARGIN * 0.6) / DT)
    assert ramp.t_s.size == n + 1
    assert ramp.beta_per_s == pytest.approx(1.0 / (n * DT))
    np.testing.assert_allclose(ramp.q_rad[-1], v * (1.0 + n * DT / 2), atol=1e-12)
    np.testing.assert_allclose(ramp.qdd_rad_s2[1:-1], np.tile(-v * ramp.beta_per_s, (n - 1, 1)))


def test_braking_at_the_limit_uses_the_largest_deceleration_per_period() -> None:
    # a joint decelerating at its limit: any constant beta > 0 adds to it at tau-dot = 1
    t = np.arange(0, 1001) * DT
    a = 0.6 * 0.99
    q4 = 0.3 * t - 0.5 * a * t**2
    qd4 = 0.3 - a * t
    q = np.zeros((t.size, 5))
    qd = np.zeros((t.size, 5))
    q[:, 3], qd[:, 3] = q4, qd4
    q[:, 0], qd[:, 0] = 0.1 * t, 0.1  # another joint cruising
    amax = np.full(5, 0.6)
    ramp = controlled_stop_ramp(t, q, qd, 0.2, amax, control_period_s=DT)
    assert ramp.status is RampStatus.OK and "largest deceleration" in ramp.reason
    traj = FakeTrajectory(t, q, qd, np.zeros_like(q))
    _check_ramp(traj, ramp, 0.2, amax)
    assert ramp.duration_s < 0.5  # q4 would need (0.3 - 0.2 a)/a = 0.3 s at the limit alone


@pytest.mark.parametrize("name", SCENES)
def test_at_rest_ends_give_one_sample(name: str) -> None:
    traj = timed(name)
    for t_now in (0.0, float(traj.t_s[-1])):
        ramp = controlled_stop(traj, t_now, _amax(name))
        assert ramp.status is RampStatus.AT_REST and ramp.t_s.size == 1
        assert ramp.duration_s == 0.0


def test_near_the_end_the_trajectory_itself_is_followed_to_rest() -> None:
    t = np.arange(0, 101) * DT
    # cruise then an abrupt (but limit-respecting) final stop the ramp cannot beat
    q = np.zeros((t.size, 5))
    qd = np.zeros((t.size, 5))
    v = 0.05
    q[:, 0] = v * t
    qd[:, 0] = v
    qd[-1, 0] = 0.0  # rest at the end: the Hermite path decelerates in the last period
    ramp = controlled_stop_ramp(t, q, qd, float(t[-3]), np.full(5, 1e-3), control_period_s=DT)
    assert ramp.status is RampStatus.TRAJECTORY_END
    assert ramp.tau_s[-1] == pytest.approx(t[-1]) and np.all(ramp.qd_rad_s[-1] == 0.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"t_now_s": -1.0}, "outside the trajectory"),
        ({"t_now_s": math.nan}, "outside the trajectory"),
        ({"qdd_max_rad_s2": np.zeros(5)}, "qdd_max_rad_s2"),
        ({"qdd_max_rad_s2": np.ones(4)}, "qdd_max_rad_s2"),
        ({"control_period_s": 0.0}, "control_period_s"),
        ({"accel_margin": 1.5}, "accel_margin"),
        ({"q_rad": np.full((3, 5), math.nan)}, "NaN"),
        ({"q_rad": np.zeros((3, 4))}, "shapes"),
        ({"t_s": np.array([0.0, 0.004, 0.004])}, "strictly increasing"),
    ],
)
def test_bad_input_is_a_status_not_an_exception(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {
        "t_s": np.array([0.0, 0.004, 0.008]),
        "q_rad": np.zeros((3, 5)),
        "qd_rad_s": np.zeros((3, 5)),
        "t_now_s": 0.004,
        "qdd_max_rad_s2": np.ones(5),
        "control_period_s": DT,
    }
    args.update(kwargs)
    ramp = controlled_stop_ramp(**args)  # type: ignore[arg-type]
    assert ramp.status is RampStatus.INVALID_INPUT and not ramp.ok
    assert message in ramp.reason and ramp.t_s.size == 0


def test_not_a_trajectory() -> None:
    ramp = controlled_stop(object(), 0.0, np.ones(5))
    assert ramp.status is RampStatus.INVALID_INPUT and "not a trajectory" in ramp.reason


@pytest.mark.parametrize("name", SCENES)
def test_streamed_ramp_passes_every_setpoint_check_and_the_gate(name: str) -> None:
    scene, kin = world(name)
    traj = timed(name)
    k = traj.t_s.size // 3
    monitor = SafetyMonitor(LIMITS, t_s=0.0)
    monitor.step(MonitorInputs(measured_events=[], at_rest=True), 0.0)
    assert monitor.reset(0.0).ok
    now = 0.0
    prev = traj.q_rad[k - 1]
    prev_qd = (traj.q_rad[k - 1] - traj.q_rad[k - 2]) / DT
    # a soft fault at trajectory time t_k: the controlled stop starts
    late = LIMITS.deadline_overrun_max_s * 1.5
    m_ev = check_measured(measured(prev), prev, drive_status(), kin, scene, LIMITS, now, late)
    assert [e.severity for e in m_ev] == [Severity.SOFT]
    q = traj.q_rad[k]
    s_ev = check_setpoint(q, prev, DT, kin, scene, LIMITS, now, prev_qd_rad_s=prev_qd)
    v = monitor.step(MonitorInputs(s_ev, q, m_ev), now)
    assert v.action is Action.CONTROLLED_STOP and v.entered and monitor.gate_setpoint(q)
    ramp = controlled_stop(traj, float(traj.t_s[k]), kin.robot.qdd_max_rad_s2)
    assert ramp.status is RampStatus.OK
    prev_qd = (q - prev) / DT
    prev = q
    for row in ramp.q_rad[1:]:
        now += DT
        s_ev = check_setpoint(row, prev, DT, kin, scene, LIMITS, now, prev_qd_rad_s=prev_qd)
        assert not [e for e in s_ev if e.check is not Check.TIP_SPEED], s_ev
        v = monitor.step(MonitorInputs(s_ev, row, [], at_rest=False), now)
        assert v.state is MonitorState.STOPPING and monitor.gate_setpoint(row)
        prev_qd = (row - prev) / DT
        prev = row
    v = monitor.step(MonitorInputs(measured_events=[], at_rest=True), now + DT)
    assert (v.action, v.state) == (Action.HOLD, MonitorState.HOLDING_FAULT)
