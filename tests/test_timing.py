"""Time parameterisation (planning/timing.py): limits hold on the samples, ends are tapered,
inputs that cannot be timed give a status and a reason.

Every limit is re-checked here independently of the module's own verification: joint rates
from the returned arrays, tip speed by differencing ``forward5`` of the returned positions.
"""

from __future__ import annotations

import json
import math
from functools import cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline, CubicSpline

from planning import timing
from planning.kinematics import SaroaKinematics
from planning.planner import make_planner
from planning.robot import RobotDescription, load_robot
from planning.scene import load_builtin_scene
from planning.timing import TimingStatus, Trajectory, time_parameterize

FloatArray = np.ndarray
JSON_KEYS = {
    "duration_s",
    "control_period_s",
    "t_s",
    "q_rad",
    "qd_rad_s",
    "qdd_rad_s2",
    "limit_ratios",
    "limits_used",
    "status",
    "reason",
}


@cache
def robot() -> RobotDescription:
    return load_robot()


@cache
def kin(scene: str = "bladder") -> SaroaKinematics:
    return SaroaKinematics(robot(), load_builtin_scene(scene).setup)


@pytest.fixture(scope="module")
def scene_paths() -> dict[str, FloatArray]:
    """The paper scenes' default joint-space plans, (M, 5) rad."""
    out = {}
    for name in ("bladder", "cholecystectomy"):
        scene = load_builtin_scene(name)
        res = make_planner("joint", kin(name), scene).plan(
            np.array(scene.spec.default_start_mm), np.array(scene.spec.default_goal_mm)
        )
        assert res.ok, res.reason
        out[name] = res.q_rad
    return out


def tip_speed_fd(k: SaroaKinematics, traj: Trajectory) -> FloatArray:
    """Tip speed between consecutive samples, mm/s (independent of the module's Jacobian)."""
    tip = k.forward5(traj.q_rad)[0]
    return np.asarray(np.linalg.norm(np.diff(tip, axis=0), axis=1) / traj.control_period_s)


def assert_within_limits(traj: Trajectory, k: SaroaKinematics, tol: float = 1e-6) -> None:
    """Every sampled limit, checked from the returned arrays alone."""
    assert traj.status == TimingStatus.SUCCESS, traj.reason
    n = traj.t_s.size
    assert traj.q_rad.shape == traj.qd_rad_s.shape == traj.qdd_rad_s2.shape == (n, 5)
    np.testing.assert_allclose(traj.t_s, np.arange(n) * traj.control_period_s, rtol=0, atol=1e-12)
    assert traj.t_s[-1] == traj.duration_s
    lim = traj.limits_used
    q_min = np.array([j.q_min_rad for j in lim])
    q_max = np.array([j.q_max_rad for j in lim])
    qd_max = np.array([j.qd_max_rad_s for j in lim])
    qdd_max = np.array([j.qdd_max_rad_s2 for j in lim])
    assert np.all(traj.q_rad >= q_min - 1e-9) and np.all(traj.q_rad <= q_max + 1e-9)
    assert np.all(np.abs(traj.qd_rad_s) <= qd_max * (1 + tol))
    assert np.all(np.abs(traj.qdd_rad_s2) <= qdd_max * (1 + tol))
    assert_jerk_limited(traj, tol)
    # chord speed between samples never exceeds the limit (it averages the true speed)
    assert np.all(tip_speed_fd(k, traj) <= traj.tip_speed_max_mm_s * (1 + 1e-4))
    assert traj.limit_ratios is not None
    r = traj.limit_ratios
    assert max(r.qd) <= 1 + tol and max(r.qdd) <= 1 + tol and r.tip_speed <= 1 + tol
    np.testing.assert_allclose(r.qd, np.max(np.abs(traj.qd_rad_s), axis=0) / qd_max)
    # the reported velocities are the derivative of the reported positions (a central
    # difference across an acceleration step of at most 2 qdd_max is off by T_c qdd_max / 2)
    dt = traj.control_period_s
    fd = (traj.q_rad[2:] - traj.q_rad[:-2]) / (2 * dt)
    assert np.all(np.abs(fd - traj.qd_rad_s[1:-1]) <= 0.5 * dt * qdd_max + 1e-9)
    # starts and ends at rest
    assert np.all(traj.qd_rad_s[0] == 0) and np.all(traj.qd_rad_s[-1] == 0)


