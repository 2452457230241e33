"""Smoothing a valid knot path: a cubic B-spline on corner-densified knots (issue 11 §2).

The roadmap search ends in a short polyline (the shortcut Dijkstra nodes, 2-7 knots) whose
straight segments were checked densely: the *validated corridor*. The paper fits a natural
cubic spline through those knots; with few, unevenly spaced knots it overshoots (7-11 deg off
the knot path, toward the port), which raises max dpsi/ds and psi_ave and needed repairs.

Here the knots are kept and only the corners are rounded:

* **Control polygon.** At each interior corner ``c`` (incoming unit direction ``a``,
  outgoing ``b``) two control points are added on each leg, at ``h_c`` and ``2 h_c`` from the
  corner, ``h_c = min(6 delta / |b - a|, L_in / 4, L_out / 4)``; the knots themselves stay
  control points. ``delta`` is the deviation budget (same units as the knots).
* **Curve.** The uniform cubic B-spline of that polygon, with phantom end points
  ``P_-1 = 2 P_0 - P_1`` (and likewise at the goal) so that it starts and ends exactly at the
  endpoints with zero curvature ("natural" ends, straight on to the first segment).

Properties, each tested:

* **C2**, piecewise cubic in its parameter, so ``q'''`` is piecewise constant (bounded): what
  TOPPRA and a jerk-limited timing want.
* **No overshoot** (variation diminishing, convex hull): every span lies in the convex hull of
  four consecutive control points. On a straight stretch the control points are collinear, so
  the curve *is* the knot path there; it leaves it only within ``2 h_c`` of a corner, by at
  most ``h_c |b - a| / 6 <= delta`` (at the corner). It never passes a knot on the far side.
* **Consistent with the metric.** The knot path is already the cost-minimising shortcut of the
  roadmap path under paper Eq. edge; rounding its corners inside the ``delta`` tube changes
  that cost only by a term of order ``delta`` (a corner cut is shorter; the planner verifies
  the cost against the knot path's on its benchmarks).

What it cannot do (README, "Smooth paths"): at a corner where the tip's direction turns
sharply (on these arms, often 100-145 deg in tip space, where the path pivots near the port)
and ``grad psi`` lies between the two legs' tip directions, *every* C1 blend in the corner's
plane has some tangent along ``grad psi`` projected on that plane, so its max dpsi/ds exceeds
the knot path's one-sided rates. Smaller ``delta`` shrinks the stretch where that happens
but not the peak; see ``benchmarks/planning_speed.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]

# Uniform cubic B-spline basis (rows: P_{j-1}, P_j, P_{j+1}, P_{j+2}) as polynomials in u.
_BASIS = (
    np.array(
        [
            [1.0, -3.0, 3.0, -1.0],
            [4.0, 0.0, -6.0, 3.0],
            [1.0, 3.0, 3.0, -3.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    / 6.0
)  # column k is the coefficient of u^k


def dedupe_knots(knots: FloatArray, tol: float = 1e-9) -> FloatArray:
    """Drop knots closer than ``tol`` to the previous kept one (zero-length segments)."""
    k = np.asarray(knots, dtype=np.float64)
    if k.shape[0] == 0:
        return k
    keep = [0]
    for i in range(1, k.shape[0]):
        if np.linalg.norm(k[i] - k[keep[-1]]) > tol:
            keep.append(i)
    return k[keep]


def corner_spacing(knots: FloatArray, deviation: float | FloatArray) -> FloatArray:
    """``h_c`` per knot (K,): 0 at the endpoints, the blend's control spacing at corners.

    ``deviation`` is one budget or one per knot (K,) (only the corners' entries are used).
    """
    seg = np.diff(knots, axis=0)
    length = np.linalg.norm(seg, axis=1)
    unit = seg / length[:, None]
    h = np.zeros(knots.shape[0])
    if knots.shape[0] > 2:
        dev = np.broadcast_to(np.asarray(deviation, dtype=np.float64), (knots.shape[0],))
        turn = np.linalg.norm(unit[1:] - unit[:-1], axis=1)
        with np.errstate(divide="ignore"):
            budget = np.where(turn > 1e-12, 6.0 * dev[1:-1] / turn, np.inf)
        h[1:-1] = np.minimum(budget, 0.25 * np.minimum(length[:-1], length[1:]))
    return h


def control_polygon(knots: FloatArray, deviation: float | FloatArray) -> FloatArray:
    """The corner-densified control polygon (P, d) of a knot path (K, d), K >= 2.

    ``deviation``: one budget, or one per knot (K,).
    """
    h = corner_spacing(knots, deviation)
    seg = np.diff(knots, axis=0)
    length = np.linalg.norm(seg, axis=1)
    unit = seg / length[:, None]
    last = knots.shape[0] - 1
    pts = [knots[0]]
    for i in range(last):
        ts: list[float] = []
        if i > 0 and h[i] > 0:
            ts += [h[i], 2.0 * h[i]]
        if i + 1 < last and h[i + 1] > 0:
            ts += [length[i] - 2.0 * h[i + 1], length[i] - h[i + 1]]
        pts.extend(knots[i] + unit[i] * t for t in sorted(ts))
        pts.append(knots[i + 1])
    return np.asarray(pts)


@dataclass(frozen=True)
class BSpline:
    """A uniform cubic B-spline with natural (interpolating) ends.

    ``controls`` (P, d), P >= 2; the curve runs over ``u in [0, P - 1]`` from ``controls[0]``
    to ``controls[-1]``; span ``j`` (``u in [j, j + 1]``) is a cubic in ``u - j``.
    """

    controls: FloatArray

    @property
    def padded(self) -> FloatArray:
        """The controls with the phantom end points, (P + 2, d)."""
        c = self.controls
        return np.vstack([2.0 * c[0] - c[1], c, 2.0 * c[-1] - c[-2]])

    @property
    def n_spans(self) -> int:
        """Number of cubic spans."""
        return int(self.controls.shape[0] - 1)

    def coefficients(self) -> FloatArray:
        """Polynomial coefficients per span (S, 4, d): ``q(u) = sum_k c[j, k] (u - j)^k``."""
        window = np.lib.stride_tricks.sliding_window_view(self.padded, 4, axis=0)  # (S, d, 4)
        return np.asarray(np.einsum("rk,sdr->skd", _BASIS, window))

    def evaluate(self, u: FloatArray, order: int = 0) -> FloatArray:
        """The curve or its ``order``-th derivative (0-3) at parameters ``u`` (N,) -> (N, d)."""
        uu = np.clip(np.asarray(u, dtype=np.float64), 0.0, float(self.n_spans))
        j = np.minimum(np.floor(uu).astype(np.int_), self.n_spans - 1)
        t = uu - j
        c = self.coefficients()[j]  # (N, 4, d)
        if order == 0:
            w = np.stack([np.ones_like(t), t, t * t, t**3], axis=1)
        elif order == 1:
            w = np.stack([np.zeros_like(t), np.ones_like(t), 2.0 * t, 3.0 * t * t], axis=1)
        elif order == 2:
            w = np.stack([np.zeros_like(t), np.zeros_like(t), np.full_like(t, 2.0), 6.0 * t], 1)
        elif order == 3:
            z = np.zeros_like(t)
            w = np.stack([z, z, z, np.full_like(t, 6.0)], axis=1)
        else:
            raise ValueError(f"order = {order} must be 0, 1, 2 or 3")
        return np.asarray(np.einsum("nk,nkd->nd", w, c))

    def samples(self, step: float) -> FloatArray:
        """Points along the curve (M, d), consecutive ones at most ``step`` apart (inf-norm).

        On span ``j`` the derivative is a convex combination of the three control-point
        differences around it, so ``|q'|_inf <= max |dP|_inf`` there; that many pieces of
        ``step`` give the sample count. Ends are exact.
        """
        p = self.padded
        dp = np.max(np.abs(np.diff(p, axis=0)), axis=1)  # (P + 1,)
        bound = np.maximum(np.maximum(dp[:-2], dp[1:-1]), dp[2:])  # per span
        n = np.maximum(np.ceil(bound / step).astype(np.int_), 1)
        owner = np.repeat(np.arange(self.n_spans), n)
        first = np.concatenate([[0], np.cumsum(n)[:-1]])
        local = np.arange(owner.size) - first[owner]
        u = np.concatenate([owner + local / n[owner], [float(self.n_spans)]])
        out = self.evaluate(u)
        out[0], out[-1] = self.controls[0], self.controls[-1]
        return out


def smooth_knot_path(
    knots: FloatArray,
    validate: Callable[[FloatArray], IntArray],
    *,
    step: float,
    deviation: float,
    passes: int,
) -> tuple[FloatArray, FloatArray, int, int]:
    """Smooth a valid knot path and check it densely.

    ``knots`` (K, d) with valid straight segments; ``validate`` gives a code per sample (0 =
    valid); ``step`` the check spacing (inf-norm); ``deviation`` the corner budget. If a
    sample fails, the budget of the corners next to the failures is halved and the curve
    rebuilt (at most ``passes`` times; each halving pulls the curve toward the validated
    segments). Returns ``(samples (M, d), controls (P, d), passes used, index of the first
    invalid sample or -1)``; knots that are all one point give that point (M = 1).
    """
    k = dedupe_knots(knots)
    if k.shape[0] == 0:
        raise ValueError("a knot path needs at least one point")
    if k.shape[0] == 1:  # start == goal: the path is that point
        bad = np.flatnonzero(validate(k))
        return k, k, 0, int(bad[0]) if bad.size else -1
    budget = np.full(k.shape[0], float(deviation))
    for attempt in range(passes + 1):
        controls = control_polygon(k, budget)
        samples = BSpline(controls).samples(step)
        codes = validate(samples)
        bad = np.flatnonzero(codes)
        if bad.size == 0:
            return samples, controls, attempt, -1
        if attempt == passes or k.shape[0] == 2:
            return samples, controls, attempt, int(bad[0])
        # the corners nearest to the failing samples get half the budget
        d = np.linalg.norm(samples[bad][:, None, :] - k[None, 1:-1, :], axis=2)
        budget[1 + np.unique(np.argmin(d, axis=1))] *= 0.5
    raise AssertionError("unreachable")  # pragma: no cover


def paper_cubic_spline(knots: FloatArray, step: float) -> FloatArray:
    """The paper's smoothing, kept as the benchmarks' reference: the natural cubic spline
    through the knots (K, d) over their chord length, sampled so that consecutive samples
    are at most about ``step`` apart (inf-norm); (M, d). No check, no repair."""
    k = dedupe_knots(knots)
    if k.shape[0] < 3:
        n = max(int(np.ceil(np.max(np.abs(k[-1] - k[0])) / step)), 1) if k.shape[0] > 1 else 0
        return np.asarray(k[0] + np.linspace(0.0, 1.0, n + 1)[:, None] * (k[-1] - k[0]))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(k, axis=0), axis=1))])
    spline = CubicSpline(s, k, bc_type="natural")
    span = float(np.sum(np.max(np.abs(np.diff(k, axis=0)), axis=1)))
    n = max(int(np.ceil(span / step)) * 2, 16)
    return np.asarray(spline(np.linspace(0.0, s[-1], n + 1)))
