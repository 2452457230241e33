"""Mesh scenes: the exact Minkowski offset of a surface (a ball per vertex, a cylinder per
edge, a prism per face), as intervals along rays from the port."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from planning.mesh.directions import _CAP_EPS_RAD, _CapIndex, _caps_of_points
from planning.mesh.kernels import _angle, _segment_distance, _unit
from planning.mesh.validation import FloatArray, IntArray

if TYPE_CHECKING:
    from planning.mesh.raycast import _Surface


def _rot_z_to(u: FloatArray, ez: FloatArray) -> FloatArray:
    """Rotation (3, 3) taking +z to the unit vector u."""
    c = float(u @ ez)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(ez, u)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.asarray(np.eye(3) + k + k @ k / (1.0 + c))


class _Shell:
    """A surface grown by ``m`` mm: balls (vertices), cylinders (edges), prisms (faces).

    The union of the pieces is exactly the set of points within ``m`` of the surface.
    Coordinates are relative to the port.
    """

    def __init__(self, s: _Surface, margin_mm: float) -> None:
        m = margin_mm
        self.m = m
        rel, f = s.rel, s.mesh.faces
        # balls
        self.ball_c = rel
        ball_d = np.linalg.norm(rel, axis=1)
        ball_cen, _ = _unit(rel)
        with np.errstate(invalid="ignore"):
            ball_rho = np.where(ball_d > m, np.arcsin(np.minimum(m / ball_d, 1.0)), math.pi)
        ball_near = ball_d - m
        # cylinders around edges
        ea, eb = rel[s.edges[:, 0]], rel[s.edges[:, 1]]
        self.cyl_a = ea
        self.cyl_u, self.cyl_len = _unit(eb - ea)
        seg_d = _segment_distance(np.zeros_like(ea), ea, eb)
        ua, _ = _unit(ea)
        ub, _ = _unit(eb)
        cyl_cen, cn = _unit(ua + ub)
        with np.errstate(invalid="ignore"):
            widen = np.arcsin(np.minimum(m / np.maximum(seg_d, 1e-300), 1.0))
        cyl_rho = 0.5 * _angle(ua, ub) + widen + _CAP_EPS_RAD
        bad = (seg_d <= m) | (cn <= 1e-9)
        cyl_rho = np.where(bad, math.pi, cyl_rho)
        cyl_cen[bad] = np.array([0.0, 0.0, -1.0])
        cyl_near = seg_d - m
        # prisms over faces (skip degenerate ones: their edges' cylinders cover them)
        good = s.face_area2 > 1e-12 * np.max(s.face_area2)
        self.prism_face = np.flatnonzero(good)
        fa, fb, fc = (rel[f[self.prism_face, k]] for k in range(3))
        n = s.face_normals[self.prism_face]
        g = [n, -n]
        h = [np.einsum("ni,ni->n", n, fa) + m, -np.einsum("ni,ni->n", n, fa) + m]
        for p0, p1 in ((fa, fb), (fb, fc), (fc, fa)):
            k, _ = _unit(np.cross(n, p1 - p0))
            g.append(-k)
            h.append(-np.einsum("ni,ni->n", k, p0))
        self.prism_g = np.stack(g, axis=1)  # (P, 5, 3)
        self.prism_h = np.stack(h, axis=1)  # (P, 5)
        corners = np.stack(
            [fa + m * n, fb + m * n, fc + m * n, fa - m * n, fb - m * n, fc - m * n], 1
        )
        pr_cen, pr_rho = _caps_of_points(corners)
        pr_near = s.tri_near_mm[self.prism_face] - m
        inside = pr_near <= 0.0
        pr_rho[inside] = math.pi
        self.n_ball, self.n_cyl = rel.shape[0], ea.shape[0]
        self.index = _CapIndex(
            np.concatenate([ball_cen, cyl_cen, pr_cen]),
            np.concatenate([ball_rho, cyl_rho, pr_rho]),
            np.concatenate([ball_near, cyl_near, pr_near]),
        )

    def intervals(
        self, d: FloatArray, limit_mm: FloatArray | None = None
    ) -> tuple[IntArray, FloatArray, FloatArray]:
        """Intervals [t0, t1] (mm) where rays d (N, 3) from the port are within ``m``."""
        ray, piece = self.index.pairs(d, limit_mm)
        nb, nc = self.n_ball, self.n_cyl
        rs, t0s, t1s = [], [], []
        m2 = self.m * self.m
        # balls
        sel = piece < nb
        r, k = ray[sel], piece[sel]
        c, dd = self.ball_c[k], d[r]
        bq = np.einsum("ni,ni->n", dd, c)
        disc = bq * bq - (np.einsum("ni,ni->n", c, c) - m2)
        ok = disc > 0.0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        rs.append(r[ok])
        t0s.append((bq - sq)[ok])
        t1s.append((bq + sq)[ok])
        # finite cylinders
        sel = (piece >= nb) & (piece < nb + nc)
        r, k = ray[sel], piece[sel] - nb
        o, u, length, dd = -self.cyl_a[k], self.cyl_u[k], self.cyl_len[k], d[r]
        du, ou = np.einsum("ni,ni->n", dd, u), np.einsum("ni,ni->n", o, u)
        dp, op = dd - du[:, None] * u, o - ou[:, None] * u
        qa = np.einsum("ni,ni->n", dp, dp)
        qb = np.einsum("ni,ni->n", dp, op)
        qc = np.einsum("ni,ni->n", op, op) - m2
        disc = qb * qb - qa * qc
        par = qa <= 1e-18
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(np.maximum(disc, 0.0))
            l0 = np.where(par, np.where(qc <= 0.0, -np.inf, np.inf), (-qb - sq) / qa)
            l1 = np.where(par, np.where(qc <= 0.0, np.inf, -np.inf), (-qb + sq) / qa)
            flat = np.abs(du) <= 1e-15
            sa = np.where(flat, -np.inf, -ou / du)
            sb = np.where(flat, np.inf, (length - ou) / du)
            inslab = (ou >= 0.0) & (ou <= length)
            s0 = np.where(flat, np.where(inslab, -np.inf, np.inf), np.minimum(sa, sb))
            s1 = np.where(flat, np.where(inslab, np.inf, -np.inf), np.maximum(sa, sb))
        ok = par | (disc > 0.0)
        lo, hi = np.maximum(l0, s0), np.minimum(l1, s1)
        ok &= hi > lo
        rs.append(r[ok])
        t0s.append(lo[ok])
        t1s.append(hi[ok])
        # prisms: intersection of five half-spaces g . x <= h along x = t d
        sel = piece >= nb + nc
        r, k = ray[sel], piece[sel] - nb - nc
        gd = np.einsum("pki,pi->pk", self.prism_g[k], d[r])
        hh = self.prism_h[k]
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = hh / gd
        upper = np.where(gd > 0.0, ratio, np.inf).min(axis=1)
        lower = np.where(gd < 0.0, ratio, -np.inf).max(axis=1)
        ok = np.all((gd != 0.0) | (hh >= 0.0), axis=1) & (upper > lower)
        rs.append(r[ok])
        t0s.append(lower[ok])
        t1s.append(upper[ok])
        return np.concatenate(rs), np.concatenate(t0s), np.concatenate(t1s)
