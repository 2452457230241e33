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
from scipy.spatial import Delaunay, QhullError, cKDTree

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


def _ray_image_directions(kin: SaroaKinematics, mesh: BoundaryMesh, step_mm: float) -> FloatArray:
    """``K^-1(x - step e) - K^-1(x)`` per vertex (M, 3): the image of the ray toward the port.

    It points into free space (the scene is star-shaped) but is not the surface normal
    (a median 50 deg off ``grad Phi`` on the paper's scenes); only its side is used.
    """
    x_in = mesh.x_mm - step_mm * mesh.directions
    q_in = kin.ik(x_in).q5d_rad[:, :3]
    return np.asarray(q_in - mesh.q_rad)


def free_side_normals(
    kin: SaroaKinematics, mesh: BoundaryMesh, scene: Scene | None = None, step_mm: float = 1.0
) -> FloatArray:
    """Unit normals of ``dQ_a`` in joint space pointing into free space, (M, 3).

    With an :class:`AnalyticScene`: ``grad Phi / |grad Phi|`` of the implicit surface
    ``Phi(q) = F(K(q))`` (positive on the free side), exact. Otherwise (mesh scenes): the
    area-weighted normals of the joint-space triangulation's faces around each vertex,
    turned to the side of the ray's image toward the port (free space, the scene being
    star-shaped); vertices in no triangle take the ray's image itself.
    """
    if isinstance(scene, AnalyticScene):
        g, _ = implicit_in_joint_space(scene, kin, mesh)
        return np.asarray(g / np.linalg.norm(g, axis=1, keepdims=True))
    q, t = mesh.q_rad, mesh.triangles
    ray = _ray_image_directions(kin, mesh, step_mm)
    ray = np.where(np.isfinite(ray), ray, 0.0)
    acc = np.zeros_like(q)
    if t.shape[0]:
        face = np.cross(q[t[:, 1]] - q[t[:, 0]], q[t[:, 2]] - q[t[:, 0]])  # |face| = 2 area
        side = np.einsum("ni,ni->n", face, ray[t[:, 0]] + ray[t[:, 1]] + ray[t[:, 2]])
        face *= np.where(side < 0.0, -1.0, 1.0)[:, None]  # each face turned to free space
        for k in range(3):
            np.add.at(acc, t[:, k], face)
    lone = np.linalg.norm(acc, axis=1) <= 1e-300
    acc[lone] = ray[lone]
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.asarray(acc / np.where(norm > 0.0, norm, 1.0))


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


def _csr_neighbours(m: int, edges: IntArray) -> tuple[IntArray, IntArray]:
    """Undirected ``edges`` (E, 2) over ``m`` vertices as CSR ``(indptr (m + 1,), indices)``."""
    both = np.concatenate([edges, edges[:, ::-1]]) if edges.size else np.zeros((0, 2), int)
    order = np.lexsort((both[:, 1], both[:, 0])) if both.size else np.zeros(0, int)
    both = both[order]
    deg = np.bincount(both[:, 0], minlength=m) if both.size else np.zeros(m, int)
    return np.concatenate([[0], np.cumsum(deg)]).astype(np.int_), both[:, 1].astype(np.int_)


def _delaunay_graph_edges(points: FloatArray) -> IntArray:
    """Edges (E, 2) of the 3-D Delaunay graph of ``points`` (K, 3), local indices.

    Below 5 points, or where Qhull finds them degenerate (coplanar), every pair is an edge
    (a complete graph: trivially exact, and such groups are tiny). Points Qhull leaves out
    of the triangulation as coincident ("coplanar" in its terms) are joined to the vertices
    of the simplex that contains them.
    """
    k = points.shape[0]
    if k < 5:
        i, j = np.triu_indices(k, 1)
        return np.column_stack([i, j]).astype(np.int_)
    try:
        tri = Delaunay(points)
    except QhullError:
        i, j = np.triu_indices(k, 1)
        return np.column_stack([i, j]).astype(np.int_)
    indptr, indices = tri.vertex_neighbor_vertices
    src = np.repeat(np.arange(k), np.diff(indptr))
    e = [np.column_stack([src, indices])]
    if tri.coplanar.size:
        pts, simp = tri.coplanar[:, 0], tri.coplanar[:, 1]
        for c in range(tri.simplices.shape[1]):
            e.append(np.column_stack([pts, tri.simplices[simp, c]]))
    edges = np.concatenate(e)
    edges = np.sort(edges, axis=1)
    edges = edges[edges[:, 0] != edges[:, 1]]
    return np.unique(edges, axis=0).astype(np.int_)


