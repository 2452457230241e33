"""The paper's planners: joint-space Riemannian roadmap and the position-space baseline.

Joint space (paper Sec. "Joint Space Path Planning", "Proposed edge cost function"):

* metric ``G(q) = G_q(q) + G_obs(q)``, ``G_q = I + grad f grad f^T + grad g grad g^T``
  (Eq. metric), ``G_obs = sigma_q / ||q - q_a|| I``;
* edge cost (Eq. edge) at the midpoint ``qbar``:
  ``c = sqrt(dq^T G(qbar) dq) [1 + sigma_q / ||qbar - q_a(qbar)||]``;
* ``|V_q|`` valid samples joined by their 3-D Delaunay graph; every edge is checked densely
  (FIELD-NOTES: about 6 % cut through an organ); Dijkstra (scipy.sparse.csgraph); the
  cost-preserving shortcut of the node path; then, instead of the paper's cubic spline
  through the nodes (which overshoots between few, unevenly spaced knots), a C2 cubic
  B-spline on corner-densified knots that rounds only the corners, within
  ``smoothing_deviation_rad`` of the validated knot path (``planning.smoothing``), checked
  densely.
  The exact endpoints join the roadmap through their ``connect_k`` nearest nodes (the
  vertices of a Delaunay insertion's star are among them in practice), each edge checked.

Position space (Eq. cost_x): samples in the free, reachable cavity, 3-D Delaunay, cost
``||dx|| (1 + sigma_x / ||xbar - x_a(xbar)||)``, Dijkstra, the same smoothing in x, then ``K^-1``
along the path. Build (expensive, cacheable per scene) and query (cheap) are separate, as in
OMPL's ``clear()`` / ``clearQuery()``.
"""

from __future__ import annotations

import enum
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import Delaunay, cKDTree

from planning import cspace
from planning.kinematics import IK_REASONS, IKStatus, SaroaKinematics
from planning.scene import Scene
from planning.smoothing import smooth_knot_path
from planning.validity import (
    INVALID_REASONS,
    Invalid,
    config_codes,
    tip_codes,
    tip_codes_and_ik,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]


class PlanStatus(enum.Enum):
    """Outcome of a plan request (cf. OMPL's ``PlannerStatus``)."""

    SUCCESS = "success"
    INVALID_INPUT = "invalid_input"
    START_INVALID = "start_invalid"
    GOAL_INVALID = "goal_invalid"
    START_UNREACHABLE = "start_unreachable"
    GOAL_UNREACHABLE = "goal_unreachable"
    NO_PATH = "no_path"
    SPLINE_REPAIR_FAILED = "spline_repair_failed"
    CLEARANCE_TOO_LOW = "clearance_too_low"


