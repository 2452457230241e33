"""Time parameterisation of a planned five-joint path: jerk-limited under TOPPRA, verified samples.

Pure: no clocks, no I/O, no printing. One entry point, :func:`time_parameterize`, turns the
dense path of a plan (``PlanResult.q_rad``, (M, 5) rad) into a :class:`Trajectory` sampled at
the control period, or into a non-success :class:`Trajectory` with a reason. It never returns
None; out-of-range *parameters* (scalings, period, tip speed, gridpoints) raise ``ValueError``
naming the quantity, the value and the limit, while bad *path data* gives
``TimingStatus.INVALID_INPUT``.

By default (``jerk_limited=True``) TOPPRA's time-optimal profile (below, without the end
ramps) is the upper bound and linearisation point of a jerk-limited profile that also keeps
the robot's ``qddd_max_rad_s3`` (:mod:`planning.jerk_timing`, README "Timing"); its samples
are verified for the jerk too (at the samples, acceleration steps over ``T``, position third
differences over ``T^3``) and a breach tightens that joint's jerk limit and retimes. The
path is the same: only its timing changes. A path that turns so sharply that TOPPRA's
speed falls to nothing at one gridpoint (a near-cusp) must stop there: it is timed as
rest-to-rest pieces joined at such stops (``_interior_stops``), since a C1 profile passing a
stop takes a time that grows like ``log(1 / speed)``. ``jerk_limited=False`` is TOPPRA alone,
as described below, a peer for comparison.

What is done, and why (FIELD-NOTES "TOPPRA 0.6.10"):

* **Path.** Samples closer than ``DUPLICATE_TOL_RAD`` (5-D Euclidean, along the path) to the
  last kept one are dropped; the last sample (the goal) is always kept. The rest get a
  ``not-a-knot`` cubic spline (C2) over their chord length normalised to ``sigma`` in [0, 1]
  (so TOPPRA's absolute tolerances, e.g. ``TINY = 1e-8`` on ``sigma-dot^2``, mean the same for
  a 1e-5 rad and a 2 rad path). TOPPRA never sees a polyline. The samples must resolve the
  path: a spline through every other sample must pass within ``path_tolerance_rad`` of the
  samples it skips (about 1e-6 rad on the planner's paths), else the path is kinked or too
  sparse for a faithful spline (the planner checked its samples, not our spline):
  ``INVALID_INPUT``.
* **Short paths.** Chord length exactly 0 (every sample the same point: start == goal) is a
  trivial ``SUCCESS``: one sample at ``t = 0`` at rest, ``duration_s = 0``. Any other length
  below ``min_length_rad`` (1e-6 rad, below encoder resolution) is ``PATH_TOO_SHORT`` with
  empty arrays: nothing worth moving, and TOPPRA is ill-conditioned there.
* **Constraints** (on ``x = sigma-dot^2``, ``u = sigma-ddot``):

  - joint acceleration, all five joints, scaled: custom ``LinearConstraint`` s in TOPPRA's
    canonical form imposed at both ends of each stage (toppra's ``Interpolation``
    discretisation), at its quarter points and at every spline knot inside it (``q''`` of a
    cubic spline is piecewise linear, extreme at the knots). Interpolation alone overshot by
    1-3 % between gridpoints on the bladder path at 100 stages;
  - joint velocity and tip speed, as an upper bound on ``x`` (a ``LinearConstraint`` returning
    only ``xbound``): ``x <= min_j (qd_max_j / |q_j'|)^2`` and ``x <= (v_tip / |dx/dsigma|)^2``,
    ``|dx/dt| = |dx/dsigma| sigma-dot``, ``dx/dsigma = J_tip(q) q'`` a central difference of the
    tip function along ``q'`` (or the derivative of a spline through given tip samples). Each
    gridpoint takes the bound's minimum over ``BOUND_SUBSAMPLES`` points of both adjacent
    stages; as ``x`` is linear on a stage, the bound then holds along it (the bladder path's
    ``|dx/dsigma|`` varies 20-fold; pointwise bounds overshot the tip speed by 14 %);
  - the end ramps (below).

* **Tapered ends.** TOPPRA has no jerk limit: its profile starts and stops with a step to full
  acceleration. Each end of the path gets a smooth ramp: the path speed is capped by a
  quintic smoothstep ``sigma-dot = v_c (10 tau^3 - 15 tau^4 + 6 tau^5)``, ``tau = t / T_r``,
  whose acceleration and jerk are 0 at rest and at ``v_c``. ``v_c`` is the largest speed the
  velocity-type bounds allow all along the ramp, ``T_r = max(ramp_time_s, 1.875 v_c / (0.8
  a_rest))`` keeps the peak path acceleration within 80 % of what the joint limits allow at
  rest; ramps that would overlap share the speed at which they meet. The ramps get
  ``RAMP_GRIDPOINTS`` equal-time stages; with piecewise-constant acceleration the first and last
  control periods carry about 3 % of the ramp's peak. What TOPPRA does between the ramps is
  time-optimal and not jerk-limited: where it switches between accelerating and braking, or
  reaches a velocity bound, the acceleration steps (up to the full span between the limits).
* **Parametrisation.** TOPPRA (seidel solver) gives ``sigma-dot`` at the gridpoints; between
  them we use the constant-acceleration model of ``ParametrizeConstAccel`` (evaluated here,
  vectorised), not the spline output that overshoots. The duration is rounded *up* to a whole
  number of control periods by a uniform time dilation (``qd`` scales by ``1/k``, ``qdd`` by
  ``1/k^2``, ``k >= 1``: limits keep holding), so the samples are exactly ``t = 0, T_c, ...,
  T`` and the last is the end of the path, at rest.
* **Infeasible.** When TOPPRA fails (its ``compute_trajectory`` would return None), we retry
  with 2x, then 4x the gridpoints; then ``INFEASIBLE`` with TOPPRA's return code.
* **Verification.** Every sample is checked against the *user-scaled* limits: positions
  (an overshoot of at most ``POSITION_CLIP_RAD`` between samples that touch a limit is clipped
  onto it), ``|qd|``, ``|qdd|``, tip speed (relative tolerance ``RATIO_TOL``).
  TOPPRA runs on limits ``SOLVER_MARGIN`` below those. If a sample still breaks a rate limit,
  that joint's limit (or the tip limit) is tightened by ``min(0.97, 0.99 / ratio)`` and TOPPRA
  rerun, ``max_attempts`` runs at most; then ``VERIFY_FAILED`` naming joint, value, limit and
  time. A position-limit breach cannot be cured by retiming and fails at once.

Performance (2-core development machine, shared with other jobs): the paper scenes' default
paths (about 300 and 75 samples; 10.1 and 9.9 s at the default 20 mm/s tip speed) take about
5.8 and 5.4 ms per call (median), 4.8 and 4.2 ms with the tip limit off (4.2 and 2.8 s); each
passes verification on its first TOPPRA run at the default 100 stages. Longer trajectories
cost more in sampling and verification (about 15 ms at 20-100 s). The one-off ``import
toppra`` takes about 1 s (it imports matplotlib); :func:`preload` does it ahead of time.
"""

from __future__ import annotations

import dataclasses
import enum
import itertools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from planning import jerk_timing
from planning.kinematics import SaroaKinematics
from planning.robot import JOINT_NAMES, RobotDescription

FloatArray = NDArray[np.float64]
TipFunction = Callable[[FloatArray], FloatArray]
TipSource = SaroaKinematics | TipFunction | ArrayLike

CONTROL_PERIOD_S = 0.004
"""Default control period, s (250 Hz, the CiA 402 cyclic-synchronous-position cycle)."""

TIP_SPEED_MAX_MM_S = 20.0
"""Default limit on the forceps tip speed inside the body, mm/s.

A project choice, not a standard's value. A holder arm repositions the instrument while the
surgeon watches the endoscope image; at 20 mm/s the paper scenes' default moves (about 190 mm
of tip travel) take about 10 s, slow enough to follow on screen and to stop: a 0.25 s human
reaction covers 5 mm, the order of the planner's 3 mm organ margin. It is an order of magnitude
below the 250 mm/s "reduced speed" of ISO 10218-1 for industrial robots near people, which
is no guide for an instrument inside a patient. Configurable per call
(``tip_speed_max_mm_s``); ``velocity_scaling`` scales it together with the joint velocities.
"""