def assert_jerk_limited(traj: Trajectory, tol: float = 1e-6) -> None:
    """The jerk at the control period, from the returned arrays alone: the planned
    accelerations' steps over T, and the positions' third differences over T^3 (each a mean
    of the continuous jerk over one or three periods), within ``qddd_max_rad_s3``."""
    jmax = np.array([j.qddd_max_rad_s3 for j in traj.limits_used])
    dt = traj.control_period_s
    if traj.t_s.size > 1:
        step = np.abs(np.diff(traj.qdd_rad_s2, axis=0)) / dt
        assert np.all(step <= jmax * (1 + tol)), np.max(step / jmax, axis=0)
    if traj.t_s.size > 3:
        third = np.abs(np.diff(traj.q_rad, 3, axis=0)) / dt**3
        assert np.all(third <= jmax * (1 + 1e-3)), np.max(third / jmax, axis=0)
    # at rest, with zero acceleration, at both ends: no acceleration step at start or stop
    assert np.all(traj.qdd_rad_s2[0] == 0) and np.all(traj.qdd_rad_s2[-1] == 0)
    assert traj.limit_ratios is not None
    assert max(traj.limit_ratios.qddd) <= 1 + tol


def assert_tapered(traj: Trajectory, fraction: float = 0.05) -> None:
    """|qdd| at the first and last samples is a small fraction of the limit."""
    qdd_max = np.array([j.qdd_max_rad_s2 for j in traj.limits_used])
    assert np.all(np.abs(traj.qdd_rad_s2[0]) <= fraction * qdd_max)
    assert np.all(np.abs(traj.qdd_rad_s2[-1]) <= fraction * qdd_max)


def smooth_path(ctrl: FloatArray, n: int = 200) -> FloatArray:
    """Clamped cubic B-spline through control points (k, 5), sampled at n points; it stays in
    the control points' convex hull (so inside any box that holds them)."""
    k = ctrl.shape[0]
    knots = np.concatenate([[0.0] * 3, np.linspace(0.0, 1.0, k - 2), [1.0] * 3])
    return np.asarray(BSpline(knots, ctrl, 3)(np.linspace(0.0, 1.0, n)))


# --------------------------------------------------------------------------- limits


def random_smooth_path(case: int, sweep: int = 20261225) -> tuple[FloatArray, float]:
    """Case ``case`` of the random sweep: a clamped B-spline through 4-7 control points
    spread 0.05-0.5 rad about a point in the middle of the joint ranges, and a tip-speed
    limit of 20, 60 mm/s or none. Drawn with numpy's PCG64 from ``case``: the same paths on
    every machine (hypothesis, derandomised, drew other examples on CI than here). ``sweep``:
    the seed of the sweep the case belongs to."""
    rng = np.random.default_rng([sweep, case])
    rob = robot()
    lo, hi = rob.q_min_rad, rob.q_max_rad
    n_ctrl = int(rng.integers(4, 8))
    spread = float(rng.uniform(0.05, 0.5))
    centre = lo + (hi - lo) * rng.uniform(0.3, 0.7, 5)
    ctrl = np.clip(centre + rng.uniform(-spread, spread, (n_ctrl, 5)), lo, hi)
    return smooth_path(ctrl), [20.0, 60.0, math.inf][case % 3]


