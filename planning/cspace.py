"""Joint-space obstacle mapping: the boundary mesh dQ_a, its curvature, convex patches and q_a.

Paper Sec. "Collision region in joint space" and "Calculation method":

1. Directions ``e_i`` are sampled uniformly over the lower half-sphere (a Fibonacci set:
   equal solid angle per sample; the paper's ``[pi/2, pi] x [0, 2 pi)``), boundary points
   ``x_i = p + r(e_i) e_i`` are mapped through ``K^-1`` and triangulated. The triangulation
   is the 2-D Delaunay triangulation of the directions in the azimuthal equidistant
   projection about the downward pole; it is a surface mesh whose vertices are the
   ``q_i``. Triangles that straddle two primitives (a silhouette, where ``r`` jumps) or
   have an unreachable vertex are dropped.
2. Gaussian and mean curvature of ``dQ_a`` per vertex (paper Eq. Gaussian, corrected):
   for the implicit surface ``Phi(q) = F(K(q)) = 0`` with ``F < 0`` on the forbidden side,
   ``grad Phi = J^T grad F`` and ``Hess Phi = J^T H(F) J + H_o``,
   ``(H_o)_ij = sum_k dF/dx_k d^2 x_k / dq_i dq_j``. Then (Goldman 2005)
   ``K = -det([[Hess Phi, grad Phi], [grad Phi^T, 0]]) / |grad Phi|^4`` and
   ``H = (|grad Phi|^2 tr(Hess Phi) - grad Phi^T Hess Phi grad Phi) / (2 |grad Phi|^3)``.
   With this orientation a convex obstacle seen from free space has ``K >= 0, H >= 0``
   (a sphere of radius r: ``K = 1/r^2``, ``H = 1/r``). The paper's printed formula has
   ``J^T |grad F|^4`` in the denominator, ``-grad F`` inside the trace and wrong indices in
   ``H_o``; the tests check ours against the discrete curvature of the mesh.
3. Vertices with ``K >= 0`` and ``H >= 0`` form non-concave patches (connected components
   of the mesh graph within one primitive). The rest is kept as an exact-search remainder.
4. ``q_a(q)`` three ways: greedy descent per patch (paper Algorithm 1) plus exact search
   on the remainder; an exact k-d tree (scipy cKDTree); brute force, the reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import Delaunay, cKDTree

from planning.kinematics import IKStatus, SaroaKinematics
from planning.scene import AnalyticScene, Scene

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]


def hemisphere_directions(n: int) -> FloatArray:
    """``n`` unit vectors spread uniformly (equal area) over the lower half-sphere, (n, 3).

    A Fibonacci lattice in ``cos(theta) in (-1, 0)``; no direction is exactly horizontal.
    """
    i = np.arange(n, dtype=np.float64) + 0.5
    z = -i / n
    rho = np.sqrt(1.0 - z * z)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    phi = golden * i
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


def _project_azimuthal(directions: FloatArray) -> FloatArray:
    """Azimuthal equidistant projection about ``-z``: (n, 3) -> (n, 2)."""
    rho = np.arccos(np.clip(-directions[:, 2], -1.0, 1.0))
    phi = np.arctan2(directions[:, 1], directions[:, 0])
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi)])


@dataclass(frozen=True)
class BoundaryMesh:
    """``dQ_a``: boundary configurations and their surface triangulation.

    ``q_rad`` (M, 3) boundary configurations (q1, q2, q3); ``x_mm`` (M, 3) the boundary
    points in the patient frame; ``directions`` (M, 3) the rays from the port;
    ``primitive`` (M,) which primitive each ray hit; ``triangles`` (T, 3) vertex indices;
    ``in_limits`` (M,) whether the configuration also satisfies all five joint limits.
    """

    q_rad: FloatArray
    x_mm: FloatArray
    directions: FloatArray
    primitive: IntArray
    triangles: IntArray
    in_limits: NDArray[np.bool_]
    n_directions: int

    @property
    def edges(self) -> IntArray:
        """Unique undirected mesh edges (E, 2)."""
        t = self.triangles
        e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
        e.sort(axis=1)
        return np.unique(e, axis=0)


def map_boundary(scene: Scene, kin: SaroaKinematics, n_directions: int = 5000) -> BoundaryMesh:
    """Map ``dX_a`` into joint space (paper Sec. "Collision region in joint space").

    Keeps the boundary points whose wrist is reachable (joint limits not applied: a
    boundary point just beyond a limit still bounds the free space conservatively) and
    flags which of them lie within all limits.
    """
    e = hemisphere_directions(n_directions)
    r = scene.radial_distance_mm(e)
    prim = scene.boundary_primitive(e)
    x = scene.port_mm + r[:, None] * e
    res = kin.ik(x)
    keep = (res.status == IKStatus.OK) | (res.status == IKStatus.JOINT_LIMIT)
    keep &= np.isfinite(r)
    tri = Delaunay(_project_azimuthal(e)).simplices
    idx_new = np.full(n_directions, -1)
    idx_new[keep] = np.arange(int(keep.sum()))
    tri_ok = np.all(keep[tri], axis=1)
    same = (prim[tri[:, 0]] == prim[tri[:, 1]]) & (prim[tri[:, 1]] == prim[tri[:, 2]])
    tri = idx_new[tri[tri_ok & same]]
    return BoundaryMesh(
        q_rad=res.q5d_rad[keep, :3].copy(),
        x_mm=x[keep],
        directions=e[keep],
        primitive=prim[keep],
        triangles=tri,
        in_limits=res.status[keep] == IKStatus.OK,
        n_directions=n_directions,
    )


def implicit_curvature(
    scene: AnalyticScene, kin: SaroaKinematics, mesh: BoundaryMesh
) -> tuple[FloatArray, FloatArray]:
    """Gaussian ``K`` and mean ``H`` curvature of ``dQ_a`` at each vertex, (M,), (M,).

    Units: ``K`` in rad^-2, ``H`` in rad^-1 (joint space). See the module docstring for
    the corrected formulas and the sign convention.
    """
    g, Hs = implicit_in_joint_space(scene, kin, mesh)
    return implicit_surface_curvature(g, Hs)


def implicit_surface_curvature(grad: FloatArray, hess: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Gaussian and mean curvature of ``Phi = 0`` from ``grad Phi`` (N, 3), ``Hess Phi`` (N, 3, 3).

    Goldman, "Curvature formulas for implicit curves and surfaces" (2005):
    ``K = -det([[H, g], [g^T, 0]]) / |g|^4``,
    ``H = (|g|^2 tr(H) - g^T H g) / (2 |g|^3)`` (positive for a sphere with ``Phi < 0``
    inside, i.e. a convex obstacle seen from free space).
    """
    m = grad.shape[0]
    gn2 = np.einsum("ni,ni->n", grad, grad)
    bordered = np.zeros((m, 4, 4))
    bordered[:, :3, :3] = hess
    bordered[:, :3, 3] = grad
    bordered[:, 3, :3] = grad
    gauss = -np.linalg.det(bordered) / gn2**2
    mean = (
        gn2 * np.trace(hess, axis1=1, axis2=2) - np.einsum("ni,nij,nj->n", grad, hess, grad)
    ) / (2.0 * gn2**1.5)
    return gauss, mean


