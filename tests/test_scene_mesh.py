"""Mesh scenes against the analytic paper scenes, margins, clearance, loading and validation.

Reference values come from the analytic ellipsoids (closed form for spheres, an independent
parametric minimisation for the ellipsoidal cavity), never from the mesh code itself.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray
from scipy.optimize import minimize

from planning.scene import (
    AnalyticScene,
    Ellipsoid,
    Scene,
    SceneError,
    load_builtin_scene,
)
from planning.scene_mesh import (
    MeshScene,
    MeshSceneError,
    SurfaceMesh,
    analytic_to_meshes,
    load_mesh_scene,
    load_scene,
    mesh_scene_from_analytic,
    write_scene_meshes,
)

FloatArray = NDArray[np.float64]
SUBDIV = 5  # 20480 triangles per surface


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def bladder() -> AnalyticScene:
    return load_builtin_scene("bladder")


@pytest.fixture(scope="module")
def chole() -> AnalyticScene:
    return load_builtin_scene("cholecystectomy")


@pytest.fixture(scope="module")
def bladder_mesh(bladder: AnalyticScene) -> MeshScene:
    return mesh_scene_from_analytic(bladder, SUBDIV)


@pytest.fixture(scope="module")
def chole_mesh(chole: AnalyticScene) -> MeshScene:
    return mesh_scene_from_analytic(chole, SUBDIV)


def lower_hemisphere(n: int, seed: int = 0) -> FloatArray:
    """Random unit directions with z < 0, (n, 3)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2])
    return np.asarray(d / np.linalg.norm(d, axis=1, keepdims=True))


def chord_error_mm(mesh: MeshScene, scene: AnalyticScene) -> float:
    """Largest distance from a face centroid to its ellipsoid: the meshes' chord error."""
    err = 0.0
    for s, p in zip(mesh.surfaces, scene.primitives, strict=True):
        c = s.vertices_mm[s.faces].mean(axis=1)
        err = max(err, float(p.surface_distance_mm(c).max()))
    return err


def incidence_cos(scene: AnalyticScene, e: FloatArray) -> FloatArray:
    """|cos| between each ray and the analytic surface normal where it ends, (N,)."""
    r = scene.radial_distance_mm(e)
    k = scene.boundary_primitive(e)
    x = scene.port_mm + r[:, None] * e
    cos = np.zeros(len(e))
    for i, p in enumerate(scene.primitives):
        sel = k == i
        g, _ = p.implicit_grad_hess(x[sel])
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        cos[sel] = np.abs(np.einsum("ni,ni->n", g, e[sel]))
    return cos


def ellipsoid_distance_ref(p: Ellipsoid, x: FloatArray) -> FloatArray:
    """Unsigned distance to an ellipsoid by minimising over its (theta, phi) parametrisation."""
    tg, pg = np.meshgrid(np.linspace(0, np.pi, 91), np.linspace(0, 2 * np.pi, 181))
    th, ph = tg.ravel(), pg.ravel()

    def surf(t: FloatArray, f: FloatArray) -> FloatArray:
        u = np.stack([np.sin(t) * np.cos(f), np.sin(t) * np.sin(f), np.cos(t)], axis=-1)
        return np.asarray(p.center_mm + u * p.radii_mm)

    grid = surf(th, ph)
    out = np.empty(len(x))
    for i, xi in enumerate(x):
        j = int(np.argmin(np.linalg.norm(grid - xi, axis=1)))
        res = minimize(
            lambda a, xi=xi: float(np.sum((surf(a[0], a[1]) - xi) ** 2)),
            np.array([th[j], ph[j]]),
            method="Nelder-Mead",
            options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 2000},
        )
        out[i] = math.sqrt(res.fun)
    return out


def random_points(scene: MeshScene, n: int, seed: int) -> FloatArray:
    rng = np.random.default_rng(seed)
    return np.asarray(scene.port_mm + rng.uniform([-250, -250, -260], [250, 250, 0], (n, 3)))


