"""Scenes: the cavity and the organs around the trocar port, and the radial map r(theta, phi).

Frames and units: patient frame, mm, z up; the port ``p`` is on the abdominal wall and the
cavity lies below it. Directions from the port are ``e(theta, phi) = (sin t cos f,
sin t sin f, cos t)`` over the lower hemisphere ``theta in [pi/2, pi]`` (paper Sec.
"Collision region in joint space").

The free space is star-shaped around the port: the tip at depth ``d`` along
``e(theta, phi)`` is free iff ``d < r(theta, phi)``, where ``r`` is the distance to the first
forbidden surface along the ray. Because the forceps shaft lies on the same ray between the
port and the tip, this one test covers tip and shaft exactly (FIELD-NOTES).

A scene is built from analytic ellipsoids (a sphere is an ellipsoid with equal radii). Each
primitive says which side is forbidden: the cavity wall forbids its outside, an organ its
inside. Mesh scenes (``planning.mesh``) provide the same interface by ray casting;
``planning.mesh.load_scene`` loads any scene (this module imports no mesh code).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator

from planning.kinematics import ArmSetup

FloatArray = NDArray[np.float64]

Forbidden = Literal["inside", "outside"]


class EllipsoidSpec(BaseModel):
    """An axis-aligned ellipsoid; ``forbidden`` says which side the tool must not enter."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    kind: Literal["cavity", "organ"]
    center_mm: tuple[float, float, float]
    radii_mm: tuple[float, float, float]
    forbidden: Forbidden

    @field_validator("radii_mm")
    @classmethod
    def _positive(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(r) and r > 0 for r in v):
            raise ValueError(f"radii_mm must be finite and positive, got {v}")
        return v


class SceneSpec(BaseModel):
    """A scene as data: primitives plus the operating-room set-up (port and base)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    description: str
    setup: ArmSetup
    primitives: tuple[EllipsoidSpec, ...] = Field(min_length=1)
    default_start_mm: tuple[float, float, float]
    default_goal_mm: tuple[float, float, float]


class Scene(Protocol):
    """What planners, metrics and safety checks need from any scene (analytic or mesh).

    All points are (N, 3) mm in the patient frame; clearances are signed (positive in free
    space) and keyed by surface name.
    """

    name: str
    setup: ArmSetup

    @property
    def port_mm(self) -> FloatArray:
        """The trocar port, (3,), mm."""
        ...

    @property
    def surface_names(self) -> tuple[str, ...]:
        """Names of the bounding surfaces (cavity wall first, then organs)."""
        ...

    def radial_distance_mm(self, directions: FloatArray) -> FloatArray:
        """``r`` along unit directions (N, 3) from the port, (N,), mm."""
        ...

    def boundary_primitive(self, directions: FloatArray) -> NDArray[np.int_]:
        """Index into :attr:`surface_names` of the surface each ray hits first, (N,)."""
        ...

    def is_free(self, tip_mm_patient: FloatArray, margin_mm: float = 0.0) -> NDArray[np.bool_]:
        """Exact star-shaped test for tip and shaft, (N,)."""
        ...

    def inflated(self, margin_mm: float) -> Scene:
        """The scene with its forbidden regions grown by about ``margin_mm``."""
        ...

    def clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, FloatArray]:
        """Per-sample clearance of tip and shaft to each surface (cavity: tip only), mm."""
        ...

    def min_clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, tuple[float, int]]:
        """Minimum clearance over the samples and its index, per surface."""
        ...

    def clearance_below_mm(
        self, tip_mm_patient: FloatArray, limit_mm: float
    ) -> tuple[str, float, int] | None:
        """``None`` if tip and shaft keep at least ``limit_mm`` from every surface at every
        sample; else the surface with the lowest clearance, its exact minimum and where."""
        ...

    def export(self) -> dict[str, object]:
        """Plain data describing the scene, for independent checks."""
        ...


def direction(theta_rad: FloatArray, phi_rad: FloatArray) -> FloatArray:
    """``e(theta, phi)``, shapes (N,), (N,) -> (N, 3)."""
    st = np.sin(theta_rad)
    return np.stack([st * np.cos(phi_rad), st * np.sin(phi_rad), np.cos(theta_rad)], axis=-1)


def angles_of(directions: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Inverse of :func:`direction`: unit (N, 3) -> theta in [0, pi], phi in [0, 2 pi)."""
    d = np.atleast_2d(directions)
    theta = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    phi = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2.0 * np.pi)
    return theta, phi


