"""Mesh scenes: reading and writing (mesh manifests, single files, analytic scenes as meshes)
and :func:`load_scene`, which loads any scene: a built-in name, an analytic TOML, a mesh
manifest or a mesh file."""

from __future__ import annotations

import json
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from planning.kinematics import ArmSetup
from planning.mesh.scene import MeshScene, _port_distance_mm, _units_hint, _winding_number
from planning.mesh.validation import (
    MESH_SUFFIXES,
    UNIT_SCALE_MM,
    MeshSceneError,
    SurfaceKind,
    SurfaceMesh,
    Units,
    _face_components,
    check_surface,
)
from planning.scene import (
    BUILTIN_SCENES,
    AnalyticScene,
    Scene,
    SceneError,
    SceneSpec,
    load_builtin_scene,
)


# --------------------------------------------------------------------------- loading
class MeshSurfaceEntry(BaseModel):
    """One ``[[surfaces]]`` table of a mesh manifest."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    kind: SurfaceKind
    file: str = Field(min_length=1, description="mesh file, relative to the manifest")


class MeshManifest(BaseModel):
    """A mesh scene manifest (TOML); mesh coordinates are in ``units``, the setup in mm."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str | None = None
    description: str = ""
    units: Units = "mm"
    setup: ArmSetup
    surfaces: tuple[MeshSurfaceEntry, ...] = Field(min_length=1)
    default_start_mm: tuple[float, float, float] | None = None
    default_goal_mm: tuple[float, float, float] | None = None
    port_tolerance_mm: float = Field(1.0, ge=0.0)
    containment_tolerance_mm: float = Field(2.0, ge=0.0)


def _read_mesh(path: Path) -> Any:
    if not path.is_file():
        raise MeshSceneError(f"{path}: no such mesh file")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types; convert at the boundary
        raise MeshSceneError(f"{path}: cannot read mesh ({exc})") from exc
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise MeshSceneError(f"{path}: empty mesh (no triangles)")
    return mesh


def _bladder_setup() -> tuple[ArmSetup, tuple[float, ...], tuple[float, ...]]:
    from planning.scene import load_builtin_scene

    b = load_builtin_scene("bladder")
    return b.setup, b.spec.default_start_mm, b.spec.default_goal_mm