def implicit_in_joint_space(
    scene: AnalyticScene, kin: SaroaKinematics, mesh: BoundaryMesh
) -> tuple[FloatArray, FloatArray]:
    """``grad Phi`` (M, 3) and ``Hess Phi`` (M, 3, 3) of ``Phi(q) = F(K(q))`` per vertex.

    ``grad Phi = J^T grad F``, ``Hess Phi = J^T H(F) J + H_o`` with
    ``(H_o)_ij = sum_k dF/dx_k d^2 x_k / dq_i dq_j`` (paper Eq. Gaussian, indices corrected).
    """
    m = mesh.q_rad.shape[0]
    kx, ky, kz = kin.tip_jets(mesh.q_rad)
    J = np.stack([kx.grad, ky.grad, kz.grad], axis=1)
    HK = np.stack([kx.hess, ky.hess, kz.hess], axis=1)
    gF = np.zeros((m, 3))
    HF = np.zeros((m, 3, 3))
    for i, prim in enumerate(scene.primitives):
        sel = mesh.primitive == i
        if not sel.any():
            continue
        grad, hess = prim.implicit_grad_hess(mesh.x_mm[sel])
        sign = 1.0 if prim.forbidden == "inside" else -1.0
        gF[sel] = sign * grad
        HF[sel] = sign * hess
    g = np.einsum("nki,nk->ni", J, gF)
    return g, np.einsum("nki,nkl,nlj->nij", J, HF, J) + np.einsum("nk,nkij->nij", gF, HK)