def check_random_path(q: FloatArray, tip_speed: float) -> Trajectory:
    traj = time_parameterize(q, robot(), kin(), tip_speed_max_mm_s=tip_speed)
    assert_within_limits(traj, kin())
    assert_tapered(traj)
    np.testing.assert_array_equal(traj.q_rad[0], q[0])
    np.testing.assert_array_equal(traj.q_rad[-1], q[-1])
    # something binds (jerk counts: the profile is jerk-limited): close to time-optimal
    r = traj.limit_ratios
    assert r is not None
    assert max(*r.qd, *r.qdd, *r.qddd, r.tip_speed) > 0.9, r
    # the jerk limit costs a few per cent against TOPPRA alone, never a crawl (case 5 took
    # 270 s against 6.1 s: its path must stop at 58 %, see the next test)
    alone = time_parameterize(q, robot(), kin(), tip_speed_max_mm_s=tip_speed, jerk_limited=False)
    assert alone.ok, alone.reason
    assert traj.duration_s <= 1.25 * alone.duration_s, (traj.reason, alone.reason)
    return traj


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="known defect: a path with a sharp turn that TOPPRA passes at speed (no dip) is "
    "crawled through, probably because the LP bounds the jerk over a whole stage with the "
    "largest q''' of the spline's knots in it (246.6 s with a stop added there, 5610 s "
    "without, against "
    "TOPPRA's 46.2 s); a finer LP grid near such knots is the fix",
)
def test_a_sharp_turn_without_a_dip_is_timed_near_toppra() -> None:
    q, tip_speed = random_smooth_path(213, sweep=4242)  # of a 300-path sweep like the above
    assert tip_speed == 20.0
    check_random_path(q, tip_speed)


def test_a_path_that_must_stop_inside_is_timed_as_rest_to_rest_pieces() -> None:
    """Case 5 of the sweep turns so sharply at 58 % of its length that TOPPRA's speed falls to
    nothing at one gridpoint (sqrt(x) 7e-5 between 0.056 and 0.097): the jerk-limited law
    crawled there (270 s against TOPPRA's 6.1 s). It now stops there, at rest with zero
    acceleration, and starts again: the whole within every limit, in TOPPRA's time."""
    q, tip_speed = random_smooth_path(5)
    traj = check_random_path(q, tip_speed)
    assert_jerk_limited(traj)
    assert "2 rest-to-rest pieces" in traj.reason and "57.8%" in traj.reason, traj.reason
    assert traj.duration_s < 7.0, traj.reason
    # the stop: one sample at rest inside the trajectory, with zero acceleration
    speed = np.linalg.norm(traj.qd_rad_s, axis=1)
    rest = np.flatnonzero(speed[1:-1] == 0.0) + 1
    assert rest.size == 1, rest
    assert np.all(traj.qdd_rad_s2[rest[0]] == 0.0)
    assert 0.3 < traj.t_s[rest[0]] / traj.duration_s < 0.7


@pytest.mark.parametrize("case", range(12))
def test_limits_hold_on_random_smooth_paths(case: int) -> None:
    check_random_path(*random_smooth_path(case))


@pytest.mark.parametrize("name", ["bladder", "cholecystectomy"])
def test_scene_default_paths(scene_paths: dict[str, FloatArray], name: str) -> None:
    q = scene_paths[name]
    traj = time_parameterize(q, robot(), kin(name))
    assert_within_limits(traj, kin(name))
    assert_tapered(traj)
    assert traj.attempts == 1, traj.reason  # verification passes without back-off
    assert traj.limit_ratios is not None
    assert traj.limit_ratios.tip_speed > 0.95  # 20 mm/s binds on these moves
    tip = kin(name).forward5(q)[0]
    travel = float(np.sum(np.linalg.norm(np.diff(tip, axis=0), axis=1)))
    assert travel / 20.0 < traj.duration_s < 1.3 * travel / 20.0 + 1.0


def test_tip_samples_and_function_agree_with_kinematics(
    scene_paths: dict[str, FloatArray],
) -> None:
    q = scene_paths["cholecystectomy"]
    k = kin("cholecystectomy")
    a = time_parameterize(q, robot(), k)
    b = time_parameterize(q, robot(), k.forward5(q)[0])
    c = time_parameterize(q, robot(), lambda qq: k.forward5(qq)[0])
    assert a.ok and b.ok and c.ok
    assert abs(a.duration_s - b.duration_s) <= 0.01 * a.duration_s
    assert a.duration_s == c.duration_s
    assert_within_limits(b, k)


# --------------------------------------------------------------------------- scaling


