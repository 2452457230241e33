"""Scenes from closed triangle meshes: ray-cast ``r(theta, phi)``, exact margins, clearance.

Frames and units: patient frame, mm, z up, as in :mod:`planning.scene`. A mesh scene has one
cavity wall (a closed surface whose *outside* is forbidden) and zero or more organs (closed
surfaces whose *inside* is forbidden). Every surface must be watertight, edge-manifold,
consistently wound and outward facing (positive volume).

What is computed, and how exact it is (all with respect to the meshes, which approximate the
anatomy with their own chord error):

* ``r(e)`` for ``margin_mm == 0`` (:meth:`MeshScene.radial_distance_mm`): exact ray casting
  from the port. All rays share one origin, so a triangle ``(a, b, c)`` (relative to the
  port) is hit by direction ``d`` iff ``d . (b x c)``, ``d . (c x a)``, ``d . (a x b)`` all
  have the sign of ``det = a . (b x c)``, at ``t = det / (sum of the three)``. The edge
  products are computed once per triangle; the neighbour across an edge computes the exact
  negation (IEEE products commute), and the tests are inclusive, so no ray slips through a
  shared edge or vertex. Candidate triangles come from spherical caps bounding each
  triangle's directions, listed per cell of a cube map of directions (O(1) per ray).
  Organs: the first crossing (0 if the port were inside one). Cavity: the first crossing
  that leaves the cavity; if the port lies outside the cavity mesh (allowed by
  ``port_tolerance_mm``, e.g. a port on a curved wall with an inscribed mesh), entry
  crossings within that tolerance of the port are the shaft passing through the wall and
  are skipped.
* ``r(e)`` of :meth:`MeshScene.inflated` (``margin_mm = m > 0``): exact ray casting against
  the Minkowski offset. A surface grown by ``m`` is the union over triangles of
  ``T + ball(m)``, which is covered exactly by convex pieces: a ball at every vertex, a
  finite cylinder around every edge and a prism ``T x [-m, m] n`` per face. Each piece
  gives one interval along a ray; their union per ray is the exact set of ray points within
  ``m`` of the surface. Organs: ``r`` is where the ray first comes within ``m`` of the organ,
  so ``depth < r`` iff the whole shaft keeps Euclidean clearance ``>= m`` (exact). Cavity:
  the ray leaves the shell component around the port (the wall the shaft passes through,
  the analogue of the analytic scene's shrunk ellipsoid) and ``r`` is where it next comes
  within ``m`` of the wall. Margins add: ``inflated(a).inflated(b) == inflated(a + b)``.
* Clearance (:meth:`MeshScene.clearance_mm`): exact Euclidean distance from python-fcl BVH
  queries (a point, or a zero-radius capsule for the shaft), signed by the angle-weighted
  pseudo-normal of the closest feature (Baerentzen and Aanaes 2005; exact for closed
  manifold meshes). Organs: minimum over the shaft segment port -> tip. When the shaft
  reaches into an organ the value is negative: minus the deepest penetration, from 16
  samples of the part of the shaft beyond the organ's first hit refined by golden-section
  search around the deepest (exact for convex organs, else a lower bound on the depth).
  Cavity: the tip only. Inflated scenes report base clearance minus
  the margin (exact for Minkowski offsets).

Not checked: self-intersections inside one surface and overlaps between organs (their union
is forbidden, which is what the planners need).
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import fcl
import numpy as np
import trimesh
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from planning.kinematics import ArmSetup
from planning.scene import (
    AnalyticScene,
    Forbidden,
    RayCastScene,
    Scene,
    SceneError,
    direction,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]
BoolArray = NDArray[np.bool_]

SurfaceKind = Literal["cavity", "organ"]
Units = Literal["mm", "cm", "m"]

UNIT_SCALE_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
UNIT_NAMES = {"mm": "millimetres", "cm": "centimetres", "m": "metres"}
#: Largest cavity extent accepted, mm; outside it the units are almost surely wrong.
PLAUSIBLE_CAVITY_EXTENT_MM = (20.0, 2000.0)
#: A body cavity's usual largest extent, mm; used to suggest the right units.
TYPICAL_CAVITY_EXTENT_MM = (50.0, 1000.0)
MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off")

_CHUNK = 4096  # rays per batch: bounds the candidate-pair arrays
_CAP_EPS_RAD = 1e-7  # caps are widened by this against rounding
_BRUTE_RAD = math.pi / 3  # caps wider than this are tested against every ray
_SHAFT_SAMPLES = 16  # samples of the in-organ part of a penetrating shaft
_GOLDEN_STEPS = 16  # golden-section refinements of the deepest sample


class MeshSceneError(SceneError):
    """A mesh scene could not be built; the message names the file or surface and the cause."""


# --------------------------------------------------------------------------- surfaces
@dataclass(frozen=True, eq=False)
class SurfaceMesh:
    """One closed surface of a scene.

    ``vertices_mm``: (V, 3) float, mm, patient frame. ``faces``: (F, 3) vertex indices,
    counter-clockwise seen from outside (outward normals). ``kind``: ``"cavity"`` (outside
    forbidden) or ``"organ"`` (inside forbidden). ``source`` names the file for messages.
    """

    name: str
    kind: SurfaceKind
    vertices_mm: FloatArray
    faces: IntArray
    source: str = "<memory>"

    @property
    def forbidden(self) -> Forbidden:
        """Which side the tool must not enter."""
        return "outside" if self.kind == "cavity" else "inside"

    @property
    def label(self) -> str:
        """``source: surface 'name'``, for messages."""
        return f"{self.source}: surface {self.name!r}"

    @classmethod
    def from_trimesh(
        cls, name: str, kind: SurfaceKind, mesh: Any, source: str = "<memory>", scale: float = 1.0
    ) -> SurfaceMesh:
        """From a ``trimesh.Trimesh`` whose coordinates times ``scale`` are mm."""
        v = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3) * scale
        f = np.asarray(mesh.faces, dtype=np.int_).reshape(-1, 3)
        return cls(name, kind, v, f, source)

    def to_trimesh(self) -> Any:
        """As a ``trimesh.Trimesh`` (mm), without reprocessing."""
        return trimesh.Trimesh(self.vertices_mm, self.faces, process=False)

    @property
    def volume_mm3(self) -> float:
        """Signed enclosed volume (divergence theorem), mm^3; positive for outward normals."""
        t = self.vertices_mm[self.faces]
        return float(np.einsum("ni,ni->", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0)


def _edge_keys(faces: IntArray, n_vertices: int) -> tuple[IntArray, IntArray]:
    """Directed edge keys ``i * V + j`` (3F,) in face order (v0v1, v1v2, v2v0), undirected keys."""
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    directed = e[:, 0] * n_vertices + e[:, 1]
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    return directed, lo * n_vertices + hi


def check_surface(s: SurfaceMesh) -> SurfaceMesh:
    """Validate one surface; return it with unreferenced vertices dropped and vertices where
    separate pieces touch duplicated (so each piece is a manifold of its own).

    Raises :class:`MeshSceneError` for: no triangles; non-finite or out-of-range data;
    holes (edges with one triangle) or non-manifold edges (more than two); inconsistent
    winding; zero or negative volume (inside-out); a cavity made of several pieces.
    """
    v = np.asarray(s.vertices_mm, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(s.faces, dtype=np.int_).reshape(-1, 3)
    if f.shape[0] == 0 or v.shape[0] == 0:
        raise MeshSceneError(f"{s.label}: empty mesh (no triangles)")
    if not np.all(np.isfinite(v)):
        raise MeshSceneError(f"{s.label}: vertex coordinates must be finite")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise MeshSceneError(f"{s.label}: face indices out of range")
    used, f = np.unique(f, return_inverse=True)
    f = f.reshape(-1, 3)
    v = v[used]
    nv = v.shape[0]
    if np.any((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])):
        raise MeshSceneError(f"{s.label}: triangles with a repeated vertex; clean the mesh")
    n_comp, labels = _face_components(f, nv)
    if n_comp > 1:  # pieces touching at a vertex get their own copies of it
        key = labels[:, None].astype(np.int64) * nv + f
        uniq, inv = np.unique(key, return_inverse=True)
        v, f = v[uniq % nv], np.asarray(inv.reshape(f.shape), dtype=np.int_)
        nv = v.shape[0]
    directed, undirected = _edge_keys(f, nv)
    _, counts = np.unique(undirected, return_counts=True)
    holes, nonmanifold = int(np.sum(counts == 1)), int(np.sum(counts > 2))
    if holes or nonmanifold:
        parts = []
        if holes:
            parts.append(f"{holes} boundary edges (holes)")
        if nonmanifold:
            parts.append(f"{nonmanifold} non-manifold edges (shared by more than two triangles)")
        raise MeshSceneError(
            f"{s.label}: not watertight / not manifold: {' and '.join(parts)}; "
            "a closed surface is required"
        )
    _, dcounts = np.unique(directed, return_counts=True)
    flipped = int(np.sum(dcounts > 1))
    if flipped:
        raise MeshSceneError(
            f"{s.label}: inconsistent winding: {flipped} edges run the same way in both of "
            "their triangles (normals flip there); re-orient the faces "
            "(e.g. trimesh.repair.fix_winding)"
        )
    out = SurfaceMesh(s.name, s.kind, v, f, s.source)
    vol = out.volume_mm3
    if not vol > 0.0:
        raise MeshSceneError(
            f"{s.label}: {'zero' if vol == 0.0 else 'negative'} volume ({vol:.4g} mm^3): "
            "the faces are wound inward (inside-out); invert the mesh "
            "(e.g. trimesh.Trimesh.invert)"
        )
    if s.kind == "cavity" and n_comp > 1:
        raise MeshSceneError(
            f"{s.label}: the cavity wall has {n_comp} separate closed pieces; one is "
            "expected (put organs in their own surfaces)"
        )
    return out


def _face_components(faces: IntArray, n_vertices: int) -> tuple[int, IntArray]:
    """Components of triangles joined across shared edges: count and label per face (F,).

    Surfaces that only touch at a vertex are separate components.
    """
    _, und = _edge_keys(faces, n_vertices)
    order = np.argsort(und, kind="stable")
    same = und[order][1:] == und[order][:-1]
    fa, fb = order[:-1][same] // 3, order[1:][same] // 3
    nf = faces.shape[0]
    g = coo_matrix((np.ones(fa.size), (fa, fb)), shape=(nf, nf))
    n, labels = connected_components(g, directed=False)
    return int(n), np.asarray(labels, dtype=np.int_)


# --------------------------------------------------------------------------- geometry helpers
def _unit(x: FloatArray) -> tuple[FloatArray, FloatArray]:
    n = np.linalg.norm(x, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = x / n[..., None]
    return np.where(n[..., None] > 0.0, u, 0.0), n


def _angle(u: FloatArray, w: FloatArray) -> FloatArray:
    """Angle between unit vectors (..., 3), accurate near 0."""
    return np.asarray(
        np.arctan2(np.linalg.norm(np.cross(u, w), axis=-1), np.einsum("...i,...i->...", u, w))
    )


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


def closest_on_triangles(
    x: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray
) -> tuple[FloatArray, IntArray]:
    """Closest point on triangles (a, b, c) to points x, all (N, 3) -> (N, 3), region (N,).

    Region: 0, 1, 2 = vertex a, b, c; 3, 4, 5 = edge ab, bc, ca; 6 = face interior
    (Ericson, "Real-Time Collision Detection", 5.1.5).
    """
    ab, ac, ap = b - a, c - a, x - a
    d1, d2 = np.einsum("ni,ni->n", ab, ap), np.einsum("ni,ni->n", ac, ap)
    bp = x - b
    d3, d4 = np.einsum("ni,ni->n", ab, bp), np.einsum("ni,ni->n", ac, bp)
    cp = x - c
    d5, d6 = np.einsum("ni,ni->n", ab, cp), np.einsum("ni,ni->n", ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(invalid="ignore", divide="ignore"):
        s = 1.0 / (va + vb + vc)
        q = a + ab * (vb * s)[:, None] + ac * (vc * s)[:, None]
        region = np.full(x.shape[0], 6, dtype=np.int_)
        cond_bc = (va <= 0.0) & (d4 - d3 >= 0.0) & (d5 - d6 >= 0.0)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        q = np.where(cond_bc[:, None], b + (c - b) * w_bc[:, None], q)
        region[cond_bc] = 4
        cond_ac = (vb <= 0.0) & (d2 >= 0.0) & (d6 <= 0.0)
        w_ac = d2 / (d2 - d6)
        q = np.where(cond_ac[:, None], a + ac * w_ac[:, None], q)
        region[cond_ac] = 5
        cond_c = (d6 >= 0.0) & (d5 <= d6)
        q = np.where(cond_c[:, None], c, q)
        region[cond_c] = 2
        cond_ab = (vc <= 0.0) & (d1 >= 0.0) & (d3 <= 0.0)
        v_ab = d1 / (d1 - d3)
        q = np.where(cond_ab[:, None], a + ab * v_ab[:, None], q)
        region[cond_ab] = 3
        cond_b = (d3 >= 0.0) & (d4 <= d3)
        q = np.where(cond_b[:, None], b, q)
        region[cond_b] = 1
        cond_a = (d1 <= 0.0) & (d2 <= 0.0)
        q = np.where(cond_a[:, None], a, q)
        region[cond_a] = 0
    return np.asarray(q), region


def _segment_distance(x: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance from points x to segments a-b, all (N, 3) -> (N,)."""
    ab = b - a
    t = np.clip(
        np.einsum("ni,ni->n", x - a, ab) / np.maximum(np.einsum("ni,ni->n", ab, ab), 1e-300),
        0.0,
        1.0,
    )
    return np.asarray(np.linalg.norm(a + t[:, None] * ab - x, axis=1))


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