def discrete_curvature(
    mesh: BoundaryMesh, free_normal: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Discrete Gaussian (angle deficit) and mean (cotangent Laplacian) curvature, (M,).

    ``free_normal`` (M, 3) points from the surface into free space; boundary vertices of
    the mesh get NaN. Used to cross-check :func:`implicit_curvature`.
    """
    q, t = mesh.q_rad, mesh.triangles
    m = q.shape[0]
    angle_sum = np.zeros(m)
    area = np.zeros(m)
    lap = np.zeros((m, 3))
    for k in range(3):
        i, j, o = t[:, k], t[:, (k + 1) % 3], t[:, (k + 2) % 3]
        a, b = q[j] - q[i], q[o] - q[i]
        cosang = np.einsum("ni,ni->n", a, b) / (
            np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
        )
        ang = np.arccos(np.clip(cosang, -1.0, 1.0))
        np.add.at(angle_sum, i, ang)
        tri_area = 0.5 * np.linalg.norm(np.cross(a, b), axis=1)
        np.add.at(area, i, tri_area / 3.0)
        # cotangent of the angle at i weights the opposite edge (j, l)
        cot = cosang / np.maximum(np.sqrt(1.0 - np.clip(cosang, -1.0, 1.0) ** 2), 1e-12)
        d = q[o] - q[j]
        np.add.at(lap, j, 0.5 * cot[:, None] * d)
        np.add.at(lap, o, -0.5 * cot[:, None] * d)
    edges = mesh.edges
    count = np.bincount(edges.ravel(), minlength=m)
    tri_count = np.bincount(t.ravel(), minlength=m)
    interior = (count == tri_count) & (tri_count > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        gauss = (2.0 * np.pi - angle_sum) / area
        mean_vec = lap / area[:, None]
        mean = -0.5 * np.einsum("ni,ni->n", mean_vec, free_normal)
    gauss[~interior] = np.nan
    mean[~interior] = np.nan
    return gauss, mean


def free_side_normals(kin: SaroaKinematics, mesh: BoundaryMesh, step_mm: float = 1.0) -> FloatArray:
    """Unit vectors in joint space from each boundary vertex toward free space, (M, 3).

    Free space is toward the port along each ray (the scene is star-shaped), so the
    normal is the direction of ``K^-1(x - step e) - K^-1(x)``.
    """
    x_in = mesh.x_mm - step_mm * mesh.directions
    q_in = kin.ik(x_in).q5d_rad[:, :3]
    v = q_in - mesh.q_rad
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True))


@dataclass(frozen=True)
class PatchSegmentation:
    """Vertex labels: ``patch`` (M,) patch id per vertex, -1 for concave vertices."""

    patch: IntArray
    n_patches: int
    non_concave: NDArray[np.bool_]

    @property
    def concave_fraction(self) -> float:
        """Fraction of boundary vertices outside every non-concave patch."""
        return float(np.mean(~self.non_concave))


def segment_patches(
    mesh: BoundaryMesh, gauss: FloatArray, mean: FloatArray, tol: float = 0.0
) -> PatchSegmentation:
    """Split ``dQ_a`` into non-concave patches: ``K >= -tol`` and ``H >= -tol``, per primitive.

    A patch is a connected component of the mesh graph restricted to non-concave vertices
    of a single primitive.
    """
    m = mesh.q_rad.shape[0]
    good = (gauss >= -tol) & (mean >= -tol)
    e = mesh.edges
    keep = good[e[:, 0]] & good[e[:, 1]] & (mesh.primitive[e[:, 0]] == mesh.primitive[e[:, 1]])
    e = e[keep]
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m))
    _, labels = connected_components(adj, directed=False)
    patch = np.full(m, -1)
    uniq = np.unique(labels[good])
    remap = {int(u): i for i, u in enumerate(uniq)}
    patch[good] = [remap[int(v)] for v in labels[good]]
    return PatchSegmentation(patch, len(uniq), good)


def _supporting_plane_violation(q: FloatArray, n: FloatArray, eps: float) -> float:
    """Fraction of vertex pairs breaking convexity: ``(q_j - q_i) . n_i > eps``.

    A convex patch seen from free space lies behind the tangent plane of each of its
    vertices (``n_i`` points into free space).
    """
    worst = 0
    for s in range(0, q.shape[0], 512):
        d = (
            np.einsum("jk,ik->ij", q, n[s : s + 512])
            - np.einsum("ik,ik->i", q[s : s + 512], n[s : s + 512])[:, None]
        )
        worst += int(np.count_nonzero(d > eps))
    return worst / float(q.shape[0] ** 2)


def refine_convex_patches(
    mesh: BoundaryMesh,
    seg: PatchSegmentation,
    free_normal: FloatArray,
    eps_rad: float,
    min_size: int = 12,
    max_violation: float = 0.0,
) -> PatchSegmentation:
    """Split locally non-concave patches until each is globally convex.

    ``K >= 0, H >= 0`` is a local test; a large patch can still fold so that greedy
    descent meets a false minimum. Each patch is split in two by the plane through its
    centroid normal to its principal axis (then into connected components) until every
    vertex's tangent plane has the whole patch behind it, within ``eps_rad``. Pieces
    smaller than ``min_size`` that still fail join the exhaustively searched remainder.
    """
    m = mesh.q_rad.shape[0]
    e = mesh.edges
    patch = np.full(m, -1)
    queue = [np.flatnonzero(seg.patch == pid) for pid in range(seg.n_patches)]
    next_id = 0
    while queue:
        members = queue.pop()
        q = mesh.q_rad[members]
        if _supporting_plane_violation(q, free_normal[members], eps_rad) <= max_violation:
            patch[members] = next_id
            next_id += 1
            continue
        if members.size < min_size:
            continue  # stays in the remainder
        centred = q - q.mean(axis=0)
        axis = np.linalg.svd(centred, full_matrices=False)[2][0]
        side = centred @ axis > 0.0
        for half in (members[side], members[~side]):
            if half.size == 0:
                continue
            local = np.full(m, -1)
            local[half] = np.arange(half.size)
            sub = e[(local[e[:, 0]] >= 0) & (local[e[:, 1]] >= 0)]
            adj = coo_matrix(
                (np.ones(len(sub)), (local[sub[:, 0]], local[sub[:, 1]])),
                shape=(half.size, half.size),
            )
            n_comp, lab = connected_components(adj, directed=False)
            queue.extend(half[lab == c] for c in range(n_comp))
    return PatchSegmentation(patch, next_id, seg.non_concave)


@dataclass(frozen=True)
class NearestResult:
    """``q_a``: the nearest boundary vertex per query; ``index`` (N,), ``distance_rad`` (N,)."""

    index: IntArray
    distance_rad: FloatArray


def nearest_brute(points_rad: FloatArray, queries_rad: FloatArray) -> NearestResult:
    """The reference: all pairwise distances, in chunks to bound memory."""
    q = np.atleast_2d(queries_rad)
    idx = np.empty(q.shape[0], dtype=np.int_)
    dist = np.empty(q.shape[0])
    for s in range(0, q.shape[0], 256):
        d2 = np.sum((q[s : s + 256, None, :] - points_rad[None, :, :]) ** 2, axis=2)
        idx[s : s + 256] = np.argmin(d2, axis=1)
        dist[s : s + 256] = np.sqrt(d2[np.arange(d2.shape[0]), idx[s : s + 256]])
    return NearestResult(idx, dist)


def _farthest_point_seeds(points: FloatArray, k: int) -> IntArray:
    """Indices of ``k`` well-spread points (farthest-point sampling from the centroid)."""
    k = min(k, points.shape[0])
    first = int(np.argmin(np.sum((points - points.mean(axis=0)) ** 2, axis=1)))
    chosen = [first]
    d2 = np.sum((points - points[first]) ** 2, axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(d2))
        chosen.append(nxt)
        d2 = np.minimum(d2, np.sum((points - points[nxt]) ** 2, axis=1))
    return np.asarray(chosen, dtype=np.int_)


@dataclass
class GreedyNearest:
    """Paper Algorithm 1: greedy descent on each convex patch, min over patches.

    Each patch keeps a padded neighbour table; descent moves to the closest neighbour
    while that is closer, for all queries and patches at once. Concave vertices (not in
    any patch) are searched exhaustively, so the result is exact wherever greedy descent
    on the patches is.
    """

    points_rad: FloatArray
    patch: IntArray
    edges: IntArray
    seeds: int = 8
    _neighbours: IntArray = field(init=False)
    _starts: IntArray = field(init=False)
    _seed_vertex: IntArray = field(init=False)
    _seed_patch: IntArray = field(init=False)
    _remainder: IntArray = field(init=False)

    def __post_init__(self) -> None:
        m = self.points_rad.shape[0]
        e = self.edges
        same = (self.patch[e[:, 0]] == self.patch[e[:, 1]]) & (self.patch[e[:, 0]] >= 0)
        e = e[same]
        both = np.concatenate([e, e[:, ::-1]])
        order = np.argsort(both[:, 0], kind="stable")
        both = both[order]
        deg = np.bincount(both[:, 0], minlength=m)
        width = max(int(deg.max(initial=0)), 1)
        nb = np.tile(np.arange(m)[:, None], (1, width))  # pad with self
        start = np.concatenate([[0], np.cumsum(deg)[:-1]])
        col = np.arange(len(both)) - start[both[:, 0]]
        nb[both[:, 0], col] = both[:, 1]
        self._neighbours = nb
        starts: list[IntArray] = []
        for pid in range(int(self.patch.max(initial=-1)) + 1):
            members = np.flatnonzero(self.patch == pid)
            starts.append(members[_farthest_point_seeds(self.points_rad[members], self.seeds)])
        self._seed_vertex = np.concatenate(starts) if starts else np.zeros(0, dtype=np.int_)
        self._seed_patch = (
            np.concatenate([np.full(len(s), i) for i, s in enumerate(starts)])
            if starts
            else np.zeros(0, dtype=np.int_)
        )
        self._starts = np.asarray([s[0] for s in starts], dtype=np.int_)
        self._remainder = np.flatnonzero(self.patch < 0)

    @property
    def n_patches(self) -> int:
        """Number of convex patches searched greedily."""
        return len(self._starts)

    def query(self, queries_rad: FloatArray, max_steps: int = 10_000) -> NearestResult:
        """``q_a`` for queries (N, 3): greedy per patch, exhaustive on the remainder."""
        q = np.atleast_2d(queries_rad)
        n = q.shape[0]
        best_idx = np.zeros(n, dtype=np.int_)
        best_d2 = np.full(n, np.inf)
        if self._starts.size:
            # q_init per patch (Algorithm 1, line 5): the nearest of a few seed vertices.
            n_p = self._starts.size
            sd2 = np.sum((self.points_rad[self._seed_vertex][None] - q[:, None, :]) ** 2, axis=2)
            cur = np.empty((n, n_p), dtype=np.int_)
            for pid in range(n_p):
                cols = np.flatnonzero(self._seed_patch == pid)
                cur[:, pid] = self._seed_vertex[cols[np.argmin(sd2[:, cols], axis=1)]]
            cur_d2 = np.sum((self.points_rad[cur] - q[:, None, :]) ** 2, axis=2)
            active = np.ones(cur.shape, dtype=bool)
            for _ in range(max_steps):
                rows, cols = np.nonzero(active)
                if rows.size == 0:
                    break
                nbr = self._neighbours[cur[rows, cols]]  # (A, W)
                d2 = np.sum((self.points_rad[nbr] - q[rows, None, :]) ** 2, axis=2)
                j = np.argmin(d2, axis=1)
                dmin = d2[np.arange(rows.size), j]
                better = dmin < cur_d2[rows, cols]
                cur[rows[better], cols[better]] = nbr[better, j[better]]
                cur_d2[rows[better], cols[better]] = dmin[better]
                active[rows[~better], cols[~better]] = False
            k = np.argmin(cur_d2, axis=1)
            best_idx = cur[np.arange(n), k]
            best_d2 = cur_d2[np.arange(n), k]
        if self._remainder.size:
            rem = nearest_brute(self.points_rad[self._remainder], q)
            take = rem.distance_rad**2 < best_d2
            best_idx = np.where(take, self._remainder[rem.index], best_idx)
            best_d2 = np.where(take, rem.distance_rad**2, best_d2)
        return NearestResult(best_idx, np.sqrt(best_d2))


@dataclass
class KDTreeNearest:
    """Exact nearest boundary vertex with scipy's cKDTree."""

    points_rad: FloatArray
    _tree: cKDTree = field(init=False)

    def __post_init__(self) -> None:
        self._tree = cKDTree(self.points_rad)

    def query(self, queries_rad: FloatArray) -> NearestResult:
        """``q_a`` for queries (N, 3)."""
        d, i = self._tree.query(np.atleast_2d(queries_rad))
        return NearestResult(np.asarray(i, dtype=np.int_), np.asarray(d))


def sigma_q_from_sigma_x(
    scene: Scene, kin: SaroaKinematics, mesh: BoundaryMesh, sigma_x_mm: float
) -> float:
    """Paper Sec. "Evaluation": ``sigma_q = mean ||K^-1(x+) - K^-1(x-)||`` over triangles.

    ``x+- = centroid +- sigma_x/2 n`` with ``n`` the triangle's unit normal in position
    space. Triangles whose offset points are unreachable are skipped. Returns rad.
    """
    t = mesh.triangles
    x1, x2, x3 = mesh.x_mm[t[:, 0]], mesh.x_mm[t[:, 1]], mesh.x_mm[t[:, 2]]
    n = np.cross(x2 - x1, x3 - x1)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    c = (x1[ok] + x2[ok] + x3[ok]) / 3.0
    qp = kin.ik(c + 0.5 * sigma_x_mm * n)
    qm = kin.ik(c - 0.5 * sigma_x_mm * n)
    good = np.isin(qp.status, (IKStatus.OK, IKStatus.JOINT_LIMIT)) & np.isin(
        qm.status, (IKStatus.OK, IKStatus.JOINT_LIMIT)
    )
    if not good.any():
        raise ValueError(f"scene {scene.name}: no boundary triangle has reachable offsets")
    d = np.linalg.norm(qp.q5d_rad[good, :3] - qm.q5d_rad[good, :3], axis=1)
    return float(np.mean(d))