def test_scaling_changes_duration(scene_paths: dict[str, FloatArray]) -> None:
    q = scene_paths["bladder"]
    k = kin()
    free = math.inf
    base = time_parameterize(q, robot(), k, tip_speed_max_mm_s=free)
    slow_v = time_parameterize(q, robot(), k, velocity_scaling=0.5, tip_speed_max_mm_s=free)
    slow_a = time_parameterize(q, robot(), k, acceleration_scaling=0.25, tip_speed_max_mm_s=free)
    for t in (base, slow_v, slow_a):
        assert_within_limits(t, k)
    assert slow_v.duration_s > 1.3 * base.duration_s
    assert slow_a.duration_s > 1.3 * base.duration_s
    np.testing.assert_allclose(
        [j.qd_max_rad_s for j in slow_v.limits_used], 0.5 * robot().qd_max_rad_s
    )
    np.testing.assert_allclose(
        [j.qdd_max_rad_s2 for j in slow_a.limits_used], 0.25 * robot().qdd_max_rad_s2
    )
    # velocity scaling also scales the tip-speed limit: a tip-bound move takes ~twice as long
    tip_bound = time_parameterize(q, robot(), k)
    tip_half = time_parameterize(q, robot(), k, velocity_scaling=0.5)
    assert tip_half.tip_speed_max_mm_s == pytest.approx(10.0)
    assert 1.8 < tip_half.duration_s / tip_bound.duration_s < 2.2


@pytest.mark.parametrize("name", ["velocity_scaling", "acceleration_scaling"])
@pytest.mark.parametrize("value", [0.0, -0.5, 1.01, math.nan, math.inf])
def test_bad_scaling_raises(scene_paths: dict[str, FloatArray], name: str, value: float) -> None:
    with pytest.raises(ValueError, match=rf"{name} = .* must be in \(0, 1\]"):
        time_parameterize(scene_paths["bladder"], robot(), kin(), **{name: value})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"control_period_s": 0.0}, "control_period_s"),
        ({"tip_speed_max_mm_s": -1.0}, "tip_speed_max_mm_s"),
        ({"gridpoints": 3}, "gridpoints"),
        ({"ramp_time_s": -0.1}, "ramp_time_s"),
    ],
)
def test_bad_parameters_raise(kwargs: dict[str, float], match: str) -> None:
    q = smooth_path(np.linspace(robot().q_min_rad + 0.3, robot().q_min_rad + 0.4, 4))
    with pytest.raises(ValueError, match=match):
        time_parameterize(q, robot(), kin(), **kwargs)  # type: ignore[arg-type]


def test_low_tip_speed_binds(scene_paths: dict[str, FloatArray]) -> None:
    q = scene_paths["cholecystectomy"]
    k = kin("cholecystectomy")
    normal = time_parameterize(q, robot(), k, tip_speed_max_mm_s=20.0)
    slow = time_parameterize(q, robot(), k, tip_speed_max_mm_s=5.0)
    assert_within_limits(slow, k)
    assert slow.duration_s > 3.5 * normal.duration_s
    assert slow.limit_ratios is not None
    assert 0.95 < slow.limit_ratios.tip_speed <= 1.0 + 1e-6
    assert np.max(tip_speed_fd(k, slow)) <= 5.0 * (1 + 1e-4)


def test_control_period_and_ends() -> None:
    q = smooth_path(np.linspace(robot().q_min_rad + 0.3, robot().q_min_rad + 0.5, 5))
    traj = time_parameterize(q, robot(), kin(), control_period_s=0.001)
    assert_within_limits(traj, kin())
    assert np.all(np.diff(traj.t_s) == pytest.approx(0.001))
    assert traj.duration_s == pytest.approx(0.001 * (traj.t_s.size - 1))


# --------------------------------------------------------------------------- tapering


def test_acceleration_ramps_at_both_ends(scene_paths: dict[str, FloatArray]) -> None:
    q = scene_paths["bladder"]
    k = kin()
    qdd_max = robot().qdd_max_rad_s2
    tapered = time_parameterize(q, robot(), k, tip_speed_max_mm_s=math.inf)
    abrupt = time_parameterize(
        q, robot(), k, tip_speed_max_mm_s=math.inf, ramp_time_s=0.0, jerk_limited=False
    )
    assert_tapered(tapered, fraction=0.03)
    # TOPPRA alone without its ramps starts with a step to (nearly) full acceleration
    assert np.max(np.abs(abrupt.qdd_rad_s2[0]) / qdd_max) > 0.5
    # the ramp climbs in small steps over the first ~0.3 s instead
    n = int(0.3 / tapered.control_period_s)
    for part in (tapered.qdd_rad_s2[: n + 1], tapered.qdd_rad_s2[-n - 1 :]):
        steps = np.abs(np.diff(part, axis=0)) / qdd_max
        assert np.max(steps) < 0.2
    first = np.max(np.abs(tapered.qdd_rad_s2[:n]) / qdd_max, axis=1)
    assert first[0] < 0.05 < first[-1]


