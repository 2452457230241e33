"""What the recording draws, as data: functions from the scene, the plan, the roadmap, the
arm and the limits to ``(entity path, rerun archetype)`` pairs that the recorder logs
statically. No stream, no I/O; the entity paths are those of :mod:`.layout`.

Colours are one table here. The per-cycle 3D entities get their styling (radius, colour)
statically too, so that their rows carry positions only.
"""

from __future__ import annotations

import re
from typing import Any, Literal

import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray

from planning.cspace import BoundaryMesh
from planning.planner import PlanResult
from safety.config import SafetyLimits
from service.recording.arm import ArmLike, base_column_mm
from service.recording.layout import CYCLE_ENTITY, JOINT_NAMES, joint_entity
from service.recording.mesh import ellipsoid_mesh, ellipsoid_wireframe

FloatArray = NDArray[np.float64]
Drawn = tuple[str, Any]
"""An entity path and what to log there."""

__all__ = [
    "Drawn",
    "arm_drawing",
    "boundary_drawing",
    "plan_drawing",
    "roadmap_drawing",
    "safe_name",
    "scene_drawing",
    "styles",
]

CAVITY_RGBA = (205, 160, 140, 150)
ORGAN_RGBA = (200, 60, 60, 255)
SURFACE_PALETTE = np.array(
    [
        (235, 190, 170, 255),
        (200, 60, 60, 255),
        (70, 130, 200, 255),
        (90, 170, 90, 255),
        (220, 170, 50, 255),
        (150, 90, 190, 255),
    ],
    dtype=np.uint8,
)
TIP_RGBA = (30, 200, 255, 255)
WRIST_RGBA = (255, 160, 30, 255)
ROADMAP_RGBA = (150, 150, 150, 60)
FORCEPS_RGBA = (40, 40, 40, 255)
ARM_RGBA = (110, 120, 135, 255)
ARM_JOINT_RGBA = (70, 75, 85, 255)
TRAIL_RGBA = (20, 110, 230, 255)
PIVOT_RGBA = (255, 0, 180, 255)
LIMIT_RGB = (220, 30, 30)
WARNING_RGB = (240, 160, 0)
SETPOINT_RGB = (240, 130, 20)
MEASURED_RGB = (20, 100, 220)
PLANNED_RGB = (150, 150, 150)
START_RGB = (40, 180, 40)
GOAL_RGB = (230, 40, 40)
JOINT_RGB = ((230, 60, 60), (60, 170, 60), (50, 110, 230), (200, 140, 20), (160, 70, 200))

_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(text: str) -> str:
    """``text`` as one entity path part (characters outside ``[A-Za-z0-9._-]`` become ``_``)."""
    return _SAFE_NAME.sub("_", text).strip("._") or "op"


def _line(name: str, rgb: tuple[int, int, int], width: float = 1.5) -> rr.SeriesLines:
    return rr.SeriesLines(names=[name], colors=[rgb], widths=[width])


def styles(limits: SafetyLimits) -> list[Drawn]:
    """Frames, and the static styling of every time series and per-cycle entity."""
    five = rr.SeriesLines(names=list(JOINT_NAMES), colors=list(JOINT_RGB))
    out: list[Drawn] = [
        ("patient", rr.ViewCoordinates.RIGHT_HAND_Z_UP),
        ("joint_space", rr.ViewCoordinates.RIGHT_HAND_Z_UP),
        ("trajectory/q_rad", five),
        ("trajectory/qd_rad_s", five),
        ("trajectory/qdd_rad_s2", five),
        ("cycle/tracking_error_rad", five),
    ]
    for q in JOINT_NAMES:
        out += [
            (joint_entity(q, "planned"), _line(f"{q} planned", PLANNED_RGB, 3.0)),
            (
                joint_entity(q),
                rr.SeriesLines(
                    names=[f"{q} setpoint", f"{q} measured"],
                    colors=[SETPOINT_RGB, MEASURED_RGB],
                    widths=[1.5, 1.5],
                ),
            ),
        ]
    lim = limits
    out += [
        ("cycle/pivot_error_mm", _line("pivot error", PIVOT_RGBA[:3], 2.0)),
        (
            "cycle/pivot_error_mm/limits",
            rr.SeriesLines(
                names=[
                    f"hard limit {lim.pivot_error_hard_mm:g} mm",
                    f"warning {lim.pivot_error_warning_mm:g} mm",
                ],
                colors=[LIMIT_RGB, WARNING_RGB],
            ),
        ),
        (
            "cycle/clearance_mm/limits",
            rr.SeriesLines(
                names=[
                    f"hard limit {lim.organ_clearance_hard_mm:g} mm",
                    f"warning {lim.organ_clearance_warning_mm:g} mm",
                ],
                colors=[LIMIT_RGB, WARNING_RGB],
            ),
        ),
        (
            "cycle/clearance_mm/monitor",
            rr.SeriesPoints(names=["monitor (in band)"], colors=[(0, 0, 0)], marker_sizes=[2.0]),
        ),
        (CYCLE_ENTITY, rr.LineStrips3D.from_fields(radii=2.0, colors=FORCEPS_RGBA)),
        ("patient/forceps/tip", rr.Points3D.from_fields(radii=4.0, colors=TIP_RGBA)),
        ("patient/tip_trail", rr.Points3D.from_fields(radii=1.0, colors=TRAIL_RGBA)),
        ("patient/pivot_error", rr.LineStrips3D.from_fields(radii=1.5, colors=PIVOT_RGBA)),
        ("patient/arm/links", rr.LineStrips3D.from_fields(radii=12.0, colors=ARM_RGBA)),
        ("patient/arm/joints", rr.Points3D.from_fields(radii=20.0, colors=ARM_JOINT_RGBA)),
        ("joint_space/measured", rr.Points3D.from_fields(radii=0.012, colors=TIP_RGBA)),
        ("joint_space/trail", rr.Points3D.from_fields(radii=0.003, colors=TRAIL_RGBA)),
    ]
    return out


