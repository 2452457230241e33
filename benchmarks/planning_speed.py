"""Planning speed and path quality: build, query, OMPL peers, smoothing, and the q_a searches.

Run: ``nice .venv/bin/python -m benchmarks.planning_speed [--pairs N] [--sections ...]``.
All figures come from this run on this machine; compare rows of the same run, not across
runs (the machine is shared: every timing is the minimum or median of repeats taken
side by side).

Sections (issue 11):

* ``speed`` (§7): mapping, roadmap build, query median / p90 on a cached roadmap for both
  planners, and OMPL peers in the same joint space with the same validity test: RRTConnect,
  PRM* (fresh per query, and with its roadmap kept between queries as ours is), and the
  lazy planners the Python bindings of ompl 2.0.1 expose (LBKPIECE1, BIT*; LazyPRM* is not
  bound), each once with a per-state Python validity callback and once with a batched
  (vectorised) motion validator that checks a whole motion in one numpy call.
* ``smoothing`` (§2): on the paper_table pairs (same sampling), the straight-segment knot
  path, the paper's natural cubic spline through the knots, and the planner's smoothing
  (corner-densified cubic B-spline): max dpsi/ds, psi_ave, retraction, path cost under
  paper Eq. edge, deviation from the knot path, repairs.
* ``qa`` (§5): q_a by Algorithm 1 (surface-mesh graph, and each patch's Delaunay graph), with
  one patch, the k-d tree and brute force, on 10 000 random free queries.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planning import cspace
from planning.evaluation import sample_pairs, sample_valid_tips
from planning.kinematics import SaroaKinematics
from planning.metrics import distance_to_polyline, path_metrics, retraction_mm
from planning.planner import JointSpacePlanner, PlannerParams, PositionSpacePlanner
from planning.robot import load_robot
from planning.scene import BUILTIN_SCENES, AnalyticScene, load_builtin_scene
from planning.smoothing import BSpline, paper_cubic_spline

FloatArray = NDArray[np.float64]


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    """Median and min wall time of ``fn`` over ``repeat`` runs, seconds."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.min(ts))


# --------------------------------------------------------------------------- OMPL peers

OMPL_KINDS = (
    "RRTConnect",
    "PRMstar",
    "PRMstar (roadmap kept)",
    "LBKPIECE1 (lazy)",
    "BITstar (lazy)",
)


class _OmplPeer:
    """One OMPL planner in the joint space of ``planner`` with the same validity test.

    ``batched``: a ``MotionValidator`` subclass checks each motion at the roadmap's edge
    resolution in one call of the planner's vectorised test, instead of OMPL calling the
    Python state checker once per interpolated state.
    """

    def __init__(self, planner: JointSpacePlanner, kind: str, batched: bool) -> None:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_NONE)
        self.ob, self.og = ob, og
        self.kind = kind
        kin = planner.kin
        space = ob.RealVectorStateSpace(3)
        bounds = ob.RealVectorBounds(3)
        for i in range(3):
            bounds.setLow(i, float(kin.q_min_rad[i]))
            bounds.setHigh(i, float(kin.q_max_rad[i]))
        space.setBounds(bounds)
        self.space = space
        self.ss = og.SimpleSetup(space)
        self.si = self.ss.getSpaceInformation()
        valid_fn = planner.valid
        step = planner.params.edge_step_rad

        def valid(state: Any) -> bool:
            return bool(valid_fn(np.array([[state[0], state[1], state[2]]]))[0] == 0)

        self.ss.setStateValidityChecker(valid)
        # same resolution as the roadmap's edge check, relative to the space's extent
        self.si.setStateValidityCheckingResolution(float(step / space.getMaximumExtent()))
        if batched:

            class BatchedMotion(ob.MotionValidator):  # type: ignore[misc]
                def checkMotion(self, s1: Any, s2: Any, *_: Any) -> bool:  # noqa: N802 (OMPL)
                    a = np.array([s1[0], s1[1], s1[2]])
                    b = np.array([s2[0], s2[1], s2[2]])
                    n = max(int(np.ceil(np.max(np.abs(b - a)) / step)), 1)
                    pts = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
                    return bool(not np.any(valid_fn(pts)))

            self._mv = BatchedMotion(self.si)
            self.si.setMotionValidator(self._mv)
        if kind.startswith("RRTConnect"):
            p = og.RRTConnect(self.si)
        elif kind.startswith("PRMstar"):
            p = og.PRMstar(self.si)
        elif kind.startswith("LBKPIECE1"):
            p = og.LBKPIECE1(self.si)
        else:
            p = og.BITstar(self.si)
        self.ss.setPlanner(p)
        self.keep = "kept" in kind
        self._grown = False

    def plan(
        self, q_start: FloatArray, q_goal: FloatArray, budget_s: float
    ) -> tuple[FloatArray | None, float]:
        """Solve; the dense joint path (M, 3) or None, and the wall time."""
        ob = self.ob
        s, g = self.space.allocState(), self.space.allocState()
        for i in range(3):
            s[i] = float(q_start[i])
            g[i] = float(q_goal[i])
        if self.keep and self._grown:
            self.ss.getPlanner().clearQuery()
        else:
            self.ss.clear()
        self.ss.setStartAndGoalStates(s, g)
        if self.keep and not self._grown:
            # grow the roadmap once (as our build), then answer queries on it
            self.ss.solve(budget_s)
            self._grown = True
            self.ss.getPlanner().clearQuery()
            self.ss.setStartAndGoalStates(s, g)
        t0 = time.perf_counter()
        if self.kind.startswith(("RRTConnect", "LBKPIECE1")):
            self.ss.solve(budget_s)
        else:
            # first solution (PRM* and BIT* would otherwise refine until the budget)
            pdef = self.ss.getProblemDefinition()
            ptc = ob.plannerOrTerminationCondition(
                ob.timedPlannerTerminationCondition(budget_s),
                ob.exactSolnPlannerTerminationCondition(pdef),
            )
            self.ss.solve(ptc)
        ok = self.ss.haveExactSolutionPath()
        if ok:
            self.ss.simplifySolution()
        elapsed = time.perf_counter() - t0
        if not ok:
            return None, elapsed
        path = self.ss.getSolutionPath()
        knots = np.array(
            [[path.getState(i)[j] for j in range(3)] for i in range(path.getStateCount())]
        )
        dense = [knots[:1]]
        for a, b in itertools.pairwise(knots):
            n = max(int(np.ceil(np.max(np.abs(b - a)) / np.radians(0.25))), 1)
            dense.append(a + np.linspace(0, 1, n + 1)[1:, None] * (b - a))
        return np.concatenate(dense), elapsed