class PlannerParams(BaseModel):
    """Planner settings; defaults are the paper's (Sec. "Experimental results")."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_samples: int = Field(1000, ge=20, le=20000, description="|V_q| and |V_x|")
    n_boundary: int = Field(5000, ge=200, le=100000, description="|V_a|")
    sigma_x_mm: float = Field(5.0, gt=0, description="position-space barrier width")
    margin_mm: float = Field(
        3.0, ge=0, description="organs grown / cavity shrunk by this for validity tests"
    )
    min_clearance_mm: float = Field(
        2.5, ge=0, description="exact tip and shaft clearance the final path must keep"
    )
    edge_step_rad: float = Field(np.radians(0.5), gt=0, description="edge check resolution")
    edge_step_mm: float = Field(2.0, gt=0, description="position-space edge check step")
    path_step_rad: float = Field(np.radians(0.25), gt=0, description="smooth path check step")
    connect_k: int = Field(12, ge=1, le=64, description="nearest nodes tried per endpoint")
    smoothing_deviation_rad: float = Field(
        np.radians(1.0),
        ge=0,
        description="corner budget of the joint path's smoothing: it stays this close to the "
        "validated knot path (issue 11 §2 asks for <= 2 deg)",
    )
    smoothing_deviation_mm: float = Field(
        4.0, ge=0, description="the same for the position-space baseline's tip path"
    )
    repair_passes: int = Field(
        8,
        ge=0,
        le=20,
        description="times a corner's budget may be halved where the smooth path fails the "
        "dense check",
    )
    shortcut: bool = Field(
        True,
        description="replace runs of Dijkstra nodes by a straight valid edge when that does "
        "not raise the path's cost under the same edge cost (removes roadmap zigzag)",
    )
    barrier_includes_limits: bool = Field(
        True, description="the joint-limit faces count as forbidden boundary in q_a"
    )
    seed: int = 0


@dataclass(frozen=True)
class PlanResult:
    """A plan: status, reason and (on success) the dense path.

    ``q_rad`` (M, 5) all five joints, ``tip_mm`` (M, 3) and ``wrist_mm`` (M, 3) in the
    patient frame, ``nodes_q_rad`` (K, 3) the knot path (shortcut Dijkstra nodes with the
    exact endpoints), ``knots_q_rad`` (J, 3) the smooth path's B-spline control polygon
    (:class:`planning.smoothing.BSpline`; the knots plus two points per leg at each corner),
    ``repairs`` how many times a corner's budget was halved.
    """

    status: PlanStatus
    reason: str
    planner: str
    q_rad: FloatArray = field(default_factory=lambda: np.zeros((0, 5)))
    tip_mm: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    wrist_mm: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    nodes_q_rad: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    knots_q_rad: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    repairs: int = 0
    cost: float = float("nan")

    @property
    def ok(self) -> bool:
        """True on success."""
        return self.status == PlanStatus.SUCCESS


@dataclass(frozen=True)
class Roadmap:
    """A built roadmap: ``nodes`` (n, d), undirected ``edges`` (E, 2) with ``costs`` (E,).

    ``adjacency`` is the symmetric cost graph in CSR form, built once: a query appends one
    row for its start (:func:`_search_from`) instead of rebuilding the graph.
    ``piece`` is the median edge length (the shortcut's cost quadrature step).
    """

    nodes: FloatArray
    edges: IntArray
    costs: FloatArray
    tree: cKDTree
    stats: dict[str, float]
    adjacency: csr_matrix
    piece: float


def _segment_samples(a: FloatArray, b: FloatArray, step: float) -> tuple[FloatArray, IntArray]:
    """Points along segments a->b (E, d) at spacing <= step (inf-norm); owner index per point."""
    n = np.maximum(np.ceil(np.max(np.abs(b - a), axis=1) / step).astype(np.int_), 1)
    owner = np.repeat(np.arange(a.shape[0]), n + 1)
    starts = np.concatenate([[0], np.cumsum(n + 1)[:-1]])
    local = np.arange(owner.size) - starts[owner]
    t = local / n[owner]
    pts = a[owner] + t[:, None] * (b[owner] - a[owner])
    return pts, owner


def _delaunay_edges(tri: Delaunay) -> IntArray:
    """Unique undirected edges (E, 2), ``i < j``, sorted, from the triangulation's vertex
    neighbour lists (one 1-D integer sort instead of a row-wise unique over all simplex
    edges)."""
    indptr, indices = tri.vertex_neighbor_vertices
    n = indptr.size - 1
    i = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr))
    j = indices.astype(np.int64)
    key = np.sort(i[i < j] * n + j[i < j])
    return np.column_stack([key // n, key % n]).astype(np.int_)


def _adjacency(n_nodes: int, edges: IntArray, costs: FloatArray) -> csr_matrix:
    """The symmetric CSR cost graph of undirected ``edges`` (E, 2) with ``costs`` (E,)."""
    return coo_matrix(
        (
            np.concatenate([costs, costs]),
            (
                np.concatenate([edges[:, 0], edges[:, 1]]),
                np.concatenate([edges[:, 1], edges[:, 0]]),
            ),
        ),
        shape=(n_nodes, n_nodes),
    ).tocsr()


def _search_from(
    adjacency: csr_matrix, first: IntArray, first_cost: FloatArray
) -> tuple[FloatArray, IntArray]:
    """Dijkstra (scipy, C) from a virtual start joined to nodes ``first`` (k,) at costs
    ``first_cost`` (k,): the cached graph plus one appended row, no rebuild. Returns
    ``(dist (n,), predecessor (n,))``; a node reached straight from the start has
    predecessor ``n`` (the start), unreached ones -9999."""
    n = adjacency.shape[0]
    order = np.argsort(first, kind="stable")
    indptr = np.concatenate([adjacency.indptr, [adjacency.indptr[-1] + first.size]])
    indices = np.concatenate([adjacency.indices, first[order]])
    data = np.concatenate([adjacency.data, first_cost[order]])
    g = csr_matrix((data, indices, indptr), shape=(n + 1, n + 1))
    dist, pred = dijkstra(g, directed=True, indices=n, return_predecessors=True)
    return np.asarray(dist[:n]), np.asarray(pred[:n])


def shortcut_path(
    nodes: FloatArray,
    edge_cost: Callable[[FloatArray, FloatArray], FloatArray],
    segments_valid: Callable[[FloatArray, FloatArray, int], NDArray[np.bool_]],
    piece: float,
) -> FloatArray:
    """Greedy shortcutting of a node path (K, d) that never raises its cost.

    From each kept node, the farthest later node whose straight segment is valid and whose
    cost (the edge cost summed over pieces of length ``<= piece``) does not exceed the
    path's cost between them becomes the next node. The cost is the planner's own (paper
    Eq. edge or Eq. cost_x), so the result is a better solution of the same problem.

    All candidate pairs are costed in one batch, then ``segments_valid(a, b, coarse)``
    screens the cost-passing ones at ``coarse`` times the check spacing (one batch: a
    segment with an invalid point is invalid), the greedy choice runs on those tables, and
    only the chosen segments get the full dense check (``coarse = 1``); one that fails it is
    struck out and the choice made again. The result is the sequential greedy's.
    """
    k_nodes = nodes.shape[0]
    if k_nodes <= 2:
        return nodes
    i_idx, j_idx = np.triu_indices(k_nodes, 1)  # every pair i < j, incl. the path's own edges
    a, b = nodes[i_idx], nodes[j_idx]
    n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / piece), 1).astype(int)
    owner = np.repeat(np.arange(i_idx.size), n)
    first = np.concatenate([[0], np.cumsum(n)[:-1]])
    k = np.arange(owner.size) - first[owner]
    t0 = (k / n[owner])[:, None]
    t1 = ((k + 1) / n[owner])[:, None]
    d = (b - a)[owner]
    pair_cost = np.add.reduceat(edge_cost(a[owner] + t0 * d, a[owner] + t1 * d), first)
    own = j_idx == i_idx + 1
    seg_cost = edge_cost(nodes[:-1], nodes[1:])  # the path's cost, as the search summed it
    cum = np.concatenate([[0.0], np.cumsum(seg_cost)])
    good = np.zeros((k_nodes, k_nodes), dtype=bool)
    cand = np.flatnonzero(~own & (pair_cost <= cum[j_idx] - cum[i_idx]))
    if cand.size:
        screened = segments_valid(a[cand], b[cand], 4)
        good[i_idx[cand[screened]], j_idx[cand[screened]]] = True
    checked = np.zeros_like(good)
    while True:
        out = [0]
        i = 0
        while i < k_nodes - 1:
            later = np.flatnonzero(good[i])
            i = int(later[-1]) if later.size else i + 1
            out.append(i)
        chosen = [(p, q) for p, q in itertools.pairwise(out) if q > p + 1 and not checked[p, q]]
        if not chosen:
            return nodes[out]
        ci = np.array([c[0] for c in chosen])
        cj = np.array([c[1] for c in chosen])
        ok = segments_valid(nodes[ci], nodes[cj], 1)
        checked[ci, cj] = True
        good[ci[~ok], cj[~ok]] = False


def _reason(code: int, frac: float) -> str:
    return f"path breaks {INVALID_REASONS[Invalid(int(code))]} at {100.0 * frac:.0f}% of its length"


def smooth_and_check(
    knots: FloatArray,
    validate: Callable[[FloatArray], IntArray],
    *,
    step: float,
    deviation: float,
    passes: int,
) -> tuple[FloatArray, FloatArray, int, str]:
    """:func:`planning.smoothing.smooth_knot_path` with a readable reason: ``(samples (M, d),
    control polygon (P, d), passes used, reason)``, the reason empty on success."""
    samples, controls, used, bad = smooth_knot_path(
        knots, validate, step=step, deviation=deviation, passes=passes
    )
    if bad < 0:
        return samples, controls, used, ""
    code = int(validate(samples[bad : bad + 1])[0])
    return samples, controls, used, _reason(code, bad / max(samples.shape[0] - 1, 1))


class _RoadmapPlanner:
    """What both planners share: the roadmap over sampled nodes (Delaunay graph, dense edge
    checks, edge costs), query-time insertion of the exact endpoints, Dijkstra and the
    cost-preserving shortcut. Subclasses give the space: ``valid``, ``edge_cost``, the
    edge check step and how to sample nodes."""

    name = ""

    def __init__(
        self, kin: SaroaKinematics, scene: Scene, params: PlannerParams | None = None
    ) -> None:
        self.kin = kin
        self.scene = scene
        self.params = params or PlannerParams()
        self.check_scene = scene.inflated(self.params.margin_mm)
        self._roadmap: Roadmap | None = None

    def valid(self, pts: FloatArray) -> IntArray:  # pragma: no cover - abstract
        raise NotImplementedError

    def edge_cost(self, a: FloatArray, b: FloatArray) -> FloatArray:  # pragma: no cover
        raise NotImplementedError

    @property
    def edge_step(self) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def _edges_valid(self, a: FloatArray, b: FloatArray) -> NDArray[np.bool_]:
        pts, owner = _segment_samples(a, b, self.edge_step)
        bad = self.valid(pts) != 0
        out = np.ones(a.shape[0], dtype=bool)
        out[np.unique(owner[bad])] = False
        return out

    def _segments_valid(self, a: FloatArray, b: FloatArray, coarse: int = 1) -> NDArray[np.bool_]:
        """Segments a -> b (E, 3) checked every ``coarse`` edge steps (1: the full check)."""
        pts, owner = _segment_samples(a, b, self.edge_step * coarse)
        bad = self.valid(pts) != 0
        out = np.ones(a.shape[0], dtype=bool)
        out[np.unique(owner[bad])] = False
        return out

    def _sample_nodes(
        self, lo: FloatArray, hi: FloatArray, rng: np.random.Generator, batch: int
    ) -> FloatArray:
        """Rejection sampling of ``n_samples`` valid nodes in the box ``[lo, hi]``."""
        n = self.params.n_samples
        found: list[FloatArray] = []
        count, tries = 0, 0
        while count < n and tries < 200:
            cand = rng.uniform(lo, hi, size=(batch * n, 3))
            ok = cand[self.valid(cand) == 0]
            found.append(ok)
            count += ok.shape[0]
            tries += 1
        nodes = np.concatenate(found)[:n]
        if nodes.shape[0] < 4:
            raise ValueError(f"scene {self.scene.name}: fewer than 4 valid {self.name} nodes")
        return nodes

    def _graph(self, nodes: FloatArray, stats: dict[str, float]) -> Roadmap:
        """Delaunay-join the nodes, drop edges that fail the dense check, cost the rest."""
        edges = _delaunay_edges(Delaunay(nodes))
        valid = self._edges_valid(nodes[edges[:, 0]], nodes[edges[:, 1]])
        cut = float(np.mean(~valid))
        edges = edges[valid]
        costs = self.edge_cost(nodes[edges[:, 0]], nodes[edges[:, 1]])
        lengths = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1)
        self._roadmap = Roadmap(
            nodes,
            edges,
            costs,
            cKDTree(nodes),
            {
                "nodes": float(nodes.shape[0]),
                "edges": float(edges.shape[0]),
                "edges_cut_fraction": cut,
                **stats,
            },
            _adjacency(nodes.shape[0], edges, costs),
            float(np.median(lengths)) if lengths.size else 1.0,
        )
        return self._roadmap

    def build(self) -> Roadmap:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def roadmap(self) -> Roadmap:
        """The built roadmap (built on first use)."""
        return self._roadmap if self._roadmap is not None else self.build()

    def _search(self, start: FloatArray, goal: FloatArray) -> tuple[FloatArray | None, float, str]:
        """Join the exact endpoints, search, shortcut: (node path, cost, reason).

        The endpoints join the cached graph through their ``connect_k`` nearest nodes (and
        each other), at paper Eq. edge costs; those joining edges are checked lazily (as
        LazyPRM does): only the ones on the best path are checked densely, and a failing one
        is dropped and the search repeated. Roadmap edges were all checked at build time,
        so the result is the same best path over valid edges as checking every joining edge
        first, with two dense checks instead of ``2 connect_k + 1`` in the usual case.
        """
        rm = self.roadmap
        n = rm.nodes.shape[0]
        k = min(self.params.connect_k, n)
        nn = np.asarray(rm.tree.query(np.stack([start, goal]), k=k)[1], dtype=np.int_)
        s_nn, t_nn = nn.reshape(2, -1)[0], nn.reshape(2, -1)[1]
        a = np.vstack([np.broadcast_to(start, (k, 3)), np.broadcast_to(goal, (k, 3)), start])
        b = np.vstack([rm.nodes[s_nn], rm.nodes[t_nn], goal])
        cost = self.edge_cost(a, b)
        s_cost, t_cost, direct_cost = cost[:k], cost[k : 2 * k], float(cost[-1])
        s_state = np.zeros(k, dtype=np.int_)  # 0 unchecked, 1 valid, -1 invalid
        t_state = np.zeros(k, dtype=np.int_)
        direct_state = 0
        dist = pred = None
        while True:
            if dist is None or pred is None:
                live = s_state >= 0
                if not live.any():
                    dist, pred = np.full(n, np.inf), np.full(n, -9999)
                else:
                    dist, pred = _search_from(rm.adjacency, s_nn[live], s_cost[live])
            total = np.where(t_state >= 0, dist[t_nn] + t_cost, np.inf)
            j = int(np.argmin(total))
            via_direct = direct_state >= 0 and direct_cost <= total[j]
            if not via_direct and not np.isfinite(total[j]):
                joined_s, joined_t = int(np.sum(s_state >= 0)), int(np.sum(t_state >= 0))
                return (
                    None,
                    float("inf"),
                    f"no roadmap path (start joins {joined_s} nodes, goal {joined_t})",
                )
            if via_direct:
                if direct_state == 0:
                    direct_state = 1 if self._edges_valid(start[None], goal[None])[0] else -1
                    if direct_state < 0:
                        continue
                return np.vstack([start, goal]), direct_cost, ""
            # the node path to t_nn[j]; its first node joins the start
            path = [int(t_nn[j])]
            while pred[path[-1]] != n:
                path.append(int(pred[path[-1]]))
            path.reverse()
            si = int(np.flatnonzero(s_nn == path[0])[0])  # the k nearest are distinct
            checks = []
            if s_state[si] == 0:
                checks.append(("s", si, start, rm.nodes[path[0]]))
            if t_state[j] == 0:
                checks.append(("t", j, goal, rm.nodes[path[-1]]))
            if checks:
                ok = self._edges_valid(
                    np.stack([c[2] for c in checks]), np.stack([c[3] for c in checks])
                )
                for (side, idx, _, _), good in zip(checks, ok, strict=True):
                    state = s_state if side == "s" else t_state
                    state[idx] = 1 if good else -1
                    if side == "s" and not good:
                        dist = pred = None  # the start's joins changed: search again
                if not ok.all():
                    continue
            poly = np.vstack([start, rm.nodes[path], goal])
            cost_total = float(total[j])
            break
        if self.params.shortcut:
            poly = shortcut_path(poly, self.edge_cost, self._segments_valid, rm.piece)
        return poly, cost_total, ""


class JointSpacePlanner(_RoadmapPlanner):
    """The paper's Riemannian joint-space planner for one scene and set-up."""

    name = "joint"

    def __init__(
        self, kin: SaroaKinematics, scene: Scene, params: PlannerParams | None = None
    ) -> None:
        super().__init__(kin, scene, params)
        self.boundary: cspace.BoundaryMesh | None = None
        self.sigma_q_rad = float("nan")
        self._qa: cspace.KDTreeNearest | None = None

    # ---------------------------------------------------------------- build
    def valid(self, q_rad: FloatArray) -> IntArray:
        """:class:`Invalid` codes for configurations (N, 3)."""
        return config_codes(self.kin, self.check_scene, q_rad)

    def obstacle_distance_rad(self, q_rad: FloatArray) -> FloatArray:
        """``||q - q_a(q)||`` (N,), rad, with the joint-limit faces if configured."""
        assert self._qa is not None
        q = np.atleast_2d(q_rad)
        d = self._qa.query(q).distance_rad
        if self.params.barrier_includes_limits:
            lo, hi = self.kin.q_min_rad[:3], self.kin.q_max_rad[:3]
            d = np.minimum(d, np.min(np.minimum(q - lo, hi - q), axis=1))
        return np.maximum(d, 1e-9)

    def edge_cost(self, qa: FloatArray, qb: FloatArray) -> FloatArray:
        """Paper Eq. edge for edges (E, 3) -> (E,)."""
        mid = 0.5 * (qa + qb)
        dq = qb - qa
        d = self.obstacle_distance_rad(mid)
        g = self.kin.metric_q(mid) + (self.sigma_q_rad / d)[:, None, None] * np.eye(3)
        length = np.sqrt(np.einsum("ni,nij,nj->n", dq, g, dq))
        return np.asarray(length * (1.0 + self.sigma_q_rad / d))

    @property
    def edge_step(self) -> float:
        """Edge check resolution, rad (inf-norm over q1..q3)."""
        return self.params.edge_step_rad

    def _sample_box(self) -> tuple[FloatArray, FloatArray]:
        """Bounding box of valid q1..q3 from the mapped free space, clipped to the limits."""
        rng = np.random.default_rng(self.params.seed + 7)
        e = cspace.hemisphere_directions(4000)
        r = self.check_scene.radial_distance_mm(e)
        depth = rng.uniform(0.0, 1.0, e.shape[0]) * np.minimum(r, self.kin.forceps_mm)
        res = self.kin.ik(self.scene.port_mm + depth[:, None] * e)
        q = res.q5d_rad[res.ok, :3]
        if q.shape[0] == 0:
            return self.kin.q_min_rad[:3], self.kin.q_max_rad[:3]
        pad = np.radians(2.0)
        lo = np.maximum(q.min(axis=0) - pad, self.kin.q_min_rad[:3])
        hi = np.minimum(q.max(axis=0) + pad, self.kin.q_max_rad[:3])
        return lo, hi

    def build(self) -> Roadmap:
        """Map dQ_a, calibrate sigma_q, sample V_q, join by Delaunay, cost every edge."""
        p = self.params
        self.boundary = cspace.map_boundary(self.scene, self.kin, p.n_boundary)
        self.sigma_q_rad = cspace.sigma_q_from_sigma_x(
            self.scene, self.kin, self.boundary, p.sigma_x_mm
        )
        self._qa = cspace.KDTreeNearest(self.boundary.q_rad)
        lo, hi = self._sample_box()
        nodes = self._sample_nodes(lo, hi, np.random.default_rng(p.seed), 4)
        return self._graph(
            nodes,
            {
                "sigma_q_deg": float(np.degrees(self.sigma_q_rad)),
                "boundary_vertices": float(self.boundary.q_rad.shape[0]),
            },
        )

    # ---------------------------------------------------------------- query
    def plan_joints(self, q_start_rad: FloatArray, q_goal_rad: FloatArray) -> PlanResult:
        """Plan between two configurations ``(q1, q2, q3)`` (3,) rad."""
        qs = np.asarray(q_start_rad, dtype=np.float64).reshape(3)
        qt = np.asarray(q_goal_rad, dtype=np.float64).reshape(3)
        for q, status, label in (
            (qs, PlanStatus.START_INVALID, "start"),
            (qt, PlanStatus.GOAL_INVALID, "goal"),
        ):
            if not np.all(np.isfinite(q)):
                return PlanResult(PlanStatus.INVALID_INPUT, f"{label} has NaN/inf", self.name)
            code = int(self.valid(q[None])[0])
            if code:
                return PlanResult(
                    status,
                    f"{label} configuration invalid: {INVALID_REASONS[Invalid(code)]}",
                    self.name,
                )
        return self._plan_valid(qs, qt)

    def _plan_valid(self, qs: FloatArray, qt: FloatArray) -> PlanResult:
        """Search, smooth and verify between two valid configurations (3,) rad."""
        poly_or_none, cost, why_not = self._search(qs, qt)
        if poly_or_none is None:
            return PlanResult(PlanStatus.NO_PATH, why_not, self.name)
        poly = poly_or_none
        samples, knots, passes, why = smooth_and_check(
            poly,
            self.valid,
            step=self.params.path_step_rad,
            deviation=self.params.smoothing_deviation_rad,
            passes=self.params.repair_passes,
        )
        if why:
            return PlanResult(PlanStatus.SPLINE_REPAIR_FAILED, why, self.name, nodes_q_rad=poly)
        return self._finish(samples, poly, knots, passes, cost)

    def _finish(
        self, q3: FloatArray, poly: FloatArray, knots: FloatArray, passes: int, cost: float
    ) -> PlanResult:
        q5d = self.kin.full_config(q3)
        tip, wrist, _ = self.kin.forward5(q5d)
        return _verify_clearance(
            self.scene, self.params, self.name, q5d, tip, wrist, poly, knots, passes, cost
        )

    def plan(self, tip_start_mm: FloatArray, tip_goal_mm: FloatArray) -> PlanResult:
        """Plan between two tip positions (3,) mm in the patient frame."""
        ends = _endpoints_check(self.kin, self.check_scene, tip_start_mm, tip_goal_mm, self.name)
        if isinstance(ends, PlanResult):
            return ends
        # the tip test above is the configuration test of plan_joints (same scene, IK within
        # all five limits), so the search starts at once
        return self._plan_valid(ends[0], ends[1])


def _endpoints_check(
    kin: SaroaKinematics, check_scene: Scene, start: FloatArray, goal: FloatArray, planner: str
) -> tuple[FloatArray, FloatArray] | PlanResult:
    """Both endpoints (3,) mm checked in one batch: their ``q1..q3`` (2, 3) rad, or the
    failure (start first) with its status and reason."""
    pts = []
    for label, x in (("start", start), ("goal", goal)):
        xv = np.asarray(x, dtype=np.float64).reshape(-1)
        if xv.shape != (3,) or not np.all(np.isfinite(xv)):
            return PlanResult(
                PlanStatus.INVALID_INPUT, f"{label} must be 3 finite numbers", planner
            )
        pts.append(xv)
    x2 = np.stack(pts)
    codes, res = tip_codes_and_ik(kin, check_scene, x2)
    for i, label in enumerate(("start", "goal")):
        code = int(codes[i])
        if code == 0:
            continue
        xv = x2[i]
        where = f"{label} ({xv[0]:.1f}, {xv[1]:.1f}, {xv[2]:.1f}) mm"
        if code in (Invalid.COLLISION, Invalid.ABOVE_PORT, Invalid.INSERTION):
            status = PlanStatus.START_INVALID if i == 0 else PlanStatus.GOAL_INVALID
            return PlanResult(status, f"{where}: {INVALID_REASONS[Invalid(code)]}", planner)
        detail = (
            kin.limit_violation(res.q5d_rad[i])
            if code == Invalid.JOINT_LIMIT
            else IK_REASONS[IKStatus(int(res.status[i]))]
        )
        msg = f"{where}: {INVALID_REASONS[Invalid(code)]}" + (f" ({detail})" if detail else "")
        status = PlanStatus.START_UNREACHABLE if i == 0 else PlanStatus.GOAL_UNREACHABLE
        return PlanResult(status, msg, planner)
    q = np.asarray(res.q5d_rad[:, :3])
    return q[0], q[1]


def _verify_clearance(
    scene: Scene,
    params: PlannerParams,
    planner: str,
    q5d: FloatArray,
    tip: FloatArray,
    wrist: FloatArray,
    poly: FloatArray,
    knots: FloatArray,
    passes: int,
    cost: float,
) -> PlanResult:
    low = scene.clearance_below_mm(tip, params.min_clearance_mm)
    if low is not None:
        worst_name, worst, i = low
        return PlanResult(
            PlanStatus.CLEARANCE_TOO_LOW,
            f"clearance to {worst_name} {worst:.2f} mm < {params.min_clearance_mm:.2f} mm "
            f"at {100.0 * i / max(len(tip) - 1, 1):.0f}% of the path",
            planner,
            nodes_q_rad=poly,
        )
    return PlanResult(
        PlanStatus.SUCCESS,
        f"path found ({passes} smoothing repair passes)",
        planner,
        q5d,
        tip,
        wrist,
        poly,
        knots,
        passes,
        cost,
    )


class PositionSpacePlanner(_RoadmapPlanner):
    """The paper's baseline: a roadmap in the free cavity, then ``K^-1`` along the path."""

    name = "position"

    def __init__(
        self, kin: SaroaKinematics, scene: Scene, params: PlannerParams | None = None
    ) -> None:
        super().__init__(kin, scene, params)
        self._xa: cKDTree | None = None

    def valid(self, x_mm: FloatArray) -> IntArray:
        """:class:`Invalid` codes for tip points (N, 3): free, inserted and reachable."""
        return tip_codes(self.kin, self.check_scene, x_mm)

    def edge_cost(self, xa: FloatArray, xb: FloatArray) -> FloatArray:
        """Paper Eq. cost_x for edges (E, 3) -> (E,)."""
        assert self._xa is not None
        mid = 0.5 * (xa + xb)
        d, _ = self._xa.query(mid)
        return np.asarray(
            np.linalg.norm(xb - xa, axis=1) * (1.0 + self.params.sigma_x_mm / np.maximum(d, 1e-9))
        )

    @property
    def edge_step(self) -> float:
        """Edge check step, mm."""
        return self.params.edge_step_mm

    def build(self) -> Roadmap:
        """Sample the free reachable cavity, Delaunay-join, cost every edge (Eq. cost_x)."""
        p = self.params
        e = cspace.hemisphere_directions(p.n_boundary)
        r = self.scene.radial_distance_mm(e)
        boundary = self.scene.port_mm + r[:, None] * e
        self._xa = cKDTree(boundary[np.isfinite(r)])
        rng = np.random.default_rng(p.seed)
        lo = self.scene.port_mm - np.array([1.0, 1.0, 0.0]) * self.kin.forceps_mm
        hi = self.scene.port_mm + np.array([1.0, 1.0, 0.0]) * self.kin.forceps_mm
        lo[2] = self.scene.port_mm[2] - float(np.nanmax(np.where(np.isfinite(r), r, 0.0)))
        # Tighten the box to the cavity's extent along each axis.
        finite = boundary[np.isfinite(r)]
        lo = np.maximum(lo, finite.min(axis=0))
        hi = np.minimum(hi, finite.max(axis=0))
        hi[2] = self.scene.port_mm[2]
        nodes = self._sample_nodes(lo, hi, rng, 8)
        return self._graph(nodes, {})

    def plan(self, tip_start_mm: FloatArray, tip_goal_mm: FloatArray) -> PlanResult:
        """Plan between two tip positions (3,) mm in the patient frame."""
        ends = _endpoints_check(self.kin, self.check_scene, tip_start_mm, tip_goal_mm, self.name)
        if isinstance(ends, PlanResult):
            return ends
        xs = np.asarray(tip_start_mm, dtype=np.float64).reshape(3)
        xt = np.asarray(tip_goal_mm, dtype=np.float64).reshape(3)
        poly_or_none, cost, why_not = self._search(xs, xt)
        if poly_or_none is None:
            return PlanResult(PlanStatus.NO_PATH, why_not, self.name)
        poly_x = poly_or_none
        step_mm = 0.5 * self.params.edge_step_mm
        samples, knots, passes, why = smooth_and_check(
            poly_x,
            self.valid,
            step=step_mm,
            deviation=self.params.smoothing_deviation_mm,
            passes=self.params.repair_passes,
        )
        poly_q = self.kin.ik(poly_x).q5d_rad[:, :3]
        if why:
            return PlanResult(PlanStatus.SPLINE_REPAIR_FAILED, why, self.name, nodes_q_rad=poly_q)
        res = self.kin.ik(samples)
        q5d = res.q5d_rad
        tip, wrist, _ = self.kin.forward5(q5d)
        knots_q = self.kin.ik(knots).q5d_rad[:, :3]
        return _verify_clearance(
            self.scene, self.params, self.name, q5d, tip, wrist, poly_q, knots_q, passes, cost
        )


Planner = JointSpacePlanner | PositionSpacePlanner


def make_planner(
    kind: str, kin: SaroaKinematics, scene: Scene, params: PlannerParams | None = None
) -> Planner:
    """``kind`` is ``"joint"`` (the paper's method) or ``"position"`` (its baseline)."""
    if kind == "joint":
        return JointSpacePlanner(kin, scene, params)
    if kind == "position":
        return PositionSpacePlanner(kin, scene, params)
    raise ValueError(f"planner must be 'joint' or 'position', got {kind!r}")