@dataclass(frozen=True)
class Ellipsoid:
    """Numeric form of :class:`EllipsoidSpec`."""

    name: str
    kind: str
    center_mm: FloatArray
    radii_mm: FloatArray
    forbidden: Forbidden

    def implicit(self, x_mm: FloatArray) -> FloatArray:
        """``F(x) = sum(((x - c)/r)^2) - 1``, negative inside, (N, 3) -> (N,)."""
        u = (np.atleast_2d(x_mm) - self.center_mm) / self.radii_mm
        return np.asarray(np.einsum("ni,ni->n", u, u) - 1.0)

    def implicit_grad_hess(self, x_mm: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``grad F`` (N, 3) and ``Hess F`` (3, 3) of :meth:`implicit`."""
        inv_r2 = 1.0 / self.radii_mm**2
        grad = 2.0 * (np.atleast_2d(x_mm) - self.center_mm) * inv_r2
        return grad, np.diag(2.0 * inv_r2)

    def forbidden_value(self, x_mm: FloatArray) -> FloatArray:
        """A function negative in the forbidden region and positive in free space, (N,)."""
        f = self.implicit(x_mm)
        return f if self.forbidden == "inside" else -f

    def ray_hit_mm(self, origin_mm: FloatArray, directions: FloatArray) -> FloatArray:
        """Distance along unit rays from ``origin`` to this surface bounding free space.

        For ``forbidden='inside'`` (an organ): the first entry, ``inf`` on a miss.
        For ``forbidden='outside'`` (the cavity wall, origin inside or on it): the exit.
        Returns (N,) mm; only hits at ``t > 0`` count.
        """
        d = np.atleast_2d(directions) / self.radii_mm
        o = (origin_mm - self.center_mm) / self.radii_mm
        a = np.einsum("ni,ni->n", d, d)
        b = 2.0 * d @ o
        c = float(o @ o) - 1.0
        disc = b * b - 4.0 * a * c
        out = np.full(a.shape, np.inf)
        hit = disc >= 0.0
        sq = np.sqrt(np.where(hit, disc, 0.0))
        t_far = (-b + sq) / (2.0 * a)
        t_near = (-b - sq) / (2.0 * a)
        if self.forbidden == "outside":
            out = np.where(hit & (t_far > 0.0), t_far, 0.0)
        else:
            t = np.where(t_near > 0.0, t_near, np.where(t_far > 0.0, 0.0, np.inf))
            out = np.where(hit, t, np.inf)
        return np.asarray(out)

    @property
    def is_sphere(self) -> bool:
        """All three radii equal."""
        return bool(np.ptp(self.radii_mm) == 0.0)

    def surface_distance_mm(self, x_mm: FloatArray, iterations: int = 120) -> FloatArray:
        """Unsigned Euclidean distance from points (N, 3) to the ellipsoid surface, mm.

        Spheres: ``| |x - c| - r |``. Ellipsoids: Eberly's method ("Distance from a point to
        an ellipse, an ellipsoid, or a hyperellipsoid", 2013). With the semi-axes sorted
        ``e0 >= e1 >= e2`` and the point folded into the first octant, the closest point
        solves ``F(s) = sum((r_i z_i / (s + r_i))^2) - 1 = 0`` (``r_i = (e_i/e2)^2``,
        ``z_i = y_i/e_i``), ``F`` convex and decreasing on ``s > -1``; safeguarded Newton
        inside the bisection bracket, run until every point has converged. A point on the
        plane of the shortest axis (``y2 = 0``) is Eberly's special case: its root sits on the
        pole ``s = -1`` and the closest point is found in closed form (or on the ellipse
        ``x2 = 0``).
        """
        x = np.atleast_2d(x_mm)
        if self.is_sphere:
            return np.asarray(np.abs(np.linalg.norm(x - self.center_mm, axis=1) - self.radii_mm[0]))
        y = np.abs(x - self.center_mm)
        order = np.argsort(-self.radii_mm, kind="stable")
        e = self.radii_mm[order]
        y = y[:, order]
        dist = _eberly_distance(e, y, iterations)
        plane = y[:, 2] <= 1e-9 * e[2]
        if plane.any():
            dist[plane] = _eberly_plane_case(e, y[plane], iterations)
        return dist

    def signed_distance_mm(self, x_mm: FloatArray) -> FloatArray:
        """Distance to the surface, positive on the free side, (N,), mm."""
        d = self.surface_distance_mm(x_mm)
        return np.asarray(np.where(self.forbidden_value(x_mm) >= 0.0, d, -d))

    def segment_distance_mm(self, a_mm: FloatArray, b_mm: FloatArray) -> FloatArray:
        """Minimum signed distance over segments a -> b (N, 3) for a forbidden inside.

        Spheres: closed form (closest point of the segment to the centre). Ellipsoids: the
        distance to a convex body is convex and smooth along a segment outside it; a
        33-point grid brackets the minimum, a 17-point grid refines it and a parabola
        through the best three samples locates it (error well below 0.01 mm for organ-sized
        ellipsoids; the tests compare with 2001-point sampling).
        """
        a, b = np.atleast_2d(a_mm), np.atleast_2d(b_mm)
        ab = b - a
        if self.is_sphere:
            t = np.clip(
                np.einsum("ni,ni->n", self.center_mm - a, ab)
                / np.maximum(np.einsum("ni,ni->n", ab, ab), 1e-300),
                0.0,
                1.0,
            )
            closest = a + t[:, None] * ab
            return np.asarray(np.linalg.norm(closest - self.center_mm, axis=1) - self.radii_mm[0])

        def dist(t: FloatArray) -> FloatArray:  # t (N, m) -> (N, m), one batched call
            pts = a[:, None, :] + t[:, :, None] * ab[:, None, :]
            return self.signed_distance_mm(pts.reshape(-1, 3)).reshape(t.shape)

        n = a.shape[0]
        rows = np.arange(n)
        # coarse grid, a fine grid in the bracket around its minimum, then the vertex of
        # the parabola through the best three fine samples (the distance is smooth and
        # convex along the segment): three batched evaluations in all.
        grid = np.linspace(0.0, 1.0, 33)
        vals = dist(np.broadcast_to(grid, (n, 33)))
        k = np.argmin(vals, axis=1)
        lo = grid[np.maximum(k - 1, 0)]
        hi = grid[np.minimum(k + 1, 32)]
        fine = lo[:, None] + np.linspace(0.0, 1.0, 17)[None, :] * (hi - lo)[:, None]
        fvals = dist(fine)
        j = np.clip(np.argmin(fvals, axis=1), 1, 15)
        t0, t1, t2 = fine[rows, j - 1], fine[rows, j], fine[rows, j + 1]
        f0, f1, f2 = fvals[rows, j - 1], fvals[rows, j], fvals[rows, j + 1]
        den = (t1 - t0) * (f1 - f2) - (t1 - t2) * (f1 - f0)
        num = (t1 - t0) ** 2 * (f1 - f2) - (t1 - t2) ** 2 * (f1 - f0)
        with np.errstate(divide="ignore", invalid="ignore"):
            tv = np.where(np.abs(den) > 1e-300, t1 - 0.5 * num / den, t1)
        tv = np.clip(np.nan_to_num(tv, nan=0.5), t0, t2)
        best = np.minimum(dist(tv[:, None])[:, 0], fvals.min(axis=1))
        return np.asarray(best)

    def segment_distance_bounds_mm(
        self, a_mm: FloatArray, b_mm: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bounds (N,), (N,) on :meth:`segment_distance_mm`, cheaply.

        The circumscribed and inscribed spheres, and the ellipsoidal radius: with ``u`` the
        smallest ``|D^-1 (x - c)|`` on the segment, ``r_min (u - 1) <= distance <= r_max
        (u - 1)`` (triangle inequality in the ``D^-1`` norm) for segments outside (u >= 1).
        """
        a, b = np.atleast_2d(a_mm), np.atleast_2d(b_mm)
        outer = Ellipsoid(
            self.name, self.kind, self.center_mm, np.full(3, self.radii_mm.max()), self.forbidden
        )
        inner = Ellipsoid(
            self.name, self.kind, self.center_mm, np.full(3, self.radii_mm.min()), self.forbidden
        )
        lower = outer.segment_distance_mm(a, b)
        upper = inner.segment_distance_mm(a, b)
        sa = (a - self.center_mm) / self.radii_mm
        sab = (b - a) / self.radii_mm
        t = np.clip(
            -np.einsum("ni,ni->n", sa, sab) / np.maximum(np.einsum("ni,ni->n", sab, sab), 1e-300),
            0.0,
            1.0,
        )
        u = np.linalg.norm(sa + t[:, None] * sab, axis=1)
        outside = u >= 1.0
        lower = np.where(outside, np.maximum(lower, self.radii_mm.min() * (u - 1.0)), lower)
        upper = np.where(outside, np.minimum(upper, self.radii_mm.max() * (u - 1.0)), upper)
        return np.asarray(lower), np.asarray(upper)

    def min_segment_distance_mm(self, a_mm: FloatArray, b_mm: FloatArray) -> tuple[float, int]:
        """``min`` over segments of :meth:`segment_distance_mm`, and which segment, exactly.

        Only segments whose lower bound (:meth:`segment_distance_bounds_mm`) beats the best
        upper bound are solved exactly.
        """
        a, b = np.atleast_2d(a_mm), np.atleast_2d(b_mm)
        if self.is_sphere:
            d = self.segment_distance_mm(a, b)
            i = int(np.argmin(d))
            return float(d[i]), i
        lower, upper = self.segment_distance_bounds_mm(a, b)
        cand = np.flatnonzero(lower <= upper.min())
        d = self.segment_distance_mm(a[cand], b[cand])
        j = int(np.argmin(d))
        return float(d[j]), int(cand[j])

    def segment_distance_below_mm(
        self, a_mm: FloatArray, b_mm: FloatArray, limit_mm: float
    ) -> tuple[float, int] | None:
        """``None`` if every segment keeps ``limit_mm``; else the exact minimum and where.

        Cheapest bound first: the circumscribed sphere's closed-form distance bounds every
        segment from below; only those below the limit get the ellipsoidal-radius bound
        (:meth:`segment_distance_bounds_mm`), and only those still below it are solved
        exactly.
        """
        a, b = np.atleast_2d(a_mm), np.atleast_2d(b_mm)
        if self.is_sphere:
            d = self.segment_distance_mm(a, b)
            i = int(np.argmin(d))
            return (float(d[i]), i) if d[i] < limit_mm else None
        ab = b - a
        t = np.clip(
            np.einsum("ni,ni->n", self.center_mm - a, ab)
            / np.maximum(np.einsum("ni,ni->n", ab, ab), 1e-300),
            0.0,
            1.0,
        )
        gap = a + t[:, None] * ab - self.center_mm
        near = np.sqrt(np.einsum("ni,ni->n", gap, gap)) - self.radii_mm.max()
        cand = np.flatnonzero(near < limit_mm)
        if cand.size == 0:
            return None
        lower, _ = self.segment_distance_bounds_mm(a[cand], b[cand])
        cand = cand[lower < limit_mm]
        if cand.size == 0:
            return None
        d = self.segment_distance_mm(a[cand], b[cand])
        j = int(np.argmin(d))
        return (float(d[j]), int(cand[j])) if d[j] < limit_mm else None


def _eberly_root(
    rz: FloatArray, r: FloatArray, lo: FloatArray, hi: FloatArray, iterations: int
) -> FloatArray:
    """Root of ``sum((rz_i / (s + r_i))^2) = 1`` in ``[lo, hi]`` per row (Eberly's ``F``).

    Newton on ``H(s) = (F(s) + 1)^(-1/2) - 1`` (same root, increasing): near the poles
    ``s = -r_i``, where ``F`` blows up, ``H`` is nearly linear (``(s + r_2) / |rz_2| - 1``
    when one term dominates), so Newton does not crawl as it does on ``F`` from a point
    deep inside (two equal short axes were the slow case: over 20 iterations). It starts
    at the bracket's left end and falls back to bisection whenever a step leaves the
    bracket; a step that lands *on* a bracket end is a converged one (counting it as outside
    once sent converged rows back to bisection: about 50 iterations per call). Now at most
    about a dozen.
    """
    s = lo.copy()
    for _ in range(iterations):
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / (s[:, None] + r)
            ratio = rz * inv
            q = np.einsum("ni,ni->n", ratio, ratio)  # F + 1
            dq = -2.0 * np.einsum("ni,ni->n", ratio * ratio, inv)  # F'
            root_q = np.sqrt(q)
            h = 1.0 / root_q - 1.0
            dh = -0.5 * dq / (q * root_q)
        lo = np.where(h < 0.0, s, lo)
        hi = np.where(h < 0.0, hi, s)
        with np.errstate(divide="ignore", invalid="ignore"):
            newton = s - h / dh
        inside = (newton >= lo) & (newton <= hi) & np.isfinite(newton)
        s_next = np.where(inside, newton, 0.5 * (lo + hi))
        done = bool(np.all(np.abs(s_next - s) <= 1e-14 * (1.0 + np.abs(s))))
        s = s_next
        if done:
            break
    return s


def _eberly_closest(e: FloatArray, y: FloatArray, iterations: int) -> tuple[FloatArray, FloatArray]:
    """The closest points (N, k) of the (hyper)ellipse with ``e`` sorted descending to the
    first-octant points ``y`` (N, k), and each point's level ``g = |y / e|^2 - 1`` (N,)."""
    z = y / e
    g = np.einsum("ni,ni->n", z, z) - 1.0
    r = (e / e[-1]) ** 2
    rz = r * z
    lo = np.where(g < 0.0, z[:, -1] - 1.0, 0.0)
    hi = np.where(g < 0.0, 0.0, np.linalg.norm(rz, axis=1) - 1.0)
    s = _eberly_root(rz, r, lo, hi, iterations)
    with np.errstate(divide="ignore", invalid="ignore"):
        closest = r * y / (s[:, None] + r)
    return closest, g


def _eberly_distance(e: FloatArray, y: FloatArray, iterations: int) -> FloatArray:
    """Distance from first-octant points ``y`` (N, k) to the (hyper)ellipse with ``e`` sorted
    descending; the general case of Eberly's algorithm."""
    closest, g = _eberly_closest(e, y, iterations)
    out = np.linalg.norm(closest - y, axis=1)
    return np.asarray(np.where(np.abs(g) < 1e-15, 0.0, out))


def _eberly_plane_case(e: FloatArray, y: FloatArray, iterations: int) -> FloatArray:
    """Points with ``y2 = 0`` (the plane of the shortest semi-axis ``e2``).

    If ``e_i y_i < e_i^2 - e2^2`` for i = 0, 1 and ``d = 1 - sum((e_i y_i/(e_i^2 - e2^2))^2)``
    is positive, the closest point is ``x_i = e_i^2 y_i/(e_i^2 - e2^2)``, ``x2 = e2 sqrt(d)``;
    otherwise it lies on the ellipse ``x2 = 0`` (a 2-D Eberly problem).
    """
    e2 = e[2]
    out = np.empty(y.shape[0])
    denom = e[:2] ** 2 - e2**2
    numer = e[:2] * y[:, :2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xde = numer / denom
        ok = np.all(numer < denom, axis=1) & (denom.min() > 0)
        discr = 1.0 - np.sum(xde**2, axis=1)
    inner = ok & (discr > 0.0)
    if inner.any():
        x01 = e[:2] * xde[inner]
        x2 = e2 * np.sqrt(discr[inner])
        out[inner] = np.sqrt(np.sum((x01 - y[inner, :2]) ** 2, axis=1) + x2**2)
    rest = ~inner
    if rest.any():
        out[rest] = _eberly_distance(e[:2], y[rest, :2], iterations)
    return out


class RayCastScene:
    """``r(theta, phi)`` from per-surface ray hits: subclasses give ``_hits(directions)``,
    (N, 3) unit rays -> (N, S) mm from the port to each surface (no hemisphere mask)."""

    def _hits(self, directions: FloatArray) -> FloatArray:
        raise NotImplementedError

    def radial_distance_mm(self, directions: FloatArray) -> FloatArray:
        """``r(theta, phi)`` along unit directions (N, 3): the first forbidden surface, mm.

        Rays with ``z >= 0`` (not into the lower hemisphere) get 0.
        """
        d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
        r = np.min(self._hits(d), axis=1)
        return np.asarray(np.where(d[:, 2] < 0.0, r, 0.0))

    def boundary_primitive(self, directions: FloatArray) -> NDArray[np.int_]:
        """Index into ``surface_names`` of the surface each ray meets first, (N,)."""
        return np.asarray(np.argmin(self._hits(directions), axis=1))

    def radial_map(self, theta_rad: FloatArray, phi_rad: FloatArray) -> FloatArray:
        """``r(theta, phi)`` on angle arrays of equal shape, mm."""
        shape = np.shape(theta_rad)
        e = direction(np.ravel(theta_rad), np.ravel(phi_rad))
        return self.radial_distance_mm(e).reshape(shape)


class AnalyticScene(RayCastScene):
    """A scene of analytic ellipsoids; implements :class:`RadialScene` in closed form."""

    def __init__(self, spec: SceneSpec) -> None:
        self.spec = spec
        self.name = spec.name
        self.setup = spec.setup
        self.primitives = tuple(
            Ellipsoid(
                p.name,
                p.kind,
                np.asarray(p.center_mm, dtype=np.float64),
                np.asarray(p.radii_mm, dtype=np.float64),
                p.forbidden,
            )
            for p in spec.primitives
        )

    @cached_property
    def port_mm(self) -> FloatArray:
        """The trocar port ``p``, (3,), mm, patient frame."""
        return np.asarray(self.setup.port_mm_patient, dtype=np.float64)

    @property
    def surface_names(self) -> tuple[str, ...]:
        """Primitive names in order."""
        return tuple(p.name for p in self.primitives)

    def inflated(self, margin_mm: float) -> AnalyticScene:
        """Organs grown and the cavity shrunk by ``margin_mm`` per semi-axis.

        For the paper's near-spherical primitives this approximates the ``margin_mm``
        offset surface; the planners verify final paths with exact Euclidean clearance.
        """
        prims = []
        for p in self.spec.primitives:
            grow = margin_mm if p.forbidden == "inside" else -margin_mm
            prims.append(
                p.model_copy(update={"radii_mm": tuple(float(r + grow) for r in p.radii_mm)})
            )
        return AnalyticScene(self.spec.model_copy(update={"primitives": tuple(prims)}))

    @property
    def organs(self) -> tuple[Ellipsoid, ...]:
        """Primitives whose inside is forbidden."""
        return tuple(p for p in self.primitives if p.forbidden == "inside")

    @cached_property
    def _ray_tables(self) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Per primitive: ``1 / radii`` (P, 3), the port in scaled coordinates (P, 3) and
        whether its outside is forbidden (P,): :meth:`Ellipsoid.ray_hit_mm` for all at once."""
        inv = np.stack([1.0 / p.radii_mm for p in self.primitives])
        o = np.stack([(self.port_mm - p.center_mm) / p.radii_mm for p in self.primitives])
        outside = np.array([p.forbidden == "outside" for p in self.primitives])
        return inv, o, outside

    def _hits(self, directions: FloatArray) -> FloatArray:
        """Distance along unit rays (N, 3) from the port to each primitive, (N, P), mm.

        The same quadratic as :meth:`Ellipsoid.ray_hit_mm`, for all primitives in one pass.
        """
        d = np.atleast_2d(directions)
        inv, o, outside = self._ray_tables
        ds = d[:, None, :] * inv[None]  # (N, P, 3)
        a = np.einsum("npi,npi->np", ds, ds)
        b = 2.0 * np.einsum("npi,pi->np", ds, o)
        c = np.einsum("pi,pi->p", o, o) - 1.0
        disc = b * b - 4.0 * a * c
        hit = disc >= 0.0
        sq = np.sqrt(np.where(hit, disc, 0.0))
        t_far = (-b + sq) / (2.0 * a)
        t_near = (-b - sq) / (2.0 * a)
        exit_hit = np.where(hit & (t_far > 0.0), t_far, 0.0)
        entry = np.where(t_near > 0.0, t_near, np.where(t_far > 0.0, 0.0, np.inf))
        entry = np.where(hit, entry, np.inf)
        return np.asarray(np.where(outside[None], exit_hit, entry))

    def is_free(self, tip_mm_patient: FloatArray, margin_mm: float = 0.0) -> NDArray[np.bool_]:
        """Exact star-shaped test for tip and shaft: depth < r(direction) - margin, (N,)."""
        v = np.atleast_2d(tip_mm_patient) - self.port_mm
        depth = np.sqrt(np.einsum("ni,ni->n", v, v))
        below = v[:, 2] < 0.0
        # rays through the port itself (depth 0) are not below it: any unit vector will do
        e = v / np.where(below, depth, 1.0)[:, None]
        r = np.min(self._hits(e), axis=1)
        return np.asarray(below & (depth < r - margin_mm))

    def forbidden_value(self, x_mm: FloatArray) -> FloatArray:
        """Negative inside any forbidden region (min over primitives), (N,)."""
        return np.asarray(
            np.min(np.stack([p.forbidden_value(x_mm) for p in self.primitives]), axis=0)
        )

    def tip_clearance_mm(self, x_mm: FloatArray) -> dict[str, FloatArray]:
        """Signed distance from points (N, 3) to each primitive's surface, mm.

        Positive in free space, negative inside the forbidden side; keyed by name.
        """
        return {p.name: p.signed_distance_mm(x_mm) for p in self.primitives}

    def shaft_clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, FloatArray]:
        """Minimum signed distance from each shaft segment (port -> tip) to each organ, mm.

        Returns ``{organ name: (N,)}``; the tip end is included. The cavity wall is
        excluded: the shaft meets it at the port by construction.
        """
        tips = np.atleast_2d(tip_mm_patient)
        port = np.broadcast_to(self.port_mm, tips.shape)
        return {o.name: o.segment_distance_mm(port, tips) for o in self.organs}

    def clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, FloatArray]:
        """Euclidean clearance per primitive for tips (N, 3), signed, mm, per sample.

        Organs: the minimum over the whole shaft segment including the tip. Cavity wall:
        the tip's distance.
        """
        out = self.tip_clearance_mm(tip_mm_patient)
        out.update(self.shaft_clearance_mm(tip_mm_patient))
        return out

    def min_clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, tuple[float, int]]:
        """Minimum of :meth:`clearance_mm` over the samples, and where, per primitive."""
        tips = np.atleast_2d(tip_mm_patient)
        out: dict[str, tuple[float, int]] = {}
        for p in self.primitives:
            if p.forbidden == "inside":
                port = np.broadcast_to(self.port_mm, tips.shape)
                out[p.name] = p.min_segment_distance_mm(port, tips)
            else:
                d = p.signed_distance_mm(tips)
                i = int(np.argmin(d))
                out[p.name] = (float(d[i]), i)
        return out

    def clearance_below_mm(
        self, tip_mm_patient: FloatArray, limit_mm: float
    ) -> tuple[str, float, int] | None:
        """``None`` if every sample keeps ``limit_mm``; else the worst surface, its exact
        minimum clearance and the sample's index (the same check as
        :meth:`min_clearance_mm` against a limit).

        Only samples whose lower bound on the clearance is below the limit are solved
        exactly: for an organ the bounds of :meth:`Ellipsoid.min_segment_distance_mm`; for
        the cavity wall ``r_min (1 - u)`` with ``u = |D^-1 (x - c)|`` the ellipsoidal radius
        (a point inside with ``u < 1`` is at least that far from the surface).
        """
        tips = np.atleast_2d(tip_mm_patient)
        worst: tuple[str, float, int] | None = None
        for p in self.primitives:
            if p.forbidden == "inside":
                port = np.broadcast_to(self.port_mm, tips.shape)
                hit = p.segment_distance_below_mm(port, tips, limit_mm)
            else:
                u = np.linalg.norm((tips - p.center_mm) / p.radii_mm, axis=1)
                cand = np.flatnonzero(p.radii_mm.min() * (1.0 - u) < limit_mm)
                hit = None
                if cand.size:
                    d = p.signed_distance_mm(tips[cand])
                    j = int(np.argmin(d))
                    if d[j] < limit_mm:
                        hit = (float(d[j]), int(cand[j]))
            if hit is not None and (worst is None or hit[0] < worst[1]):
                worst = (p.name, hit[0], hit[1])
        return worst

    def export(self) -> dict[str, object]:
        """A plain-data description that any tool can check a path against."""
        return {
            "name": self.name,
            "description": self.spec.description,
            "frame": "patient, mm, z up",
            "port_mm": list(self.setup.port_mm_patient),
            "base_mm": list(self.setup.base_mm_patient),
            "base_yaw_deg": self.setup.base_yaw_deg,
            "primitives": [
                {
                    "type": "ellipsoid",
                    "name": p.name,
                    "kind": p.kind,
                    "center_mm": list(p.center_mm),
                    "radii_mm": list(p.radii_mm),
                    "forbidden": p.forbidden,
                }
                for p in self.spec.primitives
            ],
            "free_space": "inside every primitive whose outside is forbidden, outside every "
            "primitive whose inside is forbidden, and below the port (z < port z)",
            "default_start_mm": list(self.spec.default_start_mm),
            "default_goal_mm": list(self.spec.default_goal_mm),
        }


BUILTIN_SCENES = ("bladder", "cholecystectomy")


class SceneError(ValueError):
    """A scene could not be loaded; the message names the scene or file and the cause."""


def load_builtin_scene(name: str) -> AnalyticScene:
    """One of the paper's scenes from ``planning/data/scenes.toml``."""
    data = tomllib.loads(resources.files("planning").joinpath("data/scenes.toml").read_text())
    if name not in data:
        raise SceneError(f"unknown scene {name!r}; known: {', '.join(sorted(data))}")
    return AnalyticScene(SceneSpec.model_validate({"name": name, **data[name]}))