DEFAULT_GRIDPOINTS = 100
"""Uniform TOPPRA stages along the path (the ramps add ``2 * RAMP_GRIDPOINTS``)."""
RAMP_GRIDPOINTS = 16
"""Stages per end ramp, equally spaced in the ramp's time (the first step is ~4 % of its peak)."""
RAMP_TIME_S = 0.3
"""Default shortest duration of the smooth start and stop ramps, s."""
RAMP_ACCEL_FRACTION = 0.8
"""A ramp's peak path acceleration is at most this fraction of what the limits allow at rest."""
STAGE_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)
"""Fractions of each stage where joint accelerations are imposed (plus the spline knots)."""
BOUND_SUBSAMPLES = 4
"""Points per stage at which the joint-velocity and tip-speed bounds are evaluated."""
_PEAK_OVER_MEAN = 1.875  # peak / mean acceleration of the quintic speed ramp
MIN_LENGTH_RAD = 1e-6
"""Paths shorter than this (5-D chord length, rad) but not zero are ``PATH_TOO_SHORT``."""
DUPLICATE_TOL_RAD = 1e-9
"""Consecutive samples closer than this are duplicates and dropped."""
SHORT_PATH_RAD = 1e-3
"""Paths shorter than this (5-D chord length, rad: about 0.5 mm at the tip) are timed with
one septic smoothstep in time (rest to rest, zero acceleration and jerk at both ends),
stretched until every limit holds, instead of TOPPRA, which is ill-conditioned on them (a
2e-6 rad path, a measured start a few encoder counts from the goal, was 'not controllable')."""
SHORT_PATH_MAX_TRIES = 40
PATH_TOLERANCE_RAD = 1e-3
"""Default resolution tolerance (see ``_resolution_error``), rad: about 0.5 mm at the tip."""
POSITION_TOL_RAD = 1e-9
"""Input samples may lie this far beyond a position limit (rounding), rad."""
POSITION_CLIP_RAD = 1e-6
"""Output positions this close beyond a limit (spline overshoot between samples that touch
the limit) are clipped onto it; farther is ``VERIFY_FAILED``, rad."""
RATIO_TOL = 1e-6
"""Relative tolerance on rate limits in verification (``ratio <= 1 + RATIO_TOL``)."""
SOLVER_MARGIN = 0.995
"""TOPPRA runs on the user-scaled rate limits times this (headroom between gridpoints)."""
MAX_ATTEMPTS = 6
JERK_SOLVER_MARGIN = 0.97
"""The jerk-limited profile is built for the jerk limits times this: its LP imposes them at
three points per stage, the verification at every control period."""
CRAWL_RATIO = 1.25
"""A jerk-limited timing longer than this times TOPPRA's own is taken for a crawl past a
near-stop, and a rest-to-rest stop is tried there (``_jerk_timed``)."""
STOP_ROUNDS = 3
"""Stops added that way, at most."""
STOP_DIP = 0.05
"""An interior gridpoint where TOPPRA's ``sqrt(x)`` is below this fraction of both
neighbours' is a stop the jerk-limited timing makes rest to rest (``_interior_stops``)."""

_FD_STEP = 1e-6  # central-difference step for the tip derivative (rad of q, or s of time)
_UNBOUNDED_X = 1e12  # "no bound" on sigma-dot^2 (the path parameter is normalised to [0, 1])


class TimingStatus(enum.Enum):
    """Outcome of a time-parameterisation request."""

    SUCCESS = "success"
    INVALID_INPUT = "invalid_input"
    PATH_TOO_SHORT = "path_too_short"
    INFEASIBLE = "infeasible"
    VERIFY_FAILED = "verify_failed"


@dataclass(frozen=True)
class JointLimits:
    """One joint's limits as used (after the velocity/acceleration scaling), rad units."""

    q_min_rad: float
    q_max_rad: float
    qd_max_rad_s: float
    qdd_max_rad_s2: float
    qddd_max_rad_s3: float

    def to_json(self) -> dict[str, float]:
        """The five limits by name."""
        return {
            "q_min_rad": self.q_min_rad,
            "q_max_rad": self.q_max_rad,
            "qd_max_rad_s": self.qd_max_rad_s,
            "qdd_max_rad_s2": self.qdd_max_rad_s2,
            "qddd_max_rad_s3": self.qddd_max_rad_s3,
        }


@dataclass(frozen=True)
class LimitRatios:
    """Worst sampled value over its limit (the *used*, scaled limit); <= 1 means within.

    ``qd`` and ``qdd``: per joint (5,), ``max |qd_j| / qd_max_j`` and ``max |qdd_j| /
    qdd_max_j``; ``qddd``: per joint, the largest jerk at the control period over
    ``qddd_max_j``: the steps of the sampled acceleration over ``T`` (what a drive sees), and
    for a jerk-limited trajectory also the jerk at the samples and the positions' third
    differences over ``T^3``; ``tip_speed``: ``max |dx/dt| / tip_speed_max_mm_s`` (after
    scaling).
    """

    qd: tuple[float, ...]
    qdd: tuple[float, ...]
    tip_speed: float
    qddd: tuple[float, ...] = (0.0,) * 5

    def to_json(self) -> dict[str, object]:
        """``{"qd": [5], "qdd": [5], "qddd": [5], "tip_speed": float}`` (a non-finite ratio
        becomes None)."""

        def fin(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "qd": [fin(v) for v in self.qd],
            "qdd": [fin(v) for v in self.qdd],
            "qddd": [fin(v) for v in self.qddd],
            "tip_speed": fin(self.tip_speed),
        }


def _empty(cols: int) -> FloatArray:
    return np.zeros((0, cols))


@dataclass(frozen=True)
class Trajectory:
    """A timed trajectory, or why there is none.

    On ``SUCCESS``: ``t_s`` (K,) s, ``t_s[k] = k * control_period_s``, ``t_s[-1] =
    duration_s``; ``q_rad`` (K, 5) rad, ``qd_rad_s`` (K, 5) rad/s, ``qdd_rad_s2`` (K, 5)
    rad/s^2 (the acceleration held over the following control period; the last row holds the
    final braking value, ``qd`` there is exactly 0). ``q_rad[0]`` and ``q_rad[-1]`` are the
    path's first and last samples exactly. Otherwise the arrays are empty (nothing to
    stream) and ``reason`` says why; ``limit_ratios`` then holds the last checked attempt's
    ratios when there was one.

    ``limits_used``: per joint, the position limits and the rate limits after
    ``velocity_scaling`` / ``acceleration_scaling``, which every sample satisfies.
    ``tip_speed_max_mm_s``: the tip-speed limit after ``velocity_scaling``, mm/s.
    ``attempts``: TOPPRA runs made (1 when nothing had to back off).
    """

    status: TimingStatus
    reason: str
    control_period_s: float
    limits_used: tuple[JointLimits, ...]
    tip_speed_max_mm_s: float
    t_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    q_rad: FloatArray = field(default_factory=lambda: _empty(5))
    qd_rad_s: FloatArray = field(default_factory=lambda: _empty(5))
    qdd_rad_s2: FloatArray = field(default_factory=lambda: _empty(5))
    duration_s: float = 0.0
    limit_ratios: LimitRatios | None = None
    attempts: int = 0

    def __post_init__(self) -> None:
        for arr in (self.t_s, self.q_rad, self.qd_rad_s, self.qdd_rad_s2):
            arr.setflags(write=False)  # a value: the arrays are ours and read-only

    @property
    def ok(self) -> bool:
        """True on success."""
        return self.status == TimingStatus.SUCCESS

    def to_json(self) -> dict[str, object]:
        """:func:`trajectory_json` of this trajectory."""
        return trajectory_json(self)


def trajectory_json(traj: Trajectory) -> dict[str, object]:
    """The ``trajectory`` object of ``saroa plan --json`` and of the service's plan reply.

    A JSON-ready dict (plain lists and floats, no NaN) with exactly the keys ``duration_s,
    control_period_s, t_s, q_rad, qd_rad_s, qdd_rad_s2, limit_ratios, limits_used, status,
    reason``: ``t_s`` (K,) s, ``q_rad`` / ``qd_rad_s`` / ``qdd_rad_s2`` (K, 5) lists,
    ``limit_ratios`` ``{"qd": [5], "qdd": [5], "qddd": [5], "tip_speed": float}`` or None,
    ``limits_used`` five ``{"q_min_rad", "q_max_rad", "qd_max_rad_s", "qdd_max_rad_s2",
    "qddd_max_rad_s3"}``. One builder, so the CLI and the service cannot drift apart.
    """
    return {
        "duration_s": float(traj.duration_s),
        "control_period_s": float(traj.control_period_s),
        "t_s": traj.t_s.tolist(),
        "q_rad": traj.q_rad.tolist(),
        "qd_rad_s": traj.qd_rad_s.tolist(),
        "qdd_rad_s2": traj.qdd_rad_s2.tolist(),
        "limit_ratios": None if traj.limit_ratios is None else traj.limit_ratios.to_json(),
        "limits_used": [lim.to_json() for lim in traj.limits_used],
        "status": traj.status.value,
        "reason": traj.reason,
    }