# --------------------------------------------------------------------------- protocol
def test_mesh_scene_implements_the_scene_protocol(bladder_mesh: MeshScene) -> None:
    s: Scene = bladder_mesh  # checked by mypy when run on tests; attributes checked here
    assert s.surface_names == ("cavity", "bladder")
    assert s.port_mm.shape == (3,)
    assert isinstance(s.inflated(1.0), MeshScene)
    assert set(s.min_clearance_mm(np.array([[750.0, 0.0, -340.0]]))) == set(s.surface_names)
    d = s.export()
    assert d["port_mm"] == [750.0, 0.0, -300.0]
    kinds = {x["name"]: x["forbidden"] for x in d["surfaces"]}  # type: ignore[attr-defined]
    assert kinds == {"cavity": "outside", "bladder": "inside"}
    assert d["default_start_mm"] == [810.0, 0.0, -360.0]


# --------------------------------------------------------------------------- r(theta, phi)
@pytest.mark.parametrize("name", ["bladder", "cholecystectomy"])
def test_radial_distance_agrees_with_analytic_within_chord_error(
    name: str, request: pytest.FixtureRequest
) -> None:
    scene: AnalyticScene = request.getfixturevalue("bladder" if name == "bladder" else "chole")
    mesh: MeshScene = request.getfixturevalue("bladder_mesh" if name == "bladder" else "chole_mesh")
    chord = chord_error_mm(mesh, scene)
    assert chord < 0.1  # 20k triangles per surface
    e = lower_hemisphere(5000, seed=1)
    cos = incidence_cos(scene, e)
    r_mesh, r_ref = mesh.radial_distance_mm(e), scene.radial_distance_mm(e)
    ok = cos > 0.25  # grazing rays (silhouettes, the wall at the port) amplify chord error
    assert ok.mean() > 0.75
    err = np.abs(r_mesh - r_ref)[ok]
    # a ray ending on a surface at incidence cos is off by at most chord / cos
    assert np.all(err * cos[ok] <= chord + 1e-6)
    assert err.max() < 1.5
    assert np.median(err) < 0.1
    same = mesh.boundary_primitive(e) == scene.boundary_primitive(e)
    assert same[ok].mean() > 0.999


def test_rays_that_miss_every_organ_end_on_the_cavity(
    chole: AnalyticScene, chole_mesh: MeshScene
) -> None:
    e = lower_hemisphere(3000, seed=2)
    cos = incidence_cos(chole, e)
    into = chole.radial_distance_mm(e) > 1.0  # the port is on the wall: half the rays leave
    to_wall = (chole.boundary_primitive(e) == 0) & (cos > 0.25) & into
    assert to_wall.sum() > 800
    k = chole_mesh.boundary_primitive(e[to_wall])
    assert np.all(k == 0)
    r = chole_mesh.radial_distance_mm(e[to_wall])
    assert np.all(np.isfinite(r)) and np.all(r > 0)
    assert np.abs(r - chole.radial_distance_mm(e[to_wall])).max() < 1.5
    # and organ hits come before the wall behind them
    hits = chole_mesh._hits(e)
    organ = np.min(hits[:, 1:], axis=1)
    hit_organ = np.isfinite(organ)
    assert hit_organ.any()
    assert np.all(organ[hit_organ] <= hits[hit_organ, 0])


def test_rays_through_vertices_and_edges_do_not_slip_through(
    bladder: AnalyticScene, bladder_mesh: MeshScene
) -> None:
    organ = bladder_mesh.surfaces[1]
    port = bladder_mesh.port_mm
    v = organ.vertices_mm
    mids = 0.5 * (v[organ.faces[:, 0]] + v[organ.faces[:, 1]])
    targets = np.concatenate([v, mids])
    dist = np.linalg.norm(targets - port, axis=1)
    # the part of the organ the port sees, clear of its silhouette (30 deg off the axis)
    axis = bladder.primitives[1].center_mm - port
    off_axis = np.degrees(np.arccos((targets - port) @ axis / (dist * np.linalg.norm(axis))))
    front = (dist < np.linalg.norm(axis)) & (off_axis < 28.0)
    e = (targets[front] - port) / dist[front, None]
    assert len(e) > 2000
    r = bladder_mesh.radial_distance_mm(e)
    assert np.all(bladder_mesh.boundary_primitive(e) == 1)
    assert np.all(r <= dist[front] + 1e-9)
    # straight down passes exactly through the organ's pole vertex
    down = bladder_mesh.radial_distance_mm(np.array([[0.0, 0.0, -1.0]]))
    assert down[0] == pytest.approx(75.0, abs=1e-9)