# --------------------------------------------------------------------------- degenerate


def test_duplicate_waypoints_are_dropped(scene_paths: dict[str, FloatArray]) -> None:
    q = scene_paths["cholecystectomy"]
    k = kin("cholecystectomy")
    ref = time_parameterize(q, robot(), k)
    dup = np.repeat(q, 3, axis=0)
    dup[1::3] += 1e-12  # near-duplicates too
    traj = time_parameterize(dup, robot(), k)
    assert_within_limits(traj, k)
    assert abs(traj.duration_s - ref.duration_s) <= 2 * ref.control_period_s
    np.testing.assert_array_equal(traj.q_rad[-1], q[-1])


def test_identical_points_are_a_trivial_success() -> None:
    q = np.repeat(smooth_path(np.tile(robot().q_min_rad + 0.4, (4, 1)))[:1], 7, axis=0)
    traj = time_parameterize(q, robot(), kin())
    assert traj.status == TimingStatus.SUCCESS
    assert "zero-length" in traj.reason
    assert traj.t_s.tolist() == [0.0]
    assert traj.duration_s == 0.0
    np.testing.assert_array_equal(traj.q_rad, q[:1])
    assert not np.any(traj.qd_rad_s) and not np.any(traj.qdd_rad_s2)
    single = time_parameterize(q[:1], robot(), kin())
    assert single.ok and single.t_s.size == 1


def test_very_short_path() -> None:
    q0 = robot().q_min_rad + 0.4
    d = np.ones(5) / math.sqrt(5)
    tiny = q0 + np.linspace(0, 1, 10)[:, None] * 5e-7 * d
    traj = time_parameterize(tiny, robot(), kin())
    assert traj.status == TimingStatus.PATH_TOO_SHORT
    assert "1e-06" in traj.reason and traj.t_s.size == 0
    short = q0 + np.linspace(0, 1, 2)[:, None] * 1e-4 * d  # two points, 0.1 mrad
    traj = time_parameterize(short, robot(), kin())
    assert_within_limits(traj, kin())
    assert_tapered(traj)


# --------------------------------------------------------------------------- failures


def test_invalid_inputs_give_reasons(scene_paths: dict[str, FloatArray]) -> None:
    q = scene_paths["bladder"]
    k = kin()
    cases: list[tuple[object, str]] = []
    nan = q.copy()
    nan[7, 2] = np.nan
    cases.append((nan, "sample 7 has q3 = nan"))
    out = q.copy()
    out[:, 1] -= 0.6  # q2 below its 0 deg minimum
    cases.append((out, "q2"))
    cases.append((q[:, :3], "shape"))
    cases.append((np.zeros((0, 5)), "shape"))
    cases.append(([[1, 2], [3]], "numeric"))
    cases.append((corner_path(0.01), "not resolved"))
    for path, match in cases:
        traj = time_parameterize(path, robot(), k)  # type: ignore[arg-type]
        assert traj.status == TimingStatus.INVALID_INPUT, (match, traj.reason)
        assert match in traj.reason
        assert traj.t_s.size == 0 and traj.q_rad.shape == (0, 5)
        json.dumps(traj.to_json(), allow_nan=False)
    bad_tip = time_parameterize(q, robot(), k.forward5(q)[0][:-1])
    assert bad_tip.status == TimingStatus.INVALID_INPUT and "tip samples" in bad_tip.reason
    nan_tip = time_parameterize(q, robot(), lambda qq: np.full((len(qq), 3), np.nan))
    assert nan_tip.status == TimingStatus.INVALID_INPUT and "non-finite" in nan_tip.reason


def corner_path(step: float) -> FloatArray:
    """Two straight 0.2 rad legs meeting at a right angle, samples ``step`` rad apart."""
    rob = robot()
    c = 0.5 * (rob.q_min_rad + rob.q_max_rad)
    n = round(0.2 / step)
    s = np.linspace(0.0, 1.0, n + 1)
    leg1 = c + np.outer(s, [0.2, 0, 0, 0, 0])
    leg2 = leg1[-1] + np.outer(s[1:], [0, 0.2, 0, 0, 0])
    return np.vstack([leg1, leg2])


