"""The monitor's own geometry against the shared model: scalar forward kinematics equals
``SaroaKinematics.forward5``; scalar Euclidean clearance equals ``Scene.clearance_mm`` (and
brute-force surface sampling where the scene's own numerics are approximate); the cheap
bounds really bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planning.kinematics import SaroaKinematics
from planning.scene import AnalyticScene
from safety.geometry import (
    ArmModel,
    ClearanceModel,
    _Ellipsoid,
    clearance_profile,
)
from tests.test_safety_common import v3, world

SCENES = ("bladder", "cholecystectomy")
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

unit = st.floats(0.0, 1.0, allow_nan=False)
joint_fracs = st.tuples(unit, unit, unit, unit, unit)


def _q_from_fracs(kin: SaroaKinematics, fracs: tuple[float, ...]) -> np.ndarray:
    f = np.asarray(fracs)
    return kin.q_min_rad + f * (kin.q_max_rad - kin.q_min_rad)


def _brute_distance(center: np.ndarray, radii: np.ndarray, x: np.ndarray) -> float:
    """Distance from x to the ellipsoid surface by dense sampling, then local refinement."""
    th = np.linspace(0.0, np.pi, 721)
    ph = np.linspace(0.0, 2 * np.pi, 1441)
    T, P = np.meshgrid(th, ph)
    U = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    d = np.linalg.norm(U * radii + center - x, axis=1)
    i = int(np.argmin(d))
    t0, p0 = T.ravel()[i], P.ravel()[i]
    best = float(d[i])
    step = np.pi / 720
    for _ in range(40):  # pattern search on the angles
        improved = False
        for dt, dp in ((step, 0), (-step, 0), (0, step), (0, -step)):
            t, p = t0 + dt, p0 + dp
            u = np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
            v = float(np.linalg.norm(u * radii + center - x))
            if v < best:
                best, t0, p0, improved = v, t, p, True
        if not improved:
            step /= 2
    return best


# --------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("name", SCENES)
@FAST
@given(fracs=joint_fracs)
def test_scalar_forward5_equals_shared_kinematics(name: str, fracs: tuple[float, ...]) -> None:
    _, kin = world(name)
    q = _q_from_fracs(kin, fracs)
    arm = ArmModel.from_kinematics(kin)
    tip, wrist, d = arm.forward5(q.tolist())
    tip_ref, wrist_ref, d_ref = kin.forward5(q)
    np.testing.assert_allclose(tip, tip_ref[0], atol=1e-9)
    np.testing.assert_allclose(wrist, wrist_ref[0], atol=1e-9)
    np.testing.assert_allclose(d, d_ref[0], atol=1e-12)
    assert arm.pivot_error_mm(wrist, d) == pytest.approx(float(kin.pivot_error_mm(q)[0]), abs=1e-9)


def test_pivot_error_of_a_wrist_drift_is_the_lateral_offset_at_the_port() -> None:
    scene, kin = world("bladder")
    q = kin.ik_one(np.array(scene.spec.default_start_mm))
    arm = ArmModel.from_kinematics(kin)
    _, wrist, d = arm.forward5(q.tolist())
    assert arm.pivot_error_mm(wrist, d) < 1e-6
    q2 = q.copy()
    q2[4] += 0.01  # wrist pitch drifts by 10 mrad: the axis swings about j5
    _, wrist2, d2 = arm.forward5(q2.tolist())
    dist_j5_port = float(np.linalg.norm(kin.port_mm - np.asarray(wrist2)))
    assert arm.pivot_error_mm(wrist2, d2) == pytest.approx(dist_j5_port * math.sin(0.01), rel=1e-3)


# --------------------------------------------------------------------------- point distance

ELLIPSOIDS = [
    ((0.0, 0.0, 0.0), (50.0, 20.0, 20.0)),
    ((10.0, -5.0, 3.0), (50.0, 60.0, 60.0)),
    ((0.0, 0.0, 0.0), (200.0, 200.0, 100.0)),
    ((1.0, 2.0, 3.0), (30.0, 40.0, 50.0)),
]
POINTS = [
    (0.0, 0.0, 0.0),  # centre: nearest point at the smallest semi-axis
    (10.0, 0.0, 0.0),  # on an axis, inside
    (0.0, 5.0, 0.0),
    (80.0, 0.0, 0.0),  # on an axis, outside
    (30.0, 30.0, 0.0),  # in a symmetry plane
    (12.0, -7.0, 9.0),
    (-40.0, 35.0, -25.0),
    (150.0, -20.0, 60.0),
]


@pytest.mark.parametrize(("center", "radii"), ELLIPSOIDS)
@pytest.mark.parametrize("offset", POINTS)
def test_point_distance_matches_brute_force(
    center: tuple[float, float, float],
    radii: tuple[float, float, float],
    offset: tuple[float, float, float],
) -> None:
    e = _Ellipsoid.of("e", True, center, radii)
    x = (center[0] + offset[0], center[1] + offset[1], center[2] + offset[2])
    dist, normal = e.surface_distance(x)
    ref = _brute_distance(np.asarray(center), np.asarray(radii), np.asarray(x))
    assert dist == pytest.approx(ref, abs=2e-4 + 1e-6 * ref)
    assert math.isclose(math.hypot(*normal), 1.0, rel_tol=1e-9)
    inside = e.ellipsoidal_radius(x) < 1.0
    assert e.signed_distance(x) == pytest.approx(-dist if inside else dist)


def test_point_on_the_surface_has_zero_distance() -> None:
    e = _Ellipsoid.of("e", True, (0.0, 0.0, 0.0), (50.0, 20.0, 30.0))
    for g in np.random.default_rng(3).normal(size=(50, 3)):
        u = g / np.linalg.norm(g)
        assert e.surface_distance(v3(u * np.array([50.0, 20.0, 30.0])))[0] < 1e-7


# --------------------------------------------------------------------------- scene clearance

points_in_cavity = st.tuples(
    st.floats(-150.0, 150.0), st.floats(-150.0, 150.0), st.floats(-230.0, -5.0)
)


@pytest.mark.parametrize("name", SCENES)
@FAST
@given(offset=points_in_cavity)
def test_exact_clearance_equals_the_scene_on_the_free_side(
    name: str, offset: tuple[float, float, float]
) -> None:
    scene, _ = world(name)
    tip = scene.port_mm + np.asarray(offset)
    model = ClearanceModel.from_scene(scene)
    mine = model.exact(v3(tip))
    ref = {k: float(v[0]) for k, v in scene.clearance_mm(tip[None]).items()}
    assert set(mine) == set(ref) == set(scene.surface_names)
    for prim in scene.primitives:
        sphere = prim.is_sphere
        if prim.forbidden == "inside" and ref[prim.name] > 0:
            # organs from outside: the scene's exact distance (segment search to < 0.01 mm)
            assert mine[prim.name] == pytest.approx(ref[prim.name], abs=1e-9 if sphere else 0.01)
            assert mine[prim.name] <= ref[prim.name] + 1e-6  # exact min is never above it
        elif prim.forbidden == "outside":
            # the cavity wall: the tip's point distance, closed form or converged Newton
            assert mine[prim.name] == pytest.approx(ref[prim.name], abs=1e-9 if sphere else 1e-6)
        else:
            # shaft entering an organ: both negative (the depth of the deepest point)
            assert mine[prim.name] <= 0.0
            assert mine[prim.name] == pytest.approx(ref[prim.name], abs=1e-9 if sphere else 0.05)


@pytest.mark.parametrize("name", SCENES)
@FAST
@given(offset=points_in_cavity)
def test_shaft_clearance_is_the_minimum_along_the_segment(
    name: str, offset: tuple[float, float, float]
) -> None:
    scene, _ = world(name)
    model = ClearanceModel.from_scene(scene)
    tip = scene.port_mm + np.asarray(offset)
    ts = np.linspace(0.0, 1.0, 251)
    seg = np.asarray(model.port_mm) + ts[:, None] * (tip - np.asarray(model.port_mm))
    spacing = float(np.linalg.norm(seg[1] - seg[0]))
    for s in model.surfaces or ():
        if not s.organ:
            continue
        dense = min(s.signed_distance(v3(p)) for p in seg)
        exact = s.segment_signed_distance(model.port_mm, v3(tip))
        # the minimum is at most the sampled one, and (1-Lipschitz) at most half a spacing below
        assert dense - spacing / 2 - 1e-9 <= exact <= dense + 1e-9


@pytest.mark.parametrize(
    ("name", "offset"),
    [
        ("bladder", (0.0, 0.0, -151.0)),  # through the bladder's centre
        ("bladder", (40.0, 30.0, -120.0)),
        ("cholecystectomy", (-230.0, 0.0, -120.0)),  # into the liver
        ("cholecystectomy", (-200.0, 10.0, -150.0)),  # past the gallbladder
        ("cholecystectomy", (-180.0, -40.0, -60.0)),
    ],
)
def test_shaft_clearance_equals_fine_sampling(
    name: str, offset: tuple[float, float, float]
) -> None:
    scene, _ = world(name)
    model = ClearanceModel.from_scene(scene)
    tip = scene.port_mm + np.asarray(offset)
    ts = np.linspace(0.0, 1.0, 20001)
    seg = np.asarray(model.port_mm) + ts[:, None] * (tip - np.asarray(model.port_mm))
    spacing = float(np.linalg.norm(seg[1] - seg[0]))
    for s in model.surfaces or ():
        if s.organ:
            dense = min(s.signed_distance(v3(p)) for p in seg)
            exact = s.segment_signed_distance(model.port_mm, v3(tip))
            assert dense - spacing / 2 - 1e-9 <= exact <= dense + 1e-9


@pytest.mark.parametrize("name", SCENES)
@FAST
@given(offset=points_in_cavity, pe=st.floats(0.0, 3.0))
def test_bounds_bound_and_below_reports_exactly_the_near_surfaces(
    name: str, offset: tuple[float, float, float], pe: float
) -> None:
    scene, _ = world(name)
    model = ClearanceModel.from_scene(scene)
    tip = v3(scene.port_mm + np.asarray(offset))
    exact = model.exact(tip, pe)
    for s in model.surfaces or ():
        if s.organ:
            lb = s.organ_segment_lower_bound(model.port_mm, tip) - pe
        else:
            lb = s.cavity_point_lower_bound(tip)
        assert lb <= exact[s.name] + 1e-9
    for threshold in (2.0, 5.0, 25.0):
        got = dict(model.below(tip, threshold, pe))
        want = {k: v for k, v in exact.items() if v < threshold}
        assert got.keys() == want.keys()
        for k, value in got.items():
            assert value == pytest.approx(want[k], abs=1e-9)


def test_organ_clearance_is_reduced_by_the_pivot_error_cavity_is_not() -> None:
    scene, _ = world("bladder")
    model = ClearanceModel.from_scene(scene)
    tip = (760.0, 10.0, -350.0)
    a, b = model.exact(tip), model.exact(tip, 1.5)
    assert b["bladder"] == pytest.approx(a["bladder"] - 1.5)
    assert b["cavity"] == a["cavity"]


class _OpaqueScene:
    """A scene without analytic primitives (as a mesh scene): only the Scene protocol."""

    def __init__(self, inner: AnalyticScene) -> None:
        self._inner = inner
        self.name = inner.name
        self.setup = inner.setup

    @property
    def port_mm(self) -> np.ndarray:
        return self._inner.port_mm

    @property
    def surface_names(self) -> tuple[str, ...]:
        return self._inner.surface_names

    def clearance_mm(self, tips: np.ndarray) -> dict[str, np.ndarray]:
        return self._inner.clearance_mm(tips)


def test_scenes_without_primitives_use_the_scenes_own_clearance() -> None:
    scene, _ = world("bladder")
    opaque = _OpaqueScene(scene)
    model = ClearanceModel.from_scene(opaque)
    assert model.surfaces is None
    tip = (760.0, 10.0, -350.0)
    ref = {k: float(v[0]) for k, v in scene.clearance_mm(np.asarray([tip])).items()}
    # unknown kinds: the pivot error is subtracted from every surface (conservative)
    assert model.exact(tip, 0.5) == pytest.approx({k: v - 0.5 for k, v in ref.items()})
    assert dict(model.below(tip, 1e9)) == pytest.approx(ref)
    prof = clearance_profile(opaque, np.asarray([tip, tip]), np.zeros(2), 5.0)
    assert {p.name: p.worst_mm for p in prof} == pytest.approx(ref)


# --------------------------------------------------------------------------- profile


@pytest.mark.parametrize("name", SCENES)
def test_profile_is_exact_where_it_matters(name: str) -> None:
    scene, _ = world(name)
    rng = np.random.default_rng(11)
    tips = scene.port_mm + rng.uniform([-120, -120, -220], [120, 120, -10], (400, 3))
    pe = rng.uniform(0.0, 0.5, 400)
    model = ClearanceModel.from_scene(scene)
    exact = [model.exact(v3(t), float(p)) for t, p in zip(tips, pe, strict=True)]
    threshold = 20.0
    for prof in clearance_profile(scene, tips, pe, threshold, hard_mm=2.0):
        values = np.array([e[prof.name] for e in exact])
        np.testing.assert_array_equal(prof.below, values < threshold)
        np.testing.assert_allclose(prof.values_mm[prof.below], values[prof.below], atol=1e-9)
        true_min = float(values.min())
        tol = 0.05 + 0.1 * max(0.0, true_min - 2.0)
        assert true_min - 1e-9 <= prof.worst_mm <= true_min + tol
        assert values[prof.worst_index] == pytest.approx(prof.worst_mm, abs=1e-9)
