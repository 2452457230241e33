"""Issue 11 §2: smooth paths without overshoot, and the retraction metric.

The planner-level tests reproduce the findings on the natural cubic spline through the few
knots of the shortcut path (deviation of 7-11 deg from the knot path, repairs, a higher cost,
the tip pulled back toward the port); the unit tests pin the B-spline's properties.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from planning.evaluation import sample_pairs
from planning.kinematics import SaroaKinematics
from planning.metrics import distance_to_polyline, path_metrics, retraction_mm
from planning.planner import JointSpacePlanner, PlanResult
from planning.scene import AnalyticScene
from planning.smoothing import BSpline, control_polygon, smooth_knot_path


@pytest.fixture(scope="module")
def joint_planner(kin: SaroaKinematics, scene: AnalyticScene) -> JointSpacePlanner:
    p = JointSpacePlanner(kin, scene)
    p.build()
    return p


@pytest.fixture(scope="module")
def plans(joint_planner: JointSpacePlanner, kin, scene) -> list[PlanResult]:
    pairs = sample_pairs(kin, scene, 16, np.random.default_rng(100), margin_mm=3.0)
    out = [joint_planner.plan(a, b) for a, b in pairs]
    assert sum(r.ok for r in out) >= 14
    return [r for r in out if r.ok]


def _knot_path(knots: np.ndarray, step: float) -> np.ndarray:
    """The straight-segment path through the knots, sampled every ``step`` (inf-norm)."""
    out = [knots[:1]]
    for a, b in itertools.pairwise(knots):
        n = max(int(np.ceil(np.max(np.abs(b - a)) / step)), 1)
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.concatenate(out)


def _path_cost(planner: JointSpacePlanner, q: np.ndarray) -> float:
    """Paper Eq. edge summed along a dense path (N, 3)."""
    return float(np.sum(planner.edge_cost(q[:-1], q[1:])))


def test_smooth_path_stays_within_two_degrees_of_its_knot_path(plans) -> None:
    """Natural spline: 7-11 deg off the knot path on these pairs."""
    for res in plans:
        q = res.q_rad[:, :3]
        dev = max(distance_to_polyline(p, res.nodes_q_rad) for p in q)
        assert np.degrees(dev) <= 2.0, np.degrees(dev)


def test_smooth_path_needs_no_repair_and_costs_no_more_than_its_knot_path(
    plans, joint_planner
) -> None:
    for res in plans:
        assert res.repairs == 0, res.reason
        q = res.q_rad[:, :3]
        # the knot path sampled as finely as the smooth path, so both sums see about the
        # same quadrature error
        step = float(np.max(np.abs(np.diff(q, axis=0))))
        knot = _knot_path(res.nodes_q_rad, step)
        assert _path_cost(joint_planner, q) <= _path_cost(joint_planner, knot) * (1 + 1e-4)


def test_smooth_path_does_not_pull_the_tip_back_toward_the_port(plans, kin, scene) -> None:
    """The spline's overshoot raised the tip above the knot path's highest point."""
    for res in plans:
        knot = _knot_path(res.nodes_q_rad, np.radians(0.05))
        r_knot = retraction_mm(kin.tip_mm(knot))
        r_path = retraction_mm(res.tip_mm)
        assert r_path <= r_knot + 0.5, (r_path, r_knot)


def test_retraction_is_the_rise_above_the_shallower_endpoint() -> None:
    tips = np.array([[0.0, 0.0, -100.0], [0.0, 10.0, -60.0], [0.0, 20.0, -80.0]])
    assert retraction_mm(tips) == pytest.approx(20.0)
    assert retraction_mm(tips[::-1]) == pytest.approx(20.0)
    assert retraction_mm(np.array([[0, 0, -50.0], [0, 0, -70.0], [0, 0, -90.0]])) == 0.0
    assert retraction_mm(tips[:1]) == 0.0


def test_plan_json_reports_retraction_beside_psi() -> None:
    from service.cli import app

    res = CliRunner().invoke(app, ["plan", "--scene", "bladder", "--json"])
    assert res.exit_code == 0
    d = json.loads(res.stdout)
    tips = np.array([p["tip_mm"] for p in d["path"]])
    expect = max(0.0, tips[:, 2].max() - max(tips[0, 2], tips[-1, 2]))
    assert d["metrics"]["retraction_mm"] == pytest.approx(expect, abs=1e-6)


def test_path_metrics_carry_retraction(bladder) -> None:
    tips = bladder.port_mm + np.array([[0.0, 0.0, -100.0], [30.0, 0.0, -70.0], [60.0, 0, -90.0]])
    q = np.zeros((3, 5))
    assert path_metrics(bladder, q, tips).retraction_mm == pytest.approx(20.0, abs=1e-9)


# ------------------------------------------------------------------ the B-spline itself


def test_bspline_ends_exactly_and_is_c2_with_piecewise_constant_third_derivative() -> None:
    knots = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 0.5], [3.0, 2.0, 0.0]])
    sp = BSpline(control_polygon(knots, 0.05))
    n = sp.n_spans
    assert np.allclose(sp.evaluate(np.array([0.0, float(n)])), knots[[0, -1]])
    joints = np.arange(1, n, dtype=float)
    eps = 1e-9
    for order in (0, 1, 2):
        left = sp.evaluate(joints - eps, order)
        right = sp.evaluate(joints + eps, order)
        assert np.allclose(left, right, atol=1e-6), order
    # q''' is constant on each span
    mid = sp.evaluate(joints - 0.5, 3)
    quarter = sp.evaluate(joints - 0.75, 3)
    assert np.allclose(mid, quarter)
    # natural ends: no curvature where the path starts and stops
    assert np.allclose(sp.evaluate(np.array([0.0, float(n)]), 2), 0.0)


def test_bspline_derivatives_match_finite_differences() -> None:
    knots = np.array([[0.0, 0.0], [1.0, 0.2], [1.5, 2.0], [3.0, 2.0]])
    sp = BSpline(control_polygon(knots, 0.1))
    u = np.linspace(0.1, sp.n_spans - 0.1, 37)
    h = 1e-5
    for order in (1, 2):
        fd = (sp.evaluate(u + h, order - 1) - sp.evaluate(u - h, order - 1)) / (2 * h)
        assert np.allclose(sp.evaluate(u, order), fd, atol=1e-4)


def test_straight_stretches_are_the_knot_path_and_corners_stay_within_budget() -> None:
    knots = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.5]])
    delta = 0.05
    pts = BSpline(control_polygon(knots, delta)).samples(0.01)
    dev = np.array([distance_to_polyline(p, knots) for p in pts])
    assert dev.max() <= delta + 1e-12
    assert dev.max() > 0.5 * delta  # the corners are rounded, not kept
    # away from the corners (more than 2 h from them) the curve is on the segments
    far = np.min(np.linalg.norm(pts[:, None, :] - knots[None, 1:-1, :], axis=2), axis=1) > 1.0
    assert dev[far].max() < 1e-12


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10)),
        min_size=2,
        max_size=7,
    ),
    st.floats(1e-3, 1.0),
)
def test_no_overshoot_property(points: list[tuple[float, float, float]], delta: float) -> None:
    """Whatever the knots: within ``delta`` of the knot path, and inside their bounding box."""
    knots = np.asarray(points)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(knots, axis=0), axis=1) > 1e-3])
    knots = knots[keep]
    if knots.shape[0] < 2:
        return
    pts = BSpline(control_polygon(knots, delta)).samples(0.05)
    assert np.allclose(pts[0], knots[0]) and np.allclose(pts[-1], knots[-1])
    lo, hi = knots.min(axis=0), knots.max(axis=0)
    assert np.all(pts >= lo - 1e-9) and np.all(pts <= hi + 1e-9)
    dev = max(distance_to_polyline(p, knots) for p in pts)
    assert dev <= delta * (1 + 1e-9) + 1e-12
    assert np.max(np.abs(np.diff(pts, axis=0))) <= 0.05 + 1e-12


def test_smoothing_pulls_a_blend_back_when_it_cuts_into_an_obstacle() -> None:
    """A disc just inside the corner: the full budget cuts into it, a halved one does not."""
    knots = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    centre, radius = np.array([0.955, 0.045]), 0.02

    def validate(p: np.ndarray) -> np.ndarray:
        return (np.linalg.norm(p - centre, axis=1) < radius).astype(np.int_) * 4

    assert not validate(_knot_path(knots, 0.001)).any()
    samples, _, passes, bad = smooth_knot_path(
        knots, validate, step=0.002, deviation=0.05, passes=8
    )
    assert bad == -1 and passes >= 1 and not validate(samples).any()
    _, _, _, bad0 = smooth_knot_path(knots, validate, step=0.002, deviation=0.05, passes=0)
    assert bad0 >= 0