# --------------------------------------------------------------------------- toppra


def _toppra() -> Any:
    """Import toppra lazily (about 1 s, it imports matplotlib) and silence its logger."""
    import toppra

    logging.getLogger("toppra").setLevel(logging.ERROR)
    return toppra


def preload() -> None:
    """Import toppra now (e.g. at service start) so the first request does not pay ~1 s."""
    _toppra()


# --------------------------------------------------------------------------- validation


def _check_unit_interval(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and 0.0 < v <= 1.0):
        raise ValueError(f"{name} = {value!r} must be in (0, 1]")
    return v


def _check_range(name: str, value: float, lo: float, hi: float, unit: str) -> float:
    v = float(value)
    if not (lo < v <= hi) or math.isnan(v):
        raise ValueError(f"{name} = {value!r} {unit} must be in ({lo:g}, {hi:g}] {unit}")
    return v


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class _Path:
    """C2 cubic spline ``q(sigma)``, sigma in [0, 1]; toppra's geometric-path interface."""

    spline: CubicSpline
    d1: CubicSpline
    d2: CubicSpline
    d3: CubicSpline
    sigma: FloatArray  # knots (n,)
    q_first: FloatArray
    q_last: FloatArray

    @property
    def dof(self) -> int:
        return 5

    @property
    def path_interval(self) -> FloatArray:
        return np.array([0.0, 1.0])

    def __call__(self, ss: ArrayLike, order: int = 0) -> FloatArray:
        fn = (self.spline, self.d1, self.d2, self.d3)[order]
        return np.asarray(fn(ss), dtype=np.float64)


class _Tip:
    """Tip derivatives along the path: from a tip function, or from tip samples."""

    def __init__(self, fn: TipFunction | None, spline: CubicSpline | None) -> None:
        self.fn = fn
        self.d1 = None if spline is None else spline.derivative()

    def dx_dsigma(self, path: _Path, sigma: FloatArray) -> FloatArray:
        """``dx/dsigma`` (N, 3), mm per unit sigma."""
        if self.d1 is not None:
            return np.asarray(self.d1(sigma), dtype=np.float64)
        assert self.fn is not None
        return _directional(self.fn, path(sigma), path(sigma, 1))

    def speed(
        self, path: _Path, sigma: FloatArray, q: FloatArray, qd: FloatArray, sd: FloatArray
    ) -> FloatArray:
        """Tip speed (K,) mm/s at samples with joint velocities ``qd`` and ``sigma-dot``."""
        if self.d1 is not None:
            v = np.linalg.norm(np.asarray(self.d1(sigma)), axis=1) * sd
        else:
            assert self.fn is not None
            v = np.linalg.norm(_directional(self.fn, q, qd), axis=1)
        return np.asarray(v, dtype=np.float64)


def _directional(fn: TipFunction, q: FloatArray, v: FloatArray) -> FloatArray:
    """``J_tip(q) v`` (N, 3) by a central difference along ``v`` (N, 5)."""
    h = _FD_STEP
    both = np.asarray(fn(np.vstack([q + h * v, q - h * v])), dtype=np.float64)
    n = q.shape[0]
    return (both[:n] - both[n:]) / (2.0 * h)


class _SubPath(_Path):
    """The piece ``[a, b]`` of a path, reparametrised on [0, 1]: ``q_sub(u) = q(a + u (b -
    a))`` (its ``k``-th derivative scaled by ``(b - a)^k``); its knots are the parent's inside
    the piece. One rest-to-rest piece of a path that must stop inside (``_interior_stops``)."""

    def __init__(self, parent: _Path, a: float, b: float) -> None:
        inner = parent.sigma[(parent.sigma > a) & (parent.sigma < b)]
        knots = np.concatenate([[0.0], (inner - a) / (b - a), [1.0]])
        first = parent.q_first if a == 0.0 else parent(np.array([a]))[0]
        last = parent.q_last if b == 1.0 else parent(np.array([b]))[0]
        super().__init__(
            parent.spline, parent.d1, parent.d2, parent.d3, knots, first.copy(), last.copy()
        )
        self.parent, self.a, self.length = parent, a, b - a

    def __call__(self, ss: ArrayLike, order: int = 0) -> FloatArray:
        u = np.asarray(ss, dtype=np.float64)
        return self.parent(self.a + u * self.length, order) * self.length**order


class _SubTip(_Tip):
    """The tip model on a :class:`_SubPath` (tip samples' spline scaled like the path)."""

    def __init__(self, parent: _Tip, piece: _SubPath) -> None:
        self.fn, self.d1 = parent.fn, parent.d1
        self.a, self.length = piece.a, piece.length

    def dx_dsigma(self, path: _Path, sigma: FloatArray) -> FloatArray:
        if self.d1 is not None:
            return np.asarray(self.d1(self.a + sigma * self.length), dtype=np.float64) * self.length
        return super().dx_dsigma(path, sigma)

    def speed(
        self, path: _Path, sigma: FloatArray, q: FloatArray, qd: FloatArray, sd: FloatArray
    ) -> FloatArray:
        if self.d1 is not None:
            dx = np.linalg.norm(np.asarray(self.d1(self.a + sigma * self.length)), axis=1)
            return np.asarray(dx * self.length * sd, dtype=np.float64)
        return super().speed(path, sigma, q, qd, sd)


# --------------------------------------------------------------------------- profile


@dataclass(frozen=True)
class _Profile:
    """TOPPRA's answer: gridpoints ``sigma`` (N+1,), ``x = sigma-dot^2`` (N+1,)."""

    grid: FloatArray
    x: FloatArray


@dataclass(frozen=True)
class _Samples:
    t: FloatArray
    sigma: FloatArray
    sd: FloatArray
    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    tip_speed: FloatArray
    qddd: FloatArray  # jerk at the samples (jerk-limited), or the acceleration steps over T


def _smooth_vel(tau: FloatArray) -> FloatArray:
    """Quintic smoothstep ``10 tau^3 - 15 tau^4 + 6 tau^5``: the ramp's speed / cruise speed."""
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)


def _smooth_pos(tau: FloatArray) -> FloatArray:
    """Its integral normalised to 1 at ``tau = 1``: ``5 tau^4 - 6 tau^5 + 2 tau^6``."""
    return tau**4 * (5.0 - 6.0 * tau + 2.0 * tau * tau)


def _rate_bound(
    path: _Path, tip: _Tip, vel: FloatArray, tip_max: float, sig: FloatArray
) -> FloatArray:
    """Largest ``x = sigma-dot^2`` the joint-velocity and tip-speed limits allow at ``sig``."""
    d1 = np.abs(path(sig, 1))
    with np.errstate(divide="ignore"):
        xb = np.min((vel[None, :] / d1) ** 2, axis=1)
        if math.isfinite(tip_max):
            dx = np.linalg.norm(tip.dx_dsigma(path, sig), axis=1)
            xb = np.minimum(xb, (tip_max / dx) ** 2)
    return np.asarray(np.minimum(xb, _UNBOUNDED_X), dtype=np.float64)


def _interval_bound(
    path: _Path, tip: _Tip, vel: FloatArray, tip_max: float, grid: FloatArray
) -> FloatArray:
    """Conservative ``x`` bound per gridpoint (N+1,): the rate bound's minimum over
    ``BOUND_SUBSAMPLES`` points of both adjacent stages. With ``x`` linear in ``sigma`` on a
    stage (constant path acceleration), the bound then holds all along the stage."""
    frac = np.linspace(0.0, 1.0, BOUND_SUBSAMPLES + 1)
    pts = grid[:-1, None] + frac[None, :] * np.diff(grid)[:, None]
    b = _rate_bound(path, tip, vel, tip_max, pts.ravel()).reshape(pts.shape).min(axis=1)
    out = np.empty(grid.size)
    out[0], out[-1] = b[0], b[-1]
    out[1:-1] = np.minimum(b[:-1], b[1:])
    return out


def _end_accel(path: _Path, acc: FloatArray) -> tuple[float, float]:
    """Path acceleration the joint limits allow at rest at each end, ``min acc / |q'|``."""
    d = np.abs(path(np.array([0.0, 1.0]), 1))
    with np.errstate(divide="ignore"):
        a = np.min(acc[None, :] / d, axis=1)
    return float(min(a[0], _UNBOUNDED_X)), float(min(a[1], _UNBOUNDED_X))


@dataclass(frozen=True)
class _Ramp:
    """One end's smooth start (or stop): cruise speed ``v`` (sigma/s) reached over ``length``."""

    v: float
    length: float


