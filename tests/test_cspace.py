"""Joint-space obstacle mapping: boundary mesh, curvature, patches and the three q_a searches."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning import cspace
from planning.evaluation import sample_valid_tips
from planning.kinematics import SaroaKinematics
from planning.scene import AnalyticScene, Ellipsoid


@pytest.fixture(scope="module")
def mapped(kin: SaroaKinematics, scene: AnalyticScene) -> cspace.BoundaryMesh:
    return cspace.map_boundary(scene, kin, 3000)


@pytest.fixture(scope="module")
def mapped_5000(kin: SaroaKinematics, scene: AnalyticScene) -> cspace.BoundaryMesh:
    """The planner's |V_a| = 5000 (paper Sec. "Experimental results")."""
    return cspace.map_boundary(scene, kin, 5000)


def _free_queries(kin: SaroaKinematics, scene: AnalyticScene, n: int) -> np.ndarray:
    tips = sample_valid_tips(kin, scene, n, np.random.default_rng(11), margin_mm=1.0)
    return kin.ik(tips).q5d_rad[:, :3]


def test_hemisphere_directions_are_unit_and_below() -> None:
    e = cspace.hemisphere_directions(2000)
    assert np.allclose(np.linalg.norm(e, axis=1), 1.0)
    assert np.all(e[:, 2] < 0)
    # equal area: the mean of z over the lower half-sphere is -1/2
    assert abs(e[:, 2].mean() + 0.5) < 1e-3


def test_boundary_vertices_map_back_onto_the_boundary(
    mapped: cspace.BoundaryMesh, kin: SaroaKinematics, scene: AnalyticScene
) -> None:
    assert mapped.q_rad.shape[0] > 1000
    assert np.allclose(kin.tip_mm(mapped.q_rad), mapped.x_mm, atol=1e-6)
    r = scene.radial_distance_mm(mapped.directions)
    assert np.allclose(np.linalg.norm(mapped.x_mm - scene.port_mm, axis=1), r)
    # triangles never straddle two primitives
    prim = mapped.primitive[mapped.triangles]
    assert np.all(prim == prim[:, :1])


