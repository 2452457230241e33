"""Compatibility: the mesh scenes now live in the :mod:`planning.mesh` package."""

from __future__ import annotations

from planning.mesh import (
    MESH_SUFFIXES,
    UNIT_SCALE_MM,
    MeshManifest,
    MeshScene,
    MeshSceneError,
    MeshSurfaceEntry,
    SurfaceMesh,
    analytic_to_meshes,
    check_surface,
    closest_on_triangles,
    load_mesh_scene,
    load_scene,
    mesh_scene_from_analytic,
    write_scene_meshes,
)

__all__ = [
    "MESH_SUFFIXES",
    "UNIT_SCALE_MM",
    "MeshManifest",
    "MeshScene",
    "MeshSceneError",
    "MeshSurfaceEntry",
    "SurfaceMesh",
    "analytic_to_meshes",
    "check_surface",
    "closest_on_triangles",
    "load_mesh_scene",
    "load_scene",
    "mesh_scene_from_analytic",
    "write_scene_meshes",
]