def test_densely_sampled_corner_is_timed() -> None:
    """A kink resolved by its samples (0.002 rad apart) is rounded within tolerance and timed."""
    traj = time_parameterize(corner_path(0.002), robot(), kin(), tip_speed_max_mm_s=math.inf)
    assert_within_limits(traj, kin())


def test_spline_leaving_the_joint_range_fails_verification() -> None:
    """Samples inside the limits, but q3 peaks between two samples above its 0 rad maximum."""
    rob = robot()
    s = np.linspace(0.0, 1.0, 41)
    q = np.tile(rob.q_min_rad + 0.5, (s.size, 1))
    q[:, 0] += 0.3 * s
    q3 = -((s - 0.4875) ** 2)  # the parabola's top lies midway between two samples
    q[:, 2] = q3 - q3.max()  # the highest samples touch the limit exactly
    traj = time_parameterize(q, rob, kin())
    assert traj.status == TimingStatus.VERIFY_FAILED
    assert "q3 position" in traj.reason and "limit" in traj.reason and "t = " in traj.reason
    assert traj.t_s.size == 0


def test_toppra_failure_backs_off_then_reports(
    monkeypatch: pytest.MonkeyPatch, scene_paths: dict[str, FloatArray]
) -> None:
    calls: list[int] = []

    def failing(*args: object) -> tuple[None, str]:
        calls.append(int(args[6]))  # type: ignore[call-overload]
        return None, "TOPPRA: Error: Instance is not controllable"

    monkeypatch.setattr(timing, "_solve", failing)
    traj = time_parameterize(scene_paths["bladder"], robot(), kin(), gridpoints=100)
    assert traj.status == TimingStatus.INFEASIBLE
    assert "not controllable" in traj.reason
    assert calls == [100, 200, 400]  # more gridpoints before giving up


def test_rate_violation_backs_off_then_reports(
    monkeypatch: pytest.MonkeyPatch, scene_paths: dict[str, FloatArray]
) -> None:
    """A verifier that always finds q4 too fast: limits are tightened, then a reason."""
    seen: list[float] = []
    real_solve = timing._solve

    def spy(*args: object) -> object:
        seen.append(float(np.asarray(args[3])[3]))  # q4 velocity limit given to TOPPRA
        return real_solve(*args)  # type: ignore[arg-type]

    real_verify = timing._verify

    def strict(*args: object) -> object:
        chk = real_verify(*args)  # type: ignore[arg-type]
        qd = np.array(chk.qd_ratio)
        qd[3] = 1.2
        return timing._Check(chk.ratios, qd, chk.qdd_ratio, "q4 velocity 9 rad/s exceeds", False)

    monkeypatch.setattr(timing, "_solve", spy)
    monkeypatch.setattr(timing, "_verify", strict)
    traj = time_parameterize(scene_paths["cholecystectomy"], robot(), kin(), max_attempts=3)
    assert traj.status == TimingStatus.VERIFY_FAILED
    assert "q4 velocity" in traj.reason and traj.attempts == 3
    assert seen[0] > seen[1] > seen[2]


# --------------------------------------------------------------------------- output


def test_json_has_exactly_the_keys(scene_paths: dict[str, FloatArray]) -> None:
    traj = time_parameterize(scene_paths["cholecystectomy"], robot(), kin("cholecystectomy"))
    out = traj.to_json()
    assert set(out) == JSON_KEYS
    text = json.dumps(out, allow_nan=False)
    back = json.loads(text)
    assert back["status"] == "success"
    assert len(back["t_s"]) == len(back["q_rad"]) == traj.t_s.size
    assert set(back["limit_ratios"]) == {"qd", "qdd", "qddd", "tip_speed"}
    assert len(back["limits_used"]) == 5
    for lim in back["limits_used"]:
        assert set(lim) == {
            "q_min_rad",
            "q_max_rad",
            "qd_max_rad_s",
            "qdd_max_rad_s2",
            "qddd_max_rad_s3",
        }
    assert back == timing.trajectory_json(traj)  # one builder for the CLI and the service
    with pytest.raises(ValueError):
        traj.q_rad[0, 0] = 1.0  # a value: arrays are read-only