def test_goldman_formulas_on_known_surfaces() -> None:
    # sphere radius 2, Phi = |x|^2 - 4: K = 1/4, H = 1/2 everywhere
    x = np.random.default_rng(0).normal(size=(10, 3))
    x = 2.0 * x / np.linalg.norm(x, axis=1, keepdims=True)
    k, h = cspace.implicit_surface_curvature(2.0 * x, np.broadcast_to(2.0 * np.eye(3), (10, 3, 3)))
    assert np.allclose(k, 0.25) and np.allclose(h, 0.5)
    # cylinder radius 3 about z: K = 0, H = 1/6
    t = np.linspace(0, 6, 10)
    x = np.column_stack([3 * np.cos(t), 3 * np.sin(t), t])
    g = np.column_stack([2 * x[:, 0], 2 * x[:, 1], np.zeros(10)])
    hess = np.broadcast_to(np.diag([2.0, 2.0, 0.0]), (10, 3, 3))
    k, h = cspace.implicit_surface_curvature(g, hess)
    assert np.allclose(k, 0.0, atol=1e-12) and np.allclose(h, 1.0 / 6.0)
    # ellipsoid a, b, c: K = 1 / (a b c)^2 / (x^2/a^4 + y^2/b^4 + z^2/c^4)^2
    e = Ellipsoid("e", "organ", np.zeros(3), np.array([5.0, 3.0, 2.0]), "inside")
    u = np.random.default_rng(1).normal(size=(10, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    x = u * e.radii_mm
    grad, hess = e.implicit_grad_hess(x)
    k, _ = cspace.implicit_surface_curvature(grad, np.broadcast_to(hess, (10, 3, 3)))
    a, b, c = e.radii_mm
    expect = 1.0 / (a * b * c) ** 2 / (np.sum(x**2 / e.radii_mm**4, axis=1)) ** 2
    assert np.allclose(k, expect)


def test_joint_space_hessian_chain_rule_matches_finite_differences(
    mapped: cspace.BoundaryMesh, kin: SaroaKinematics, scene: AnalyticScene
) -> None:
    sel = np.arange(0, mapped.q_rad.shape[0], 97)
    sub = cspace.BoundaryMesh(
        mapped.q_rad[sel],
        mapped.x_mm[sel],
        mapped.directions[sel],
        mapped.primitive[sel],
        np.zeros((0, 3), dtype=int),
        mapped.in_limits[sel],
        mapped.n_directions,
    )
    g, hess = cspace.implicit_in_joint_space(scene, kin, sub)
    h = 1e-4
    eye = np.eye(3) * h
    for row, (q, prim_idx) in enumerate(zip(sub.q_rad, sub.primitive, strict=True)):
        prim = scene.primitives[prim_idx]
        sign = 1.0 if prim.forbidden == "inside" else -1.0

        def phi(qq: np.ndarray, p: Ellipsoid = prim, sg: float = sign) -> float:
            return float(sg * p.implicit(kin.tip_mm(qq[None]))[0])

        fd_g = np.array([(phi(q + eye[i]) - phi(q - eye[i])) / (2 * h) for i in range(3)])
        fd_h = np.array(
            [
                [
                    (
                        phi(q + eye[i] + eye[j])
                        - phi(q + eye[i] - eye[j])
                        - phi(q - eye[i] + eye[j])
                        + phi(q - eye[i] - eye[j])
                    )
                    / (4 * h * h)
                    for j in range(3)
                ]
                for i in range(3)
            ]
        )
        assert np.allclose(g[row], fd_g, rtol=1e-5, atol=1e-6)
        assert np.allclose(hess[row], fd_h, rtol=1e-3, atol=1e-3)


def test_analytic_and_discrete_curvature_agree_in_sign(
    mapped: cspace.BoundaryMesh, kin: SaroaKinematics, scene: AnalyticScene
) -> None:
    k, h = cspace.implicit_curvature(scene, kin, mapped)
    kd, hd = cspace.discrete_curvature(mapped, cspace.free_side_normals(kin, mapped, scene))
    ok = np.isfinite(kd) & np.isfinite(hd) & (np.abs(h) > 0.2) & (np.abs(k) > 0.2)
    assert ok.sum() > 200
    assert np.mean(np.sign(h[ok]) == np.sign(hd[ok])) > 0.95
    assert np.mean(np.sign(k[ok]) == np.sign(kd[ok])) > 0.9


def test_organs_are_convex_in_joint_space(
    mapped: cspace.BoundaryMesh, kin: SaroaKinematics, scene: AnalyticScene
) -> None:
    """The paper's observation: the organs' images in joint space are non-concave."""
    k, h = cspace.implicit_curvature(scene, kin, mapped)
    for i, prim in enumerate(scene.primitives):
        if prim.forbidden == "inside":
            sel = mapped.primitive == i
            assert np.all(k[sel] >= 0) and np.all(h[sel] >= 0), prim.name


def test_kdtree_is_exact(mapped: cspace.BoundaryMesh, kin, scene) -> None:
    q = _free_queries(kin, scene, 300)
    a = cspace.KDTreeNearest(mapped.q_rad).query(q)
    b = cspace.nearest_brute(mapped.q_rad, q)
    assert np.array_equal(a.index, b.index)
    assert np.allclose(a.distance_rad, b.distance_rad)


def test_greedy_ends_in_a_local_minimum_of_its_patch(mapped, kin, scene) -> None:
    k, h = cspace.implicit_curvature(scene, kin, mapped)
    seg = cspace.segment_patches(mapped, k, h)
    greedy = cspace.GreedyNearest(mapped.q_rad, seg.patch, mapped.edges, seeds=1, graph="surface")
    q = _free_queries(kin, scene, 200)
    res = greedy.query(q)
    brute = cspace.nearest_brute(mapped.q_rad, q)
    assert np.all(res.distance_rad >= brute.distance_rad - 1e-12)  # never better than exact
    e = mapped.edges
    for qi, vi, di in zip(q, res.index, res.distance_rad, strict=True):
        if seg.patch[vi] < 0:
            continue
        nb = np.concatenate([e[e[:, 0] == vi, 1], e[e[:, 1] == vi, 0]])
        nb = nb[seg.patch[nb] == seg.patch[vi]]
        assert np.all(np.linalg.norm(mapped.q_rad[nb] - qi, axis=1) >= di - 1e-12)


def test_surface_mesh_descent_misses_even_on_convex_patches(mapped, kin, scene) -> None:
    """Why the surface-mesh reading of Algorithm 1 cannot be exact: with the true normals the
    supporting-plane refinement accepts the patches as convex, yet descent along the mesh's
    own edges still stops early (at patch edges, and within a mesh spacing of the surface).
    On the same patches, descent on each patch's Delaunay graph is exact."""
    k, h = cspace.implicit_curvature(scene, kin, mapped)
    seg = cspace.segment_patches(mapped, k, h)
    e = mapped.edges
    edge_len = float(
        np.median(np.linalg.norm(mapped.q_rad[e[:, 0]] - mapped.q_rad[e[:, 1]], axis=1))
    )
    normals = cspace.free_side_normals(kin, mapped, scene)
    convex = cspace.refine_convex_patches(mapped, seg, normals, eps_rad=0.1 * edge_len)
    # the refinement is not an exhaustive search in disguise any more
    assert np.mean(convex.patch >= 0) > 0.5
    q = _free_queries(kin, scene, 400)
    brute = cspace.nearest_brute(mapped.q_rad, q)
    surface = cspace.GreedyNearest(mapped.q_rad, convex.patch, e, seeds=8, graph="surface")
    res = surface.query(q)
    assert np.mean(np.isclose(res.distance_rad, brute.distance_rad)) < 0.95
    delaunay = cspace.GreedyNearest(mapped.q_rad, convex.patch, e, seeds=8, graph="delaunay")
    assert np.allclose(delaunay.query(q).distance_rad, brute.distance_rad, rtol=0, atol=1e-12)


def test_sigma_q_is_near_the_papers_value(mapped, kin, scene) -> None:
    """The paper calibrates sigma_q = 0.842 deg from sigma_x = 5 mm on its arm."""
    sigma = np.degrees(cspace.sigma_q_from_sigma_x(scene, kin, mapped, 5.0))
    assert 0.5 < sigma < 1.5


def _angle_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    c = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def test_free_side_normals_follow_the_implicit_gradient(mapped, kin, scene) -> None:
    """Issue 11 §5: the ray's image was used as the normal, a median 50 deg off grad Phi."""
    g, _ = cspace.implicit_in_joint_space(scene, kin, mapped)
    from_mesh = cspace.free_side_normals(kin, mapped)
    ang = _angle_deg(from_mesh, g)
    assert np.all(np.isfinite(ang))
    assert np.median(ang) < 3.0 and np.percentile(ang, 90) < 10.0
    exact = cspace.free_side_normals(kin, mapped, scene)
    assert np.allclose(np.linalg.norm(exact, axis=1), 1.0)
    assert np.max(_angle_deg(exact, g)) < 1e-4  # arccos resolution near 1


def test_algorithm1_is_exact_on_10000_free_queries(mapped_5000, kin, scene) -> None:
    """Issue 11 §5: greedy descent per patch, min over patches, equals brute force on
    >= 99.9 % of 10 000 random free queries (it was 84.9 % / 81.4 %, worst 13.7 / 8.0 deg)."""
    mesh = mapped_5000
    k, h = cspace.implicit_curvature(scene, kin, mesh)
    seg = cspace.segment_patches(mesh, k, h)
    greedy = cspace.GreedyNearest(mesh.q_rad, seg.patch, mesh.edges, seeds=8)
    q = _free_queries(kin, scene, 10_000)
    res = greedy.query(q)
    brute = cspace.nearest_brute(mesh.q_rad, q)
    exact = np.isclose(res.distance_rad, brute.distance_rad, rtol=0.0, atol=1e-12)
    assert np.mean(exact) >= 0.999, (
        np.mean(exact),
        np.degrees(np.max(res.distance_rad - brute.distance_rad)),
    )
    assert np.all(res.distance_rad >= brute.distance_rad - 1e-12)
    # it is a search, not a scan: far fewer distances than the brute force's M per query
    assert greedy.last_distance_evaluations < 0.2 * mesh.q_rad.shape[0] * q.shape[0]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(5, 400), st.integers(1, 4))
def test_greedy_descent_on_delaunay_graphs_is_exact_for_any_points(
    seed: int, n: int, groups: int
) -> None:
    """The Voronoi argument behind it: from any vertex that is not the nearest, some
    Delaunay neighbour is closer to the query, so descent cannot stop early."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * rng.uniform(0.1, 3.0, size=3)
    patch = rng.integers(-1, groups, size=n)
    greedy = cspace.GreedyNearest(pts, patch, np.zeros((0, 2), dtype=int), seeds=2)
    q = rng.normal(size=(300, 3)) * 2.0
    res = greedy.query(q)
    brute = cspace.nearest_brute(pts, q)
    assert np.allclose(res.distance_rad, brute.distance_rad, rtol=0.0, atol=1e-12)
