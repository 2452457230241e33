"""Mesh scenes: the direction index. Spherical caps bound each triangle's (or offset piece's)
directions from the port, listed per cell of a cube map of directions (O(1) per ray)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from planning.mesh.kernels import _angle, _unit
from planning.mesh.validation import FloatArray, IntArray

_CAP_EPS_RAD = 1e-7  # caps are widened by this against rounding
_BRUTE_RAD = math.pi / 3  # caps wider than this are tested against every ray


def _caps_of_points(pts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Cap (centre (K, 3), half-angle (K,) rad) holding the directions of each point set.

    ``pts`` (K, M, 3) relative to the port. The cap holds the convex hull's directions when
    its half-angle is below pi/2 (the cap is then convex); wider caps are set to pi.
    """
    u, n = _unit(pts)
    c, cn = _unit(u.sum(axis=1))
    rho = np.max(_angle(u, c[:, None, :]), axis=1) + _CAP_EPS_RAD
    bad = (np.min(n, axis=1) <= 1e-9) | (cn <= 1e-9) | (rho >= 0.5 * math.pi - 1e-6)
    rho = np.where(bad, math.pi, rho)
    c[bad] = np.array([0.0, 0.0, -1.0])
    return c, rho


# --------------------------------------------------------------------------- candidate search
def _cube_cells(d: FloatArray, side: int) -> IntArray:
    """Cube-map cell (equal-angle, ``side`` x ``side`` per face) of unit directions (N, 3)."""
    ad = np.abs(d)
    ax = np.argmax(ad, axis=1)
    rows = np.arange(d.shape[0])
    major = d[rows, ax]
    i1, i2 = (ax + 1) % 3, (ax + 2) % 3
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.arctan(d[rows, i1] / ad[rows, ax])
        v = np.arctan(d[rows, i2] / ad[rows, ax])
    scale = side / (0.5 * math.pi)
    iu = np.clip(np.floor((u + 0.25 * math.pi) * scale), 0, side - 1).astype(np.int_)
    iv = np.clip(np.floor((v + 0.25 * math.pi) * scale), 0, side - 1).astype(np.int_)
    face = 2 * ax + (major < 0.0)
    return np.asarray((face * side + iu) * side + iv)


def _cube_cell_geometry(side: int) -> tuple[FloatArray, FloatArray]:
    """Centres (C, 3) and circumradii (C,) rad of all ``6 side^2`` cube-map cells."""
    edges = (np.arange(side + 1) / side - 0.5) * 0.5 * math.pi
    mids = 0.5 * (edges[1:] + edges[:-1])
    centres, radii = [], []
    for face in range(6):
        ax, sign = face // 2, (-1.0 if face % 2 else 1.0)

        def dirs(a: FloatArray, b: FloatArray, ax: int = ax, sign: float = sign) -> FloatArray:
            p = np.zeros((*a.shape, 3))
            p[..., ax] = sign
            p[..., (ax + 1) % 3] = np.tan(a)
            p[..., (ax + 2) % 3] = np.tan(b)
            return _unit(p)[0]

        cu, cv = np.meshgrid(mids, mids, indexing="ij")
        c = dirs(cu, cv)
        rad = np.zeros(cu.shape)
        for du in (0, 1):
            for dv in (0, 1):
                eu, ev = np.meshgrid(edges[du : side + du], edges[dv : side + dv], indexing="ij")
                rad = np.maximum(rad, _angle(c, dirs(eu, ev)))
        centres.append(c.reshape(-1, 3))
        radii.append(rad.reshape(-1))
    return np.concatenate(centres), np.concatenate(radii)


