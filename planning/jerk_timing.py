"""Jerk-limited time scaling of a geometric path under TOPPRA's velocity profile.

Pure: arrays and functions in, a :class:`JerkProfile` (or the reason there is none) out; no
clocks, no I/O. :mod:`planning.timing` calls it after TOPPRA and samples, verifies and backs
off as for the other limits.

The problem. A path ``q(sigma)``, ``sigma`` in [0, 1] (a C2 cubic spline: ``q'''`` piecewise
constant), is to be timed rest to rest with joint velocity, acceleration and jerk limits and a
tip-speed limit. The joint jerk is the third-order chain rule
``q''' = q'(s) s''' + 3 q''(s) s' s'' + q'''(s) s'^3``: not linear in TOPPRA's variables, and a
jerk-limited start from rest is singular in ``sigma`` (``sigma-dot^2 ~ sigma^(4/3)``).

The method.

1. **End reparametrisation.** ``sigma = phi(r)``, ``r`` in [0, 1], with ``phi' = phi'' = 0`` at
   both ends (a cubic-smoothstep blend of width :data:`BLEND` in ``r``, linear between; C2,
   ``phi'''`` piecewise continuous). On the composite path ``q~(r) = q(phi(r))``
   (``q~' = q' phi'``, ``q~'' = q'' phi'^2 + q' phi''``, ``q~''' = q''' phi'^3 + 3 q'' phi'
   phi'' + q' phi'''``, all bounded) the joints are at rest with zero acceleration at the ends
   whatever ``r-dot`` is, so ``y = r-dot^2`` is positive everywhere, the start is a constant
   jerk ``q' phi''' r-dot^3`` and no singularity remains. The path is the same set of points.
2. **Profile.** ``y(r)`` is C1 and piecewise quadratic on a grid of stages (refined at the
   ends): per node the values ``y_i`` and ``v_i = r-ddot = y'/2``, ``v`` linear on a stage,
   ``y_{i+1} = y_i + h_i (v_i + v_{i+1})``. Then ``r-dddot = sqrt(y) v'`` and, at a point of a
   stage, the joint velocity ``q~' sqrt(y)``, acceleration ``q~'' y + q~' v`` and jerk
   ``sqrt(y) (q~''' y + 3 q~'' v + q~' v')`` are known in closed form.
3. **Linear programme.** Velocity and tip speed bound ``y`` from above, acceleration is linear
   in ``(y, v)``; the jerk is linear once ``sqrt(y)`` is bounded: with ``y <= y_ref``,
   ``|q~''' y + 3 q~'' v + q~' v'| <= j_max / sqrt(y_ref)`` implies the true limit (a sound
   inner approximation). ``y_ref`` is TOPPRA's profile (mapped to ``r``; no profile is faster
   than the time-optimal one under velocity and acceleration limits alone, so that bound
   costs nothing) capped by the pure-jerk bound ``(j_max / |q~'''|)^(2/3)``; a second pass
   re-linearises at ``TRUST`` times the first solution and keeps the faster. The objective is
   the duration ``int dr / sqrt(y)`` linearised at the reference. Each constraint is imposed at
   the start, middle and end of every stage, for the jerk with ``q'''`` taken at both extremes
   of its values over the stage (it jumps at the spline's knots, and the jerk is linear in
   it). Rows are generated lazily: the LP starts with the rows near-active at a guess and adds
   the violated ones until none is (HiGHS dual simplex, scipy).
4. **Sampling** (:func:`sample`): stage times by Gauss-Legendre quadrature of ``1 / sqrt(y)``,
   ``r(t)`` by Newton's method on the same quadrature (to ~1e-13 in ``r``: the positions'
   third differences over ``T^3`` stay meaningful), then the chain rule in closed form.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.optimize import linprog

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]

BLEND = 0.05
"""Width in ``r`` of each end's blend of ``phi`` (``phi' = 0`` at the ends, linear between)."""
MID_STAGES = 60
"""Uniform stages between the refined ends."""
END_STAGES = 16
"""Stages over ``[0, 2 BLEND]`` (and its mirror): the blend and as much again."""
PASSES = 2
"""LP passes: the sound first pass under TOPPRA's profile, then one re-linearisation."""
TRUST = 2.0
"""The second pass lets ``y = r-dot^2`` grow to this factor of the first pass's solution."""
Y_FLOOR = 1e-12
"""Lower bound on ``y`` at every constraint point (``r-dot >= 1e-6``/s): no stall."""
_UNBOUNDED = 1e12
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_THETA = np.array([0.0, 0.25, 0.5, 0.75, 1.0])  # constraint points per stage
_SIDE = 1e-12  # offset into the stage at its ends (one-sided q''' and phi''')
_ROWGEN_ROUNDS = 6