def _ramp_length(v: float, a: float, ramp_time_s: float) -> float:
    """Path length of the quintic ramp to speed ``v`` with peak acceleration <= ``a``."""
    duration = max(ramp_time_s, _PEAK_OVER_MEAN * v / a)
    return 0.5 * v * duration


def _bisect(pred: Callable[[float], bool], hi: float) -> float:
    """Largest ``v`` in [0, hi] with ``pred(v)`` (pred monotone: true below, false above)."""
    if pred(hi):
        return hi
    lo = 0.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if pred(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _plan_ramps(
    path: _Path,
    tip: _Tip,
    vel: FloatArray,
    acc: FloatArray,
    tip_max: float,
    n_uniform: int,
    ramp_time_s: float,
) -> tuple[_Ramp, _Ramp]:
    """Cruise speeds and lengths of the start and stop ramps.

    Each ramp's cruise speed is the largest the velocity-type limits allow all along it (on a
    preliminary uniform grid); when the two would overlap, both aim at the common speed at
    which they meet (a bell-shaped speed profile on short paths).
    """
    pre = np.linspace(0.0, 1.0, BOUND_SUBSAMPLES * n_uniform + 1)
    xb = _rate_bound(path, tip, vel, tip_max, pre)
    a0, a1 = (RAMP_ACCEL_FRACTION * a for a in _end_accel(path, acc))
    pmin0 = np.minimum.accumulate(xb)  # min over [0, pre[i]]
    pmin1 = np.minimum.accumulate(xb[::-1])  # min over [1 - pre[i], 1]
    hi = math.sqrt(float(xb.max()))

    def fits(pmin: FloatArray, a: float) -> Callable[[float], bool]:
        def pred(v: float) -> bool:
            i = int(np.searchsorted(pre, _ramp_length(v, a, ramp_time_s)))
            return bool(v * v <= pmin[min(i, pre.size - 1)])

        return pred

    v0 = _bisect(fits(pmin0, a0), hi)
    v1 = _bisect(fits(pmin1, a1), hi)
    total = _ramp_length(v0, a0, ramp_time_s) + _ramp_length(v1, a1, ramp_time_s)
    if total > 1.0:
        w = _bisect(
            lambda v: _ramp_length(v, a0, ramp_time_s) + _ramp_length(v, a1, ramp_time_s) <= 1.0,
            max(v0, v1),
        )
        v0, v1 = min(v0, w), min(v1, w)
        if v0 == v1 == w:  # the ramps meet: close the gap bisection leaves between them
            r0 = _ramp_length(w, a0, ramp_time_s)
            return _Ramp(w, r0), _Ramp(w, 1.0 - r0)
    return (
        _Ramp(v0, _ramp_length(v0, a0, ramp_time_s)),
        _Ramp(v1, _ramp_length(v1, a1, ramp_time_s)),
    )


def _ramp_cap(ramp: _Ramp, dist: FloatArray) -> FloatArray:
    """The ramp's ``x`` at distance ``dist`` (N,) from its end of the path (inf beyond it)."""
    tau_tab = np.linspace(0.0, 1.0, 257)
    tau = np.interp(dist / ramp.length, _smooth_pos(tau_tab), tau_tab)
    return np.where(dist <= ramp.length, (ramp.v * _smooth_vel(tau)) ** 2, _UNBOUNDED_X)


def _grid_and_caps(
    n_uniform: int, start: _Ramp | None, stop: _Ramp | None
) -> tuple[FloatArray, FloatArray]:
    """Gridpoints (uniform, plus ``RAMP_GRIDPOINTS - 1`` equal-time points inside each
    ramp) and the ramps' cap on ``x`` at each (``_UNBOUNDED_X`` outside them, 0 at the ends)."""
    tau = np.arange(1, RAMP_GRIDPOINTS) / RAMP_GRIDPOINTS
    pts = [np.linspace(0.0, 1.0, n_uniform + 1)]
    if start is not None:
        pts.append(start.length * _smooth_pos(tau))
    if stop is not None:
        pts.append(1.0 - stop.length * _smooth_pos(tau))
    p = np.unique(np.clip(np.concatenate(pts), 0.0, 1.0))
    p = p[np.concatenate([[True], np.diff(p) > 1e-12])]
    p[0], p[-1] = 0.0, 1.0
    cap = np.full(p.size, _UNBOUNDED_X)
    if start is not None:
        cap = np.minimum(cap, _ramp_cap(start, p))
    if stop is not None:
        cap = np.minimum(cap, _ramp_cap(stop, 1.0 - p))
    cap[[0, -1]] = 0.0
    return p, cap


def _stage_points(grid: FloatArray, knots: FloatArray) -> FloatArray:
    """Fractions ``theta`` (N+1, P) of each stage where the acceleration limits are imposed:
    ``STAGE_FRACTIONS`` and every spline knot inside the stage (padded with 1)."""
    base = np.asarray(STAGE_FRACTIONS)
    n = grid.size
    lo = np.searchsorted(knots, grid[:-1], side="right")
    hi = np.searchsorted(knots, grid[1:], side="left")
    count = np.maximum(hi - lo, 0)
    kmax = int(count.max()) if count.size else 0
    theta = np.ones((n, base.size + kmax))
    theta[:, : base.size] = base
    if kmax:
        j = np.arange(kmax)
        kidx = np.minimum(lo[:, None] + j[None, :], knots.size - 1)
        inner = (knots[kidx] - grid[:-1, None]) / np.diff(grid)[:, None]
        theta[:-1, base.size :] = np.where(j[None, :] < count[:, None], inner, 1.0)
    theta[-1, :] = 0.0  # the last gridpoint has no stage after it
    return theta


AccelParams = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]


def _accel_params(path: _Path, grid: FloatArray, acc: FloatArray) -> list[AccelParams]:
    """Joint-acceleration constraints at several points of every stage (``_stage_points``).

    On stage i (constant ``u``, ``x(sigma) = x_i + 2 (sigma - sigma_i) u``) the joint
    acceleration at ``sigma_p = sigma_i + theta Delta_i`` is ``(q'(sigma_p) + 2 theta Delta_i
    q''(sigma_p)) u + q''(sigma_p) x_i``: linear in ``(u_i, x_i)``, TOPPRA's canonical form.
    ``theta = 0, 1`` is toppra's ``Interpolation`` scheme; the knots matter because ``q''`` of
    a cubic spline is piecewise linear with its extremes there. One ``(a, b, c, F, g)`` per
    point column: ``a, b, c`` (N+1, 5), ``F = [I; -I]`` (10, 5), ``g`` (10,). (Small separate
    constraints keep the seidel wrapper's ``a F^T`` products below OpenBLAS's threading
    threshold; its threads cost several ms when the cores are busy.)
    """
    theta = _stage_points(grid, path.sigma)
    n, npts = theta.shape
    delta = np.append(np.diff(grid), 0.0)
    span = theta * delta[:, None]
    sp = np.minimum(grid[:, None] + span, 1.0).ravel()
    d1 = path(sp, 1).reshape(n, npts, 5)
    d2 = path(sp, 2).reshape(n, npts, 5)
    a = d1 + 2.0 * span[:, :, None] * d2
    f = np.vstack([np.eye(5), -np.eye(5)])
    g = np.concatenate([acc, acc])
    zero = np.zeros((n, 5))
    return [
        (np.ascontiguousarray(a[:, p]), np.ascontiguousarray(d2[:, p]), zero, f, g)
        for p in range(npts)
    ]


