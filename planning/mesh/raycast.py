"""Mesh scenes: one prepared surface relative to the port: exact ray crossings, nearest
points, signed distances (python-fcl) and its offset shells."""

from __future__ import annotations

import fcl
import numpy as np

from planning.mesh.directions import _CapIndex, _caps_of_points
from planning.mesh.kernels import _angle, _unit, closest_on_triangles
from planning.mesh.offset import _rot_z_to, _Shell
from planning.mesh.validation import BoolArray, FloatArray, IntArray, SurfaceMesh, _edge_keys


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