def test_upper_hemisphere_and_zero_rays_are_blocked(bladder_mesh: MeshScene) -> None:
    e = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    assert np.all(bladder_mesh.radial_distance_mm(e) == 0.0)
    tips = np.array([[750.0, 0.0, -300.0], [750.0, 0.0, -250.0], [760.0, 0.0, -300.0]])
    assert not bladder_mesh.is_free(tips).any()


def test_mapping_5000_rays_over_20000_faces(bladder_mesh: MeshScene, chole_mesh: MeshScene) -> None:
    """5000 rays over meshes of 20 000+ faces, plain and inflated (the offset pieces built on
    the way). Behaviour only: its speed is benchmarks/planning_speed.py's to print."""
    e = lower_hemisphere(5000, seed=3)
    for scene in (bladder_mesh, chole_mesh):
        assert sum(s.faces.shape[0] for s in scene.surfaces) >= 20000
        r = np.asarray(scene.radial_distance_mm(e))
        assert r.shape == (5000,) and np.all(np.isfinite(r)) and np.all(r >= 0)
        assert len(scene.boundary_primitive(e)) == 5000
        grown = np.asarray(scene.inflated(3.0).radial_distance_mm(e))
        assert grown.shape == (5000,) and np.all(np.isfinite(grown))
        assert np.all(grown <= r + 1e-6)  # a 3 mm margin never lengthens a free ray


# --------------------------------------------------------------------------- is_free
@pytest.mark.parametrize("name", ["bladder", "cholecystectomy"])
def test_is_free_agrees_with_analytic_away_from_surfaces(
    name: str, request: pytest.FixtureRequest
) -> None:
    scene: AnalyticScene = request.getfixturevalue("bladder" if name == "bladder" else "chole")
    mesh: MeshScene = request.getfixturevalue("bladder_mesh" if name == "bladder" else "chole_mesh")
    chord = chord_error_mm(mesh, scene)
    x = random_points(mesh, 20000, seed=4)
    # the mesh moves the boundary along a ray by at most chord / cos(incidence): compare
    # tips farther than that from the analytic boundary on their ray (and > 2 mm)
    v = x - scene.port_mm
    depth = np.linalg.norm(v, axis=1)
    e = v / depth[:, None]
    r, cos = scene.radial_distance_mm(e), incidence_cos(scene, e)
    # and rays clear of the organs' silhouettes (a graze can miss the inscribed mesh)
    shaft = scene.shaft_clearance_mm(x)
    clear = np.all([np.abs(c) > chord + 1e-3 for c in shaft.values()], axis=0)
    for along in (0.0, 5.0):
        gap = np.abs(depth - (r - along))
        away = (gap > 2.0) & (gap * cos > chord + 1e-6) & clear
        assert away.mean() > 0.9
        free_mesh, free_ref = mesh.is_free(x, along), scene.is_free(x, along)
        assert free_ref[away].any() and not free_ref[away].all()
        assert np.array_equal(free_mesh[away], free_ref[away])


# --------------------------------------------------------------------------- margins
def test_inflated_bladder_matches_the_exact_sphere_offsets(
    bladder: AnalyticScene, bladder_mesh: MeshScene
) -> None:
    chord = chord_error_mm(bladder_mesh, bladder)
    for m in (1.0, 3.0, 8.0):
        ref = bladder.inflated(m)  # spheres: radii +- m is the exact offset
        grown = bladder_mesh.inflated(m)
        e = lower_hemisphere(4000, seed=5)
        cos = incidence_cos(ref, e)
        ok = cos > 0.25
        err = np.abs(grown.radial_distance_mm(e) - ref.radial_distance_mm(e))[ok]
        assert np.all(err * cos[ok] <= chord + 1e-6)
        assert np.median(err) < 0.1
        x = random_points(bladder_mesh, 20000, seed=6)
        # exact clearances to the grown spheres; the mesh can only differ within chord
        c_ref = ref.clearance_mm(x)
        away = np.all([np.abs(c) > chord + 1e-6 for c in c_ref.values()], axis=0)
        assert away.mean() > 0.95
        assert np.array_equal(grown.is_free(x)[away], ref.is_free(x)[away])