def arm_drawing(kin: ArmLike) -> list[Drawn]:
    """The arm's column (drawn only) and the q1-q3 joint-limit box in joint space."""
    out: list[Drawn] = [
        ("patient/arm/column", rr.LineStrips3D([base_column_mm(kin)], radii=30.0, colors=ARM_RGBA))
    ]
    q_min, q_max = joint_limits(kin)
    if np.all(np.isfinite(q_min[:3])) and np.all(np.isfinite(q_max[:3])):
        out.append(
            (
                "joint_space/limits",
                rr.Boxes3D(
                    mins=[q_min[:3]],
                    sizes=[q_max[:3] - q_min[:3]],
                    colors=LIMIT_RGB,
                    radii=0.004,
                    fill_mode="MajorWireframe",
                    labels=["joint limits q1-q3"],
                ),
            )
        )
    return out


def joint_limits(kin: ArmLike) -> tuple[FloatArray, FloatArray]:
    """(q_min, q_max) (5,) rad of the arm, NaN where it does not say."""
    q_min = np.asarray(getattr(kin, "q_min_rad", np.full(5, np.nan)), dtype=np.float64)
    q_max = np.asarray(getattr(kin, "q_max_rad", np.full(5, np.nan)), dtype=np.float64)
    return q_min.reshape(5), q_max.reshape(5)


def scene_drawing(scene: Any) -> list[Drawn]:
    """The scene in the patient frame (mm): the cavity wall as a wireframe, organs as meshes,
    the port. ``scene``: ``primitives`` of ellipsoids (``name``, ``kind``, ``center_mm``,
    ``radii_mm``) or ``surfaces`` (``name``, ``kind``, ``vertices_mm`` (V, 3), ``faces``
    (F, 3)); and ``port_mm`` (3,). Raises ``TypeError`` for anything else."""
    out: list[Drawn] = []
    primitives = getattr(scene, "primitives", None)
    surfaces = getattr(scene, "surfaces", None)
    if primitives is not None:
        for i, p in enumerate(primitives):
            path = f"patient/scene/{safe_name(str(getattr(p, 'name', f'surface_{i}')))}"
            if getattr(p, "kind", "") == "cavity":
                rings = [r.astype(np.float32) for r in ellipsoid_wireframe(p.center_mm, p.radii_mm)]
                out.append((path, rr.LineStrips3D(rings, radii=0.6, colors=CAVITY_RGBA)))
                continue
            verts, tri, normals = ellipsoid_mesh(p.center_mm, p.radii_mm)
            out.append(
                (
                    path,
                    rr.Mesh3D(
                        vertex_positions=verts,
                        triangle_indices=tri,
                        vertex_normals=normals,
                        albedo_factor=ORGAN_RGBA,
                    ),
                )
            )
    elif surfaces is not None:
        for i, s in enumerate(surfaces):
            path = f"patient/scene/{safe_name(str(getattr(s, 'name', f'surface_{i}')))}"
            verts = np.asarray(s.vertices_mm, dtype=np.float64)
            faces = np.asarray(s.faces, dtype=np.int_)
            if getattr(s, "kind", "") == "cavity":  # every mesh edge once
                pairs = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
                edges = np.unique(np.sort(pairs, axis=1), axis=0)
                segs = verts[edges].astype(np.float32)
                out.append((path, rr.LineStrips3D(segs, radii=0.3, colors=CAVITY_RGBA)))
                continue
            out.append(
                (
                    path,
                    rr.Mesh3D(
                        vertex_positions=verts, triangle_indices=faces, albedo_factor=ORGAN_RGBA
                    ),
                )
            )
    else:
        raise TypeError(f"scene {type(scene).__name__} has neither primitives nor surfaces to draw")
    port = np.asarray(scene.port_mm, dtype=np.float64).reshape(1, 3)
    out.append(
        (
            "patient/scene/port",
            rr.Points3D(port, radii=5.0, colors=(255, 255, 255), labels=["port"]),
        )
    )
    return out