class _CapIndex:
    """Finds (ray, piece) pairs whose ray direction lies in the piece's cap of directions.

    Caps are ``(centre (K, 3) unit, half-angle (K,) rad)``; ``near_mm`` (K,) is a lower
    bound on the distance from the port to the piece, so pieces beyond a query depth are
    skipped. Caps up to ``_BRUTE_RAD`` are listed in every cube-map cell they may overlap
    (cell circumradius added), sorted by ``near_mm``: a ray's candidates are a prefix of its
    cell's list, found in O(1). Wider caps are tested against every ray.
    """

    def __init__(self, centres: FloatArray, half_angle_rad: FloatArray, near_mm: FloatArray):
        rho = np.clip(half_angle_rad, 0.0, math.pi)
        self.near_mm = near_mm
        self.centres = centres
        self._cos = np.cos(rho)
        brute = rho > _BRUTE_RAD
        self._brute = np.flatnonzero(brute)
        rest = np.flatnonzero(~brute)
        med = float(np.median(rho[rest])) if rest.size else 0.1
        self._side = int(np.clip(round(0.5 * math.pi / max(med, 1e-3)), 8, 128))
        cell_c, cell_r = _cube_cell_geometry(self._side)
        r_max = float(cell_r.max())
        tree = cKDTree(cell_c)
        cells_of: list[IntArray] = []
        pieces_of: list[IntArray] = []
        # bucket by cap size so each KD query uses one radius
        size_class = np.ceil(np.log2(np.maximum(rho[rest], 1e-9))).astype(np.int_)
        for k in np.unique(size_class):
            idx = rest[size_class == k]
            reach = float(rho[idx].max()) + r_max
            chord = 2.0 * math.sin(0.5 * min(reach, math.pi))
            sm = cKDTree(centres[idx]).sparse_distance_matrix(tree, chord, output_type="ndarray")
            piece, cell = idx[sm["i"]], np.asarray(sm["j"], dtype=np.int_)
            ang = 2.0 * np.arcsin(np.minimum(0.5 * sm["v"], 1.0))
            keep = ang <= rho[piece] + cell_r[cell] + _CAP_EPS_RAD
            cells_of.append(cell[keep])
            pieces_of.append(piece[keep])
        n_cells = cell_c.shape[0]
        cell = np.concatenate(cells_of) if cells_of else np.zeros(0, np.int_)
        piece = np.concatenate(pieces_of) if pieces_of else np.zeros(0, np.int_)
        self._key_scale = 4.0 * (float(np.max(np.abs(near_mm), initial=1.0)) + 1.0)
        key = cell * self._key_scale + near_mm[piece]
        order = np.argsort(key, kind="stable")
        self._piece = piece[order]
        self._key = key[order]
        self._cell_start = np.searchsorted(
            self._key, np.arange(n_cells + 1) * self._key_scale - 0.5 * self._key_scale
        )

    def pairs(self, d: FloatArray, limit_mm: FloatArray | None = None) -> tuple[IntArray, IntArray]:
        """Candidate pairs for unit directions ``d`` (N, 3): (ray index, piece index)."""
        n = d.shape[0]
        cell = _cube_cells(d, self._side)
        start = self._cell_start[cell]
        if limit_mm is None:
            end = self._cell_start[cell + 1]
        else:
            lim = np.minimum(limit_mm, 0.25 * self._key_scale) + 1e-3
            end = np.maximum(np.searchsorted(self._key, cell * self._key_scale + lim), start)
        counts = end - start
        total = int(counts.sum())
        ray = np.repeat(np.arange(n), counts)
        offs = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        piece = self._piece[np.repeat(start, counts) + offs]
        if self._brute.size:
            rb, pb = np.nonzero(d @ self.centres[self._brute].T >= self._cos[self._brute])
            ray = np.concatenate([ray, rb])
            piece = np.concatenate([piece, self._brute[pb]])
        keep = np.einsum("ni,ni->n", d[ray], self.centres[piece]) >= self._cos[piece]
        if limit_mm is not None:
            keep &= self.near_mm[piece] < limit_mm[ray]
        return np.asarray(ray[keep], dtype=np.int_), np.asarray(piece[keep], dtype=np.int_)