def _solve(
    tp: Any,
    path: _Path,
    tip: _Tip,
    vel: FloatArray,
    acc: FloatArray,
    tip_max: float,
    n_uniform: int,
    ramp_time_s: float,
) -> tuple[_Profile | None, str]:
    """One TOPPRA run; ``(profile, "")`` or ``(None, why)``."""
    if ramp_time_s > 0:
        start, stop = _plan_ramps(path, tip, vel, acc, tip_max, n_uniform, ramp_time_s)
        grid, cap = _grid_and_caps(n_uniform, start, stop)
    else:
        grid, cap = _grid_and_caps(n_uniform, None, None)
    xmax = np.minimum(cap, _interval_bound(path, tip, vel, tip_max, grid))
    xbound = np.column_stack([np.zeros(grid.size), xmax])
    accel = _accel_params(path, grid, acc)
    con = tp.constraint
    base: Any = con.LinearConstraint

    class _XBound(base):  # type: ignore[misc]
        """Bounds on ``x = sigma-dot^2`` only: joint velocities, tip speed, ramps."""

        def __init__(self) -> None:
            super().__init__()
            self.dof = 5
            self._format_string = "    path-velocity bound\n"

        def compute_constraint_params(self, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
            del args, kwargs
            return None, None, None, None, None, None, xbound

    class _Accel(base):  # type: ignore[misc]
        """Joint accelerations at one point of every stage (see ``_accel_params``)."""

        def __init__(self, params: AccelParams) -> None:
            super().__init__()
            self.dof = 5
            self.identical = True
            self.discretization_type = con.DiscretizationType.Interpolation
            self._format_string = "    joint acceleration (sub-sampled stages)\n"
            self.params = params

        def compute_constraint_params(self, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
            del args, kwargs
            return (*self.params, None, None)

    algo = tp.algorithm.TOPPRA(
        [*(_Accel(p) for p in accel), _XBound()],
        path,
        gridpoints=grid,
        solver_wrapper="seidel",
        parametrizer="ParametrizeConstAccel",
    )
    try:
        _, sd, _ = algo.compute_parameterization(0.0, 0.0)
    except (ValueError, ArithmeticError) as exc:  # pragma: no cover - toppra internals
        return None, f"TOPPRA raised {type(exc).__name__}: {exc}"
    code = algo.problem_data.return_code
    if sd is None or not np.all(np.isfinite(sd)) or code.name != "Ok":
        return None, f"TOPPRA: {code.value} ({grid.size} gridpoints)"
    x = np.asarray(sd, dtype=np.float64) ** 2
    x[[0, -1]] = 0.0
    stall = x[:-1] + x[1:] <= 0.0
    if stall.any():
        i = int(np.flatnonzero(stall)[0])
        return None, f"TOPPRA stalls (zero path velocity) at {100.0 * grid[i]:.0f}% of the path"
    return _Profile(grid, x), ""


def _jerk_law(
    profile: _Profile,
    path: _Path,
    tip: _Tip,
    vel: FloatArray,
    acc: FloatArray,
    jerk: FloatArray,
    tip_max: float,
    period: float,
) -> tuple[jerk_timing.TimeLaw | None, str]:
    """The jerk-limited time law under TOPPRA's profile (:mod:`planning.jerk_timing`)."""
    grid, x = profile.grid, profile.x

    def x_toppra(sig: FloatArray) -> FloatArray:
        return np.asarray(np.interp(sig, grid, x), dtype=np.float64)  # x is linear per stage

    def x_upper(sig: FloatArray) -> FloatArray:
        return _rate_bound(path, tip, vel, tip_max, sig)

    lim = jerk_timing.Limits(vel, acc, jerk)
    jp, why = jerk_timing.jerk_profile(path, lim, x_upper, x_toppra)
    if jp is None:
        return None, why
    return jerk_timing.sample(jp, period), ""


def _interior_stops(profile: _Profile, path: _Path, acc: FloatArray) -> list[float]:
    """Where the path must come to rest inside: ``sigma`` of each near-cusp.

    TOPPRA's ``sqrt(x)`` falls linearly to almost nothing at one gridpoint there (the path
    turns so sharply that the acceleration limits leave no speed: seen on a random smooth
    path, ``sqrt(x)`` 0.056 and 0.097 either side of 7e-5, and 0.040 / 0.070 / 2e-4 with
    twice the gridpoints). The jerk-limited law cannot pass such a point well: its ``y`` is
    C1 and piecewise quadratic, so near a stop ``y ~ k (r - r0)^2`` and the time ``int dr /
    sqrt(y)`` grows like ``log(1 / y_min)`` (270 s for a path TOPPRA times in 6.1 s). A stop
    is rest to rest instead, with the end reparametrisation's exact zero speed and
    acceleration. A gridpoint counts when ``sqrt(x)`` there is below ``STOP_DIP`` of both
    neighbours'; the stop is the spline knot nearby (or the gridpoint) where the curvature
    term ``max_j |q_j''| / a_j`` is largest (``q''`` of a cubic spline is piecewise linear, so
    its extremes are at knots). Stops closer than two stages to an end or to each other
    merge."""
    g, sq = profile.grid, np.sqrt(profile.x)
    if g.size < 5:
        return []
    mid = sq[1:-1]
    dip = (mid < STOP_DIP * sq[:-2]) & (mid < STOP_DIP * sq[2:])
    stops: list[float] = []
    for i in np.flatnonzero(dip) + 1:
        stops = _add_stop(stops, _stop_near(path, acc, g, int(i)), g)
    return stops


def _stop_near(path: _Path, acc: FloatArray, grid: FloatArray, i: int) -> float:
    """The stop for a slow gridpoint ``grid[i]``: the point of ``[grid[i-1], grid[i+1]]``
    among the gridpoint and the spline's knots with the largest ``max_j |q_j''| / a_j``."""
    lo_s, hi_s = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    cand = np.concatenate([[grid[i]], path.sigma[(path.sigma > lo_s) & (path.sigma < hi_s)]])
    curv = np.max(np.abs(path(cand, 2)) / acc[None, :], axis=1)
    return float(cand[int(np.argmax(curv))])


def _add_stop(stops: list[float], s_stop: float, grid: FloatArray) -> list[float]:
    """``stops`` with ``s_stop`` added, sorted, unless it is within two stages of an end or
    of another stop."""
    gap = 2.0 * float(np.max(np.diff(grid)))
    if s_stop < gap or s_stop > 1.0 - gap or any(abs(s_stop - v) < gap for v in stops):
        return stops
    return sorted([*stops, s_stop])


def _profile_duration(profile: _Profile) -> float:
    """TOPPRA's own duration of its profile (constant path acceleration per stage), s."""
    sd = np.sqrt(profile.x)
    return float(np.sum(2.0 * np.diff(profile.grid) / np.maximum(sd[:-1] + sd[1:], 1e-300)))


def _jerk_timed(
    tp: Any,
    profile: _Profile,
    path: _Path,
    tip: _Tip,
    vel: FloatArray,
    acc: FloatArray,
    jerk: FloatArray,
    tip_max: float,
    n_grid: int,
    period: float,
) -> tuple[_Samples | None, str, list[float]]:
    """The jerk-limited samples, the reason there are none, and the interior stops used.

    First with the stops TOPPRA's profile shows (``_interior_stops``, often none). Where the
    result still takes more than ``CRAWL_RATIO`` times TOPPRA's own duration, the law crawls
    past a near-stop that TOPPRA's dip did not mark (seen: ``sqrt(x)`` at 12 % of its
    neighbours, 21.8 s against 3.0 s): a stop is added where the law is slowest against
    TOPPRA, and it is timed again, up to ``STOP_ROUNDS`` times; the fastest result is kept."""
    stops = _interior_stops(profile, path, acc)
    t_ref = _profile_duration(profile)
    best: tuple[_Samples, list[float]] | None = None
    why = ""
    for _ in range(STOP_ROUNDS + 1):
        smp, why = _jerk_pieces(
            tp, profile, stops, path, tip, vel, acc, jerk, tip_max, n_grid, period
        )
        if smp is None:
            break
        if best is None or smp.t[-1] < best[0].t[-1]:
            best = (smp, stops)
        if smp.t[-1] <= CRAWL_RATIO * t_ref:
            break
        # where the law is slowest against TOPPRA, away from the ends and the stops
        g = profile.grid
        ref = np.sqrt(np.interp(smp.sigma, g, profile.x))
        gap = 2.0 * float(np.max(np.diff(g)))
        away = (smp.sigma > gap) & (smp.sigma < 1.0 - gap)
        for v in stops:
            away &= np.abs(smp.sigma - v) > gap
        if not away.any():
            break
        rel = np.where(away, smp.sd / np.maximum(ref, 1e-300), np.inf)
        slow = float(smp.sigma[int(np.argmin(rel))])
        i = int(np.clip(np.searchsorted(g, slow), 1, g.size - 2))
        i = i if abs(g[i] - slow) <= abs(g[i - 1] - slow) else i - 1
        more = _add_stop(stops, _stop_near(path, acc, g, i), g)
        if more == stops:
            break
        stops = more
    if best is None:
        return None, why, stops
    return best[0], "", best[1]


def _jerk_pieces(
    tp: Any,
    profile: _Profile,
    stops: list[float],
    path: _Path,
    tip: _Tip,
    vel: FloatArray,
    acc: FloatArray,
    jerk: FloatArray,
    tip_max: float,
    n_grid: int,
    period: float,
) -> tuple[_Samples | None, str]:
    """The path timed as rest-to-rest pieces between ``stops`` (TOPPRA, then the jerk law,
    on each), joined end to start: at a junction both sides are at rest with zero
    acceleration, so the joined samples are continuous up to the acceleration and every
    piece is on the control period's grid (each piece lasts a whole number of periods)."""
    if not stops:  # one law over the whole path, under its TOPPRA profile
        law, why = _jerk_law(profile, path, tip, vel, acc, jerk, tip_max, period)
        return (None, why) if law is None else (_sample_jerk(law, path, tip), "")
    bounds = [0.0, *stops, 1.0]
    parts: list[_Samples] = []
    for a, b in itertools.pairwise(bounds):
        piece = _SubPath(path, a, b)
        ptip = _SubTip(tip, piece)
        prof, why = _solve(tp, piece, ptip, vel, acc, tip_max, n_grid, 0.0)
        if prof is None:
            return None, f"piece {100 * a:.0f}-{100 * b:.0f}% of the path: {why}"
        law, why = _jerk_law(prof, piece, ptip, vel, acc, jerk, tip_max, period)
        if law is None:
            return None, f"piece {100 * a:.0f}-{100 * b:.0f}% of the path: {why}"
        smp = _sample_jerk(law, piece, ptip)
        parts.append(
            dataclasses.replace(smp, sigma=a + smp.sigma * piece.length, sd=smp.sd * piece.length)
        )
    fields = [f.name for f in dataclasses.fields(_Samples)]
    joined: dict[str, list[FloatArray]] = {name: [] for name in fields}
    t0 = 0.0
    for k, part in enumerate(parts):
        skip = 0 if k == 0 else 1  # the junction sample is the previous piece's last
        for name in fields:
            v = getattr(part, name)
            joined[name].append((v + t0 if name == "t" else v)[skip:])
        t0 += float(part.t[-1])
    return _Samples(**{name: np.concatenate(v) for name, v in joined.items()}), ""


def _sample(profile: _Profile, path: _Path, tip: _Tip, period: float) -> _Samples:
    """Sample the constant-acceleration parametrisation at ``k * period``, dilated to fit."""
    g, x = profile.grid, profile.x
    sd_g = np.sqrt(x)
    ds = np.diff(g)
    u = (x[1:] - x[:-1]) / (2.0 * ds)
    tg = np.concatenate([[0.0], np.cumsum(2.0 * ds / (sd_g[:-1] + sd_g[1:]))])
    t_end = float(tg[-1])
    n_steps = max(1, math.ceil(t_end / period - 1e-9))
    k = n_steps * period / t_end  # >= 1: uniform slow-down to a whole number of periods
    t_out = np.asarray(np.arange(n_steps + 1) * period, dtype=np.float64)
    t = t_out / k
    idx = np.clip(np.searchsorted(tg, t, side="right") - 1, 0, g.size - 2)
    dt = t - tg[idx]
    ui = u[idx]
    sd = sd_g[idx] + ui * dt
    sigma = g[idx] + sd_g[idx] * dt + 0.5 * ui * dt * dt
    sigma[-1], sd[-1] = 1.0, 0.0
    sd = np.maximum(sd, 0.0)
    sigma = np.clip(sigma, 0.0, 1.0)
    q = path(sigma)
    q[0], q[-1] = path.q_first, path.q_last
    d1, d2 = path(sigma, 1), path(sigma, 2)
    qd = d1 * (sd / k)[:, None]
    qdd = (d2 * (sd * sd)[:, None] + d1 * ui[:, None]) / (k * k)
    qd[-1] = 0.0
    speed = tip.speed(path, sigma, q, qd, sd / k)
    steps = np.zeros_like(qdd)
    steps[:-1] = np.diff(qdd, axis=0) / period
    return _Samples(t_out, sigma, sd / k, q, qd, qdd, speed, steps)


def _sample_jerk(law: jerk_timing.TimeLaw, path: _Path, tip: _Tip) -> _Samples:
    """Positions and their derivatives along the path at the time law's samples (the
    third-order chain rule: jerk = q'(s) s_ddd + 3 q''(s) s_d s_dd + q_3(s) s_d^3)."""
    s, sd, sdd, sddd = law.sigma, law.sd, law.sdd, law.sddd
    q = path(s)
    q[0], q[-1] = path.q_first, path.q_last
    d1, d2, d3 = path(s, 1), path(s, 2), path(s, 3)
    qd = d1 * sd[:, None]
    qdd = d2 * (sd * sd)[:, None] + d1 * sdd[:, None]
    qddd = d3 * (sd**3)[:, None] + 3.0 * d2 * (sd * sdd)[:, None] + d1 * sddd[:, None]
    for arr in (qd, qdd):
        arr[[0, -1]] = 0.0  # phi' = phi'' = 0 at both ends: exactly at rest, no acceleration
    speed = tip.speed(path, s, q, qd, sd)
    return _Samples(law.t_s, s, sd, q, qd, qdd, speed, qddd)


@dataclass(frozen=True)
class _Check:
    ratios: LimitRatios
    qd_ratio: FloatArray
    qdd_ratio: FloatArray
    reason: str  # empty when every limit holds
    position: bool  # the breach is a position limit (retiming cannot help)
    qddd_ratio: FloatArray = field(default_factory=lambda: np.zeros(5))


def _jerk_measures(smp: _Samples, period: float, enforced: bool) -> FloatArray:
    """(K, 5) the jerk at the control period: the acceleration steps over ``T``; when the
    timing is jerk-limited also the jerk at the samples and the positions' third differences
    over ``T^3`` (each the largest of the three at its sample)."""
    steps = np.zeros_like(smp.qdd)
    if smp.qdd.shape[0] > 1:
        steps[1:] = np.diff(smp.qdd, axis=0) / period
    if not enforced:
        return np.abs(steps)
    third = np.zeros_like(smp.q)
    if smp.q.shape[0] > 3:
        third[2:-1] = np.diff(smp.q, 3, axis=0) / period**3
    return np.asarray(np.maximum(np.maximum(np.abs(steps), np.abs(third)), np.abs(smp.qddd)))


def _verify(
    smp: _Samples,
    lo: FloatArray,
    hi: FloatArray,
    vel: FloatArray,
    acc: FloatArray,
    tip_max: float,
    jerk: FloatArray,
    period: float,
    jerk_enforced: bool,
) -> _Check:
    qd_r = np.max(np.abs(smp.qd), axis=0) / vel
    qdd_r = np.max(np.abs(smp.qdd), axis=0) / acc
    jm = _jerk_measures(smp, period, jerk_enforced)
    qddd_r = np.max(jm, axis=0) / jerk
    tip_r = float(np.max(smp.tip_speed) / tip_max) if math.isfinite(tip_max) else 0.0
    if not math.isfinite(tip_r):  # pragma: no cover - the tip function was probed finite
        tip_r = math.inf
    ratios = LimitRatios(
        tuple(map(float, qd_r)), tuple(map(float, qdd_r)), tip_r, tuple(map(float, qddd_r))
    )
    out = (smp.q < lo) | (smp.q > hi)
    if out.any():
        k, j = np.argwhere(out)[0]
        v = smp.q[k, j]
        lim = lo[j] if v < lo[j] else hi[j]
        why = (
            f"{JOINT_NAMES[j]} position {v:.6f} rad ({np.degrees(v):.3f} deg) beyond its limit "
            f"{lim:.6f} rad ({np.degrees(lim):.1f} deg) at t = {smp.t[k]:.3f} s "
            "(the spline through the samples leaves the joint range)"
        )
        return _Check(ratios, qd_r, qdd_r, why, True, qddd_r)
    rates = [("velocity", smp.qd, vel, "rad/s"), ("acceleration", smp.qdd, acc, "rad/s^2")]
    if jerk_enforced:
        rates.append(("jerk", jm, jerk, "rad/s^3"))
    for name, arr, lim, unit in rates:
        r = np.abs(arr) / lim
        if r.max() > 1.0 + RATIO_TOL:
            k, j = np.unravel_index(int(np.argmax(r)), r.shape)
            why = (
                f"{JOINT_NAMES[j]} {name} {abs(arr[k, j]):.6f} {unit} exceeds its limit "
                f"{lim[j]:.6f} {unit} at t = {smp.t[k]:.3f} s"
            )
            return _Check(ratios, qd_r, qdd_r, why, False, qddd_r)
    if tip_r > 1.0 + RATIO_TOL:
        k = int(np.argmax(smp.tip_speed))
        why = (
            f"tip speed {smp.tip_speed[k]:.4f} mm/s exceeds its limit {tip_max:.4f} mm/s "
            f"at t = {smp.t[k]:.3f} s"
        )
        return _Check(ratios, qd_r, qdd_r, why, False, qddd_r)
    return _Check(ratios, qd_r, qdd_r, "", False, qddd_r)


def _septic(tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``s = 35 t^4 - 84 t^5 + 70 t^6 - 20 t^7`` and its first three derivatives in ``t``:
    rest to rest with zero acceleration and jerk at both ends."""
    t = tau
    s = t**4 * (35.0 - 84.0 * t + 70.0 * t**2 - 20.0 * t**3)
    d1 = t**3 * (140.0 - 420.0 * t + 420.0 * t**2 - 140.0 * t**3)
    d2 = t**2 * (420.0 - 1680.0 * t + 2100.0 * t**2 - 840.0 * t**3)
    d3 = t * (840.0 - 5040.0 * t + 8400.0 * t**2 - 4200.0 * t**3)
    return s, d1, d2, d3


def _time_short(
    path: _Path,
    tip: _Tip,
    lo: FloatArray,
    hi: FloatArray,
    vel: FloatArray,
    acc: FloatArray,
    tip_max: float,
    jerk: FloatArray,
    period: float,
) -> tuple[_Samples, _Check, int] | None:
    """A short path timed by one septic smoothstep in time, stretched (by whole periods,
    at least 1.2x per try) until :func:`_verify` passes; None if it never does."""
    probe = np.linspace(0.0, 1.0, 65)
    d1 = np.max(np.abs(path(probe, 1)), axis=0)
    d2 = np.max(np.abs(path(probe, 2)), axis=0)
    d3 = np.max(np.abs(path(probe, 3)), axis=0)
    # the smoothstep's peaks for T = 1: s' 2.1875, s'' 7.5132, s''' 52.5
    t_min = max(
        float(np.max(2.1875 * d1 / vel)),
        float(np.max(np.sqrt((7.5132 * d1 + 2.1875**2 * d2) / acc))),
        float(np.max(np.cbrt((52.5 * d1 + 3 * 2.1875 * 7.5132 * d2 + 2.1875**3 * d3) / jerk))),
        2.0 * period,
    )
    n = max(2, math.ceil(t_min / period - 1e-9))
    for tries in range(1, SHORT_PATH_MAX_TRIES + 1):
        t_end = n * period
        t_s = np.arange(n + 1, dtype=np.float64) * period
        sig, a1, a2, a3 = _septic(t_s / t_end)
        sig[-1] = 1.0
        law = jerk_timing.TimeLaw(t_s, sig, a1 / t_end, a2 / t_end**2, a3 / t_end**3)
        smp = _sample_jerk(law, path, tip)
        chk = _verify(smp, lo, hi, vel, acc, tip_max, jerk, period, True)
        if not chk.reason:
            return smp, chk, tries
        if chk.position:
            return None
        n = max(n + 1, math.ceil(n * 1.2))
    return None


def _resolution_error(sig: FloatArray, qk: FloatArray) -> tuple[float, int] | None:
    """How well the samples resolve the path: the largest distance (rad) from a sample to the
    spline through every other sample, and that sample's index; None below 5 samples.

    For a smooth, densely sampled path this is tiny (the interpolation error is O(h^4)) and
    bounds the error of the spline through all samples; at a kink or where samples are
    sparse it is of the order of the spline's departure from the true path."""
    n = qk.shape[0]
    if n < 5:
        return None
    even = np.arange(0, n, 2)
    if even[-1] != n - 1:
        even = np.append(even, n - 1)
    odd = np.setdiff1d(np.arange(n), even)
    coarse = CubicSpline(sig[even], qk[even], bc_type="not-a-knot")
    err = np.linalg.norm(coarse(sig[odd]) - qk[odd], axis=1)
    worst = int(np.argmax(err))
    return float(err[worst]), int(odd[worst])


# --------------------------------------------------------------------------- entry point


def time_parameterize(
    q5d_rad: ArrayLike,
    robot: RobotDescription,
    tip: TipSource,
    *,
    control_period_s: float = CONTROL_PERIOD_S,
    velocity_scaling: float = 1.0,
    acceleration_scaling: float = 1.0,
    tip_speed_max_mm_s: float = TIP_SPEED_MAX_MM_S,
    gridpoints: int = DEFAULT_GRIDPOINTS,
    ramp_time_s: float = RAMP_TIME_S,
    path_tolerance_rad: float = PATH_TOLERANCE_RAD,
    min_length_rad: float = MIN_LENGTH_RAD,
    max_attempts: int = MAX_ATTEMPTS,
    jerk_limited: bool = True,
) -> Trajectory:
    """Jerk-limited rest-to-rest timing of a dense five-joint path, verified at the samples.

    ``q5d_rad``: (M, 5) rad, the path's samples in order (``PlanResult.q_rad``: ``q1..q3``
    and the pivot's ``q4 = f, q5 = g``). ``robot``: limits (``q_min_rad`` ... (5,)).
    ``tip``: where the forceps tip is, for the tip-speed limit: a :class:`SaroaKinematics`
    (``forward5``), a function (N, 5) rad -> (N, 3) mm, or tip samples (M, 3) mm matching
    ``q5d_rad`` row for row (``PlanResult.tip_mm``).

    ``control_period_s`` in (0, 0.1] s; ``velocity_scaling`` and ``acceleration_scaling`` in
    (0, 1] scale the joint velocity (and the tip speed) and joint acceleration limits;
    ``tip_speed_max_mm_s`` > 0 mm/s (``math.inf`` disables it, see
    :data:`TIP_SPEED_MAX_MM_S`); ``gridpoints`` uniform TOPPRA stages in [10, 5000];
    ``ramp_time_s`` in [0, 2] s the shortest smooth start/stop ramp of TOPPRA alone (0: none,
    TOPPRA's steps); ``path_tolerance_rad`` > 0; ``min_length_rad`` >= 0; ``max_attempts``
    in [1, 20]. ``jerk_limited`` (the default): the robot's jerk limits
    (``qddd_max_rad_s3``, scaled by ``acceleration_scaling``) hold too, under TOPPRA's
    profile (:mod:`planning.jerk_timing`); False gives TOPPRA alone with its tapered ends, a
    peer for comparison whose jerk the safety preflight rejects.
    Raises ``ValueError`` for parameters out of range; every outcome for the path itself is a
    :class:`Trajectory` (see the module docstring for the statuses).
    """
    period = _check_range("control_period_s", control_period_s, 0.0, 0.1, "s")
    vs = _check_unit_interval("velocity_scaling", velocity_scaling)
    acs = _check_unit_interval("acceleration_scaling", acceleration_scaling)
    tip_lim = float(tip_speed_max_mm_s)
    if not tip_lim > 0.0:
        raise ValueError(f"tip_speed_max_mm_s = {tip_speed_max_mm_s!r} mm/s must be > 0 mm/s")
    if (
        isinstance(gridpoints, bool)
        or int(gridpoints) != gridpoints
        or not (10 <= gridpoints <= 5000)
    ):
        raise ValueError(f"gridpoints = {gridpoints!r} must be an integer in [10, 5000]")
    if not 0.0 <= float(ramp_time_s) <= 2.0:
        raise ValueError(f"ramp_time_s = {ramp_time_s!r} s must be in [0, 2] s")
    if not float(path_tolerance_rad) > 0.0:
        raise ValueError(f"path_tolerance_rad = {path_tolerance_rad!r} rad must be > 0 rad")
    if not float(min_length_rad) >= 0.0:
        raise ValueError(f"min_length_rad = {min_length_rad!r} rad must be >= 0 rad")
    if int(max_attempts) != max_attempts or not 1 <= max_attempts <= 20:
        raise ValueError(f"max_attempts = {max_attempts!r} must be an integer in [1, 20]")

    lo, hi = robot.q_min_rad, robot.q_max_rad
    vel = robot.qd_max_rad_s * vs
    acc = robot.qdd_max_rad_s2 * acs
    jerk = robot.qddd_max_rad_s3 * acs
    tip_max = tip_lim * vs
    limits = tuple(
        JointLimits(float(lo[j]), float(hi[j]), float(vel[j]), float(acc[j]), float(jerk[j]))
        for j in range(5)
    )

    def result(status: TimingStatus, reason: str, **kw: Any) -> Trajectory:
        return Trajectory(status, reason, period, limits, tip_max, **kw)

    # ---- the path samples
    try:
        q = np.array(q5d_rad, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        return result(TimingStatus.INVALID_INPUT, f"path is not a numeric array: {exc}")
    if q.ndim != 2 or q.shape[1] != 5 or q.shape[0] < 1:
        return result(
            TimingStatus.INVALID_INPUT, f"path must have shape (M >= 1, 5), got {q.shape}"
        )
    bad = ~np.isfinite(q)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        return result(
            TimingStatus.INVALID_INPUT, f"path sample {k} has {JOINT_NAMES[j]} = {q[k, j]}"
        )
    out = (q < lo - POSITION_TOL_RAD) | (q > hi + POSITION_TOL_RAD)
    if out.any():
        k, j = np.argwhere(out)[0]
        v = q[k, j]
        lim, side = (lo[j], "below its minimum") if v < lo[j] else (hi[j], "above its maximum")
        return result(
            TimingStatus.INVALID_INPUT,
            f"path sample {k}: {JOINT_NAMES[j]} = {v:.6f} rad ({np.degrees(v):.2f} deg) is "
            f"{side} {lim:.6f} rad ({np.degrees(lim):.1f} deg)",
        )

    # ---- the tip source
    tip_fn: TipFunction | None = None
    tip_samples: FloatArray | None = None
    if isinstance(tip, SaroaKinematics):
        kin = tip

        def _fk(qq: FloatArray) -> FloatArray:
            return kin.forward5(qq)[0]

        tip_fn = _fk
    elif callable(tip):
        tip_fn = tip
    else:
        try:
            tip_samples = np.array(tip, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            return result(TimingStatus.INVALID_INPUT, f"tip samples are not numeric: {exc}")
        if tip_samples.shape != (q.shape[0], 3):
            return result(
                TimingStatus.INVALID_INPUT,
                f"tip samples must have shape ({q.shape[0]}, 3) to match the path, "
                f"got {tip_samples.shape}",
            )
        if not np.all(np.isfinite(tip_samples)):
            k = int(np.flatnonzero(~np.all(np.isfinite(tip_samples), axis=1))[0])
            return result(TimingStatus.INVALID_INPUT, f"tip sample {k} is not finite")

    # ---- length, duplicates
    seg = np.linalg.norm(np.diff(q, axis=0), axis=1)
    length = float(seg.sum())
    if length == 0.0:
        return result(
            TimingStatus.SUCCESS,
            "zero-length path (start == goal): one sample at rest",
            t_s=np.zeros(1),
            q_rad=q[:1].copy(),
            qd_rad_s=np.zeros((1, 5)),
            qdd_rad_s2=np.zeros((1, 5)),
            duration_s=0.0,
            limit_ratios=LimitRatios((0.0,) * 5, (0.0,) * 5, 0.0, (0.0,) * 5),
        )
    if length < min_length_rad:
        return result(
            TimingStatus.PATH_TOO_SHORT,
            f"path length {length:.3g} rad is below {min_length_rad:.3g} rad: nothing to "
            "time (the arm is at its goal to within that)",
        )
    keep = [0]
    acc_len = 0.0
    for i in range(1, q.shape[0]):
        acc_len += seg[i - 1]
        if acc_len > DUPLICATE_TOL_RAD:
            keep.append(i)
            acc_len = 0.0
    if keep[-1] != q.shape[0] - 1:
        keep[-1] = q.shape[0] - 1  # the last sample is the goal: it replaces its near twin
    if len(keep) < 2:  # pragma: no cover - length >= min_length rules this out
        keep = [0, q.shape[0] - 1]
    qk = q[keep]
    chord = np.linalg.norm(np.diff(qk, axis=0), axis=1)
    sig = np.concatenate([[0.0], np.cumsum(chord)])
    sig /= sig[-1]
    sig[-1] = 1.0
    spline = CubicSpline(sig, qk, bc_type="not-a-knot")
    path = _Path(
        spline,
        spline.derivative(),
        spline.derivative(2),
        spline.derivative(3),
        sig,
        q[0].copy(),
        q[-1].copy(),
    )
    resolved = _resolution_error(sig, qk)
    if resolved is not None and resolved[0] > path_tolerance_rad:
        err, i = resolved
        return result(
            TimingStatus.INVALID_INPUT,
            f"path not resolved by its samples: a spline through every other sample misses "
            f"sample {keep[i]} by {err:.3g} rad (tolerance {path_tolerance_rad:.3g} rad); the "
            "path has a kink or is too sparse, sample it more densely",
        )
    if tip_fn is not None:
        probe = np.asarray(tip_fn(qk), dtype=np.float64)
        if probe.shape != (qk.shape[0], 3) or not np.all(np.isfinite(probe)):
            return result(
                TimingStatus.INVALID_INPUT,
                f"the tip function must map (N, 5) rad to finite (N, 3) mm; on the path it "
                f"gave shape {probe.shape}"
                + ("" if np.all(np.isfinite(probe)) else " with non-finite values"),
            )
    tip_model = _Tip(tip_fn, None if tip_samples is None else CubicSpline(sig, tip_samples[keep]))

    if length < SHORT_PATH_RAD:
        short = _time_short(path, tip_model, lo, hi, vel, acc, tip_max, jerk, period)
        if short is not None:
            smp, chk, tries = short
            return result(
                TimingStatus.SUCCESS,
                f"timed: {smp.t[-1]:.3f} s, {smp.t.size} samples, a septic smoothstep over "
                f"the {length:.2e} rad path (shorter than {SHORT_PATH_RAD:g} rad), {tries} "
                "stretch(es)",
                t_s=smp.t,
                q_rad=smp.q,
                qd_rad_s=smp.qd,
                qdd_rad_s2=smp.qdd,
                duration_s=float(smp.t[-1]),
                limit_ratios=chk.ratios,
                attempts=1,
            )

    # ---- TOPPRA with back-off, verified at the control period
    tp = _toppra()
    vel_i, acc_i, tip_i = vel * SOLVER_MARGIN, acc * SOLVER_MARGIN, tip_max * SOLVER_MARGIN
    jerk_i = jerk * JERK_SOLVER_MARGIN
    n_grid = int(gridpoints)
    grid_tries = 0
    last_ratios: LimitRatios | None = None
    why = ""
    ramps = 0.0 if jerk_limited else float(ramp_time_s)  # TOPPRA bounds the jerk-limited one
    for attempt in range(1, int(max_attempts) + 1):
        profile, why = _solve(tp, path, tip_model, vel_i, acc_i, tip_i, n_grid, ramps)
        if profile is None:
            if grid_tries < 2 and attempt < max_attempts:
                grid_tries += 1
                n_grid = min(2 * n_grid, 5000)
                continue
            return result(
                TimingStatus.INFEASIBLE,
                f"no time parameterisation: {why}",
                limit_ratios=last_ratios,
                attempts=attempt,
            )
        if jerk_limited:
            timed, why, stops = _jerk_timed(
                tp, profile, path, tip_model, vel_i, acc_i, jerk_i, tip_i, n_grid, period
            )
            if timed is None:
                return result(
                    TimingStatus.INFEASIBLE,
                    f"no jerk-limited time parameterisation: {why}",
                    limit_ratios=last_ratios,
                    attempts=attempt,
                )
            smp = timed
            how = f"jerk-limited under TOPPRA's {profile.grid.size}-gridpoint profile"
            if stops:
                at = ", ".join(f"{100 * v:.1f}%" for v in stops)
                how = (
                    f"jerk-limited in {len(stops) + 1} rest-to-rest pieces (the path must "
                    f"stop at {at} of its length, where it turns too sharply to pass)"
                )
        else:
            smp = _sample(profile, path, tip_model, period)
            how = f"TOPPRA alone, {profile.grid.size} gridpoints"
        clipped = np.clip(smp.q, lo, hi)
        if np.max(np.abs(clipped - smp.q)) <= POSITION_CLIP_RAD:
            smp = dataclasses.replace(smp, q=clipped)
        chk = _verify(smp, lo, hi, vel, acc, tip_max, jerk, period, jerk_limited)
        last_ratios = chk.ratios
        if not chk.reason:
            return result(
                TimingStatus.SUCCESS,
                f"timed: {smp.t[-1]:.3f} s, {smp.t.size} samples, {how}, {attempt} attempt(s)",
                t_s=smp.t,
                q_rad=smp.q,
                qd_rad_s=smp.qd,
                qdd_rad_s2=smp.qdd,
                duration_s=float(smp.t[-1]),
                limit_ratios=chk.ratios,
                attempts=attempt,
            )
        why = chk.reason
        if chk.position:
            break
        # targeted back-off: tighten what broke
        over_v = chk.qd_ratio > 1.0 + RATIO_TOL
        over_a = chk.qdd_ratio > 1.0 + RATIO_TOL
        vel_i = np.where(
            over_v, vel_i * np.minimum(0.97, 0.99 / np.maximum(chk.qd_ratio, 1e-12)), vel_i
        )
        acc_i = np.where(
            over_a, acc_i * np.minimum(0.97, 0.99 / np.maximum(chk.qdd_ratio, 1e-12)), acc_i
        )
        if jerk_limited:
            over_j = chk.qddd_ratio > 1.0 + RATIO_TOL
            jerk_i = np.where(
                over_j, jerk_i * np.minimum(0.97, 0.99 / np.maximum(chk.qddd_ratio, 1e-12)), jerk_i
            )
        if chk.ratios.tip_speed > 1.0 + RATIO_TOL:
            tip_i *= min(0.97, 0.99 / chk.ratios.tip_speed)
    return result(
        TimingStatus.VERIFY_FAILED,
        f"sampled trajectory breaks a limit: {why}",
        limit_ratios=last_ratios,
        attempts=attempt,
    )