# --------------------------------------------------------------------------- jerk (issue 11 §3)


@pytest.mark.parametrize("name", ["bladder", "cholecystectomy"])
@pytest.mark.parametrize("tip_speed", [20.0, math.inf])
def test_jerk_limit_holds_on_the_scene_paths(
    scene_paths: dict[str, FloatArray], name: str, tip_speed: float
) -> None:
    """TOPPRA alone jolts (up to 240 rad/s^3 on the bladder default); the jerk-limited
    timing keeps every joint within the robot's ``qddd_max_rad_s3`` at the control period."""
    traj = time_parameterize(scene_paths[name], robot(), kin(name), tip_speed_max_mm_s=tip_speed)
    assert_within_limits(traj, kin(name))
    np.testing.assert_allclose(
        [j.qddd_max_rad_s3 for j in traj.limits_used], robot().qddd_max_rad_s3
    )
    r = traj.limit_ratios
    assert r is not None and max(r.qddd) > 0.7  # the jerk limit binds somewhere: not merely slow


def independent_path_spline(q: FloatArray) -> CubicSpline:
    """The path the timing follows, rebuilt here from its definition (module docstring):
    duplicates dropped, the rest joined by a not-a-knot cubic spline over their chord length
    normalised to [0, 1]."""
    keep = [0]
    acc = 0.0
    seg = np.linalg.norm(np.diff(q, axis=0), axis=1)
    for i in range(1, q.shape[0]):
        acc += seg[i - 1]
        if acc > timing.DUPLICATE_TOL_RAD:
            keep.append(i)
            acc = 0.0
    keep[-1] = q.shape[0] - 1
    qk = q[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(qk, axis=0), axis=1))])
    return CubicSpline(s / s[-1], qk, bc_type="not-a-knot")


def path_parameters(spline: CubicSpline, q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """For each sample (K, 5), the nearest path parameter and the distance to the path (a
    dense table, then Gauss-Newton on |q(s) - q_k|^2)."""
    table = np.linspace(0.0, 1.0, 20001)
    pts = spline(table)
    d1, d2 = spline.derivative(), spline.derivative(2)
    from scipy.spatial import cKDTree

    s = table[cKDTree(pts).query(q)[1]]
    for _ in range(8):
        r = spline(s) - q
        g = np.einsum("ij,ij->i", r, d1(s))
        hss = np.einsum("ij,ij->i", d1(s), d1(s)) + np.einsum("ij,ij->i", r, d2(s))
        s = np.clip(s - g / np.maximum(hss, 1e-30), 0.0, 1.0)
    return s, np.linalg.norm(spline(s) - q, axis=1)


@settings(
    max_examples=8,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_ctrl=st.integers(4, 7),
    spread=st.floats(0.05, 0.5),
    tip_speed=st.sampled_from([20.0, math.inf]),
)
def test_the_timed_samples_lie_on_the_same_path(
    seed: int, n_ctrl: int, spread: float, tip_speed: float
) -> None:
    """Only the timing changes, never the path: every jerk-limited sample is a point of the
    path's spline (to 1e-9 rad), visited in order from its start to its end, the same curve
    TOPPRA alone follows. So pivot error and clearance are the path's own."""
    rob = robot()
    rng = np.random.default_rng(seed)
    lo, hi = rob.q_min_rad, rob.q_max_rad
    centre = lo + (hi - lo) * rng.uniform(0.3, 0.7, 5)
    q = smooth_path(np.clip(centre + rng.uniform(-spread, spread, (n_ctrl, 5)), lo, hi))
    spline = independent_path_spline(q)
    for jerk_limited in (True, False):
        traj = time_parameterize(
            q, rob, kin(), tip_speed_max_mm_s=tip_speed, jerk_limited=jerk_limited
        )
        assert traj.ok, traj.reason
        s, dist = path_parameters(spline, traj.q_rad)
        assert np.max(dist) < 1e-9, np.max(dist)
        assert s[0] == 0.0 and s[-1] == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.diff(s) >= -1e-12)  # forward along the path, never back
        if jerk_limited:
            assert_within_limits(traj, kin())