def speed_figures(
    scene: AnalyticScene, kin: SaroaKinematics, n_pairs: int, budget_s: float, ompl: bool
) -> None:
    """§7: build and query times, with OMPL peers on the same pairs."""
    t, tmin = timed(functools.partial(cspace.map_boundary, scene, kin, 5000), 5)
    print(f"  mapping 5000 boundary samples: median {t * 1e3:.1f} ms (min {tmin * 1e3:.1f})")
    jp = JointSpacePlanner(kin, scene)
    pp = PositionSpacePlanner(kin, scene)
    tj, tjmin = timed(jp.build, 5)
    tp, _ = timed(pp.build, 3)
    print(
        f"  roadmap build |V|=1000: joint median {tj * 1e3:.0f} ms (min {tjmin * 1e3:.0f}; "
        f"{jp.roadmap.stats['edges']:.0f} edges, "
        f"{100 * jp.roadmap.stats['edges_cut_fraction']:.1f}% cut), position {tp * 1e3:.0f} ms"
    )
    pairs = sample_pairs(kin, scene, n_pairs, np.random.default_rng(9), 3.0)
    qt: dict[str, list[float]] = {"joint": [], "position": []}
    rows: dict[str, list[tuple[float, float, float, float]]] = {}
    peers = [_OmplPeer(jp, k, b) for k in OMPL_KINDS for b in (False, True)] if ompl else []
    for a, b in pairs:
        for planner in (jp, pp):
            planner.plan(a, b)  # warm
            t0 = time.perf_counter()
            res = planner.plan(a, b)
            qt[planner.name].append(time.perf_counter() - t0)
            if res.ok:
                m = path_metrics(scene, res.q_rad, res.tip_mm)
                rows.setdefault(f"{planner.name} roadmap", []).append(
                    (qt[planner.name][-1], m.psi_ave_deg, m.psi_max_deg, sum(m.joint_range_deg))
                )
        qs = kin.ik(np.stack([a, b])).q5d_rad[:, :3]
        for peer, batched in zip(peers, itertools.cycle((False, True)), strict=False):
            dense, el = peer.plan(qs[0], qs[1], budget_s)
            label = f"OMPL {peer.kind}{', batched' if batched else ''}"
            if dense is not None:
                q5d = kin.full_config(dense)
                m = path_metrics(scene, q5d, kin.tip_mm(dense))
                rows.setdefault(label, []).append(
                    (el, m.psi_ave_deg, m.psi_max_deg, sum(m.joint_range_deg))
                )
            else:
                rows.setdefault(label, [])
    for kind, ts in qt.items():
        arr = np.array(ts) * 1e3
        print(
            f"  query ({kind}): median {np.median(arr):.2f} ms, p90 "
            f"{np.percentile(arr, 90):.2f} ms over {len(arr)} pairs"
        )
    print(f"  side by side on {len(pairs)} pairs (same joint space, same validity test):")
    print(
        f"    {'planner':42s} {'solved':>6s} {'median ms':>10s} {'p90 ms':>8s} {'psi_ave':>8s}"
        f" {'psi_max':>8s} {'sum joint range deg':>20s}"
    )
    for label, vals in rows.items():
        if not vals:
            print(f"    {label:42s} {0:6d}")
            continue
        v = np.array(vals)
        print(
            f"    {label:42s} {len(v):6d} {np.median(v[:, 0]) * 1e3:10.2f}"
            f" {np.percentile(v[:, 0], 90) * 1e3:8.2f} {v[:, 1].mean():8.1f}"
            f" {v[:, 2].mean():8.1f} {v[:, 3].mean():20.1f}"
        )