@dataclass
class GreedyNearest:
    """Paper Algorithm 1: greedy descent on each patch's graph, the minimum over patches.

    ``patch`` (M,) labels vertices with their non-concave patch (paper Sec. "Calculation
    method", step 2); label -1 (the concave remainder) is one more group, searched the same
    way. For each group and query, descent starts at the nearest of ``seeds`` well-spread
    vertices (``q_init``, line 5) and moves to the closest neighbour while that is closer
    (lines 6-18); the query's answer is the best group's (lines 19-21).

    ``graph`` chooses the graph ``E_{a,i}`` of each group:

    * ``"delaunay"`` (default): the 3-D Delaunay graph of the group's points, as the paper
      builds its graphs ("applying Delaunay triangulation to the point set"). Greedy
      descent on a Delaunay graph is *exact*, whatever the shape: if vertex ``p`` is not the
      nearest to ``q``, the segment ``p q`` leaves ``p``'s Voronoi cell through a facet
      shared with a Delaunay neighbour ``p'``; at that point ``z``, ``|z - p'| = |z - p|``,
      so ``|q - p'| <= |q - z| + |z - p'| = |q - p|`` (strictly, but for ties). So every
      group's descent ends at its nearest vertex, and the minimum over groups is ``q_a``.
    * ``"surface"``: the boundary mesh's own edges ``edges`` (E, 2) restricted to each patch
      (the reading the code had before). On a convex surface the continuous distance has a
      single local minimum, but on the mesh descent stops at vertices that are local minima
      only of the graph: on patch edges (a patch is not geodesically convex) and within a
      mesh spacing of the surface. It misses 15-19 % of free queries (benchmark).

    Groups are visited in the order of a lower bound on their distance (over the group's
    seeds, the seed's distance less the radius of its cell: every member lies within that
    radius of its nearest seed) and skipped once that bound cannot beat the best distance
    found, which changes no result. ``last_distance_evaluations`` counts the
    point distances the last :meth:`query` computed (brute force: ``M`` per query).
    """

    points_rad: FloatArray
    patch: IntArray
    edges: IntArray
    seeds: int = 8
    graph: str = "delaunay"
    last_distance_evaluations: int = field(init=False, default=0)
    _indptr: IntArray = field(init=False)
    _indices: IntArray = field(init=False)
    _nbr_pts: FloatArray = field(init=False)  # (E, 3) neighbour coordinates, CSR order
    _group_seeds: IntArray = field(init=False)  # (G, S) vertex ids, padded by repetition
    _radius: FloatArray = field(init=False)  # (G, S) radius of each seed's cell
    _remainder: IntArray = field(init=False)  # searched exhaustively ("surface" only)

    def __post_init__(self) -> None:
        if self.graph not in ("delaunay", "surface"):
            raise ValueError(f"graph must be 'delaunay' or 'surface', got {self.graph!r}")
        pts = np.asarray(self.points_rad, dtype=np.float64)
        m = pts.shape[0]
        labels = np.asarray(self.patch, dtype=np.int_)
        group_ids = [int(g) for g in np.unique(labels) if g >= 0]
        if np.any(labels < 0):
            group_ids.append(-1)
        edge_parts: list[IntArray] = []
        seeds: list[IntArray] = []
        radii: list[FloatArray] = []
        for gid in group_ids:
            members = np.flatnonzero(labels == gid)
            if self.graph == "delaunay":
                local = _delaunay_graph_edges(pts[members])
                edge_parts.append(members[local])
            chosen = members[_farthest_point_seeds(pts[members], self.seeds)]
            seeds.append(np.resize(chosen, self.seeds))
            # each seed's cell radius: every member is within it of its nearest seed
            dist = np.linalg.norm(pts[members][:, None, :] - pts[chosen][None], axis=2)
            cell = np.argmin(dist, axis=1)
            r = np.zeros(chosen.size)
            np.maximum.at(r, cell, dist[np.arange(members.size), cell])
            radii.append(np.resize(r, self.seeds))
        if self.graph == "surface":
            e = np.asarray(self.edges, dtype=np.int_).reshape(-1, 2)
            same = (labels[e[:, 0]] == labels[e[:, 1]]) & (labels[e[:, 0]] >= 0)
            edge_parts.append(e[same])
            # the remainder is searched exhaustively in this variant (as before)
            if -1 in group_ids:
                k = group_ids.index(-1)
                del group_ids[k], seeds[k], radii[k]
        all_edges = np.concatenate(edge_parts) if edge_parts else np.zeros((0, 2), np.int_)
        self._indptr, self._indices = _csr_neighbours(m, all_edges)
        self._nbr_pts = pts[self._indices]
        self._group_seeds = (
            np.stack(seeds) if seeds else np.zeros((0, max(self.seeds, 1)), dtype=np.int_)
        )
        self._radius = (
            np.stack(radii) if radii else np.zeros((0, max(self.seeds, 1)), dtype=np.float64)
        )
        self._remainder = (
            np.flatnonzero(labels < 0) if self.graph == "surface" else np.zeros(0, np.int_)
        )

    @property
    def n_patches(self) -> int:
        """Number of groups searched greedily."""
        return int(self._group_seeds.shape[0])

    def _descend(self, q: FloatArray, cur: IntArray) -> tuple[IntArray, FloatArray, int]:
        """Steepest descent on the graph from vertices ``cur`` (A,) toward queries (A, 3).

        Per step, the active queries' neighbour lists are one flat gather from the
        neighbours' coordinates stored in CSR order; the closest neighbour of each list is
        its first position attaining the list's minimum.
        """
        pts = self.points_rad
        cur = cur.copy()
        cur_d2 = np.sum((pts[cur] - q) ** 2, axis=1)
        evals = cur.size
        act = np.flatnonzero(self._indptr[cur + 1] > self._indptr[cur])
        while act.size:
            v = cur[act]
            lo = self._indptr[v]
            deg = self._indptr[v + 1] - lo
            first = np.concatenate([[0], np.cumsum(deg)[:-1]])
            pos = np.arange(int(deg.sum())) + np.repeat(lo - first, deg)
            diff = self._nbr_pts[pos] - np.repeat(q[act], deg, axis=0)
            d2 = np.einsum("ij,ij->i", diff, diff)
            evals += int(d2.size)
            seg_min = np.minimum.reduceat(d2, first)
            at_min = np.where(d2 == np.repeat(seg_min, deg), pos, np.iinfo(np.int64).max)
            best_pos = np.minimum.reduceat(at_min, first)
            better = seg_min < cur_d2[act]
            moved = act[better]
            cur[moved] = self._indices[best_pos[better]]
            cur_d2[moved] = seg_min[better]
            act = moved
        return cur, cur_d2, evals

    def query(self, queries_rad: FloatArray) -> NearestResult:
        """``q_a`` for queries (N, 3): the nearest boundary vertex (index, distance)."""
        q = np.atleast_2d(np.asarray(queries_rad, dtype=np.float64))
        n = q.shape[0]
        pts = self.points_rad
        best_idx = np.zeros(n, dtype=np.int_)
        best_d2 = np.full(n, np.inf)
        evals = 0
        n_groups = self.n_patches
        if n_groups:
            # q_init (line 5): the nearest of each group's seeds; the seeds' distances, less
            # the group's covering radius, bound every member's distance from below
            seeds = self._group_seeds  # (G, S)
            sd2 = np.sum((pts[seeds][None] - q[:, None, None, :]) ** 2, axis=3)  # (N, G, S)
            evals += int(sd2.size)
            j = np.argmin(sd2, axis=2)
            # a member of seed s's cell is at least |q - s| - r_s away
            bound = np.min(np.maximum(np.sqrt(sd2) - self._radius[None], 0.0), axis=2)
            order = np.argsort(bound, axis=1, kind="stable")
            rows_all = np.arange(n)
            for rank in range(n_groups):
                g = order[:, rank]
                lb = bound[rows_all, g]
                rows = np.flatnonzero(lb * lb < best_d2)
                if rows.size == 0:
                    break
                start = seeds[g[rows], j[rows, g[rows]]]
                v, d2, e = self._descend(q[rows], start)
                evals += e
                take = d2 < best_d2[rows]
                best_idx[rows[take]] = v[take]
                best_d2[rows[take]] = d2[take]
        if self._remainder.size:
            rem = nearest_brute(pts[self._remainder], q)
            evals += self._remainder.size * n
            take = rem.distance_rad**2 < best_d2
            best_idx = np.where(take, self._remainder[rem.index], best_idx)
            best_d2 = np.where(take, rem.distance_rad**2, best_d2)
        self.last_distance_evaluations = evals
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