def test_a_c2_path_with_a_piecewise_constant_third_derivative() -> None:
    """The planner's smoothing gives a C2 path whose q''' steps at its few knots (here a
    natural cubic spline through four uneven knots, sampled densely): the jerk limit holds
    across the steps (the timing bounds q''' by its extremes over each stage)."""
    rob = robot()
    c = 0.5 * (rob.q_min_rad + rob.q_max_rad)
    knots = c + np.array(
        [
            [0.0] * 5,
            [0.25, 0.1, -0.2, 0.3, 0.2],
            [0.3, 0.35, -0.1, 0.1, 0.4],
            [0.6, 0.2, 0.2, -0.2, 0.3],
        ]
    )
    u = np.array([0.0, 0.15, 0.7, 1.0])
    path = CubicSpline(u, knots, bc_type="natural")
    third = path.derivative(3)(np.array([0.1, 0.4, 0.9]))
    assert np.all(np.max(np.abs(np.diff(third, axis=0)), axis=1) > 5.0)  # it steps at the knots
    q = path(np.linspace(0.0, 1.0, 300))
    for tip_speed in (20.0, math.inf):
        traj = time_parameterize(q, rob, kin(), tip_speed_max_mm_s=tip_speed)
        assert_within_limits(traj, kin())
        peer = time_parameterize(q, rob, kin(), tip_speed_max_mm_s=tip_speed, jerk_limited=False)
        assert peer.limit_ratios is not None and max(peer.limit_ratios.qddd) > 3.0  # TOPPRA jolts
        assert traj.duration_s <= 1.3 * peer.duration_s  # the duration cost stays moderate


def test_resume_and_realignment_are_jerk_limited(scene_paths: dict[str, FloatArray]) -> None:
    """planning.resume (the remainder of a paused move) and planning.realign (back onto the
    pivot) time through the same jerk-limited timing."""
    from planning.realign import plan_realignment
    from planning.resume import plan_resume

    rob, k = robot(), kin()
    traj = time_parameterize(scene_paths["bladder"], rob, k)
    mid = traj.t_s.size // 3
    plan = plan_resume(
        traj,
        float(traj.t_s[mid]),
        traj.q_rad[mid],
        rob,
        k,
        velocity_scaling=1.0,
        acceleration_scaling=1.0,
        tip_speed_max_mm_s=20.0,
    )
    assert plan.ok and plan.trajectory is not None, plan.reason
    assert_within_limits(plan.trajectory, k)
    q0 = np.asarray(k.ik_one(np.asarray(load_builtin_scene("bladder").spec.default_start_mm)))
    move = plan_realignment(q0 + np.array([0.01, -0.01, 0.01, 0.015, -0.01]), k, rob)
    assert move.ok and move.trajectory is not None, move.reason
    assert_within_limits(move.trajectory, k)
    # the realignment's quarter scaling scales the jerk limit with the acceleration limit
    np.testing.assert_allclose(
        [j.qddd_max_rad_s3 for j in move.trajectory.limits_used], 0.25 * rob.qddd_max_rad_s3
    )


@pytest.mark.parametrize("eps_rad", [1e-6, 1e-5, 1e-4, 4e-4])
def test_a_path_a_few_encoder_counts_long_is_timed(eps_rad: float) -> None:
    """A plan from a measured start a few counts off the goal: a path of microradians. TOPPRA
    answered "Instance is not controllable" for a 7.5e-6 rad one (the service's concurrent
    plans failed on it); now a septic smoothstep times it, within every limit, at rest with
    zero acceleration at both ends."""
    k = kin()
    goal = np.asarray(k.ik_one(np.array([795.0, 20.0, -365.0])))
    start = goal[:3] + np.array([eps_rad, -eps_rad, eps_rad])
    path = k.full_config(np.linspace(start, goal[:3], 2))
    traj = time_parameterize(path, robot(), k)
    assert traj.ok, traj.reason
    assert_within_limits(traj, k)
    np.testing.assert_allclose(traj.q_rad[0], path[0])
    np.testing.assert_allclose(traj.q_rad[-1], path[-1])
    assert np.all(traj.qd_rad_s[[0, -1]] == 0.0)
    assert float(np.max(np.abs(traj.qdd_rad_s2[0]))) < 1e-9
