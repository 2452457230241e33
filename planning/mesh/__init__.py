"""Scenes from closed triangle meshes: ray-cast ``r(theta, phi)``, exact margins, clearance.

Frames and units: patient frame, mm, z up, as in :mod:`planning.scene`. A mesh scene has one
cavity wall (a closed surface whose *outside* is forbidden) and zero or more organs (closed
surfaces whose *inside* is forbidden). Every surface must be watertight, edge-manifold,
consistently wound and outward facing (positive volume).

What is computed, and how exact it is (all with respect to the meshes, which approximate the
anatomy with their own chord error):

* ``r(e)`` for ``margin_mm == 0`` (:meth:`MeshScene.radial_distance_mm`): exact ray casting
  from the port. All rays share one origin, so a triangle ``(a, b, c)`` (relative to the
  port) is hit by direction ``d`` iff ``d . (b x c)``, ``d . (c x a)``, ``d . (a x b)`` all
  have the sign of ``det = a . (b x c)``, at ``t = det / (sum of the three)``. The edge
  products are computed once per triangle; the neighbour across an edge computes the exact
  negation (IEEE products commute), and the tests are inclusive, so no ray slips through a
  shared edge or vertex. Candidate triangles come from spherical caps bounding each
  triangle's directions, listed per cell of a cube map of directions (O(1) per ray).
  Organs: the first crossing (0 if the port were inside one). Cavity: the first crossing
  that leaves the cavity; if the port lies outside the cavity mesh (allowed by
  ``port_tolerance_mm``, e.g. a port on a curved wall with an inscribed mesh), entry
  crossings within that tolerance of the port are the shaft passing through the wall and
  are skipped.
* ``r(e)`` of :meth:`MeshScene.inflated` (``margin_mm = m > 0``): exact ray casting against
  the Minkowski offset. A surface grown by ``m`` is the union over triangles of
  ``T + ball(m)``, which is covered exactly by convex pieces: a ball at every vertex, a
  finite cylinder around every edge and a prism ``T x [-m, m] n`` per face. Each piece
  gives one interval along a ray; their union per ray is the exact set of ray points within
  ``m`` of the surface. Organs: ``r`` is where the ray first comes within ``m`` of the organ,
  so ``depth < r`` iff the whole shaft keeps Euclidean clearance ``>= m`` (exact). Cavity:
  the ray leaves the shell component around the port (the wall the shaft passes through,
  the analogue of the analytic scene's shrunk ellipsoid) and ``r`` is where it next comes
  within ``m`` of the wall. Margins add: ``inflated(a).inflated(b) == inflated(a + b)``.
* Clearance (:meth:`MeshScene.clearance_mm`): exact Euclidean distance from python-fcl BVH
  queries (a point, or a zero-radius capsule for the shaft), signed by the angle-weighted
  pseudo-normal of the closest feature (Baerentzen and Aanaes 2005; exact for closed
  manifold meshes). Organs: minimum over the shaft segment port -> tip. When the shaft
  reaches into an organ the value is negative: minus the deepest penetration, from 16
  samples of the part of the shaft beyond the organ's first hit refined by golden-section
  search around the deepest (exact for convex organs, else a lower bound on the depth).
  Cavity: the tip only. Inflated scenes report base clearance minus
  the margin (exact for Minkowski offsets).

Not checked: self-intersections inside one surface and overlaps between organs (their union
is forbidden, which is what the planners need).

Modules: :mod:`~planning.mesh.validation` (surface meshes and their checks),
:mod:`~planning.mesh.kernels` (distance kernels), :mod:`~planning.mesh.directions` (the
direction index), :mod:`~planning.mesh.raycast` (ray casting against one surface),
:mod:`~planning.mesh.offset` (the Minkowski offset), :mod:`~planning.mesh.scene`
(:class:`MeshScene`) and :mod:`~planning.mesh.io` (files, and :func:`load_scene` for any
scene). :mod:`planning.scene` (the analytic scenes and the ``Scene`` protocol) imports none
of them.
"""

from __future__ import annotations

from planning.mesh.io import (
    MeshManifest,
    MeshSurfaceEntry,
    analytic_to_meshes,
    load_mesh_scene,
    load_scene,
    mesh_scene_from_analytic,
    write_scene_meshes,
)
from planning.mesh.kernels import closest_on_triangles
from planning.mesh.scene import MeshScene
from planning.mesh.validation import (
    MESH_SUFFIXES,
    UNIT_SCALE_MM,
    MeshSceneError,
    SurfaceMesh,
    check_surface,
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
