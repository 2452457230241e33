"""Scenes: the paper's dimensions, r(theta, phi), the star-shaped test, distances."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from planning.mesh import load_scene
from planning.scene import (
    AnalyticScene,
    Ellipsoid,
    SceneError,
    direction,
    load_builtin_scene,
)


def test_cholecystectomy_port_lies_on_the_cavity_wall() -> None:
    s = load_builtin_scene("cholecystectomy")
    cavity = s.primitives[0]
    assert cavity.name == "cavity"
    assert abs(cavity.implicit(s.port_mm[None])[0]) < 1e-12
    liver, gall = s.organs
    assert np.isclose(s.port_mm[2] - liver.center_mm[2], 50 * np.sqrt(3) + 20)  # 107 mm
    assert np.isclose(s.port_mm[2] - gall.center_mm[2], 50 * np.sqrt(3) + 70)  # 157 mm


def test_bladder_blocks_every_direction_within_30_degrees() -> None:
    s = load_builtin_scene("bladder")
    for alpha in np.radians([0.0, 10.0, 29.5]):
        e = direction(np.full(36, np.pi - alpha), np.linspace(0, 2 * np.pi, 36))
        assert np.all(s.boundary_primitive(e) == 1)
        # first hit on the sphere of r = 75 centred 150 below the port
        r = s.radial_distance_mm(e)
        expect = 150 * np.cos(alpha) - np.sqrt(75**2 - (150 * np.sin(alpha)) ** 2)
        assert np.allclose(r, expect)
    e = direction(np.full(36, np.pi - np.radians(31.0)), np.linspace(0, 2 * np.pi, 36))
    assert np.all(s.boundary_primitive(e) == 0)


@settings(max_examples=200, deadline=None)
@given(
    theta=st.floats(np.pi / 2 + 0.01, np.pi),
    phi=st.floats(0, 2 * np.pi),
    frac=st.floats(0.0, 0.999),
)
def test_star_shaped_test_matches_the_implicit_functions(
    theta: float, phi: float, frac: float
) -> None:
    for name in ("bladder", "cholecystectomy"):
        s = load_builtin_scene(name)
        e = direction(np.array([theta]), np.array([phi]))
        r = s.radial_distance_mm(e)[0]
        inside = s.port_mm + frac * r * e
        beyond = s.port_mm + (r + 1.0) * e
        if frac * r > 1e-6:
            assert s.is_free(inside)[0]
            # every point between port and tip is free: the shaft is covered
            assert np.all(
                s.forbidden_value(s.port_mm + np.linspace(1e-3, frac, 8)[:, None] * r * e) > -1e-9
            )
        assert not s.is_free(beyond)[0]
        assert s.forbidden_value(beyond)[0] < 0


def test_point_distance_to_an_ellipsoid_is_exact() -> None:
    e = Ellipsoid("e", "organ", np.array([1.0, 2.0, 3.0]), np.array([50.0, 60.0, 20.0]), "inside")
    rng = np.random.default_rng(0)
    x = e.center_mm + rng.normal(size=(500, 3)) * 60
    d = e.surface_distance_mm(x)
    u = rng.normal(size=(400_000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    surf = e.center_mm + u * e.radii_mm
    from scipy.spatial import cKDTree

    dense, _ = cKDTree(surf).query(x)
    assert np.all(d <= dense + 1e-9)  # never more than a surface sample's distance
    assert np.percentile(dense - d, 99) < 0.05
    assert np.max(dense - d) < 0.3


@pytest.mark.parametrize(
    "radii", [(200.0, 200.0, 100.0), (50.0, 20.0, 20.0), (50.0, 60.0, 60.0), (30.0, 60.0, 10.0)]
)
def test_distance_near_the_short_axis_plane_is_exact(radii: tuple[float, float, float]) -> None:
    """Points on or near the plane of the shortest semi-axis (Eberly's special case), inside
    and outside: the hard case for the root finder."""
    from scipy.spatial import cKDTree

    e = Ellipsoid("e", "organ", np.array([5.0, -3.0, 2.0]), np.array(radii), "inside")
    rng = np.random.default_rng(7)
    ax = int(np.argmin(e.radii_mm))
    x = e.center_mm + rng.uniform(-1.1, 1.1, size=(1500, 3)) * e.radii_mm
    x[:, ax] = e.center_mm[ax] + rng.choice([0.0, 1e-12, 1e-7, 1e-4, 1e-2, -1e-3], 1500)
    d = e.surface_distance_mm(x)
    u = rng.normal(size=(800_000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dense, _ = cKDTree(e.center_mm + u * e.radii_mm).query(x)
    assert np.all(d <= dense + 1e-9)
    assert np.max(dense - d) < 0.5  # the sampling's own resolution
    # batch-independent: each point alone gives the same answer
    alone = np.array([e.surface_distance_mm(p[None])[0] for p in x[::30]])
    assert np.allclose(alone, d[::30], atol=1e-3)


def test_segment_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(2)
    for radii in ([75.0, 75.0, 75.0], [50.0, 60.0, 20.0]):
        e = Ellipsoid("e", "organ", np.zeros(3), np.array(radii), "inside")
        a = rng.normal(size=(50, 3)) * 150
        b = rng.normal(size=(50, 3)) * 150
        d = e.segment_distance_mm(a, b)
        t = np.linspace(0, 1, 2001)
        dense = np.min(np.stack([e.signed_distance_mm(a + ti * (b - a)) for ti in t]), axis=0)
        assert np.allclose(d, dense, atol=0.05)
        value, idx = e.min_segment_distance_mm(a, b)
        assert np.isclose(value, dense.min(), atol=0.05) and np.isclose(d[idx], value)


def test_inflated_scene_grows_organs_and_shrinks_the_cavity() -> None:
    s = load_builtin_scene("bladder")
    g = s.inflated(3.0)
    assert np.allclose(g.primitives[1].radii_mm, 78.0)
    assert np.allclose(g.primitives[0].radii_mm, 247.0)
    e = direction(np.array([np.pi]), np.array([0.0]))
    assert np.isclose(g.radial_distance_mm(e)[0], s.radial_distance_mm(e)[0] - 3.0)


def test_export_has_what_an_independent_checker_needs() -> None:
    d = load_builtin_scene("cholecystectomy").export()
    assert d["port_mm"] == [750.0, 0.0, -300.0]
    kinds = {p["name"]: p["forbidden"] for p in d["primitives"]}  # type: ignore[index]
    assert kinds == {"cavity": "outside", "liver": "inside", "gallbladder": "inside"}


def test_unknown_scene_and_bad_file_are_clear_errors(tmp_path) -> None:
    with pytest.raises(SceneError, match="unknown scene 'kidney'"):
        load_scene("kidney")
    bad = tmp_path / "s.toml"
    bad.write_text("this is not toml = = =")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(str(bad))
    neg = tmp_path / "neg.toml"
    neg.write_text(
        """description = "x"
default_start_mm = [0, 0, 0]
default_goal_mm = [0, 0, 0]
[setup]
port_mm_patient = [0, 0, 0]
base_mm_patient = [0, 0, 0]
[[primitives]]
name = "c"
kind = "cavity"
center_mm = [0, 0, 0]
radii_mm = [1, -2, 3]
forbidden = "outside"
"""
    )
    with pytest.raises(SceneError, match="radii_mm must be finite and positive"):
        load_scene(str(neg))


def test_analytic_scene_file_round_trip(tmp_path) -> None:
    src = load_builtin_scene("bladder")
    import tomllib
    from importlib import resources

    data = tomllib.loads(resources.files("planning").joinpath("data/scenes.toml").read_text())
    bladder = data["bladder"]
    lines = [
        f'description = "{bladder["description"]}"',
        f"default_start_mm = {bladder['default_start_mm']}",
        f"default_goal_mm = {bladder['default_goal_mm']}",
        "[setup]",
    ]
    for k, v in bladder["setup"].items():
        lines.append(f"{k} = {v}")
    for p in bladder["primitives"]:
        lines.append("[[primitives]]")
        for k, v in p.items():
            lines.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v}")
    f = tmp_path / "mine.toml"
    f.write_text("\n".join(lines))
    s = load_scene(str(f))
    assert isinstance(s, AnalyticScene)
    e = direction(np.linspace(np.pi / 2 + 0.1, np.pi, 20), np.linspace(0, 6, 20))
    assert np.allclose(s.radial_distance_mm(e), src.radial_distance_mm(e))


@settings(max_examples=60, deadline=None)
@example(radii=(5.0, 5.0, 6.0), scale=0.25, seed=2058)  # CI: two equal axes, deep inside
@given(
    radii=st.tuples(*(st.floats(5.0, 200.0) for _ in range(3))),
    scale=st.floats(0.02, 20.0),
    seed=st.integers(0, 2**16),
)
def test_the_ellipsoid_root_converges_fast_to_a_closest_point(
    radii: tuple[float, float, float], scale: float, seed: int
) -> None:
    """Eberly's root within 16 iterations (a Newton step landing on a bracket end once sent
    converged rows back to bisection: every call ran about 50, and stopped early it was
    not converged), and the closest point it gives is on the surface and along the surface
    normal from the query point."""
    from planning import scene as scene_mod

    e = np.sort(np.asarray(radii))[::-1].copy()
    assume(e[0] - e[2] > 1e-3)  # an ellipsoid, not a sphere (spheres are closed form)
    rng = np.random.default_rng(seed)
    y = np.abs(rng.normal(size=(64, 3))) * e * scale
    y = y[y[:, 2] > 1e-6 * e[2]]  # off the short-axis plane (its own closed-form case)
    assume(len(y) > 0)
    x, _ = scene_mod._eberly_closest(e, y, 16)  # the closest points; at most 16 iterations
    on_surface = np.einsum("ni,ni->n", x / e, x / e)
    assert np.allclose(on_surface, 1.0, atol=1e-9)
    # y - x is along the normal x / e^2 at x
    n = x / e**2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = y - x
    cross = np.linalg.norm(np.cross(d, n), axis=1)
    assert np.all(cross <= 1e-7 * (1.0 + np.linalg.norm(d, axis=1))), cross.max()


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(["bladder", "cholecystectomy"]),
    st.integers(0, 2**31 - 1),
    st.floats(0.0, 40.0),
)
def test_clearance_below_agrees_with_the_exact_minimum(name: str, seed: int, limit: float) -> None:
    """The planner's pruned check is the exact minimum clearance compared with a limit."""
    s = load_builtin_scene(name)
    rng = np.random.default_rng(seed)
    # a wiggly tip path below the port, partly through organs and past the wall
    n = 60
    start = s.port_mm + rng.uniform([-150, -150, -200], [150, 150, -20])
    walk = np.cumsum(rng.normal(scale=6.0, size=(n, 3)), axis=0)
    tips = start + walk
    tips[:, 2] = np.minimum(tips[:, 2], s.port_mm[2] - 5.0)
    exact = s.min_clearance_mm(tips)
    name_min, (d_min, _) = min(exact.items(), key=lambda kv: kv[1][0])
    got = s.clearance_below_mm(tips, limit)
    if d_min >= limit:
        assert got is None
    else:
        assert got is not None
        assert got[0] == name_min and np.isclose(got[1], d_min, atol=1e-9)
        assert exact[got[0]][0] == pytest.approx(got[1], abs=1e-9)


@pytest.mark.parametrize("name", ["bladder", "cholecystectomy"])
def test_batched_ray_hits_equal_each_primitives_own(name: str) -> None:
    s = load_builtin_scene(name)
    rng = np.random.default_rng(3)
    e = rng.normal(size=(500, 3))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    one_by_one = np.stack([p.ray_hit_mm(s.port_mm, e) for p in s.primitives], axis=1)
    assert np.array_equal(np.isinf(s._hits(e)), np.isinf(one_by_one))
    fin = np.isfinite(one_by_one)
    assert np.allclose(s._hits(e)[fin], one_by_one[fin], rtol=1e-12, atol=1e-9)


def test_the_analytic_scene_module_imports_no_mesh_code() -> None:
    """The import circle scene <-> scene_mesh is broken: planning.scene stands alone."""
    import subprocess
    import sys

    code = (
        "import sys, planning.scene; "
        "bad = [m for m in sys.modules if m.startswith('planning.mesh') or m == 'trimesh']; "
        "sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
