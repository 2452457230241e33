"""Planning speed: mapping, roadmap build, query, the three q_a searches, and OMPL peers.

Run: ``.venv/bin/python -m benchmarks.planning_speed [--pairs N]``. All figures come from
this run on this machine; compare rows of the same run, not across runs.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import time
from collections.abc import Callable

import numpy as np

from planning import cspace
from planning.evaluation import sample_pairs, sample_valid_tips
from planning.kinematics import SaroaKinematics
from planning.metrics import path_metrics
from planning.planner import JointSpacePlanner, PositionSpacePlanner
from planning.robot import load_robot
from planning.scene import BUILTIN_SCENES, AnalyticScene, load_builtin_scene


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    """Median and min wall time of ``fn`` over ``repeat`` runs, seconds."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.min(ts))


def ompl_plan(
    planner: JointSpacePlanner, q_start: np.ndarray, q_goal: np.ndarray, kind: str, budget_s: float
) -> tuple[np.ndarray | None, float]:
    """OMPL RRTConnect or PRM* in the same joint space with the same validity test."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    kin = planner.kin
    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for i in range(3):
        bounds.setLow(i, float(kin.q_min_rad[i]))
        bounds.setHigh(i, float(kin.q_max_rad[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)

    def valid(state: object) -> bool:
        q = np.array([[state[0], state[1], state[2]]])  # type: ignore[index]
        return bool(planner.valid(q)[0] == 0)

    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    # same resolution as the roadmap's edge check, relative to the space's extent
    si.setStateValidityCheckingResolution(
        float(planner.params.edge_step_rad / space.getMaximumExtent())
    )
    s, g = space.allocState(), space.allocState()
    for i in range(3):
        s[i] = float(q_start[i])
        g[i] = float(q_goal[i])
    ss.setStartAndGoalStates(s, g)
    ss.setPlanner(og.RRTConnect(si) if kind == "RRTConnect" else og.PRMstar(si))
    t0 = time.perf_counter()
    status = ss.solve(budget_s)
    if not ss.haveExactSolutionPath():
        return None, time.perf_counter() - t0
    ss.simplifySolution()
    elapsed = time.perf_counter() - t0
    del status
    path = ss.getSolutionPath()
    knots = np.array([[path.getState(i)[j] for j in range(3)] for i in range(path.getStateCount())])
    dense = [knots[:1]]
    for a, b in itertools.pairwise(knots):
        n = max(int(np.ceil(np.max(np.abs(b - a)) / np.radians(0.25))), 1)
        dense.append(a + np.linspace(0, 1, n + 1)[1:, None] * (b - a))
    return np.concatenate(dense), elapsed


def qa_figures(scene: AnalyticScene, kin: SaroaKinematics) -> None:
    """Greedy (Algorithm 1), k-d tree and brute force for q_a on free-space queries."""
    mesh = cspace.map_boundary(scene, kin, 5000)
    k, h = cspace.implicit_curvature(scene, kin, mesh)
    seg = cspace.segment_patches(mesh, k, h)
    e = mesh.edges
    edge = float(np.median(np.linalg.norm(mesh.q_rad[e[:, 0]] - mesh.q_rad[e[:, 1]], axis=1)))
    normals = cspace.free_side_normals(kin, mesh)
    convex = cspace.refine_convex_patches(mesh, seg, normals, eps_rad=0.1 * edge)
    tips = sample_valid_tips(kin, scene, 1000, np.random.default_rng(5), 1.0)
    q = kin.ik(tips).q5d_rad[:, :3]
    brute = cspace.nearest_brute(mesh.q_rad, q)
    kd = cspace.KDTreeNearest(mesh.q_rad)
    rows: list[tuple[str, float, float, float]] = []
    for label, seg_used in (("curvature patches", seg), ("convex-refined patches", convex)):
        g = cspace.GreedyNearest(mesh.q_rad, seg_used.patch, mesh.edges, seeds=8)
        res = g.query(q)
        t, _ = timed(functools.partial(g.query, q), 3)
        exact = float(np.mean(np.isclose(res.distance_rad, brute.distance_rad)))
        err = float(np.degrees(np.max(res.distance_rad - brute.distance_rad)))
        remainder = int(np.sum(seg_used.patch < 0))
        rows.append(
            (
                f"greedy, {label} ({seg_used.n_patches} patches, {remainder} exhaustive vertices)",
                t,
                exact,
                err,
            )
        )
    rows.append(("k-d tree", timed(lambda: kd.query(q), 5)[0], 1.0, 0.0))
    rows.append(("brute force", timed(lambda: cspace.nearest_brute(mesh.q_rad, q), 3)[0], 1.0, 0.0))
    print(
        f"  q_a over {mesh.q_rad.shape[0]} boundary vertices, 1000 free queries "
        f"(non-concave vertices {100 * np.mean(seg.non_concave):.0f}%):"
    )
    for label, t, exact, err in rows:
        print(
            f"    {label:62s} {t * 1e6 / 1000:8.2f} us/query  exact {100 * exact:5.1f}%"
            f"  max err {err:.3f} deg"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--ompl-budget-s", type=float, default=1.0)
    args = ap.parse_args()
    robot = load_robot()
    for name in BUILTIN_SCENES:
        scene = load_builtin_scene(name)
        kin = SaroaKinematics(robot, scene.setup)
        print(f"== {name}")
        t, tmin = timed(functools.partial(cspace.map_boundary, scene, kin, 5000), 5)
        print(f"  mapping 5000 boundary samples: median {t * 1e3:.1f} ms (min {tmin * 1e3:.1f})")
        jp = JointSpacePlanner(kin, scene)
        pp = PositionSpacePlanner(kin, scene)
        tj, _ = timed(jp.build, 3)
        tp, _ = timed(pp.build, 3)
        print(
            f"  roadmap build |V|=1000: joint {tj * 1e3:.0f} ms ({jp.roadmap.stats['edges']:.0f} "
            f"edges, {100 * jp.roadmap.stats['edges_cut_fraction']:.1f}% cut), position "
            f"{tp * 1e3:.0f} ms"
        )
        pairs = sample_pairs(kin, scene, args.pairs, np.random.default_rng(9), 3.0)
        qt: dict[str, list[float]] = {"joint": [], "position": []}
        rows: dict[str, list[tuple[float, float, float, float]]] = {}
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
            for kind in ("RRTConnect", "PRMstar"):
                dense, el = ompl_plan(jp, qs[0], qs[1], kind, args.ompl_budget_s)
                if dense is not None:
                    q5d = kin.full_config(dense)
                    m = path_metrics(scene, q5d, kin.tip_mm(dense))
                    rows.setdefault(f"OMPL {kind}", []).append(
                        (el, m.psi_ave_deg, m.psi_max_deg, sum(m.joint_range_deg))
                    )
        for kind, ts in qt.items():
            arr = np.array(ts) * 1e3
            print(
                f"  query ({kind}): median {np.median(arr):.1f} ms, p90 "
                f"{np.percentile(arr, 90):.1f} ms over {len(arr)} pairs"
            )
        print(f"  side by side on {len(pairs)} pairs (same joint space, same validity test):")
        print(
            f"    {'planner':18s} {'solved':>6s} {'time ms':>9s} {'psi_ave':>8s} {'psi_max':>8s}"
            f" {'sum joint range deg':>20s}"
        )
        for label, vals in rows.items():
            v = np.array(vals)
            print(
                f"    {label:18s} {len(v):6d} {np.median(v[:, 0]) * 1e3:9.1f} {v[:, 1].mean():8.1f}"
                f" {v[:, 2].mean():8.1f} {v[:, 3].mean():20.1f}"
            )
        qa_figures(scene, kin)


if __name__ == "__main__":
    main()