def _segmented_min(index: IntArray, values: FloatArray, n: int) -> FloatArray:
    out = np.full(n, np.inf)
    np.minimum.at(out, index, values)
    return out


def _first_components(
    ray: IntArray, t0: FloatArray, t1: FloatArray, n: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Union of intervals [t0, t1] per ray on t >= 0: first component [a1, b1], next start a2.

    All (n,), ``inf`` where absent.
    """
    a1, b1, a2 = np.full(n, np.inf), np.full(n, np.inf), np.full(n, np.inf)
    t0 = np.maximum(t0, 0.0)
    keep = t1 > t0
    ray, t0, t1 = ray[keep], t0[keep], t1[keep]
    if ray.size == 0:
        return a1, b1, a2
    order = np.lexsort((t0, ray))
    ray, t0, t1 = ray[order], t0[order], t1[order]
    new = ray[1:] != ray[:-1]
    first = np.concatenate([[True], new])
    last = np.concatenate([new, [True]])
    rank = np.cumsum(first) - 1
    span = float(t1.max()) + 1.0
    cummax = np.maximum.accumulate(t1 + rank * span) - rank * span
    prev = np.concatenate([[-np.inf], cummax[:-1]])
    gap = ~first & (t0 > prev)
    a1[ray[first]] = t0[first]
    b1[ray[last]] = cummax[last]
    gi = np.flatnonzero(gap)
    if gi.size:
        u, pos = np.unique(ray[gi], return_index=True)
        g = gi[pos]
        a2[u] = t0[g]
        b1[u] = prev[g]
    return a1, b1, a2


# --------------------------------------------------------------------------- per-surface data
class _Surface:
    """One surface prepared around the port: crossings, caps, BVH and pseudo-normals."""

    def __init__(self, mesh: SurfaceMesh, port_mm: FloatArray) -> None:
        self.mesh = mesh
        self.port_mm = port_mm
        v, f = mesh.vertices_mm, mesh.faces
        self.rel = v - port_mm  # (V, 3) vertices relative to the port
        a, b, c = self.rel[f[:, 0]], self.rel[f[:, 1]], self.rel[f[:, 2]]
        self.edge_cross = np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=1)
        self.det = np.einsum("ni,ni->n", a, self.edge_cross[:, 0])
        self.tri_near_mm = self._port_distance_to_faces()
        cen, rho = _caps_of_points(np.stack([a, b, c], axis=1))
        self.tri_index = _CapIndex(cen, rho, self.tri_near_mm)
        # normals and pseudo-normals (Baerentzen & Aanaes) for signed distances
        n_raw = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        self.face_normals, self.face_area2 = _unit(n_raw)
        nv = v.shape[0]
        _, und = _edge_keys(f, nv)
        self.edges_key, inv = np.unique(und, return_inverse=True)
        self.edges = np.stack([self.edges_key // nv, self.edges_key % nv], axis=1).astype(np.int_)
        edge_pn = np.zeros((self.edges_key.size, 3))
        np.add.at(edge_pn, inv, np.repeat(self.face_normals, 3, axis=0))
        self.face_edge_pn = edge_pn[inv].reshape(-1, 3, 3)
        vert_pn = np.zeros((nv, 3))
        tri = v[f]
        for k in range(3):
            e1 = tri[:, (k + 1) % 3] - tri[:, k]
            e2 = tri[:, (k + 2) % 3] - tri[:, k]
            u1, _ = _unit(e1)
            u2, _ = _unit(e2)
            np.add.at(vert_pn, f[:, k], _angle(u1, u2)[:, None] * self.face_normals)
        self.vertex_pn = vert_pn
        bvh = fcl.BVHModel()
        bvh.beginModel(nv, f.shape[0])
        bvh.addSubModel(v, f)
        bvh.endModel()
        self._bvh_obj = fcl.CollisionObject(bvh, fcl.Transform())
        self._shells: dict[float, _Shell] = {}

    def _port_distance_to_faces(self) -> FloatArray:
        f = self.mesh.faces
        z = np.zeros((f.shape[0], 3))
        q, _ = closest_on_triangles(z, self.rel[f[:, 0]], self.rel[f[:, 1]], self.rel[f[:, 2]])
        return np.asarray(np.linalg.norm(q, axis=1))

    # ---------------------------------------------------------------- margin 0
    def crossings(
        self, d: FloatArray, limit_mm: FloatArray | None = None
    ) -> tuple[IntArray, FloatArray, BoolArray]:
        """Ray-surface crossings for unit rays d (N, 3) from the port: ray, t (mm), is-exit."""
        ray, tri = self.tri_index.pairs(d, limit_mm)
        s = np.einsum("pij,pj->pi", self.edge_cross[tri], d[ray])
        det = self.det[tri]
        sg = np.sign(det)
        ssum = s.sum(axis=1)
        hit = (det != 0.0) & np.all(s * sg[:, None] >= 0.0, axis=1) & (ssum != 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = det / ssum
        hit &= t > 0.0
        return ray[hit], t[hit], det[hit] > 0.0

    def shell(self, margin_mm: float) -> _Shell:
        """The surface grown by ``margin_mm`` as convex pieces (cached per margin)."""
        key = float(margin_mm)
        if key not in self._shells:
            self._shells[key] = _Shell(self, key)
        return self._shells[key]

    # ---------------------------------------------------------------- distances
    def nearest(self, x: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
        """Closest surface points to x (N, 3): unsigned distance (N,), point (N, 3), region.

        ``region`` encodes ``face * 8 + feature`` (feature as :func:`closest_on_triangles`).
        """
        n = x.shape[0]
        face = np.empty(n, dtype=np.int_)
        req = fcl.DistanceRequest(enable_nearest_points=False)
        point = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform())  # per call: reentrant
        for i in range(n):
            point.setTranslation(x[i])
            res = fcl.DistanceResult()
            fcl.distance(self._bvh_obj, point, req, res)
            face[i] = int(res.b1)
        bad = (face < 0) | (face >= self.mesh.faces.shape[0])
        for j in np.flatnonzero(bad):  # fcl reported no primitive: exhaustive search
            face[j] = int(np.argmin(self._all_face_distances(x[j])))
        tri = self.mesh.vertices_mm[self.mesh.faces[face]]
        q, feature = closest_on_triangles(x, tri[:, 0], tri[:, 1], tri[:, 2])
        return np.asarray(np.linalg.norm(x - q, axis=1)), q, face * 8 + feature

    def _all_face_distances(self, x: FloatArray) -> FloatArray:
        tri = self.mesh.vertices_mm[self.mesh.faces]
        xx = np.broadcast_to(x, (tri.shape[0], 3))
        q, _ = closest_on_triangles(xx, tri[:, 0], tri[:, 1], tri[:, 2])
        return np.asarray(np.linalg.norm(q - xx, axis=1))

    def signed_distance(self, x: FloatArray) -> FloatArray:
        """Euclidean distance to the surface, positive outside the closed surface, (N,), mm."""
        x = np.atleast_2d(x)
        if x.shape[0] == 0:
            return np.zeros(0)
        dist, q, code = self.nearest(x)
        face, feature = code // 8, code % 8
        fv = self.mesh.faces[face]
        pn = self.face_normals[face].copy()
        is_v = feature <= 2
        pn[is_v] = self.vertex_pn[fv[is_v, feature[is_v]]]
        is_e = (feature >= 3) & (feature <= 5)
        pn[is_e] = self.face_edge_pn[face[is_e], feature[is_e] - 3]
        side = np.einsum("ni,ni->n", x - q, pn)
        return np.asarray(np.where(side < 0.0, -dist, dist))

    def segment_distance(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Unsigned minimum distance from segments a-b (N, 3) to the surface, (N,), mm.

        0 where a segment touches the surface.
        """
        n = a.shape[0]
        out = np.empty(n)
        req = fcl.DistanceRequest(enable_nearest_points=False)
        ez = np.array([0.0, 0.0, 1.0])
        for i in range(n):
            ab = b[i] - a[i]
            length = float(np.linalg.norm(ab))
            if length <= 1e-12:
                obj = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform(a[i]))
            else:
                obj = fcl.CollisionObject(
                    fcl.Capsule(0.0, length),
                    fcl.Transform(_rot_z_to(ab / length, ez), 0.5 * (a[i] + b[i])),
                )
            res = fcl.DistanceResult()
            out[i] = max(float(fcl.distance(self._bvh_obj, obj, req, res)), 0.0)
        return out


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