class PathLike(Protocol):
    """The path: ``path(sigma, order)`` (N,) -> (N, 5) for order 0..3, and its knots."""

    @property
    def sigma(self) -> FloatArray: ...

    def __call__(self, ss: FloatArray, order: int = 0) -> FloatArray: ...


@dataclass(frozen=True)
class Reparam:
    """``sigma = phi(r)``: cubic-smoothstep blends of width ``e`` at both ends, linear
    between, ``phi(0) = 0``, ``phi(1) = 1``, ``phi' = phi'' = 0`` at both ends."""

    e: float = BLEND

    @property
    def slope(self) -> float:
        """``phi'`` between the blends."""
        return 1.0 / (1.0 - self.e)

    def __call__(self, r: FloatArray, order: int = 0) -> FloatArray:
        r = np.asarray(r, dtype=np.float64)
        e, c = self.e, self.slope
        lo, hi = r < e, r > 1.0 - e
        u = np.where(lo, r, np.where(hi, 1.0 - r, e)) / e  # blend coordinate, 1 in the middle
        if order == 0:
            blend = c * e * (u**3 - 0.5 * u**4)
            mid = c * e / 2.0 + c * (r - e)
            return np.where(lo, blend, np.where(hi, 1.0 - blend, mid))
        if order == 1:
            return np.where(lo | hi, c * (3.0 * u**2 - 2.0 * u**3), c)
        if order == 2:
            d2 = c * (6.0 * u - 6.0 * u**2) / e
            return np.where(lo, d2, np.where(hi, -d2, 0.0))
        if order == 3:
            return np.where(lo | hi, c * (6.0 - 12.0 * u) / e**2, 0.0)
        raise ValueError(f"order {order} must be 0..3")


@dataclass(frozen=True)
class JerkProfile:
    """``y = r-dot^2`` (N+1,) and ``v = r-ddot`` (N+1,) at the ``grid`` nodes (N+1,) in ``r``;
    ``y`` is quadratic and ``v`` linear on each stage. ``duration_s``: its length in time."""

    grid: FloatArray
    y: FloatArray
    v: FloatArray
    reparam: Reparam
    duration_s: float
    passes: int
    lp_solves: int


@dataclass(frozen=True)
class Limits:
    """Limits the profile is built for (the solver's, already margined), rad units."""

    vel: FloatArray
    acc: FloatArray
    jerk: FloatArray


def make_grid(e: float = BLEND, n_mid: int = MID_STAGES, n_end: int = END_STAGES) -> FloatArray:
    """Stage boundaries in ``r``: ``n_end`` stages over ``[0, 2e]`` and ``[1 - 2e, 1]``,
    ``n_mid`` between (``e`` and ``1 - e``, where ``phi'''`` jumps, are nodes)."""
    end = np.linspace(0.0, 2.0 * e, n_end + 1)
    return np.unique(np.concatenate([end, np.linspace(2 * e, 1 - 2 * e, n_mid + 1), 1 - end]))


