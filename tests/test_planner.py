"""The joint-space planner and the position-space baseline."""

from __future__ import annotations

import numpy as np
import pytest

from planning.evaluation import sample_pairs
from planning.kinematics import SaroaKinematics
from planning.planner import (
    JointSpacePlanner,
    PlannerParams,
    PlanStatus,
    PositionSpacePlanner,
    make_planner,
)
from planning.scene import AnalyticScene
from planning.validity import config_codes


@pytest.fixture(scope="module")
def planners(kin: SaroaKinematics, scene: AnalyticScene) -> dict[str, object]:
    out = {kind: make_planner(kind, kin, scene) for kind in ("joint", "position")}
    for p in out.values():
        p.build()
    return out


def _assert_path_valid(res, kin: SaroaKinematics, scene: AnalyticScene, params: PlannerParams):
    assert res.ok, res.reason
    q = res.q_rad
    assert q.shape[1] == 5 and q.shape[0] >= 2
    assert np.all(kin.within_limits(q))
    assert np.max(kin.pivot_error_mm(q)) < 1e-6
    tips, wrists, _ = kin.forward5(q)
    assert np.allclose(tips, res.tip_mm) and np.allclose(wrists, res.wrist_mm)
    assert np.all(scene.is_free(tips))
    depth = np.linalg.norm(tips - scene.port_mm, axis=1)
    assert np.all(depth >= kin.robot.min_insertion_mm)
    clear = scene.min_clearance_mm(tips)
    assert min(v for v, _ in clear.values()) >= params.min_clearance_mm
    # consecutive samples are close: the dense check saw the whole path
    assert np.max(np.abs(np.diff(q[:, :3], axis=0))) < np.radians(2.0)


@pytest.mark.parametrize("kind", ["joint", "position"])
def test_default_pair_plans_a_valid_path(planners, kind, kin, scene) -> None:
    p = planners[kind]
    start = np.array(scene.spec.default_start_mm)
    goal = np.array(scene.spec.default_goal_mm)
    res = p.plan(start, goal)
    _assert_path_valid(res, kin, scene, p.params)
    assert np.allclose(res.tip_mm[0], start, atol=1e-6)
    assert np.allclose(res.tip_mm[-1], goal, atol=1e-6)


def test_random_pairs_plan_and_every_path_is_valid(planners, kin, scene) -> None:
    pairs = sample_pairs(kin, scene, 12, np.random.default_rng(4), margin_mm=3.0)
    for kind, p in planners.items():
        ok = 0
        for a, b in pairs:
            res = p.plan(a, b)
            if res.ok:
                ok += 1
                _assert_path_valid(res, kin, scene, p.params)
            else:
                assert res.reason
        assert ok >= 10, kind


def test_query_does_not_change_the_roadmap(planners, scene) -> None:
    p = planners["joint"]
    rm = p.roadmap
    nodes, edges, costs = rm.nodes.copy(), rm.edges.copy(), rm.costs.copy()
    p.plan(np.array(scene.spec.default_start_mm), np.array(scene.spec.default_goal_mm))
    assert p.roadmap is rm
    assert np.array_equal(rm.nodes, nodes) and np.array_equal(rm.edges, edges)
    assert np.array_equal(rm.costs, costs)


def test_build_is_deterministic_for_a_seed(kin, scene) -> None:
    params = PlannerParams(n_samples=200, n_boundary=1000, seed=3)
    a = JointSpacePlanner(kin, scene, params).build()
    b = JointSpacePlanner(kin, scene, params).build()
    assert np.array_equal(a.nodes, b.nodes) and np.array_equal(a.edges, b.edges)
    c = JointSpacePlanner(kin, scene, params.model_copy(update={"seed": 4})).build()
    assert not np.array_equal(a.nodes, c.nodes)


def test_roadmap_edges_are_collision_free_and_some_were_cut(planners, kin, scene) -> None:
    p = planners["joint"]
    rm = p.roadmap
    assert 0.0 < rm.stats["edges_cut_fraction"] < 0.3
    t = np.linspace(0, 1, 9)[:, None, None]
    a, b = rm.nodes[rm.edges[:, 0]], rm.nodes[rm.edges[:, 1]]
    pts = (a + t * (b - a)).reshape(-1, 3)
    # edges are checked at 0.5 deg against the scene grown by the margin, so between
    # check points they stay out of the true organs
    assert np.all(config_codes(kin, scene, pts) == 0)


def test_edge_cost_is_the_papers_equation(planners) -> None:
    p: JointSpacePlanner = planners["joint"]  # type: ignore[assignment]
    rm = p.roadmap
    i, j = rm.edges[0]
    qa, qb = rm.nodes[i], rm.nodes[j]
    mid = 0.5 * (qa + qb)
    d = float(p.obstacle_distance_rad(mid[None])[0])
    f, g = p.kin.wrist_angle_jets(mid[None])
    G = np.eye(3) + np.outer(f.grad[0], f.grad[0]) + np.outer(g.grad[0], g.grad[0])
    G += p.sigma_q_rad / d * np.eye(3)
    dq = qb - qa
    expect = np.sqrt(dq @ G @ dq) * (1.0 + p.sigma_q_rad / d)
    assert np.isclose(rm.costs[0], expect)


def test_position_edge_cost_is_the_papers_equation(planners) -> None:
    p: PositionSpacePlanner = planners["position"]  # type: ignore[assignment]
    rm = p.roadmap
    i, j = rm.edges[5]
    xa, xb = rm.nodes[i], rm.nodes[j]
    d, _ = p._xa.query(0.5 * (xa + xb))
    expect = np.linalg.norm(xb - xa) * (1 + p.params.sigma_x_mm / d)
    assert np.isclose(rm.costs[5], expect)


@pytest.mark.parametrize("kind", ["joint", "position"])
def test_bad_endpoints_give_a_status_and_a_reason(planners, kind, scene) -> None:
    p = planners[kind]
    good = np.array(scene.spec.default_goal_mm)
    organ = scene.organs[0].center_mm
    res = p.plan(organ, good)
    assert res.status == PlanStatus.START_INVALID and "inside an organ" in res.reason
    res = p.plan(
        good,
        np.array([705.0, -26.0, -330.0])
        if scene.name == "bladder"
        else np.array([800.0, 150.0, -320.0]),
    )
    assert res.status in (PlanStatus.GOAL_UNREACHABLE, PlanStatus.GOAL_INVALID)
    assert res.reason.startswith("goal (")
    res = p.plan(np.array([np.nan, 0, 0]), good)
    assert res.status == PlanStatus.INVALID_INPUT
    res = p.plan(good, scene.port_mm + np.array([0, 0, 10.0]))
    assert res.status == PlanStatus.GOAL_INVALID and "above the port" in res.reason


def test_start_equal_to_goal_is_a_one_point_path(planners, scene) -> None:
    p = planners["joint"]
    x = np.array(scene.spec.default_start_mm)
    res = p.plan(x, x)
    assert res.ok, res.reason
    assert res.q_rad.shape == (1, 5) and np.allclose(res.tip_mm[0], x, atol=1e-6)


def test_make_planner_rejects_unknown_kind(kin, scene) -> None:
    with pytest.raises(ValueError, match="planner must be 'joint' or 'position', got 'rrt'"):
        make_planner("rrt", kin, scene)