# --------------------------------------------------------------------------- smoothing


def _knot_path(knots: FloatArray, step: float) -> FloatArray:
    out = [knots[:1]]
    for a, b in itertools.pairwise(knots):
        n = max(int(np.ceil(np.max(np.abs(b - a)) / step)), 1)
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.concatenate(out)


def smoothing_figures(scene: AnalyticScene, kin: SaroaKinematics, n_pairs: int, seeds: int) -> None:
    """§2 on the paper_table pairs: knot path, the paper's spline, the planner's smoothing."""
    fine = np.radians(0.05)
    rows: dict[str, list[list[float]]] = {"knot path": [], "paper spline": [], "smooth": []}
    repairs = 0
    smooth_le_rate = smooth_le_cost = total = 0
    for seed in range(seeds):
        jp = JointSpacePlanner(kin, scene, PlannerParams(seed=seed))
        jp.build()
        pairs = sample_pairs(kin, scene, n_pairs, np.random.default_rng(100 + seed), 3.0)
        for a, b in pairs:
            res = jp.plan(a, b)
            if not res.ok:
                continue
            total += 1
            repairs += res.repairs
            knots = res.nodes_q_rad
            paths = {
                "knot path": _knot_path(knots, fine),
                "paper spline": paper_cubic_spline(knots, fine),
                "smooth": BSpline(res.knots_q_rad).samples(fine),
            }
            vals = {}
            for label, q in paths.items():
                q5 = kin.full_config(q)
                tip = kin.tip_mm(q)
                m = path_metrics(scene, q5, tip)
                cost = float(np.sum(jp.edge_cost(q[:-1], q[1:])))
                dev = max(distance_to_polyline(p, knots) for p in q[:: max(len(q) // 400, 1)])
                bad = float(np.count_nonzero(jp.valid(q)))
                vals[label] = [
                    m.psi_rate_max_deg_per_mm,
                    m.psi_rate_rms_deg_per_mm,
                    m.psi_ave_deg,
                    retraction_mm(tip),
                    cost,
                    float(np.degrees(dev)),
                    bad,
                ]
                rows[label].append(vals[label])
            smooth_le_rate += vals["smooth"][0] <= vals["knot path"][0] * (1 + 1e-3)
            smooth_le_cost += vals["smooth"][4] <= vals["knot path"][4] * (1 + 1e-4)
    print(
        f"  smoothing on {total} paper_table pairs ({seeds} seeds x {n_pairs}; sampled at "
        f"0.05 deg, path cost = paper Eq. edge summed along the path):"
    )
    head = ("max dpsi/ds", "psi'_RMS", "psi_ave", "retraction", "cost", "dev deg", "invalid")
    print(f"    {'path':14s}" + "".join(f"{h:>13s}" for h in head))
    for label, v in rows.items():
        arr = np.array(v)
        cells = [
            f"{arr[:, 0].mean():13.3f}",
            f"{arr[:, 1].mean():13.3f}",
            f"{arr[:, 2].mean():13.2f}",
            f"{arr[:, 3].mean():11.1f}mm",
            f"{arr[:, 4].mean():13.4f}",
            f"{arr[:, 5].max():13.2f}",
            f"{int(np.sum(arr[:, 6] > 0)):>13d}",
        ]
        print(f"    {label:14s}" + "".join(cells))
    print(
        f"    smooth: repairs {repairs}; max dpsi/ds <= knot path's on {smooth_le_rate}/{total}"
        f" pairs, cost <= knot path's on {smooth_le_cost}/{total}"
    )


# --------------------------------------------------------------------------- q_a


def _evals_per_query(g: cspace.GreedyNearest, n: int) -> float:
    return g.last_distance_evaluations / n


def qa_figures(scene: AnalyticScene, kin: SaroaKinematics, n_queries: int) -> None:
    """§5: Algorithm 1 two ways, one patch, the k-d tree and brute force."""
    mesh = cspace.map_boundary(scene, kin, 5000)
    k, h = cspace.implicit_curvature(scene, kin, mesh)
    seg = cspace.segment_patches(mesh, k, h)
    tips = sample_valid_tips(kin, scene, n_queries, np.random.default_rng(5), 1.0)
    q = kin.ik(tips).q5d_rad[:, :3]
    brute = cspace.nearest_brute(mesh.q_rad, q)
    m = mesh.q_rad.shape[0]
    searches: list[tuple[str, Callable[[], cspace.NearestResult], Callable[[], float]]] = []
    for label, patch, graph in (
        ("Algorithm 1, surface-mesh graph, curvature patches", seg.patch, "surface"),
        ("Algorithm 1, Delaunay graph per curvature patch", seg.patch, "delaunay"),
        ("Algorithm 1, Delaunay graph, one patch (n = 1)", np.zeros(m, dtype=int), "delaunay"),
    ):
        g = cspace.GreedyNearest(mesh.q_rad, patch, mesh.edges, seeds=32, graph=graph)
        searches.append(
            (
                f"{label} [{g.n_patches} groups]",
                functools.partial(g.query, q),
                functools.partial(_evals_per_query, g, q.shape[0]),
            )
        )
    kd = cspace.KDTreeNearest(mesh.q_rad)
    searches.append(
        ("k-d tree (scipy cKDTree)", functools.partial(kd.query, q), lambda: float("nan"))
    )
    # brute force last; each search is timed alternately with it, so every ratio is a
    # side-by-side figure under the same load
    print(
        f"  q_a over {m} boundary vertices, {q.shape[0]} free queries "
        f"(non-concave vertices {100 * np.mean(seg.non_concave):.0f}%, remainder "
        f"{int(np.sum(seg.patch < 0))}):"
    )

    def brute_run() -> object:
        return cspace.nearest_brute(mesh.q_rad, q)

    for label, fn, evals_fn in searches:
        res = fn()
        evals = evals_fn()
        t_s, t_b = [], []
        for _ in range(3):
            t_s.append(timed(fn, 1)[1])
            t_b.append(timed(brute_run, 1)[1])
        ts, tb = min(t_s), min(t_b)
        exact = float(np.mean(np.isclose(res.distance_rad, brute.distance_rad, rtol=0, atol=1e-12)))
        err = float(np.degrees(np.max(res.distance_rad - brute.distance_rad)))
        ev = f"{evals:7.0f}" if np.isfinite(evals) else "      -"
        print(
            f"    {label:62s} {ts * 1e6 / q.shape[0]:7.2f} us/query ({tb / ts:5.1f}x brute)"
            f"  exact {100 * exact:6.2f}%  max err {err:6.3f} deg  distances/query {ev}"
        )
    tb = timed(brute_run, 3)[1]
    print(
        f"    {'brute force (numpy, chunks of 256)':62s} {tb * 1e6 / q.shape[0]:7.2f} us/query"
        f"               exact 100.00%  max err  0.000 deg  distances/query {m:7d}"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--ompl-budget-s", type=float, default=1.0)
    ap.add_argument("--no-ompl", action="store_true")
    ap.add_argument("--smoothing-pairs", type=int, default=30)
    ap.add_argument("--smoothing-seeds", type=int, default=2)
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument(
        "--sections",
        nargs="+",
        default=["speed", "smoothing", "qa"],
        choices=["speed", "smoothing", "qa"],
    )
    args = ap.parse_args()
    robot = load_robot()
    for name in BUILTIN_SCENES:
        scene = load_builtin_scene(name)
        kin = SaroaKinematics(robot, scene.setup)
        print(f"== {name}")
        if "speed" in args.sections:
            speed_figures(scene, kin, args.pairs, args.ompl_budget_s, not args.no_ompl)
        if "smoothing" in args.sections:
            smoothing_figures(scene, kin, args.smoothing_pairs, args.smoothing_seeds)
        if "qa" in args.sections:
            qa_figures(scene, kin, args.queries)


if __name__ == "__main__":
    main()