def boundary_drawing(mesh: BoundaryMesh) -> list[Drawn]:
    """``dQ_a`` in joint space (q1..q3 rad): its mesh and its points, coloured by surface."""
    q = np.asarray(mesh.q_rad, dtype=np.float64)
    prim = np.asarray(mesh.primitive, dtype=np.int_)
    colors = SURFACE_PALETTE[prim % len(SURFACE_PALETTE)]
    return [
        (
            "joint_space/boundary",
            rr.Mesh3D(
                vertex_positions=q,
                triangle_indices=np.asarray(mesh.triangles, dtype=np.int_),
                vertex_colors=colors,
            ),
        ),
        ("joint_space/boundary/points", rr.Points3D(q, radii=0.004, colors=colors, class_ids=prim)),
    ]


def roadmap_drawing(
    nodes: ArrayLike, edges: ArrayLike, space: Literal["joint", "position"]
) -> list[Drawn]:
    """A roadmap's edges as segments and its nodes: ``nodes`` (n, 3) q1..q3 rad
    (``space="joint"``) or tip positions mm (``"position"``), ``edges`` (E, 2) indices."""
    if space not in ("joint", "position"):
        raise ValueError(f"roadmap space {space!r}: expected 'joint' or 'position'")
    seg = segments(nodes, edges)
    root = "joint_space" if space == "joint" else "patient"
    radius = 0.001 if space == "joint" else 0.3
    return [
        (
            f"{root}/roadmap",
            rr.LineStrips3D(seg.astype(np.float32), radii=radius, colors=ROADMAP_RGBA),
        ),
        (
            f"{root}/roadmap/nodes",
            rr.Points3D(np.asarray(nodes, dtype=np.float64), radii=2.5 * radius),
        ),
    ]


def plan_drawing(plan: PlanResult) -> list[Drawn]:
    """A plan in both spaces: its status; the tip and wrist paths (mm) with the start and
    goal; the q1..q3 path (rad) with its Dijkstra nodes and spline knots. A plan without a
    path draws only its status."""
    level = rr.TextLogLevel.INFO if plan.ok else rr.TextLogLevel.WARN
    out: list[Drawn] = [
        (
            "plan/status",
            rr.TextLog(f"{plan.planner} planner: {plan.status.name}: {plan.reason}", level=level),
        )
    ]
    if plan.q_rad.shape[0] == 0:
        return out
    tip = np.asarray(plan.tip_mm, dtype=np.float64)
    out += [
        ("patient/plan/tip_path", rr.LineStrips3D([tip], radii=1.0, colors=TIP_RGBA)),
        ("patient/plan/wrist_path", rr.LineStrips3D([plan.wrist_mm], radii=1.0, colors=WRIST_RGBA)),
        ("patient/plan/start", rr.Points3D(tip[:1], radii=4.0, colors=START_RGB, labels=["start"])),
        ("patient/plan/goal", rr.Points3D(tip[-1:], radii=4.0, colors=GOAL_RGB, labels=["goal"])),
        (
            "joint_space/plan/path",
            rr.LineStrips3D([plan.q_rad[:, :3]], radii=0.003, colors=TIP_RGBA),
        ),
    ]
    if plan.nodes_q_rad.shape[0]:
        out.append(
            (
                "joint_space/plan/nodes",
                rr.Points3D(plan.nodes_q_rad, radii=0.008, colors=(255, 255, 0)),
            )
        )
    if plan.knots_q_rad.shape[0]:
        out.append(
            (
                "joint_space/plan/knots",
                rr.Points3D(plan.knots_q_rad, radii=0.006, colors=(255, 0, 255)),
            )
        )
    return out


def segments(nodes: ArrayLike, edges: ArrayLike) -> FloatArray:
    """Edges (E, 2) of nodes (n, 3) as line segments (E, 2, 3)."""
    p = np.asarray(nodes, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int_)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"roadmap nodes shape {p.shape}: expected (n, 3)")
    if e.size == 0:
        return np.zeros((0, 2, 3))
    if e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"roadmap edges shape {e.shape}: expected (E, 2)")
    if e.min() < 0 or e.max() >= p.shape[0]:
        raise ValueError(f"roadmap edge index outside [0, {p.shape[0] - 1}]")
    return p[e]