def test_margins_add_up(chole_mesh: MeshScene) -> None:
    e = lower_hemisphere(2000, seed=7)
    a = chole_mesh.inflated(1.0).inflated(2.0)
    b = chole_mesh.inflated(3.0)
    assert a.margin_mm == b.margin_mm == 3.0
    assert np.array_equal(a.radial_distance_mm(e), b.radial_distance_mm(e))
    assert np.all(b.radial_distance_mm(e) <= chole_mesh.radial_distance_mm(e) + 1e-9)
    with pytest.raises(ValueError, match="margin_mm"):
        chole_mesh.inflated(-1.0)


def test_inflated_organs_match_the_exact_ellipsoid_offset(
    chole: AnalyticScene, chole_mesh: MeshScene
) -> None:
    """First point within m of the liver/gallbladder on rays, from analytic distances."""
    m = 3.0
    grown = chole_mesh.inflated(m)
    organs = chole.organs
    rng = np.random.default_rng(8)  # rays aimed at the organs and their surroundings
    aim = np.concatenate(
        [o.center_mm + rng.uniform(-1, 1, (300, 3)) * (o.radii_mm + 10.0) for o in organs]
    )
    e = (aim - chole.port_mm) / np.linalg.norm(aim - chole.port_mm, axis=1, keepdims=True)
    hits = grown._hits(e)
    r_mesh = np.min(hits[:, 1:], axis=1)
    t = np.arange(0.0, 360.0, 0.5)

    def gap(tt: FloatArray, rays: FloatArray) -> FloatArray:  # (R, T): distance - m
        pts = chole.port_mm + tt[..., None] * rays[:, None, :]
        flat = pts.reshape(-1, 3)
        d = np.min([o.surface_distance_mm(flat) for o in organs], axis=0)
        return np.asarray(d.reshape(tt.shape) - m)

    g = gap(np.broadcast_to(t, (len(e), len(t))), e)
    deep = g.min(axis=1) < -1.0  # rays that clearly enter the offset (not grazing it)
    assert deep.sum() > 200
    first = np.argmax(g[deep] < 0.0, axis=1)
    lo, hi = t[first - 1], t[first]
    rays = e[deep]
    for _ in range(30):  # bisection on the first crossing
        mid = 0.5 * (lo + hi)
        neg = gap(mid[:, None], rays)[:, 0] < 0.0
        hi, lo = np.where(neg, mid, hi), np.where(neg, lo, mid)
    err = np.abs(r_mesh[deep] - hi)
    assert np.median(err) < 0.1
    assert np.percentile(err, 99) < 1.0


def test_inflated_scene_is_sound_by_euclidean_clearance(chole_mesh: MeshScene) -> None:
    """Free in inflated(m) implies shaft clearance >= m (exact, from independent fcl code)."""
    m = 3.0
    grown = chole_mesh.inflated(m)
    x = random_points(chole_mesh, 6000, seed=9)
    free = grown.is_free(x)
    assert free.sum() > 300
    tips = x[free]
    c = chole_mesh.clearance_mm(tips)
    for organ in ("liver", "gallbladder"):
        assert c[organ].min() >= m - 1e-6
    # the cavity: the tip keeps m from the wall unless the whole shaft is in the wall's
    # m-shell around the port (the part the shaft passes through, as in the analytic scene)
    low = np.flatnonzero(c["cavity"] < m - 1e-6)
    for i in low:
        s = np.linspace(0.0, 1.0, 40)[:, None]
        seg = chole_mesh.port_mm + s * (tips[i] - chole_mesh.port_mm)
        assert chole_mesh.signed_distance_mm("cavity", seg).max() <= m + 1e-6
    # and it is not much more conservative than needed: points well clear are free
    base_free = chole_mesh.is_free(x)
    cb = chole_mesh.clearance_mm(x[base_free])
    clear = (cb["liver"] > m + 0.5) & (cb["gallbladder"] > m + 0.5) & (cb["cavity"] > m + 0.5)
    assert grown.is_free(x[base_free][clear]).mean() > 0.97


