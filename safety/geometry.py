"""The safety monitor's own geometry: five-joint forward kinematics and Euclidean clearance.

The monitor shares the robot description and the scene with the planner, not the planner's
code or approximations: no star-shaped radial test, no joint-space boundary map, no inflated
scene. It uses

* the full five-joint forward kinematics (``SaroaKinematics.forward5``, q4 and q5 free), so a
  pivot drift in the wrist shows up as a pivot error and as a moved tip;
* the real Euclidean distance from the forceps tip, and from the shaft segment port -> tip,
  to each surface of the scene (``Scene.clearance_mm``: organs by tip and shaft, the cavity
  wall by the tip).

Two forms of each, with one meaning:

* **Scalar** (:class:`ArmModel`, :class:`ClearanceModel`), for the per-cycle checks: plain
  ``math`` on Python floats, because a numpy call costs 1-5 us and the per-cycle budget is
  100 us. Spheres are closed form. Ellipsoids get cheap closed-form bounds first (the
  circumscribed sphere and the ellipsoidal radius); only when a bound comes within the
  threshold is the exact distance solved (Eberly's point-ellipsoid distance, safeguarded
  Newton; the shaft's minimum along the segment by a bracketing root search on its derivative,
  the signed distance to a convex body being convex along a segment).
* **Vectorised** (:func:`clearance_profile`), for preflight over a whole trajectory: the same
  bounds as arrays, and the scene's own exact functions (``Ellipsoid.segment_distance_mm``,
  ``signed_distance_mm``) on the samples the bounds cannot clear.

Scenes that are not :class:`planning.scene.AnalyticScene` (mesh scenes) fall back to
``scene.clearance_mm`` itself, at its cost.

**Pivot error and the shaft.** ``Scene.clearance_mm`` measures the shaft as the segment port ->
tip. A measured configuration with pivot error ``e`` (the port's distance from the forceps
axis) has its real shaft on the axis; every point of the real segment from the axis point
nearest the port to the tip lies within ``e`` of the modelled segment (linear interpolation
between endpoints ``e`` and 0 apart), so the organ clearance reported here is the modelled
one **minus the pivot error**: a lower bound on the real shaft's clearance. The cavity wall
is measured at the tip, which forward kinematics places exactly; no correction there.

Frames and units: patient frame, mm, z up; angles rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

_PLANE_MM = 1e-9
"""Coordinates (in the ellipsoid's frame) this close to a symmetry plane count as on it, mm
(Eberly's special cases); the distance is 1-Lipschitz, so the error is below 2e-9 mm."""
WORST_TOL_MM = 0.05
WORST_TOL_FRACTION = 0.1
"""A trajectory's minimum clearance to an ellipsoid is found to within ``WORST_TOL_MM +
WORST_TOL_FRACTION * (minimum - hard limit)``: exact where it matters, cheap far away."""
_NEWTON_MAX_ITER = 60
_SEGMENT_MAX_ITER = 60
_SEGMENT_T_TOL = 1e-5
"""Stop the shaft-minimum search when the bracket on the segment parameter is this narrow:
the distance is smooth at its minimum, so the error is ~f'' tol^2 / 2, below 1e-6 mm for a
300 mm shaft passing an organ of 20 mm radius."""


class KinematicsLike(Protocol):
    """What the monitor reads from :class:`planning.kinematics.SaroaKinematics`."""

    l2_mm: float
    r2_mm: float
    dz_mm: float
    forceps_mm: float
    port_mm: FloatArray
    shoulder_mm: FloatArray
    base_yaw_rad: float
    q_min_rad: FloatArray
    q_max_rad: FloatArray

    def forward5(self, q5d_rad: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]: ...

    def pivot_error_mm(self, q5d_rad: FloatArray) -> FloatArray: ...


class SceneLike(Protocol):
    """The part of :class:`planning.scene.Scene` the monitor needs."""

    @property
    def port_mm(self) -> FloatArray: ...

    @property
    def surface_names(self) -> tuple[str, ...]: ...

    def clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, FloatArray]: ...


# --------------------------------------------------------------------------- kinematics


@dataclass(frozen=True)
class ArmModel:
    """Scalar five-joint forward kinematics of one arm in one set-up.

    The same equations as ``SaroaKinematics.forward5`` (see ``planning.kinematics``):
    ``j5 = s + l2 (cos q2 u(yaw + q1) + sin q2 z) + r2 u(a) - dz z``, ``a = yaw + q1 + q3``,
    forceps direction in the forearm frame ``(cos q5, sin q5 sin q4, -sin q5 cos q4)``,
    ``tip = j5 + L d``. The tests compare the two on random configurations.
    """

    l2_mm: float
    r2_mm: float
    dz_mm: float
    forceps_mm: float
    port_mm: Vec3
    shoulder_mm: Vec3
    base_yaw_rad: float

    @classmethod
    def from_kinematics(cls, kin: KinematicsLike) -> ArmModel:
        """Copy the parameters of a :class:`SaroaKinematics` (floats, tuples)."""
        p = [float(v) for v in np.asarray(kin.port_mm, dtype=np.float64).ravel()]
        s = [float(v) for v in np.asarray(kin.shoulder_mm, dtype=np.float64).ravel()]
        return cls(
            l2_mm=float(kin.l2_mm),
            r2_mm=float(kin.r2_mm),
            dz_mm=float(kin.dz_mm),
            forceps_mm=float(kin.forceps_mm),
            port_mm=(p[0], p[1], p[2]),
            shoulder_mm=(s[0], s[1], s[2]),
            base_yaw_rad=float(kin.base_yaw_rad),
        )

    def forward5(self, q: list[float] | tuple[float, ...]) -> tuple[Vec3, Vec3, Vec3]:
        """``(tip_mm_patient, wrist_mm_patient, direction)`` for one configuration (5,) rad."""
        q1, q2, q3, q4, q5 = q[0], q[1], q[2], q[3], q[4]
        a1 = self.base_yaw_rad + q1
        a = a1 + q3
        l2c2 = self.l2_mm * math.cos(q2)
        ca, sa = math.cos(a), math.sin(a)
        s = self.shoulder_mm
        jx = s[0] + l2c2 * math.cos(a1) + self.r2_mm * ca
        jy = s[1] + l2c2 * math.sin(a1) + self.r2_mm * sa
        jz = s[2] + self.l2_mm * math.sin(q2) - self.dz_mm
        s5 = math.sin(q5)
        dfx, dfy, dfz = math.cos(q5), s5 * math.sin(q4), -s5 * math.cos(q4)
        dx, dy = ca * dfx - sa * dfy, sa * dfx + ca * dfy
        L = self.forceps_mm
        return (jx + L * dx, jy + L * dy, jz + L * dfz), (jx, jy, jz), (dx, dy, dfz)

    def pivot_error_mm(self, wrist_mm: Vec3, direction: Vec3) -> float:
        """Distance from the port to the forceps axis line through ``wrist_mm``, mm."""
        p = self.port_mm
        vx, vy, vz = p[0] - wrist_mm[0], p[1] - wrist_mm[1], p[2] - wrist_mm[2]
        along = vx * direction[0] + vy * direction[1] + vz * direction[2]
        ex = vx - along * direction[0]
        ey = vy - along * direction[1]
        ez = vz - along * direction[2]
        return math.sqrt(ex * ex + ey * ey + ez * ez)


# --------------------------------------------------------------------------- ellipsoid math


def _sphere_segment_sd(a: Vec3, b: Vec3, c: Vec3, r: float) -> float:
    """Signed distance from segment a -> b to a sphere (negative if it enters), mm."""
    abx, aby, abz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    acx, acy, acz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    den = abx * abx + aby * aby + abz * abz
    t = (acx * abx + acy * aby + acz * abz) / den if den > 1e-300 else 0.0
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    dx, dy, dz = acx - t * abx, acy - t * aby, acz - t * abz
    return math.sqrt(dx * dx + dy * dy + dz * dz) - r


def _root(z0: float, z1: float, z2: float, r0: float, r1: float, g: float) -> float:
    """Root ``w > 0`` of ``F(w) = sum((r_i z_i / (w + r_i - 1))^2) - 1`` with ``r2 = 1``.

    ``r_i = (e_i / e2)^2 >= 1``, ``z_i = y_i / e_i >= 0`` (``z2 > 0``), ``g = |z|^2 - 1`` (< 0
    inside). ``w = s + 1`` in Eberly's scaled parameter ``s``: full relative precision near
    the pole ``w = 0``, where interior points of flat ellipsoids have their root. ``F`` is
    convex and decreasing on ``w > 0``; the bracket is ``[z2, 1]`` inside and ``[1, |r z|]``
    outside. The first Newton step from ``w = 1`` lands at or left of the root, after which
    Newton climbs monotonically (bisection guards against rounding). 4-6 steps typically;
    it stops when a step is below the rounding of ``w``. For the planar case pass ``z1 = 0``.
    """
    if g == 0.0:
        return 1.0
    n0, n1, a0, a1 = r0 * z0, r1 * z1, r0 - 1.0, r1 - 1.0
    lo = z2
    hi = 1.0 if g < 0.0 else math.sqrt(n0 * n0 + n1 * n1 + z2 * z2)
    w = 1.0 + g / (2.0 * (z0 * z0 / r0 + z1 * z1 / r1 + z2 * z2))
    if not lo < w < hi:
        w = 0.5 * (lo + hi)
    for _ in range(_NEWTON_MAX_ITER):
        d0, d1 = w + a0, w + a1
        q0, q1, q2 = n0 / d0, n1 / d1, z2 / w
        q0, q1, q2 = q0 * q0, q1 * q1, q2 * q2
        f = q0 + q1 + q2 - 1.0
        if f > 0.0:
            lo = w
        elif f < 0.0:
            hi = w
        else:
            return w
        df = -2.0 * (q0 / d0 + q1 / d1 + q2 / w)
        nxt = w - f / df
        if abs(nxt - w) <= 1e-15 * w or hi - lo <= 1e-15 * lo:
            return min(max(nxt, lo), hi)  # converged (to a few ulps)
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
            if nxt in (lo, hi):
                return nxt  # the bracket cannot shrink further
        w = nxt
    return w


def _closest3(
    e0: float, e1: float, e2: float, y0: float, y1: float, y2: float
) -> tuple[float, float, float]:
    """Closest surface point, general 3-D case (all ``y_i > 0``), sorted first octant."""
    r0, r1 = (e0 / e2) ** 2, (e1 / e2) ** 2
    z0, z1, z2 = y0 / e0, y1 / e1, y2 / e2
    w = _root(z0, z1, z2, r0, r1, z0 * z0 + z1 * z1 + z2 * z2 - 1.0)
    # x_i = r_i y_i / (s + r_i) with s = w - 1
    return r0 * y0 / (w - 1.0 + r0), r1 * y1 / (w - 1.0 + r1), y2 / w


def _closest2(e0: float, e1: float, y0: float, y1: float) -> tuple[float, float]:
    """Closest point on the ellipse ``(x0/e0)^2 + (x1/e1)^2 = 1``, ``e0 >= e1``, ``y >= 0``."""
    if y1 > _PLANE_MM:
        r0 = (e0 / e1) ** 2
        z0, z1 = max(y0, _PLANE_MM) / e0, y1 / e1
        w = _root(z0, 0.0, z1, r0, 1.0, z0 * z0 + z1 * z1 - 1.0)
        return r0 * max(y0, _PLANE_MM) / (w - 1.0 + r0), y1 / w
    n0, den0 = e0 * y0, e0 * e0 - e1 * e1
    if n0 < den0:
        xd0 = n0 / den0
        return e0 * xd0, e1 * math.sqrt(max(0.0, 1.0 - xd0 * xd0))
    return e0, 0.0


@dataclass(frozen=True)
class _Ellipsoid:
    """An axis-aligned ellipsoid in a form for scalar distance queries.

    ``order`` sorts the axes by decreasing radius (Eberly's convention ``e0 >= e1 >= e2``).
    """

    name: str
    organ: bool  # forbidden inside (organ) vs forbidden outside (cavity wall)
    center: Vec3
    radii: Vec3
    order: tuple[int, int, int]
    e: Vec3  # radii sorted, decreasing
    r: Vec3  # (e_i / e2)^2
    sphere: bool

    @classmethod
    def of(cls, name: str, organ: bool, center: Vec3, radii: Vec3) -> _Ellipsoid:
        order_list = sorted(range(3), key=lambda i: -radii[i])
        order = (order_list[0], order_list[1], order_list[2])
        e = (radii[order[0]], radii[order[1]], radii[order[2]])
        r = ((e[0] / e[2]) ** 2, (e[1] / e[2]) ** 2, 1.0)
        return cls(name, organ, center, radii, order, e, r, e[0] == e[2])

    @property
    def r_min(self) -> float:
        return self.e[2]

    @property
    def r_max(self) -> float:
        return self.e[0]

    def ellipsoidal_radius(self, x: Vec3) -> float:
        """``u = |D^-1 (x - c)|``: 1 on the surface, < 1 inside."""
        c, rr = self.center, self.radii
        ux, uy, uz = (x[0] - c[0]) / rr[0], (x[1] - c[1]) / rr[1], (x[2] - c[2]) / rr[2]
        return math.sqrt(ux * ux + uy * uy + uz * uz)

    def surface_distance(self, x: Vec3) -> tuple[float, Vec3]:
        """Unsigned distance from ``x`` to the surface and the unit outward normal there.

        Eberly (2013), "Distance from a point to an ellipse, an ellipsoid, or a
        hyperellipsoid", in the axes sorted ``e0 >= e1 >= e2`` and the first octant
        (``y = |x - c|``):

        * general case: the closest point is ``x_i = e_i^2 y_i / (t + e_i^2)`` where ``t``
          is the root of ``F(t) = sum((e_i y_i / (t + e_i^2))^2) - 1``, convex and decreasing;
          :func:`_root` solves it in ``w = (t + e_last^2) / e_last^2`` (full relative
          precision near the pole, where interior points of flat ellipsoids have their root);
        * ``y2 = 0`` (the point in the plane of the two largest axes): the closest point may
          leave that plane (Eberly's closed form), else the planar ellipse problem.

        Coordinates below :data:`_PLANE_MM` count as 0 (the distance is 1-Lipschitz: the
        error is below that).
        """
        c, o = self.center, self.order
        d = (x[0] - c[0], x[1] - c[1], x[2] - c[2])
        y0, y1, y2 = abs(d[o[0]]), abs(d[o[1]]), abs(d[o[2]])
        e0, e1, e2 = self.e
        if y2 > _PLANE_MM:
            x0, x1, x2 = _closest3(e0, e1, e2, max(y0, _PLANE_MM), max(y1, _PLANE_MM), y2)
        else:
            x0 = x1 = -1.0
            x2 = 0.0
            den0, den1 = e0 * e0 - e2 * e2, e1 * e1 - e2 * e2
            n0, n1 = e0 * y0, e1 * y1
            if n0 < den0 and n1 < den1:
                xd0, xd1 = n0 / den0, n1 / den1
                disc = 1.0 - xd0 * xd0 - xd1 * xd1
                if disc > 0.0:
                    x0, x1, x2 = e0 * xd0, e1 * xd1, e2 * math.sqrt(disc)
            if x0 < 0.0:
                x0, x1 = _closest2(e0, e1, y0, y1)
                x2 = 0.0
        dist = math.sqrt((x0 - y0) ** 2 + (x1 - y1) ** 2 + (x2 - y2) ** 2)
        # outward normal at the closest point: grad of sum((x/e)^2), back to the axes' order
        g0 = math.copysign(x0 / (e0 * e0), d[o[0]])
        g1 = math.copysign(x1 / (e1 * e1), d[o[1]])
        g2 = math.copysign(x2 / (e2 * e2), d[o[2]])
        gn = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        normal = [0.0, 0.0, 0.0]
        normal[o[0]], normal[o[1]], normal[o[2]] = g0 / gn, g1 / gn, g2 / gn
        return dist, (normal[0], normal[1], normal[2])

    def signed_distance(self, x: Vec3) -> float:
        """Distance to the surface, positive on the free side, mm (exact)."""
        if self.sphere:
            c = self.center
            dist = math.sqrt((x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2 + (x[2] - c[2]) ** 2)
            return dist - self.e[0] if self.organ else self.e[0] - dist
        dist, _ = self.surface_distance(x)
        inside = self.ellipsoidal_radius(x) < 1.0
        return (-dist if inside else dist) if self.organ else (dist if inside else -dist)

    def _sd_and_slope(self, a: Vec3, ab: Vec3, t: float) -> tuple[float, float]:
        """Organ signed distance at ``a + t ab`` and its derivative along ``ab``."""
        x = (a[0] + t * ab[0], a[1] + t * ab[1], a[2] + t * ab[2])
        dist, n = self.surface_distance(x)
        inside = self.ellipsoidal_radius(x) < 1.0
        slope = n[0] * ab[0] + n[1] * ab[1] + n[2] * ab[2]
        return (-dist if inside else dist), slope

    def segment_signed_distance(self, a: Vec3, b: Vec3) -> float:
        """Minimum organ signed distance over the segment a -> b, mm (to ~1e-7 mm).

        The signed distance to a convex body is convex, its gradient the outward unit normal
        at the closest surface point; along the segment its derivative ``n . (b - a)`` is
        increasing, so the minimum is at an end or at the derivative's root. The ``b`` end
        (the tip) is tried first, then ``a`` (the port); an interior minimum is bracketed
        from the scaled-space closest point (the segment's smallest ellipsoidal radius,
        closed form) and found by Illinois regula falsi (bisection when it stalls). Returns
        the smallest distance evaluated, within ~1e-7 mm above the minimum.
        """
        if self.sphere:
            return _sphere_segment_sd(a, b, self.center, self.e[0])
        ab = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
        f1, g1 = self._sd_and_slope(a, ab, 1.0)
        if g1 <= 0.0:
            return f1
        f0, g0 = self._sd_and_slope(a, ab, 0.0)
        if g0 >= 0.0:
            return f0
        best = min(f0, f1)
        t0, t1 = 0.0, 1.0
        # first guess: where the segment comes nearest the centre in the scaled space
        c, rr = self.center, self.radii
        sa = ((a[0] - c[0]) / rr[0], (a[1] - c[1]) / rr[1], (a[2] - c[2]) / rr[2])
        sab = (ab[0] / rr[0], ab[1] / rr[1], ab[2] / rr[2])
        den = sab[0] * sab[0] + sab[1] * sab[1] + sab[2] * sab[2]
        t = -(sa[0] * sab[0] + sa[1] * sab[1] + sa[2] * sab[2]) / den if den > 0.0 else 0.5
        if not 0.0 < t < 1.0:
            t = 0.5
        side = 0
        for _ in range(_SEGMENT_MAX_ITER):
            f, g = self._sd_and_slope(a, ab, t)
            best = min(best, f)
            if g > 0.0:
                t1, g1 = t, g
                if side == -1:
                    g0 *= 0.5
                side = -1
            elif g < 0.0:
                t0, g0 = t, g
                if side == 1:
                    g1 *= 0.5
                side = 1
            else:
                break
            if t1 - t0 <= _SEGMENT_T_TOL:
                break
            t = (t0 * g1 - t1 * g0) / (g1 - g0)
            if not t0 < t < t1:
                t = 0.5 * (t0 + t1)
        return best

    # --- cheap bounds, closed form --------------------------------------------------------
    def organ_segment_lower_bound(self, a: Vec3, b: Vec3) -> float:
        """A lower bound on :meth:`segment_signed_distance` (``-inf`` if the segment enters).

        Circumscribed sphere, and ``r_min (u - 1)`` with ``u`` the segment's smallest
        ellipsoidal radius (triangle inequality in the ``D^-1`` norm).
        """
        outer = _sphere_segment_sd(a, b, self.center, self.e[0])
        c, rr = self.center, self.radii
        sa = ((a[0] - c[0]) / rr[0], (a[1] - c[1]) / rr[1], (a[2] - c[2]) / rr[2])
        sab = ((b[0] - a[0]) / rr[0], (b[1] - a[1]) / rr[1], (b[2] - a[2]) / rr[2])
        u = _sphere_segment_sd(sa, (sa[0] + sab[0], sa[1] + sab[1], sa[2] + sab[2]), _O, 0.0)
        if u < 1.0:
            return -math.inf
        return max(outer, self.e[2] * (u - 1.0))

    def cavity_point_lower_bound(self, x: Vec3) -> float:
        """A lower bound on the cavity wall's signed distance at ``x`` (``-inf`` outside)."""
        u = self.ellipsoidal_radius(x)
        if u >= 1.0:
            return -math.inf
        c = self.center
        dist_c = math.sqrt((x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2 + (x[2] - c[2]) ** 2)
        return max(self.e[2] * (1.0 - u), self.e[2] - dist_c)


_O: Vec3 = (0.0, 0.0, 0.0)


# --------------------------------------------------------------------------- clearance model


class ClearanceModel:
    """Per-surface clearance of one configuration's tip and shaft, scalar.

    Built once per scene (:meth:`from_scene`). :meth:`below` is the per-cycle query.
    """

    def __init__(
        self,
        port_mm: Vec3,
        surfaces: tuple[_Ellipsoid, ...] | None,
        scene: SceneLike,
    ) -> None:
        self.port_mm = port_mm
        self.surfaces = surfaces
        self.scene = scene
        names = (
            tuple(s.name for s in surfaces) if surfaces is not None else tuple(scene.surface_names)
        )
        self.surface_names: tuple[str, ...] = names
        self.organ_names: frozenset[str] = (
            frozenset(s.name for s in surfaces if s.organ)
            if surfaces is not None
            else frozenset(names)
        )

    @classmethod
    def from_scene(cls, scene: SceneLike) -> ClearanceModel:
        """Scalar evaluators for an analytic scene's ellipsoids; the generic path otherwise."""
        port = [float(v) for v in np.asarray(scene.port_mm, dtype=np.float64).ravel()]
        prims: Any = getattr(scene, "primitives", None)
        surfaces: list[_Ellipsoid] | None = None
        if prims is not None:
            surfaces = []
            for p in prims:
                try:
                    c = [float(v) for v in np.asarray(p.center_mm, dtype=np.float64).ravel()]
                    r = [float(v) for v in np.asarray(p.radii_mm, dtype=np.float64).ravel()]
                    organ = p.forbidden == "inside"
                    name = str(p.name)
                except AttributeError:
                    surfaces = None
                    break
                surfaces.append(_Ellipsoid.of(name, organ, (c[0], c[1], c[2]), (r[0], r[1], r[2])))
        return cls(
            (port[0], port[1], port[2]),
            tuple(surfaces) if surfaces is not None else None,
            scene,
        )

    def exact(self, tip_mm: Vec3, pivot_error_mm: float = 0.0) -> dict[str, float]:
        """Every surface's clearance (organs: shaft and tip, less the pivot error), mm."""
        if self.surfaces is None:
            return self._generic(tip_mm, pivot_error_mm)
        out: dict[str, float] = {}
        for s in self.surfaces:
            if s.organ:
                out[s.name] = s.segment_signed_distance(self.port_mm, tip_mm) - pivot_error_mm
            else:
                out[s.name] = s.signed_distance(tip_mm)
        return out

    def below(
        self, tip_mm: Vec3, threshold_mm: float, pivot_error_mm: float = 0.0
    ) -> list[tuple[str, float]]:
        """Surfaces whose clearance is below ``threshold_mm``, with the exact value, mm.

        Surfaces that a closed-form lower bound clears are not solved exactly.
        """
        if self.surfaces is None:
            return [
                (k, v) for k, v in self._generic(tip_mm, pivot_error_mm).items() if v < threshold_mm
            ]
        out: list[tuple[str, float]] = []
        port = self.port_mm
        for s in self.surfaces:
            if s.sphere:
                if s.organ:
                    v = _sphere_segment_sd(port, tip_mm, s.center, s.e[0]) - pivot_error_mm
                else:
                    v = s.signed_distance(tip_mm)
            elif s.organ:
                if s.organ_segment_lower_bound(port, tip_mm) - pivot_error_mm >= threshold_mm:
                    continue
                v = s.segment_signed_distance(port, tip_mm) - pivot_error_mm
            else:
                if s.cavity_point_lower_bound(tip_mm) >= threshold_mm:
                    continue
                v = s.signed_distance(tip_mm)
            if not v >= threshold_mm:
                out.append((s.name, v))
        return out

    def _generic(self, tip_mm: Vec3, pivot_error_mm: float) -> dict[str, float]:
        c = self.scene.clearance_mm(np.asarray([tip_mm], dtype=np.float64))
        return {
            k: float(np.asarray(v).ravel()[0]) - (pivot_error_mm if k in self.organ_names else 0.0)
            for k, v in c.items()
        }


# --------------------------------------------------------------------------- vectorised


@dataclass(frozen=True)
class SurfaceProfile:
    """One surface's clearance over a trajectory's samples.

    ``worst_mm`` and ``worst_index``: the exact minimum and where. ``below``: (K,) mask of the
    samples whose exact clearance is under the threshold; ``values_mm``: (K,) exact where
    ``below`` (and wherever else computed), ``nan`` where a bound cleared the sample.
    """

    name: str
    organ: bool
    worst_mm: float
    worst_index: int
    below: NDArray[np.bool_]
    values_mm: FloatArray


def _seg_sphere_sd(a: FloatArray, b: FloatArray, c: FloatArray, r: float) -> FloatArray:
    ab = b - a
    t = np.clip(
        np.einsum("ni,ni->n", c - a, ab) / np.maximum(np.einsum("ni,ni->n", ab, ab), 1e-300),
        0.0,
        1.0,
    )
    return np.asarray(np.linalg.norm(a + t[:, None] * ab - c, axis=1) - r)


def clearance_profile(
    scene: SceneLike,
    tips_mm: FloatArray,
    pivot_error_mm: FloatArray,
    threshold_mm: float,
    *,
    hard_mm: float = 0.0,
) -> list[SurfaceProfile]:
    """Clearance of tips (K, 3) mm and shafts (port -> tip) to every surface, over samples.

    Organ values are less ``pivot_error_mm`` (K,). Rows of ``tips_mm`` must be finite.
    Analytic scenes: spheres in closed form (vectorised); ellipsoids get vectorised
    closed-form bounds, then the exact scalar distance only where a bound cannot prove the
    clearance above ``threshold_mm``, and for the minimum by branch and bound (samples in
    increasing order of their lower bound until the bound comes within
    :data:`WORST_TOL_MM` + :data:`WORST_TOL_FRACTION` x (margin over ``hard_mm``) of the best
    exact value; the minimum is exact to that tolerance, every threshold decision exactly).
    Other scenes: ``scene.clearance_mm`` on all samples.
    """
    tips = np.atleast_2d(np.asarray(tips_mm, dtype=np.float64))
    k = tips.shape[0]
    pe = np.asarray(pivot_error_mm, dtype=np.float64).reshape(k)
    model = ClearanceModel.from_scene(scene)
    out: list[SurfaceProfile] = []
    if k == 0:
        for name in model.surface_names:
            empty = np.zeros(0)
            out.append(
                SurfaceProfile(name, name in model.organ_names, math.inf, 0, empty > 0, empty)
            )
        return out
    if model.surfaces is None:
        for name, vals in scene.clearance_mm(tips).items():
            organ = name in model.organ_names
            v = np.asarray(vals, dtype=np.float64) - (pe if organ else 0.0)
            i = int(np.argmin(v))
            out.append(SurfaceProfile(name, organ, float(v[i]), i, ~(v >= threshold_mm), v))
        return out
    port = np.asarray(model.port_mm, dtype=np.float64)
    ports = np.broadcast_to(port, tips.shape)
    for s in model.surfaces:
        c = np.asarray(s.center, dtype=np.float64)
        radii = np.asarray(s.radii, dtype=np.float64)
        if s.sphere:
            if s.organ:
                values = _seg_sphere_sd(ports, tips, c, s.e[0]) - pe
            else:
                values = s.e[0] - np.linalg.norm(tips - c, axis=1)
            i = int(np.argmin(values))
            below = ~(values >= threshold_mm)
            out.append(SurfaceProfile(s.name, s.organ, float(values[i]), i, below, values))
            continue
        if s.organ:
            su = _seg_sphere_sd((ports - c) / radii, (tips - c) / radii, np.zeros(3), 0.0)
            lb = np.maximum(_seg_sphere_sd(ports, tips, c, s.r_max), s.r_min * (su - 1.0))
            lb = np.where(su >= 1.0, lb, -np.inf) - pe
        else:
            u = np.linalg.norm((tips - c) / radii, axis=1)
            dc = np.linalg.norm(tips - c, axis=1)
            lb = np.where(u < 1.0, np.maximum(s.r_min * (1.0 - u), s.r_min - dc), -np.inf)
        values = np.full(k, np.nan)

        def exact(i: int, s: _Ellipsoid = s) -> float:
            tip = (float(tips[i, 0]), float(tips[i, 1]), float(tips[i, 2]))
            if s.organ:
                return s.segment_signed_distance(model.port_mm, tip) - float(pe[i])
            return s.signed_distance(tip)

        for idx in np.flatnonzero(~(lb >= threshold_mm)).tolist():
            values[idx] = exact(idx)
        best_i, best = -1, math.inf
        if np.any(np.isfinite(values)):
            best_i = int(np.nanargmin(values))
            best = float(values[best_i])
        for i in np.argsort(lb, kind="stable"):
            if lb[i] >= best - (WORST_TOL_MM + WORST_TOL_FRACTION * max(0.0, best - hard_mm)):
                break
            if math.isnan(values[i]):
                values[i] = exact(int(i))
            if values[i] < best:
                best_i, best = int(i), float(values[i])
        below = np.isfinite(values) & ~(values >= threshold_mm)
        out.append(SurfaceProfile(s.name, s.organ, best, max(best_i, 0), below, values))
    return out