def composite(
    path: PathLike, phi: Reparam, r: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """``sigma`` and ``q~'``, ``q~''``, the ``q'''``-free part of ``q~'''``, and ``phi'^3`` at
    ``r`` (so that ``q~''' = q'''(sigma) phi'^3 + rest``)."""
    s = phi(r)
    p1, p2, p3 = phi(r, 1), phi(r, 2), phi(r, 3)
    d1, d2 = path(s, 1), path(s, 2)
    t1 = d1 * p1[:, None]
    t2 = d2 * (p1**2)[:, None] + d1 * p2[:, None]
    rest = 3.0 * d2 * (p1 * p2)[:, None] + d1 * p3[:, None]
    return s, t1, t2, rest, p1**3


def _third_extremes(
    path: PathLike, s_lo: FloatArray, s_hi: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Per stage (N,) the least and largest ``q'''`` (N, 5) over ``[s_lo, s_hi]``: ``q'''`` is
    constant between the spline's knots."""
    knots = np.asarray(path.sigma, dtype=np.float64)
    vals = path(0.5 * (knots[:-1] + knots[1:]), 3)  # (K-1, 5), one per knot interval
    ia = np.clip(np.searchsorted(knots, s_lo, side="right") - 1, 0, knots.size - 2)
    ib = np.clip(np.searchsorted(knots, s_hi, side="left") - 1, 0, knots.size - 2)
    ib = np.maximum(ib, ia)
    # a sparse table of running min/max answers each stage's interval range in O(1)
    levels_min, levels_max = [vals], [vals]
    span = 1
    while 2 * span <= vals.shape[0]:
        a, b = levels_min[-1], levels_max[-1]
        levels_min.append(np.minimum(a[:-span], a[span:]))
        levels_max.append(np.maximum(b[:-span], b[span:]))
        span *= 2
    length = ib - ia + 1
    k = np.floor(np.log2(length)).astype(np.int64)
    lo = np.empty((s_lo.size, 5))
    hi = np.empty((s_lo.size, 5))
    for level in np.unique(k):
        m = k == level
        w = 1 << int(level)
        tmin, tmax = levels_min[int(level)], levels_max[int(level)]
        lo[m] = np.minimum(tmin[ia[m]], tmin[ib[m] - w + 1])
        hi[m] = np.maximum(tmax[ia[m]], tmax[ib[m] - w + 1])
    return lo, hi


@dataclass(frozen=True)
class _Rows:
    """Every inequality of the LP as a 3-term row on ``(y_i, v_i, v_{i+1})`` of its stage."""

    coef: FloatArray  # (R, 3)
    stage: IntArray  # (R,)
    rhs_fixed: FloatArray  # (R,), the right-hand side, or NaN where it is the jerk's
    jerk_scale: FloatArray  # (R,), j_max where the rhs is j_max / sqrt(y_ref[point]), else 0
    point: IntArray  # (R,), the constraint point of the row


@dataclass(frozen=True)
class _Problem:
    grid: FloatArray
    h: FloatArray
    n: int
    cy: FloatArray  # (P, 3): y at each point from (y_i, v_i, v_{i+1})
    stage: IntArray  # (P,)
    y_upper: FloatArray  # (P,), velocity and tip-speed bound on y
    y_jerk: FloatArray  # (P,), the pure-jerk estimate (j / |q~'''|)^(2/3)
    s: FloatArray  # (P,), sigma of each point
    p1: FloatArray  # (P,), phi'
    rows: _Rows


def _problem(
    path: PathLike, phi: Reparam, lim: Limits, x_upper: Callable[[FloatArray], FloatArray]
) -> _Problem:
    grid = make_grid(phi.e)
    n = grid.size - 1
    h = np.diff(grid)
    pts = grid[:-1, None] + _THETA[None, :] * h[:, None]
    pts[:, 0] += _SIDE * h
    pts[:, -1] -= _SIDE * h
    r = pts.ravel()
    stage = np.repeat(np.arange(n), _THETA.size)
    th = np.tile(_THETA, n)
    hp = h[stage]
    s, t1, t2, rest, p1c = composite(path, phi, r)
    q3 = path(s, 3)
    lo3, hi3 = _third_extremes(path, phi(grid[:-1]), phi(grid[1:]))
    lo3 = np.minimum(lo3[stage], q3)  # the point's own value is in the stage's range
    hi3 = np.maximum(hi3[stage], q3)
    cy = np.stack([np.ones_like(hp), hp * (2.0 * th - th**2), hp * th**2], axis=1)
    cv = np.stack([np.zeros_like(hp), 1.0 - th, th], axis=1)
    cd = np.stack([np.zeros_like(hp), -1.0 / hp, 1.0 / hp], axis=1)
    p1 = phi(r, 1)
    xb = np.asarray(x_upper(s), dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        yv = np.where(p1 > 1e-9, xb / np.maximum(p1, 1e-300) ** 2, _UNBOUNDED)
        q3t = np.abs(q3 * p1c[:, None] + rest)
        yj = np.min((lim.jerk[None, :] / q3t) ** (2.0 / 3.0), axis=1)
    yv = np.minimum(np.nan_to_num(yv, nan=_UNBOUNDED), _UNBOUNDED)
    yj = np.clip(np.nan_to_num(yj, nan=_UNBOUNDED), Y_FLOOR, _UNBOUNDED)

    coef: list[FloatArray] = []
    st: list[IntArray] = []
    rhs: list[FloatArray] = []
    js: list[FloatArray] = []
    pt: list[IntArray] = []
    idx = np.arange(r.size)
    acc_pts = th < 1.0  # acceleration is continuous: a stage's end is the next one's start
    acc_pts[-1] = True

    def add(c: FloatArray, m: NDArray[np.bool_], b: FloatArray, j: FloatArray) -> None:
        coef.append(c[m])
        st.append(stage[m])
        rhs.append(b[m])
        js.append(j[m])
        pt.append(idx[m])

    zero = np.zeros(r.size)
    every = np.ones(r.size, dtype=bool)
    for j in range(5):
        a = t2[:, j, None] * cy + t1[:, j, None] * cv
        b = np.full(r.size, lim.acc[j])
        add(a, acc_pts, b, zero)
        add(-a, acc_pts, b, zero)
    for j in range(5):
        common = 3.0 * t2[:, j, None] * cv + t1[:, j, None] * cd
        upper = (hi3[:, j] * p1c + rest[:, j])[:, None] * cy + common
        lower = (lo3[:, j] * p1c + rest[:, j])[:, None] * cy + common
        nan = np.full(r.size, np.nan)
        jj = np.full(r.size, lim.jerk[j])
        add(upper, every, nan, jj)  # the jerk is linear in q''': its extremes bound it
        add(-lower, every, nan, jj)
    add(-cy, every, np.full(r.size, -Y_FLOOR), zero)
    rows = _Rows(
        np.concatenate(coef),
        np.concatenate(st),
        np.concatenate(rhs),
        np.concatenate(js),
        np.concatenate(pt),
    )
    return _Problem(grid, h, n, cy, stage, yv, yj, s, p1, rows)


def _rhs(rows: _Rows, y_ref: FloatArray) -> FloatArray:
    jerk = rows.jerk_scale / np.sqrt(np.maximum(y_ref[rows.point], Y_FLOOR))
    return np.where(np.isnan(rows.rhs_fixed), jerk, rows.rhs_fixed)


def _values(coef: FloatArray, stage: IntArray, n: int, z: FloatArray) -> FloatArray:
    y, v = z[: n + 1], z[n + 1 :]
    return np.asarray(
        coef[:, 0] * y[stage] + coef[:, 1] * v[stage] + coef[:, 2] * v[stage + 1],
        dtype=np.float64,
    )


def stage_times(grid: FloatArray, y: FloatArray, v: FloatArray) -> FloatArray:
    """Time spent on each stage (N,), s: Gauss-Legendre quadrature of ``1 / sqrt(y)``."""
    h = np.diff(grid)
    i = np.arange(h.size)
    return _time_in(y, v, h, i, h)


def _y_at(y: FloatArray, v: FloatArray, h: FloatArray, i: IntArray, rho: FloatArray) -> FloatArray:
    return np.asarray(y[i] + 2.0 * v[i] * rho + (v[i + 1] - v[i]) * rho**2 / h[i])


def _time_in(
    y: FloatArray, v: FloatArray, h: FloatArray, i: IntArray, rho: FloatArray
) -> FloatArray:
    """``int_0^rho dr / sqrt(y)`` on stage ``i`` (vectorised)."""
    x = 0.5 * (_GL_X[None, :] + 1.0) * rho[:, None]
    yy = _y_at(y, v, h, np.repeat(i[:, None], _GL_X.size, axis=1), x)
    f = 1.0 / np.sqrt(np.maximum(yy, Y_FLOOR))
    return np.asarray(0.5 * rho * (f @ _GL_W))


def _solve_lp(
    pb: _Problem, rhs: FloatArray, cost: FloatArray, sel: IntArray
) -> tuple[FloatArray | None, str]:
    n = pb.n
    rows = pb.rows
    nr = sel.size
    ri = np.repeat(np.arange(nr), 3)
    st = rows.stage[sel]
    ci = np.stack([st, n + 1 + st, n + 2 + st], axis=1).ravel()
    a_ub = sp.csr_matrix((rows.coef[sel].ravel(), (ri, ci)), shape=(nr, 2 * n + 2))
    i = np.arange(n)
    a_eq = sp.csr_matrix(
        (
            np.concatenate([np.ones(n), -np.ones(n), -pb.h, -pb.h]),
            (np.tile(i, 4), np.concatenate([i + 1, i, n + 1 + i, n + 2 + i])),
        ),
        shape=(n, 2 * n + 2),
    )
    bounds = [(Y_FLOOR, None)] * (n + 1) + [(None, None)] * (n + 1)
    out = linprog(
        cost,
        A_ub=a_ub,
        b_ub=rhs[sel],
        A_eq=a_eq,
        b_eq=np.zeros(n),
        bounds=bounds,
        method="highs-ds",
    )
    if out.status != 0 or out.x is None:
        return None, f"LP status {out.status}: {out.message}"
    return np.asarray(out.x, dtype=np.float64), ""


def _solve_pass(
    pb: _Problem, y_ref: FloatArray, y_lin: FloatArray, guess: FloatArray
) -> tuple[FloatArray | None, int, str]:
    """One LP under ``y <= y_ref`` (rows generated lazily from ``guess``)."""
    n = pb.n
    rows = pb.rows
    rhs = _rhs(rows, y_ref)
    # the trust bound y <= y_ref and the velocity bound, one row per point
    up = np.minimum(pb.y_upper, y_ref)
    keep = up < _UNBOUNDED
    cap_coef = pb.cy[keep]
    cap_stage = pb.stage[keep]
    full = _Rows(
        np.concatenate([rows.coef, cap_coef]),
        np.concatenate([rows.stage, cap_stage]),
        np.concatenate([rows.rhs_fixed, up[keep]]),
        np.concatenate([rows.jerk_scale, np.zeros(int(keep.sum()))]),
        np.concatenate([rows.point, np.flatnonzero(keep)]),
    )
    sub = dataclasses.replace(pb, rows=full)
    rhs = np.concatenate([rhs, up[keep]])
    node_y = np.append(y_lin.reshape(n, _THETA.size)[:, 0], y_lin[-1])
    w = np.zeros(n + 1)
    w[:-1] += pb.h / 2.0
    w[1:] += pb.h / 2.0
    cost = np.zeros(2 * n + 2)
    cost[: n + 1] = -w * np.maximum(node_y, Y_FLOOR) ** -1.5
    cost /= np.max(np.abs(cost))
    val = _values(full.coef, full.stage, n, guess)
    sel = np.flatnonzero(val > 0.5 * rhs)
    solves = 0
    why = "no LP round"
    for rnd in range(_ROWGEN_ROUNDS + 1):
        if rnd == _ROWGEN_ROUNDS:  # the lazy rows did not settle: every row, once
            sel = np.arange(rhs.size)
        z, why = _solve_lp(sub, rhs, cost, sel)
        solves += 1
        if z is None:
            return None, solves, why
        val = _values(full.coef, full.stage, n, z)
        tol = 1e-7 * np.maximum(np.abs(rhs), 1.0)
        viol = np.setdiff1d(np.flatnonzero(val > rhs + tol), sel)
        if viol.size == 0:
            return z, solves, ""
        near = np.flatnonzero(val > 0.9 * rhs)
        sel = np.union1d(np.union1d(sel, near), viol)
    return None, solves, "the LP's solution breaks rows it was given"  # pragma: no cover


def jerk_profile(
    path: PathLike,
    lim: Limits,
    x_upper: Callable[[FloatArray], FloatArray],
    x_toppra: Callable[[FloatArray], FloatArray],
    *,
    reparam: Reparam | None = None,
    passes: int = PASSES,
) -> tuple[JerkProfile | None, str]:
    """The jerk-limited profile (see the module docstring), or None and why.

    ``x_upper(sigma)``: the largest ``sigma-dot^2`` the joint-velocity and tip-speed limits
    allow; ``x_toppra(sigma)``: TOPPRA's time-optimal ``sigma-dot^2`` under velocity and
    acceleration limits (without end ramps).
    """
    phi = reparam or Reparam()
    pb = _problem(path, phi, lim, x_upper)
    n = pb.n
    xt = np.asarray(x_toppra(pb.s), dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        y_top = np.where(pb.p1 > 1e-9, xt / np.maximum(pb.p1, 1e-300) ** 2, _UNBOUNDED)
    y_top = np.minimum(np.nan_to_num(y_top, nan=_UNBOUNDED), pb.y_upper)
    y_ref = np.clip(np.minimum(y_top, pb.y_jerk), Y_FLOOR, _UNBOUNDED)
    finite = y_ref[y_ref < _UNBOUNDED]
    cap = float(finite.max()) if finite.size else 1.0
    y_lin = np.minimum(y_ref, cap)
    y_node = np.append(y_lin.reshape(n, _THETA.size)[:, 0], y_lin[-1])
    guess = np.concatenate([y_node, 0.5 * np.gradient(y_node, pb.grid)])
    best: JerkProfile | None = None
    solves = 0
    why = ""
    for k in range(passes):
        z, used, why = _solve_pass(pb, y_ref, y_lin, guess)
        solves += used
        if z is None:
            break
        y, v = z[: n + 1], z[n + 1 :]
        dur = float(np.sum(stage_times(pb.grid, y, v)))
        if best is None or dur < best.duration_s:
            best = JerkProfile(pb.grid, y, v, phi, dur, k + 1, solves)
        y_pts = _values(pb.cy, pb.stage, n, z)
        y_lin = np.maximum(y_pts, Y_FLOOR)
        y_ref = np.clip(np.minimum(y_top, TRUST * y_lin), Y_FLOOR, _UNBOUNDED)
        guess = z
    if best is None:
        return None, f"jerk-limited profile: {why}"
    return dataclasses.replace(best, lp_solves=solves), ""


@dataclass(frozen=True)
class TimeLaw:
    """``sigma`` and its first three time derivatives at the sample times."""

    t_s: FloatArray
    sigma: FloatArray
    sd: FloatArray
    sdd: FloatArray
    sddd: FloatArray


def sample(profile: JerkProfile, period_s: float) -> TimeLaw:
    """The profile at ``k * period_s``, uniformly dilated so its duration is a whole number
    of periods (``r-dot / k``, ``r-ddot / k^2``, ``r-dddot / k^3``, ``k >= 1``)."""
    grid, y, v = profile.grid, profile.y, profile.v
    h = np.diff(grid)
    n = h.size
    tg = np.concatenate([[0.0], np.cumsum(stage_times(grid, y, v))])
    t_end = float(tg[-1])
    steps = max(1, math.ceil(t_end / period_s - 1e-9))
    k = steps * period_s / t_end
    t_out = np.asarray(np.arange(steps + 1) * period_s, dtype=np.float64)
    tt = t_out / k
    i = np.clip(np.searchsorted(tg, tt, side="right") - 1, 0, n - 1)
    tau = tt - tg[i]
    rho = np.clip(tau * np.sqrt(y[i]), 0.0, h[i])
    for _ in range(30):
        f = _time_in(y, v, h, i, rho) - tau
        step = f * np.sqrt(np.maximum(_y_at(y, v, h, i, rho), Y_FLOOR))
        rho = np.clip(rho - step, 0.0, h[i])
        if np.max(np.abs(step)) < 1e-15:
            break
    r = grid[i] + rho
    r[0], r[-1] = 0.0, 1.0
    yy = np.maximum(_y_at(y, v, h, i, rho), 0.0)
    vv = v[i] + (v[i + 1] - v[i]) * rho / h[i]
    vd = (v[i + 1] - v[i]) / h[i]
    rd = np.sqrt(yy) / k
    rdd = vv / k**2
    rddd = np.sqrt(yy) * vd / k**3
    phi = profile.reparam
    p1, p2, p3 = phi(r, 1), phi(r, 2), phi(r, 3)
    sigma = np.clip(phi(r), 0.0, 1.0)
    sigma[0], sigma[-1] = 0.0, 1.0
    sd = p1 * rd
    sdd = p2 * rd**2 + p1 * rdd
    sddd = p3 * rd**3 + 3.0 * p2 * rd * rdd + p1 * rddd
    return TimeLaw(t_out, sigma, sd, sdd, sddd)