# --------------------------------------------------------------------------- clearance
def test_clearance_agrees_with_closed_form_spheres(
    bladder: AnalyticScene, bladder_mesh: MeshScene
) -> None:
    chord = chord_error_mm(bladder_mesh, bladder)
    x = random_points(bladder_mesh, 3000, seed=10)
    inside = bladder.primitives[0].implicit(x) < 0
    tips = x[inside][:800]
    c_mesh, c_ref = bladder_mesh.clearance_mm(tips), bladder.clearance_mm(tips)
    err_cav = np.abs(c_mesh["cavity"] - c_ref["cavity"])
    assert err_cav.max() <= chord + 1e-6
    ref = c_ref["bladder"]
    assert (ref < 0).sum() > 20 and (ref > 0).sum() > 200
    pos = ref > chord
    assert np.abs(c_mesh["bladder"][pos] - ref[pos]).max() <= chord + 1e-6
    assert np.all(c_mesh["bladder"][ref < -chord] < 0)
    # penetration depth: samples plus golden-section search (exact for a convex organ)
    neg = ref < -chord
    assert np.abs(c_mesh["bladder"][neg] - ref[neg]).max() <= chord + 1e-3
    low = bladder_mesh.min_clearance_mm(tips)
    for name, (val, i) in low.items():
        assert val == pytest.approx(float(c_mesh[name].min()))
        assert c_mesh[name][i] == val
    grown = bladder_mesh.inflated(2.0).clearance_mm(tips)
    assert np.allclose(grown["bladder"], c_mesh["bladder"] - 2.0)


def test_clearance_agrees_with_ellipsoids(chole: AnalyticScene, chole_mesh: MeshScene) -> None:
    chord = chord_error_mm(chole_mesh, chole)
    x = random_points(chole_mesh, 4000, seed=11)
    tips = x[chole_mesh.is_free(x)][:150]
    c = chole_mesh.clearance_mm(tips)
    ref_cav = ellipsoid_distance_ref(chole.primitives[0], tips)
    assert np.abs(c["cavity"] - ref_cav).max() <= chord + 1e-4
    ref = chole.shaft_clearance_mm(tips)
    for organ in ("liver", "gallbladder"):
        assert np.abs(c[organ] - ref[organ]).max() <= chord + 2e-3


def test_signed_distance_sign_at_vertices_edges_and_faces(bladder_mesh: MeshScene) -> None:
    organ = bladder_mesh.surfaces[1]
    v, f = organ.vertices_mm, organ.faces
    centre = v.mean(axis=0)
    feats = np.concatenate([v[:200], 0.5 * (v[f[:200, 0]] + v[f[:200, 1]]), v[f[:200]].mean(1)])
    out_dir = (feats - centre) / np.linalg.norm(feats - centre, axis=1, keepdims=True)
    for h in (0.01, 1.0):
        outside = bladder_mesh.signed_distance_mm("bladder", feats + h * out_dir)
        inside = bladder_mesh.signed_distance_mm("bladder", feats - h * out_dir)
        assert np.all(outside > 0) and np.all(inside < 0)


# --------------------------------------------------------------------------- files
def test_written_meshes_round_trip_through_the_manifest(
    tmp_path: Path, chole: AnalyticScene, chole_mesh: MeshScene
) -> None:
    manifest = write_scene_meshes(chole, tmp_path, SUBDIV)
    assert manifest.name == "cholecystectomy.toml"
    assert {p.name for p in tmp_path.glob("*.stl")} == {
        "cavity.stl",
        "liver.stl",
        "gallbladder.stl",
    }
    loaded = load_mesh_scene(manifest)
    assert loaded.surface_names == chole_mesh.surface_names
    assert loaded.default_goal_mm == chole.spec.default_goal_mm
    e = lower_hemisphere(2000, seed=12)
    # STL stores float32 vertices: agreement to well under a micrometre
    assert np.abs(loaded.radial_distance_mm(e) - chole_mesh.radial_distance_mm(e)).max() < 1e-3
    via_dispatch = load_scene(str(manifest))
    assert isinstance(via_dispatch, MeshScene)


