"""Mesh scenes: surface meshes and their validation (watertight, manifold, wound, outward),
units, and the error type. See :mod:`planning.mesh` for what is computed and how exactly."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from planning.scene import (
    Forbidden,
    SceneError,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]
BoolArray = NDArray[np.bool_]

SurfaceKind = Literal["cavity", "organ"]
Units = Literal["mm", "cm", "m"]

UNIT_SCALE_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
UNIT_NAMES = {"mm": "millimetres", "cm": "centimetres", "m": "metres"}
#: Largest cavity extent accepted, mm; outside it the units are almost surely wrong.
PLAUSIBLE_CAVITY_EXTENT_MM = (20.0, 2000.0)
#: A body cavity's usual largest extent, mm; used to suggest the right units.
TYPICAL_CAVITY_EXTENT_MM = (50.0, 1000.0)
MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off")


class MeshSceneError(SceneError):
    """A mesh scene could not be built; the message names the file or surface and the cause."""


# --------------------------------------------------------------------------- surfaces
@dataclass(frozen=True, eq=False)
class SurfaceMesh:
    """One closed surface of a scene.

    ``vertices_mm``: (V, 3) float, mm, patient frame. ``faces``: (F, 3) vertex indices,
    counter-clockwise seen from outside (outward normals). ``kind``: ``"cavity"`` (outside
    forbidden) or ``"organ"`` (inside forbidden). ``source`` names the file for messages.
    """

    name: str
    kind: SurfaceKind
    vertices_mm: FloatArray
    faces: IntArray
    source: str = "<memory>"

    @property
    def forbidden(self) -> Forbidden:
        """Which side the tool must not enter."""
        return "outside" if self.kind == "cavity" else "inside"

    @property
    def label(self) -> str:
        """``source: surface 'name'``, for messages."""
        return f"{self.source}: surface {self.name!r}"

    @classmethod
    def from_trimesh(
        cls, name: str, kind: SurfaceKind, mesh: Any, source: str = "<memory>", scale: float = 1.0
    ) -> SurfaceMesh:
        """From a ``trimesh.Trimesh`` whose coordinates times ``scale`` are mm."""
        v = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3) * scale
        f = np.asarray(mesh.faces, dtype=np.int_).reshape(-1, 3)
        return cls(name, kind, v, f, source)

    def to_trimesh(self) -> Any:
        """As a ``trimesh.Trimesh`` (mm), without reprocessing."""
        return trimesh.Trimesh(self.vertices_mm, self.faces, process=False)

    @property
    def volume_mm3(self) -> float:
        """Signed enclosed volume (divergence theorem), mm^3; positive for outward normals."""
        t = self.vertices_mm[self.faces]
        return float(np.einsum("ni,ni->", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0)


def _edge_keys(faces: IntArray, n_vertices: int) -> tuple[IntArray, IntArray]:
    """Directed edge keys ``i * V + j`` (3F,) in face order (v0v1, v1v2, v2v0), undirected keys."""
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    directed = e[:, 0] * n_vertices + e[:, 1]
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    return directed, lo * n_vertices + hi


def check_surface(s: SurfaceMesh) -> SurfaceMesh:
    """Validate one surface; return it with unreferenced vertices dropped and vertices where
    separate pieces touch duplicated (so each piece is a manifold of its own).

    Raises :class:`MeshSceneError` for: no triangles; non-finite or out-of-range data;
    holes (edges with one triangle) or non-manifold edges (more than two); inconsistent
    winding; zero or negative volume (inside-out); a cavity made of several pieces.
    """
    v = np.asarray(s.vertices_mm, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(s.faces, dtype=np.int_).reshape(-1, 3)
    if f.shape[0] == 0 or v.shape[0] == 0:
        raise MeshSceneError(f"{s.label}: empty mesh (no triangles)")
    if not np.all(np.isfinite(v)):
        raise MeshSceneError(f"{s.label}: vertex coordinates must be finite")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise MeshSceneError(f"{s.label}: face indices out of range")
    used, f = np.unique(f, return_inverse=True)
    f = f.reshape(-1, 3)
    v = v[used]
    nv = v.shape[0]
    if np.any((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])):
        raise MeshSceneError(f"{s.label}: triangles with a repeated vertex; clean the mesh")
    n_comp, labels = _face_components(f, nv)
    if n_comp > 1:  # pieces touching at a vertex get their own copies of it
        key = labels[:, None].astype(np.int64) * nv + f
        uniq, inv = np.unique(key, return_inverse=True)
        v, f = v[uniq % nv], np.asarray(inv.reshape(f.shape), dtype=np.int_)
        nv = v.shape[0]
    directed, undirected = _edge_keys(f, nv)
    _, counts = np.unique(undirected, return_counts=True)
    holes, nonmanifold = int(np.sum(counts == 1)), int(np.sum(counts > 2))
    if holes or nonmanifold:
        parts = []
        if holes:
            parts.append(f"{holes} boundary edges (holes)")
        if nonmanifold:
            parts.append(f"{nonmanifold} non-manifold edges (shared by more than two triangles)")
        raise MeshSceneError(
            f"{s.label}: not watertight / not manifold: {' and '.join(parts)}; "
            "a closed surface is required"
        )
    _, dcounts = np.unique(directed, return_counts=True)
    flipped = int(np.sum(dcounts > 1))
    if flipped:
        raise MeshSceneError(
            f"{s.label}: inconsistent winding: {flipped} edges run the same way in both of "
            "their triangles (normals flip there); re-orient the faces "
            "(e.g. trimesh.repair.fix_winding)"
        )
    out = SurfaceMesh(s.name, s.kind, v, f, s.source)
    vol = out.volume_mm3
    if not vol > 0.0:
        raise MeshSceneError(
            f"{s.label}: {'zero' if vol == 0.0 else 'negative'} volume ({vol:.4g} mm^3): "
            "the faces are wound inward (inside-out); invert the mesh "
            "(e.g. trimesh.Trimesh.invert)"
        )
    if s.kind == "cavity" and n_comp > 1:
        raise MeshSceneError(
            f"{s.label}: the cavity wall has {n_comp} separate closed pieces; one is "
            "expected (put organs in their own surfaces)"
        )
    return out


def _face_components(faces: IntArray, n_vertices: int) -> tuple[int, IntArray]:
    """Components of triangles joined across shared edges: count and label per face (F,).

    Surfaces that only touch at a vertex are separate components.
    """
    _, und = _edge_keys(faces, n_vertices)
    order = np.argsort(und, kind="stable")
    same = und[order][1:] == und[order][:-1]
    fa, fb = order[:-1][same] // 3, order[1:][same] // 3
    nf = faces.shape[0]
    g = coo_matrix((np.ones(fa.size), (fa, fb)), shape=(nf, nf))
    n, labels = connected_components(g, directed=False)
    return int(n), np.asarray(labels, dtype=np.int_)