def load_mesh_scene(
    path: str | Path,
    *,
    setup: ArmSetup | None = None,
    units: Units = "mm",
    name: str | None = None,
    port_tolerance_mm: float = 1.0,
    containment_tolerance_mm: float = 2.0,
) -> MeshScene:
    """A mesh scene from a manifest (``.toml``) or one segmented mesh (STL/PLY/OBJ/OFF).

    Manifest: ``name``, ``description``, ``units = "mm" | "cm" | "m"`` (of the mesh files;
    the setup is always mm), ``[setup]`` as in ``scenes.toml``, ``[[surfaces]]`` with
    ``name``, ``kind = "cavity" | "organ"``, ``file`` (relative to the manifest), optional
    ``default_start_mm``/``default_goal_mm``, ``port_tolerance_mm``,
    ``containment_tolerance_mm``. The keyword arguments are ignored for manifests.

    One mesh file: its connected components are the surfaces; the largest-volume component
    that encloses the port is the cavity, the others are organs ``organ_1``, ... by
    decreasing volume. ``setup`` defaults to the bladder scene's (``scenes.toml``), and then
    so do the default endpoints when they are free in this scene.

    Raises :class:`MeshSceneError` naming the file and the problem.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".toml":
        return _load_manifest(p)
    if suffix not in MESH_SUFFIXES:
        raise MeshSceneError(f"{p}: expected a .toml manifest or one of {', '.join(MESH_SUFFIXES)}")
    return _load_single(p, setup, units, name, port_tolerance_mm, containment_tolerance_mm)


def _load_manifest(p: Path) -> MeshScene:
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise MeshSceneError(f"{p}: not a readable TOML manifest ({exc})") from exc
    try:
        man = MeshManifest.model_validate(data)
    except ValidationError as exc:
        raise MeshSceneError(f"{p}: invalid mesh manifest: {exc}") from exc
    scale = UNIT_SCALE_MM[man.units]
    surfaces = []
    for entry in man.surfaces:
        f = (p.parent / entry.file).resolve()
        mesh = _read_mesh(f)
        surfaces.append(SurfaceMesh.from_trimesh(entry.name, entry.kind, mesh, str(f), scale))
    return MeshScene(
        man.name or p.stem,
        man.setup,
        surfaces,
        description=man.description,
        default_start_mm=man.default_start_mm,
        default_goal_mm=man.default_goal_mm,
        units=man.units,
        port_tolerance_mm=man.port_tolerance_mm,
        containment_tolerance_mm=man.containment_tolerance_mm,
    )


def _load_single(
    p: Path,
    setup: ArmSetup | None,
    units: Units,
    name: str | None,
    port_tolerance_mm: float,
    containment_tolerance_mm: float,
) -> MeshScene:
    mesh = _read_mesh(p)
    scale = UNIT_SCALE_MM[units]
    start: Sequence[float] | None = None
    goal: Sequence[float] | None = None
    if setup is None:
        setup, start, goal = _bladder_setup()
    port = np.asarray(setup.port_mm_patient, dtype=np.float64)
    v = np.asarray(mesh.vertices, dtype=np.float64) * scale
    f = np.asarray(mesh.faces, dtype=np.int_)
    n_comp, face_label = _face_components(f, v.shape[0])
    comps: list[SurfaceMesh] = []
    for k in range(n_comp):
        sel = face_label == k
        if not sel.any():
            continue
        label = f"{p} (component {len(comps) + 1} of {n_comp})"
        comps.append(check_surface(SurfaceMesh(f"component_{k}", "organ", v, f[sel], label)))
    vols = np.array([c.volume_mm3 for c in comps])
    order = np.argsort(-vols)
    enclosing = [
        int(i)
        for i in order
        if _winding_number(comps[int(i)], port) > 0.5
        or _port_distance_mm(comps[int(i)], port) <= port_tolerance_mm
    ]
    if not enclosing:
        big = comps[int(order[0])]
        raise MeshSceneError(
            f"{p}: no component encloses the port ({port[0]:.1f}, {port[1]:.1f}, "
            f"{port[2]:.1f}) mm; the largest spans "
            f"{float(np.ptp(big.vertices_mm, axis=0).max()):.4g} mm (units = '{units}')"
            f"{_units_hint(big, units, port) or _units_hint(big, units)}"
        )
    cav_i = enclosing[0]
    surfaces = [
        SurfaceMesh("cavity", "cavity", comps[cav_i].vertices_mm, comps[cav_i].faces, str(p))
    ]
    organ_no = 0
    for i in order:
        if int(i) == cav_i:
            continue
        organ_no += 1
        c = comps[int(i)]
        surfaces.append(SurfaceMesh(f"organ_{organ_no}", "organ", c.vertices_mm, c.faces, str(p)))
    scene = MeshScene(
        name or p.stem,
        setup,
        surfaces,
        description=f"segmented mesh {p.name}",
        units=units,
        port_tolerance_mm=port_tolerance_mm,
        containment_tolerance_mm=containment_tolerance_mm,
    )
    if start is not None and goal is not None:
        pts = np.array([start, goal], dtype=np.float64)
        if np.all(scene.inflated(5.0).is_free(pts)):
            scene.default_start_mm = tuple(float(x) for x in start)
            scene.default_goal_mm = tuple(float(x) for x in goal)
    return scene


# --------------------------------------------------------------------------- analytic -> mesh
def analytic_to_meshes(scene: AnalyticScene, subdivisions: int = 5) -> dict[str, Any]:
    """Triangle meshes of an analytic scene's ellipsoids, keyed by primitive name.

    Each is a unit icosphere (``subdivisions`` levels: 20 * 4**k triangles, 20480 at 5)
    scaled by the radii and moved to the centre, mm, patient frame. Vertices lie on the
    ellipsoid, so each mesh is inscribed in its ellipsoid (chord error: the faces lie
    inside by up to about ``R * (edge angle)^2 / 6``).
    """
    if not 0 <= subdivisions <= 7:
        raise ValueError(f"subdivisions must be in [0, 7], got {subdivisions}")
    unit = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    verts = np.asarray(unit.vertices, dtype=np.float64)
    verts /= np.linalg.norm(verts, axis=1, keepdims=True)
    out: dict[str, Any] = {}
    for p in scene.primitives:
        v = verts * p.radii_mm + p.center_mm
        out[p.name] = trimesh.Trimesh(v, np.asarray(unit.faces), process=False)
    return out


def mesh_scene_from_analytic(scene: AnalyticScene, subdivisions: int = 5) -> MeshScene:
    """The :class:`MeshScene` of :func:`analytic_to_meshes`, same setup and endpoints."""
    meshes = analytic_to_meshes(scene, subdivisions)
    surfaces = [
        SurfaceMesh.from_trimesh(p.name, _kind_of(p.forbidden, p.name), meshes[p.name])
        for p in scene.primitives
    ]
    return MeshScene(
        scene.name,
        scene.setup,
        surfaces,
        description=f"{scene.spec.description} (icosphere meshes, {subdivisions} subdivisions)",
        default_start_mm=scene.spec.default_start_mm,
        default_goal_mm=scene.spec.default_goal_mm,
    )


def _kind_of(forbidden: str, name: str) -> SurfaceKind:
    if forbidden == "outside":
        return "cavity"
    if forbidden == "inside":
        return "organ"
    raise ValueError(f"primitive {name!r}: forbidden must be 'inside' or 'outside'")


def _toml_value(v: object) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def write_scene_meshes(scene: AnalyticScene, out_dir: str | Path, subdivisions: int = 5) -> Path:
    """Write ``{primitive}.stl`` per ellipsoid and a manifest ``{scene}.toml``; its path.

    The manifest loads with :func:`load_mesh_scene` (and ``planning.mesh.load_scene``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meshes = analytic_to_meshes(scene, subdivisions)
    lines = [
        f"name = {_toml_value(scene.name)}",
        f"description = {_toml_value(scene.spec.description + ' (icosphere meshes)')}",
        'units = "mm"',
        f"default_start_mm = {_toml_value(list(scene.spec.default_start_mm))}",
        f"default_goal_mm = {_toml_value(list(scene.spec.default_goal_mm))}",
        "",
        "[setup]",
        f"port_mm_patient = {_toml_value(list(scene.setup.port_mm_patient))}",
        f"base_mm_patient = {_toml_value(list(scene.setup.base_mm_patient))}",
        f"base_yaw_deg = {_toml_value(float(scene.setup.base_yaw_deg))}",
    ]
    for p in scene.primitives:
        fname = f"{p.name}.stl"
        meshes[p.name].export(str(out / fname))
        lines += [
            "",
            "[[surfaces]]",
            f"name = {_toml_value(p.name)}",
            f"kind = {_toml_value(_kind_of(p.forbidden, p.name))}",
            f"file = {_toml_value(fname)}",
        ]
    manifest = out / f"{scene.name}.toml"
    manifest.write_text("\n".join(lines) + "\n")
    return manifest


def load_scene(name_or_path: str) -> Scene:
    """A built-in scene name, an analytic scene TOML, a mesh manifest TOML or a mesh file.

    A TOML with ``[[surfaces]]`` tables is a mesh manifest (:func:`load_mesh_scene`); one
    with ``[[primitives]]`` is analytic. Raises :class:`SceneError` naming the input.
    """
    if name_or_path in BUILTIN_SCENES:
        return load_builtin_scene(name_or_path)
    path = Path(name_or_path)
    if not path.exists():
        raise SceneError(
            f"unknown scene {name_or_path!r}: not one of {', '.join(BUILTIN_SCENES)} "
            "and no such file"
        )
    suffix = path.suffix.lower()
    if suffix in MESH_SUFFIXES:
        loaded: Scene = load_mesh_scene(path)
        return loaded
    if suffix == ".toml":
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise SceneError(f"scene file {path}: not valid TOML ({exc})") from exc
        if "surfaces" in data:
            mesh_scene: Scene = load_mesh_scene(path)
            return mesh_scene
        try:
            return AnalyticScene(SceneSpec.model_validate({"name": path.stem, **data}))
        except ValueError as exc:
            raise SceneError(f"scene file {path}: {exc}") from exc
    raise SceneError(f"scene file {path}: expected .toml, .stl, .ply, .obj or .off")