def test_one_segmented_file_splits_into_cavity_and_organs(
    tmp_path: Path, chole: AnalyticScene, chole_mesh: MeshScene
) -> None:
    meshes = analytic_to_meshes(chole, SUBDIV)
    one: Any = trimesh.util.concatenate([meshes[k] for k in ("liver", "cavity", "gallbladder")])
    path = tmp_path / "segmented.ply"
    one.export(str(path))
    scene = load_mesh_scene(path, setup=chole.setup)
    assert scene.surface_names == ("cavity", "organ_1", "organ_2")  # organs by volume
    liver = chole.primitives[1]
    assert np.allclose(scene.surfaces[1].vertices_mm.mean(axis=0), liver.center_mm, atol=1e-6)
    e = lower_hemisphere(2000, seed=13)
    # PLY stores float32 vertices: agreement to well under a micrometre
    assert np.abs(scene.radial_distance_mm(e) - chole_mesh.radial_distance_mm(e)).max() < 1e-3
    # without a setup the bladder scene's is used (and its endpoints, when free)
    bl = load_builtin_scene("bladder")
    bm = analytic_to_meshes(bl, 4)
    path2 = tmp_path / "pelvis.stl"
    pelvis: Any = trimesh.util.concatenate([bm["bladder"], bm["cavity"]])
    pelvis.export(str(path2))
    s2 = load_scene(str(path2))
    assert isinstance(s2, MeshScene)
    assert s2.setup == bl.setup and s2.default_start_mm == bl.spec.default_start_mm


def _sphere(center: tuple[float, float, float], radius: float, sub: int = 3) -> Any:
    m: Any = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    m.apply_translation(center)
    return m


def _manifest(tmp_path: Path, surfaces: dict[str, tuple[str, trimesh.Trimesh]], **kw: str) -> Path:
    lines = [f'{k} = "{v}"' for k, v in kw.items()]
    lines += [
        "[setup]",
        "port_mm_patient = [750.0, 0.0, -300.0]",
        "base_mm_patient = [40.0, -1020.0, -60.0]",
    ]
    for name, (kind, mesh) in surfaces.items():
        f = tmp_path / f"{name}.stl"
        mesh.export(str(f))
        lines += ["[[surfaces]]", f'name = "{name}"', f'kind = "{kind}"', f'file = "{f.name}"']
    p = tmp_path / "scene.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


CAVITY = ((750.0, 0.0, -275.0), 250.0)


def test_valid_manifest_loads(tmp_path: Path) -> None:
    p = _manifest(
        tmp_path,
        {"cavity": ("cavity", _sphere(*CAVITY)), "b": ("organ", _sphere((750, 0, -450), 75))},
    )
    s = load_mesh_scene(p)
    assert s.surface_names == ("cavity", "b")
    assert s.is_free(np.array(s.default_start_mm)[None])[0]


def test_empty_mesh_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "cavity.stl").write_text("solid empty\nendsolid empty\n")
    p = tmp_path / "scene.toml"
    p.write_text(
        'units = "mm"\n[setup]\nport_mm_patient = [750.0, 0.0, -300.0]\n'
        "base_mm_patient = [0.0, 0.0, 0.0]\n"
        '[[surfaces]]\nname = "cavity"\nkind = "cavity"\nfile = "cavity.stl"\n'
    )
    with pytest.raises(MeshSceneError, match=r"cavity\.stl: empty mesh"):
        load_mesh_scene(p)
    with pytest.raises(MeshSceneError, match="empty mesh"):
        load_mesh_scene(tmp_path / "cavity.stl")


def test_box_with_a_missing_face_is_not_watertight(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(400.0, 400.0, 400.0))
    box.apply_translation((750.0, 0.0, -300.0))
    open_box = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)  # one side gone
    p = _manifest(tmp_path, {"cavity": ("cavity", open_box)})
    with pytest.raises(MeshSceneError, match=r"cavity\.stl.*not watertight.*4 boundary edges"):
        load_mesh_scene(p)
    assert isinstance(load_mesh_scene(_manifest(tmp_path, {"cavity": ("cavity", box)})), MeshScene)


def test_non_manifold_winding_and_inside_out_are_rejected(tmp_path: Path) -> None:
    good = _sphere(*CAVITY)

    def surf(faces: NDArray[np.int_]) -> SurfaceMesh:
        return SurfaceMesh("cavity", "cavity", np.asarray(good.vertices), faces, "x.stl")

    bl = load_builtin_scene("bladder")
    f = np.asarray(good.faces)
    dup = np.concatenate([f, f[:1]])
    with pytest.raises(MeshSceneError, match=r"x\.stl: surface 'cavity'.*non-manifold"):
        MeshScene("t", bl.setup, [surf(dup)])
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    with pytest.raises(MeshSceneError, match="inconsistent winding"):
        MeshScene("t", bl.setup, [surf(flipped)])
    with pytest.raises(MeshSceneError, match=r"negative volume.*inside-out"):
        MeshScene("t", bl.setup, [surf(f[:, ::-1].copy())])