# --------------------------------------------------------------------------- the scene
@dataclass
class _Geometry:
    """Everything shared by a scene and its inflated copies."""

    surfaces: tuple[_Surface, ...]  # cavity first
    port_mm: FloatArray
    port_gap_mm: float  # how far the port lies outside the cavity mesh (0 if inside)
    port_tolerance_mm: float

    @property
    def cavity_skip_mm(self) -> float:
        """Entry crossings this close to the port are the shaft passing through the wall."""
        return self.port_tolerance_mm if self.port_gap_mm > 0.0 else 0.0


class MeshScene(RayCastScene):
    """A scene of closed triangle meshes; implements :class:`planning.scene.Scene`.

    ``surfaces``: exactly one ``kind="cavity"`` surface and any number of organs (see
    :class:`SurfaceMesh`), all mm in the patient frame. ``port_tolerance_mm``: how far the
    port may lie outside the cavity mesh (chord error of a wall through the port).
    ``containment_tolerance_mm``: an organ is rejected when more than half of its vertices
    lie farther than this outside the cavity (parts outside are harmless: no ray from the
    port reaches them; the paper's liver protrudes by 18 mm).
    Raises :class:`MeshSceneError` on invalid input. See the module docstring for what is
    exact and what is approximate.
    """

    def __init__(
        self,
        name: str,
        setup: ArmSetup,
        surfaces: Sequence[SurfaceMesh],
        *,
        description: str = "",
        default_start_mm: Sequence[float] | None = None,
        default_goal_mm: Sequence[float] | None = None,
        units: str = "mm",
        port_tolerance_mm: float = 1.0,
        containment_tolerance_mm: float = 2.0,
    ) -> None:
        self.name = name
        self.setup = setup
        self.description = description
        self.margin_mm = 0.0
        self._geo = _build_geometry(
            surfaces, setup, units, port_tolerance_mm, containment_tolerance_mm
        )
        start, goal = default_start_mm, default_goal_mm
        if start is None or goal is None:
            auto_start, auto_goal = self._auto_endpoints()
            start = auto_start if start is None else start
            goal = auto_goal if goal is None else goal
        self.default_start_mm = tuple(float(x) for x in start)
        self.default_goal_mm = tuple(float(x) for x in goal)

    # ---------------------------------------------------------------- protocol
    @property
    def port_mm(self) -> FloatArray:
        """The trocar port ``p``, (3,), mm, patient frame."""
        return self._geo.port_mm

    @property
    def surface_names(self) -> tuple[str, ...]:
        """Surface names, cavity wall first, then organs."""
        return tuple(s.mesh.name for s in self._geo.surfaces)

    @property
    def surfaces(self) -> tuple[SurfaceMesh, ...]:
        """The validated surfaces (cavity first), mm."""
        return tuple(s.mesh for s in self._geo.surfaces)

    def _hits(
        self,
        directions: FloatArray,
        limit_mm: FloatArray | None = None,
        margin_mm: float | None = None,
    ) -> FloatArray:
        """``r`` per surface for unit rays (N, 3) (no hemisphere mask), (N, S), mm.

        With ``limit_mm`` (N,), pieces farther than the limit from the port are ignored, so
        values at or beyond the limit mean only "not before the limit". ``margin_mm``
        overrides the scene's margin (0 gives the plain meshes). Zero directions get 0.
        """
        d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
        d, norm = _unit(d)
        n = d.shape[0]
        out = np.zeros((n, len(self._geo.surfaces)))
        m = self.margin_mm if margin_mm is None else margin_mm
        live = np.flatnonzero(norm > 0.0)
        if limit_mm is not None:  # similar depths share a chunk: short candidate prefixes
            live = live[np.argsort(limit_mm[live], kind="stable")]
        for lo in range(0, live.size, _CHUNK):
            idx = live[lo : lo + _CHUNK]
            lim = None if limit_mm is None else limit_mm[idx]
            out[idx] = self._hits_chunk(d[idx], lim, m)
        return out

    def _hits_chunk(self, d: FloatArray, limit_mm: FloatArray | None, m: float) -> FloatArray:
        n = d.shape[0]
        geo = self._geo
        out = np.empty((n, len(geo.surfaces)))
        cav = geo.surfaces[0]
        ray, t, exit_ = cav.crossings(d)  # never depth-limited: "no exit" means "outside"
        t_exit = _segmented_min(ray[exit_], t[exit_], n)
        far_entry = ~exit_ & (t > geo.cavity_skip_mm)
        t_entry = _segmented_min(ray[far_entry], t[far_entry], n)
        r0 = np.where(t_exit <= t_entry * (1.0 + 1e-12), t_exit, 0.0)
        r0 = np.where(np.isfinite(r0), r0, 0.0)
        if m > 0.0:
            a1, b1, a2 = _first_components(*cav.shell(m).intervals(d, limit_mm), n)
            skip = a1 <= geo.cavity_skip_mm
            r_cav = np.where(skip, np.where(b1 < r0, a2, 0.0), a1)
            out[:, 0] = np.minimum(r_cav, r0)
        else:
            out[:, 0] = r0
        for j, s in enumerate(geo.surfaces[1:], start=1):
            if m > 0.0:
                a1, _, _ = _first_components(*s.shell(m).intervals(d, limit_mm), n)
                out[:, j] = a1
            else:
                ray, t, exit_ = s.crossings(d, limit_mm)
                t_in = _segmented_min(ray[~exit_], t[~exit_], n)
                t_out = _segmented_min(ray[exit_], t[exit_], n)
                out[:, j] = np.where(t_out < t_in * (1.0 - 1e-12), 0.0, t_in)
        return out

    def is_free(self, tip_mm_patient: FloatArray, margin_mm: float = 0.0) -> NDArray[np.bool_]:
        """Star-shaped test for tip and shaft: below the port and depth < r - margin, (N,).

        Exact for the (inflated) meshes; ``margin_mm`` here is along the ray, as in the
        analytic scene (use :meth:`inflated` for a Euclidean margin).
        """
        x = np.atleast_2d(np.asarray(tip_mm_patient, dtype=np.float64))
        v = x - self.port_mm
        depth = np.linalg.norm(v, axis=1)
        free = np.zeros(x.shape[0], dtype=bool)
        live = (v[:, 2] < 0.0) & (depth > 0.0)
        idx = np.flatnonzero(live)
        if self.margin_mm > 0.0 and idx.size:
            # grown surfaces are hit no later than the meshes: test the cheap base first
            e = v[idx] / depth[idx, None]
            lim = depth[idx] + max(margin_mm, 0.0) + 1e-6
            r = np.min(self._hits(e, lim, margin_mm=0.0), axis=1)
            idx = idx[depth[idx] < r - margin_mm]
        if idx.size:
            e = v[idx] / depth[idx, None]
            lim = depth[idx] + max(margin_mm, 0.0) + 1e-6
            r = np.min(self._hits(e, lim), axis=1)
            free[idx] = depth[idx] < r - margin_mm
        return free

    def inflated(self, margin_mm: float) -> MeshScene:
        """The scene with organs grown and the cavity wall moved in by ``margin_mm`` (>= 0).

        Exact Minkowski offsets of the meshes (see the module docstring); the result shares
        the prepared geometry with this scene and adds its margin to this scene's.
        """
        if not (math.isfinite(margin_mm) and margin_mm >= 0.0):
            raise ValueError(f"margin_mm must be finite and >= 0, got {margin_mm}")
        out = MeshScene.__new__(MeshScene)
        out.name = self.name
        out.setup = self.setup
        out.description = self.description
        out._geo = self._geo
        out.margin_mm = self.margin_mm + float(margin_mm)
        out.default_start_mm = self.default_start_mm
        out.default_goal_mm = self.default_goal_mm
        return out

    def signed_distance_mm(self, surface: str, x_mm: FloatArray) -> FloatArray:
        """Distance from points (N, 3) to one surface (grown by the margin), free side > 0."""
        j = self.surface_names.index(surface)
        sd = self._geo.surfaces[j].signed_distance(np.atleast_2d(x_mm))
        free_side = -sd if j == 0 else sd
        return np.asarray(free_side - self.margin_mm)

    def tip_clearance_mm(self, x_mm: FloatArray) -> dict[str, FloatArray]:
        """Signed Euclidean distance from points (N, 3) to each surface, mm, keyed by name."""
        return {name: self.signed_distance_mm(name, x_mm) for name in self.surface_names}

    def shaft_clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, FloatArray]:
        """Minimum signed distance from each shaft segment (port -> tip) to each organ, mm.

        Returns ``{organ name: (N,)}``. Positive values are exact; where the shaft reaches
        into the organ the value is minus the penetration depth (:meth:`_penetration`).
        """
        tips = np.atleast_2d(np.asarray(tip_mm_patient, dtype=np.float64))
        n = tips.shape[0]
        v = tips - self.port_mm
        depth = np.linalg.norm(v, axis=1)
        e, _ = _unit(v)
        port = np.broadcast_to(self.port_mm, tips.shape)
        out: dict[str, FloatArray] = {}
        for s in self._geo.surfaces[1:]:
            ray, t, _ = s.crossings(e) if n else (np.zeros(0, np.int_), np.zeros(0), None)
            r_first = _segmented_min(ray, t, n)
            hit = (depth >= r_first) & (depth > 0.0)
            val = np.empty(n)
            clear = np.flatnonzero(~hit)
            val[clear] = s.segment_distance(port[clear], tips[clear])
            deep = np.flatnonzero(hit)
            if deep.size:
                val[deep] = self._penetration(s, e[deep], r_first[deep], depth[deep])
            out[s.mesh.name] = val - self.margin_mm
        return out

    def _penetration(
        self, s: _Surface, e: FloatArray, t_in: FloatArray, t_tip: FloatArray
    ) -> FloatArray:
        """Most negative signed distance on rays ``e`` (K, 3) over ``[t_in, t_tip]``, (K,).

        ``_SHAFT_SAMPLES`` samples, then golden-section search around the deepest one
        (exact when the depth is unimodal there, as in convex organs).
        """
        k = e.shape[0]

        def depth_at(t: FloatArray) -> FloatArray:  # (K, M) -> signed distance (K, M)
            pts = self.port_mm + t[..., None] * e[:, None, :]
            return s.signed_distance(pts.reshape(-1, 3)).reshape(t.shape)

        w = np.linspace(0.0, 1.0, _SHAFT_SAMPLES)
        ts = t_in[:, None] + w * (t_tip - t_in)[:, None]
        sd = depth_at(ts)
        j = np.argmin(sd, axis=1)
        rows = np.arange(k)
        best = sd[rows, j]
        lo = ts[rows, np.maximum(j - 1, 0)]
        hi = ts[rows, np.minimum(j + 1, _SHAFT_SAMPLES - 1)]
        ratio = (math.sqrt(5.0) - 1.0) / 2.0
        for _ in range(_GOLDEN_STEPS):
            ta, tb = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
            d = depth_at(np.column_stack([ta, tb]))
            a_lower = d[:, 0] < d[:, 1]
            best = np.minimum(best, d.min(axis=1))
            hi, lo = np.where(a_lower, tb, hi), np.where(a_lower, lo, ta)
        return np.asarray(np.minimum(best, 0.0))

    def clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, FloatArray]:
        """Euclidean clearance per surface for tips (N, 3), signed, mm, per sample.

        Organs: the minimum over the whole shaft segment including the tip. Cavity wall:
        the tip's distance (the shaft meets the wall at the port by construction).
        """
        tips = np.atleast_2d(np.asarray(tip_mm_patient, dtype=np.float64))
        cav = self.surface_names[0]
        out = {cav: self.signed_distance_mm(cav, tips)}
        out.update(self.shaft_clearance_mm(tips))
        return out

    def min_clearance_mm(self, tip_mm_patient: FloatArray) -> dict[str, tuple[float, int]]:
        """Minimum of :meth:`clearance_mm` over the samples, and where, per surface."""
        out: dict[str, tuple[float, int]] = {}
        for name, d in self.clearance_mm(tip_mm_patient).items():
            i = int(np.argmin(d))
            out[name] = (float(d[i]), i)
        return out

    def clearance_below_mm(
        self, tip_mm_patient: FloatArray, limit_mm: float
    ) -> tuple[str, float, int] | None:
        """``None`` if every sample keeps ``limit_mm`` from every surface; else the worst
        surface, its minimum clearance and where (from :meth:`min_clearance_mm`)."""
        name, (d, i) = min(self.min_clearance_mm(tip_mm_patient).items(), key=lambda kv: kv[1][0])
        return (name, d, i) if d < limit_mm else None

    def export(self) -> dict[str, object]:
        """Plain data (JSON-ready) with the full geometry, for independent checks."""
        surfaces: list[dict[str, object]] = []
        for s in self.surfaces:
            surfaces.append(
                {
                    "type": "triangle_mesh",
                    "name": s.name,
                    "kind": s.kind,
                    "forbidden": s.forbidden,
                    "source": s.source,
                    "n_vertices": int(s.vertices_mm.shape[0]),
                    "n_faces": int(s.faces.shape[0]),
                    "volume_mm3": s.volume_mm3,
                    "bounds_mm": [
                        [float(x) for x in s.vertices_mm.min(axis=0)],
                        [float(x) for x in s.vertices_mm.max(axis=0)],
                    ],
                    "vertices_mm": s.vertices_mm.tolist(),
                    "faces": s.faces.tolist(),
                }
            )
        return {
            "name": self.name,
            "description": self.description,
            "type": "mesh",
            "frame": "patient, mm, z up",
            "port_mm": [float(x) for x in self.port_mm],
            "base_mm": list(self.setup.base_mm_patient),
            "base_yaw_deg": self.setup.base_yaw_deg,
            "margin_mm": self.margin_mm,
            "surfaces": surfaces,
            "free_space": "inside the cavity surface, outside every organ surface, below the "
            "port (z < port z), and star-shaped from the port: a tip is free iff the segment "
            "port -> tip stays in that region (every surface grown by margin_mm, the cavity "
            "wall around the port excepted)",
            "default_start_mm": list(self.default_start_mm),
            "default_goal_mm": list(self.default_goal_mm),
        }

    # ---------------------------------------------------------------- helpers
    def _auto_endpoints(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Two free points at 60% of ``r`` on a cone 20 deg from vertical (phi = 0, pi)."""
        pts: list[tuple[float, ...]] = []
        for phi in (0.0, math.pi, 0.5 * math.pi, 1.5 * math.pi):
            e = direction(np.array([math.radians(160.0)]), np.array([phi]))
            r = float(self.radial_distance_mm(e)[0])
            if r > 0.0:
                pts.append(tuple(float(x) for x in self.port_mm + 0.6 * r * e[0]))
            if len(pts) == 2:
                break
        while len(pts) < 2:
            pts.append(tuple(float(x) for x in self.port_mm - np.array([0.0, 0.0, 1.0])))
        return pts[0], pts[1]


def _is_a_scene(s: MeshScene) -> Scene:  # mypy checks MeshScene against the protocol here
    return s


# --------------------------------------------------------------------------- validation
def _winding_number(mesh: SurfaceMesh, x: FloatArray) -> float:
    """Generalised winding number of a closed mesh at one point (Van Oosterom-Strackee)."""
    t = mesh.vertices_mm[mesh.faces] - x
    n = np.linalg.norm(t, axis=2)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    num = np.einsum("ni,ni->n", a, np.cross(b, c))
    den = (
        n[:, 0] * n[:, 1] * n[:, 2]
        + np.einsum("ni,ni->n", a, b) * n[:, 2]
        + np.einsum("ni,ni->n", b, c) * n[:, 0]
        + np.einsum("ni,ni->n", c, a) * n[:, 1]
    )
    return float(np.sum(2.0 * np.arctan2(num, den)) / (4.0 * math.pi))


def _port_distance_mm(mesh: SurfaceMesh, x: FloatArray) -> float:
    """Unsigned distance from one point (3,) to a mesh, mm (exhaustive)."""
    tri = mesh.vertices_mm[mesh.faces]
    xx = np.broadcast_to(x, (tri.shape[0], 3))
    q, _ = closest_on_triangles(xx, tri[:, 0], tri[:, 1], tri[:, 2])
    return float(np.min(np.linalg.norm(q - xx, axis=1)))


def _units_hint(cavity: SurfaceMesh, units: str, port_mm: FloatArray | None = None) -> str:
    """``; looks like metres; set units = 'm'`` when another unit makes the cavity plausible."""
    scale = UNIT_SCALE_MM.get(units, 1.0)
    extent = float(np.ptp(cavity.vertices_mm, axis=0).max())
    lo, hi = TYPICAL_CAVITY_EXTENT_MM
    for u, s in UNIT_SCALE_MM.items():
        if u == units:
            continue
        f = s / scale
        if not lo <= extent * f <= hi:
            continue
        if port_mm is not None:
            scaled = SurfaceMesh(cavity.name, cavity.kind, cavity.vertices_mm * f, cavity.faces)
            if _winding_number(scaled, port_mm) < 0.5:
                continue
        return f"; looks like {UNIT_NAMES[u]}; set units = '{u}'"
    return ""


def _build_geometry(
    surfaces: Sequence[SurfaceMesh],
    setup: ArmSetup,
    units: str,
    port_tolerance_mm: float,
    containment_tolerance_mm: float,
) -> _Geometry:
    if not surfaces:
        raise MeshSceneError("a mesh scene needs a cavity surface; none given")
    names = [s.name for s in surfaces]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise MeshSceneError(f"surface names must be unique; repeated: {', '.join(dup)}")
    cavities = [s for s in surfaces if s.kind == "cavity"]
    if len(cavities) != 1:
        raise MeshSceneError(
            f"exactly one surface of kind 'cavity' is required, got {len(cavities)} "
            f"({', '.join(s.name for s in cavities) or 'none'})"
        )
    ordered = cavities + [s for s in surfaces if s.kind != "cavity"]
    checked = [check_surface(s) for s in ordered]
    cav = checked[0]
    port = np.asarray(setup.port_mm_patient, dtype=np.float64)
    extent = float(np.ptp(cav.vertices_mm, axis=0).max())
    lo, hi = PLAUSIBLE_CAVITY_EXTENT_MM
    if not lo <= extent <= hi:
        raise MeshSceneError(
            f"{cav.label}: cavity extent {extent:.4g} mm (units = '{units}') is implausible "
            f"for a body cavity (expected {TYPICAL_CAVITY_EXTENT_MM[0]:.0f}-"
            f"{TYPICAL_CAVITY_EXTENT_MM[1]:.0f} mm){_units_hint(cav, units)}"
        )
    prepared = [_Surface(s, port) for s in checked]
    sd_port = float(prepared[0].signed_distance(port[None])[0])  # > 0 outside the cavity
    if sd_port > port_tolerance_mm:
        raise MeshSceneError(
            f"{cav.label}: the port ({port[0]:.1f}, {port[1]:.1f}, {port[2]:.1f}) mm is "
            f"outside the cavity by {sd_port:.1f} mm (tolerance {port_tolerance_mm:g} mm); "
            "the port must be inside or on the cavity wall"
            f"{_units_hint(cav, units, port)}"
        )
    for s in prepared[1:]:
        if float(s.signed_distance(port[None])[0]) <= 0.0:
            raise MeshSceneError(f"{s.mesh.label}: the port lies inside this organ")
    geo = _Geometry(tuple(prepared), port, max(sd_port, 0.0), port_tolerance_mm)
    for s in prepared[1:]:
        vtx = s.mesh.vertices_mm
        vtx = vtx[:: max(1, vtx.shape[0] // 2000)]  # a spread-out sample bounds the cost
        sd = prepared[0].signed_distance(vtx)
        out = sd > containment_tolerance_mm
        if 2 * int(out.sum()) > vtx.shape[0]:
            raise MeshSceneError(
                f"{s.mesh.label}: the organ lies outside the cavity: {int(out.sum())} of "
                f"{vtx.shape[0]} sampled vertices are more than {containment_tolerance_mm:g} mm "
                f"outside (up to {float(sd.max()):.1f} mm); organs must be (mostly) inside "
                "the cavity"
            )
    return geo


# --------------------------------------------------------------------------- loading
class MeshSurfaceEntry(BaseModel):
    """One ``[[surfaces]]`` table of a mesh manifest."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    kind: SurfaceKind
    file: str = Field(min_length=1, description="mesh file, relative to the manifest")


class MeshManifest(BaseModel):
    """A mesh scene manifest (TOML); mesh coordinates are in ``units``, the setup in mm."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str | None = None
    description: str = ""
    units: Units = "mm"
    setup: ArmSetup
    surfaces: tuple[MeshSurfaceEntry, ...] = Field(min_length=1)
    default_start_mm: tuple[float, float, float] | None = None
    default_goal_mm: tuple[float, float, float] | None = None
    port_tolerance_mm: float = Field(1.0, ge=0.0)
    containment_tolerance_mm: float = Field(2.0, ge=0.0)


def _read_mesh(path: Path) -> Any:
    if not path.is_file():
        raise MeshSceneError(f"{path}: no such mesh file")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types; convert at the boundary
        raise MeshSceneError(f"{path}: cannot read mesh ({exc})") from exc
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise MeshSceneError(f"{path}: empty mesh (no triangles)")
    return mesh


def _bladder_setup() -> tuple[ArmSetup, tuple[float, ...], tuple[float, ...]]:
    from planning.scene import load_builtin_scene

    b = load_builtin_scene("bladder")
    return b.setup, b.spec.default_start_mm, b.spec.default_goal_mm


def load_mesh_scene(
    path: str | Path,
    *,
    setup: ArmSetup | None = None,
    units: Units = "mm",
    name: str | None = None,
    port_tolerance_mm: float = 1.0,
    containment_tolerance_mm: float = 2.0,
) -> MeshScene:
    """A mesh scene from a manifest (``.toml``) or one segmented mesh (STL/PLY/OBJ/OFF).

    Manifest: ``name``, ``description``, ``units = "mm" | "cm" | "m"`` (of the mesh files;
    the setup is always mm), ``[setup]`` as in ``scenes.toml``, ``[[surfaces]]`` with
    ``name``, ``kind = "cavity" | "organ"``, ``file`` (relative to the manifest), optional
    ``default_start_mm``/``default_goal_mm``, ``port_tolerance_mm``,
    ``containment_tolerance_mm``. The keyword arguments are ignored for manifests.

    One mesh file: its connected components are the surfaces; the largest-volume component
    that encloses the port is the cavity, the others are organs ``organ_1``, ... by
    decreasing volume. ``setup`` defaults to the bladder scene's (``scenes.toml``), and then
    so do the default endpoints when they are free in this scene.

    Raises :class:`MeshSceneError` naming the file and the problem.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".toml":
        return _load_manifest(p)
    if suffix not in MESH_SUFFIXES:
        raise MeshSceneError(f"{p}: expected a .toml manifest or one of {', '.join(MESH_SUFFIXES)}")
    return _load_single(p, setup, units, name, port_tolerance_mm, containment_tolerance_mm)


def _load_manifest(p: Path) -> MeshScene:
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise MeshSceneError(f"{p}: not a readable TOML manifest ({exc})") from exc
    try:
        man = MeshManifest.model_validate(data)
    except ValidationError as exc:
        raise MeshSceneError(f"{p}: invalid mesh manifest: {exc}") from exc
    scale = UNIT_SCALE_MM[man.units]
    surfaces = []
    for entry in man.surfaces:
        f = (p.parent / entry.file).resolve()
        mesh = _read_mesh(f)
        surfaces.append(SurfaceMesh.from_trimesh(entry.name, entry.kind, mesh, str(f), scale))
    return MeshScene(
        man.name or p.stem,
        man.setup,
        surfaces,
        description=man.description,
        default_start_mm=man.default_start_mm,
        default_goal_mm=man.default_goal_mm,
        units=man.units,
        port_tolerance_mm=man.port_tolerance_mm,
        containment_tolerance_mm=man.containment_tolerance_mm,
    )


def _load_single(
    p: Path,
    setup: ArmSetup | None,
    units: Units,
    name: str | None,
    port_tolerance_mm: float,
    containment_tolerance_mm: float,
) -> MeshScene:
    mesh = _read_mesh(p)
    scale = UNIT_SCALE_MM[units]
    start: Sequence[float] | None = None
    goal: Sequence[float] | None = None
    if setup is None:
        setup, start, goal = _bladder_setup()
    port = np.asarray(setup.port_mm_patient, dtype=np.float64)
    v = np.asarray(mesh.vertices, dtype=np.float64) * scale
    f = np.asarray(mesh.faces, dtype=np.int_)
    n_comp, face_label = _face_components(f, v.shape[0])
    comps: list[SurfaceMesh] = []
    for k in range(n_comp):
        sel = face_label == k
        if not sel.any():
            continue
        label = f"{p} (component {len(comps) + 1} of {n_comp})"
        comps.append(check_surface(SurfaceMesh(f"component_{k}", "organ", v, f[sel], label)))
    vols = np.array([c.volume_mm3 for c in comps])
    order = np.argsort(-vols)
    enclosing = [
        int(i)
        for i in order
        if _winding_number(comps[int(i)], port) > 0.5
        or _port_distance_mm(comps[int(i)], port) <= port_tolerance_mm
    ]
    if not enclosing:
        big = comps[int(order[0])]
        raise MeshSceneError(
            f"{p}: no component encloses the port ({port[0]:.1f}, {port[1]:.1f}, "
            f"{port[2]:.1f}) mm; the largest spans "
            f"{float(np.ptp(big.vertices_mm, axis=0).max()):.4g} mm (units = '{units}')"
            f"{_units_hint(big, units, port) or _units_hint(big, units)}"
        )
    cav_i = enclosing[0]
    surfaces = [
        SurfaceMesh("cavity", "cavity", comps[cav_i].vertices_mm, comps[cav_i].faces, str(p))
    ]
    organ_no = 0
    for i in order:
        if int(i) == cav_i:
            continue
        organ_no += 1
        c = comps[int(i)]
        surfaces.append(SurfaceMesh(f"organ_{organ_no}", "organ", c.vertices_mm, c.faces, str(p)))
    scene = MeshScene(
        name or p.stem,
        setup,
        surfaces,
        description=f"segmented mesh {p.name}",
        units=units,
        port_tolerance_mm=port_tolerance_mm,
        containment_tolerance_mm=containment_tolerance_mm,
    )
    if start is not None and goal is not None:
        pts = np.array([start, goal], dtype=np.float64)
        if np.all(scene.inflated(5.0).is_free(pts)):
            scene.default_start_mm = tuple(float(x) for x in start)
            scene.default_goal_mm = tuple(float(x) for x in goal)
    return scene


# --------------------------------------------------------------------------- analytic -> mesh
def analytic_to_meshes(scene: AnalyticScene, subdivisions: int = 5) -> dict[str, Any]:
    """Triangle meshes of an analytic scene's ellipsoids, keyed by primitive name.

    Each is a unit icosphere (``subdivisions`` levels: 20 * 4**k triangles, 20480 at 5)
    scaled by the radii and moved to the centre, mm, patient frame. Vertices lie on the
    ellipsoid, so each mesh is inscribed in its ellipsoid (chord error: the faces lie
    inside by up to about ``R * (edge angle)^2 / 6``).
    """
    if not 0 <= subdivisions <= 7:
        raise ValueError(f"subdivisions must be in [0, 7], got {subdivisions}")
    unit = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    verts = np.asarray(unit.vertices, dtype=np.float64)
    verts /= np.linalg.norm(verts, axis=1, keepdims=True)
    out: dict[str, Any] = {}
    for p in scene.primitives:
        v = verts * p.radii_mm + p.center_mm
        out[p.name] = trimesh.Trimesh(v, np.asarray(unit.faces), process=False)
    return out


def mesh_scene_from_analytic(scene: AnalyticScene, subdivisions: int = 5) -> MeshScene:
    """The :class:`MeshScene` of :func:`analytic_to_meshes`, same setup and endpoints."""
    meshes = analytic_to_meshes(scene, subdivisions)
    surfaces = [
        SurfaceMesh.from_trimesh(p.name, _kind_of(p.forbidden, p.name), meshes[p.name])
        for p in scene.primitives
    ]
    return MeshScene(
        scene.name,
        scene.setup,
        surfaces,
        description=f"{scene.spec.description} (icosphere meshes, {subdivisions} subdivisions)",
        default_start_mm=scene.spec.default_start_mm,
        default_goal_mm=scene.spec.default_goal_mm,
    )


def _kind_of(forbidden: str, name: str) -> SurfaceKind:
    if forbidden == "outside":
        return "cavity"
    if forbidden == "inside":
        return "organ"
    raise ValueError(f"primitive {name!r}: forbidden must be 'inside' or 'outside'")


def _toml_value(v: object) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def write_scene_meshes(scene: AnalyticScene, out_dir: str | Path, subdivisions: int = 5) -> Path:
    """Write ``{primitive}.stl`` per ellipsoid and a manifest ``{scene}.toml``; its path.

    The manifest loads with :func:`load_mesh_scene` (and ``planning.scene.load_scene``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meshes = analytic_to_meshes(scene, subdivisions)
    lines = [
        f"name = {_toml_value(scene.name)}",
        f"description = {_toml_value(scene.spec.description + ' (icosphere meshes)')}",
        'units = "mm"',
        f"default_start_mm = {_toml_value(list(scene.spec.default_start_mm))}",
        f"default_goal_mm = {_toml_value(list(scene.spec.default_goal_mm))}",
        "",
        "[setup]",
        f"port_mm_patient = {_toml_value(list(scene.setup.port_mm_patient))}",
        f"base_mm_patient = {_toml_value(list(scene.setup.base_mm_patient))}",
        f"base_yaw_deg = {_toml_value(float(scene.setup.base_yaw_deg))}",
    ]
    for p in scene.primitives:
        fname = f"{p.name}.stl"
        meshes[p.name].export(str(out / fname))
        lines += [
            "",
            "[[surfaces]]",
            f"name = {_toml_value(p.name)}",
            f"kind = {_toml_value(_kind_of(p.forbidden, p.name))}",
            f"file = {_toml_value(fname)}",
        ]
    manifest = out / f"{scene.name}.toml"
    manifest.write_text("\n".join(lines) + "\n")
    return manifest


__all__ = [
    "MESH_SUFFIXES",
    "UNIT_SCALE_MM",
    "MeshManifest",
    "MeshScene",
    "MeshSceneError",
    "MeshSurfaceEntry",
    "SurfaceMesh",
    "analytic_to_meshes",
    "check_surface",
    "closest_on_triangles",
    "load_mesh_scene",
    "mesh_scene_from_analytic",
    "write_scene_meshes",
]