def test_mesh_in_metres_is_detected(tmp_path: Path) -> None:
    c, r = CAVITY
    metres = _sphere((c[0] / 1000, c[1] / 1000, c[2] / 1000), r / 1000)
    p = _manifest(tmp_path, {"cavity": ("cavity", metres)}, units="mm")
    with pytest.raises(MeshSceneError, match="looks like metres; set units = 'm'"):
        load_mesh_scene(p)
    ok = load_mesh_scene(_manifest(tmp_path, {"cavity": ("cavity", metres)}, units="m"))
    assert np.ptp(ok.surfaces[0].vertices_mm, axis=0).max() == pytest.approx(2 * r, rel=1e-3)
    with pytest.raises(MeshSceneError, match="looks like metres"):
        load_mesh_scene(tmp_path / "cavity.stl")


def test_port_outside_the_cavity_is_rejected(tmp_path: Path) -> None:
    p = _manifest(tmp_path, {"cavity": ("cavity", _sphere((0.0, 0.0, 0.0), 250.0))})
    with pytest.raises(MeshSceneError, match=r"port \(750.0, 0.0, -300.0\) mm is outside the"):
        load_mesh_scene(p)
    with pytest.raises(MeshSceneError, match="no component encloses the port"):
        load_mesh_scene(tmp_path / "cavity.stl")


def test_organ_outside_the_cavity_and_port_in_an_organ_are_rejected(tmp_path: Path) -> None:
    far = _manifest(
        tmp_path,
        {"cavity": ("cavity", _sphere(*CAVITY)), "kidney": ("organ", _sphere((0, 0, 0), 50))},
    )
    with pytest.raises(MeshSceneError, match=r"kidney\.stl.*organ lies outside the cavity"):
        load_mesh_scene(far)
    at_port = _manifest(
        tmp_path,
        {"cavity": ("cavity", _sphere(*CAVITY)), "cyst": ("organ", _sphere((750, 0, -300), 20))},
    )
    with pytest.raises(MeshSceneError, match="port lies inside this organ"):
        load_mesh_scene(at_port)


def test_manifest_errors_name_the_file(tmp_path: Path) -> None:
    p = _manifest(tmp_path, {"cavity": ("cavity", _sphere(*CAVITY))}, units="furlong")
    with pytest.raises(MeshSceneError, match=r"(?s)scene\.toml: invalid mesh manifest.*units"):
        load_mesh_scene(p)
    two = _manifest(
        tmp_path,
        {"a": ("cavity", _sphere(*CAVITY)), "b": ("cavity", _sphere((750, 0, -350), 100))},
    )
    with pytest.raises(MeshSceneError, match="exactly one surface of kind 'cavity'"):
        load_mesh_scene(two)
    missing = tmp_path / "missing.toml"
    missing.write_text(
        "[setup]\nport_mm_patient = [750.0, 0.0, -300.0]\nbase_mm_patient = [0.0, 0.0, 0.0]\n"
        '[[surfaces]]\nname = "cavity"\nkind = "cavity"\nfile = "nope.stl"\n'
    )
    with pytest.raises(SceneError, match=r"nope\.stl: no such mesh file"):
        load_scene(str(missing))
    both = trimesh.util.concatenate([_sphere(*CAVITY), _sphere((750, 0, -400), 300)])
    with pytest.raises(MeshSceneError, match="2 separate closed pieces"):
        MeshScene(
            "t",
            load_builtin_scene("bladder").setup,
            [SurfaceMesh.from_trimesh("c", "cavity", both)],
        )


def test_analytic_meshes_are_inscribed_icospheres(bladder: AnalyticScene) -> None:
    meshes = analytic_to_meshes(bladder, 3)
    assert list(meshes) == ["cavity", "bladder"]
    for p in bladder.primitives:
        m = meshes[p.name]
        assert len(m.faces) == 1280 and m.is_watertight and m.volume > 0
        assert np.abs(p.implicit(np.asarray(m.vertices))).max() < 1e-12
        assert m.volume < 4.0 / 3.0 * math.pi * float(np.prod(p.radii_mm))
