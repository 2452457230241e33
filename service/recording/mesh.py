"""Triangle meshes and wireframes of the scene's ellipsoids, for drawing (patient frame, mm).

Pure geometry: no rerun, no I/O. The icosphere is the unit sphere refined by edge midpoints;
an ellipsoid mesh scales it; a wireframe is a set of latitude and longitude rings, which
leaves the inside of a cavity visible (a translucent mesh hides the tip path in the web
viewer's renderer).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]

__all__ = ["ellipsoid_mesh", "ellipsoid_wireframe", "icosphere"]

_ICOSAHEDRON_FACES = (
    (0, 11, 5),
    (0, 5, 1),
    (0, 1, 7),
    (0, 7, 10),
    (0, 10, 11),
    (1, 5, 9),
    (5, 11, 4),
    (11, 10, 2),
    (10, 7, 6),
    (7, 1, 8),
    (3, 9, 4),
    (3, 4, 2),
    (3, 2, 6),
    (3, 6, 8),
    (3, 8, 9),
    (4, 9, 5),
    (2, 4, 11),
    (6, 2, 10),
    (8, 6, 7),
    (9, 8, 1),
)


def icosphere(subdivisions: int = 3) -> tuple[FloatArray, IntArray]:
    """A unit icosphere: vertices (10 * 4**n + 2, 3) on the unit sphere and triangles
    (20 * 4**n, 3), counter-clockwise seen from outside (outward normals).
    """
    if not 0 <= subdivisions <= 7:
        raise ValueError(f"icosphere subdivisions = {subdivisions} outside [0, 7]")
    phi = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            (-1, phi, 0),
            (1, phi, 0),
            (-1, -phi, 0),
            (1, -phi, 0),
            (0, -1, phi),
            (0, 1, phi),
            (0, -1, -phi),
            (0, 1, -phi),
            (phi, 0, -1),
            (phi, 0, 1),
            (-phi, 0, -1),
            (-phi, 0, 1),
        ],
        dtype=np.float64,
    )
    f = np.array(_ICOSAHEDRON_FACES, dtype=np.int_)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        # one midpoint per undirected edge: edges (3F, 2) sorted -> unique ids
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e_sorted = np.sort(e, axis=1)
        uniq, inverse = np.unique(e_sorted, axis=0, return_inverse=True)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inverse.reshape(3, -1).T + v.shape[0]  # (F, 3): midpoints of edges 01, 12, 20
        v = np.concatenate([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        f = np.concatenate(
            [
                np.stack([a, m01, m20], axis=1),
                np.stack([b, m12, m01], axis=1),
                np.stack([c, m20, m12], axis=1),
                np.stack([m01, m12, m20], axis=1),
            ]
        )
    return v, f


def ellipsoid_mesh(
    center_mm: ArrayLike, radii_mm: ArrayLike, subdivisions: int = 3
) -> tuple[FloatArray, IntArray, FloatArray]:
    """Triangle mesh of an axis-aligned ellipsoid: vertices (V, 3) mm, triangles (T, 3),
    unit outward vertex normals (V, 3) (``(x - c) / r**2``, normalised). Patient frame.
    """
    c = np.asarray(center_mm, dtype=np.float64).reshape(3)
    r = np.asarray(radii_mm, dtype=np.float64).reshape(3)
    unit, tri = icosphere(subdivisions)
    verts = c + unit * r
    n = unit / r
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return verts, tri, n


def ellipsoid_wireframe(
    center_mm: ArrayLike,
    radii_mm: ArrayLike,
    *,
    n_latitudes: int = 9,
    n_longitudes: int = 12,
    samples: int = 64,
) -> list[FloatArray]:
    """Latitude and longitude rings of an axis-aligned ellipsoid, mm, patient frame.

    ``n_latitudes`` closed rings at polar angles evenly spaced strictly between the poles
    (z = const), ``n_longitudes`` meridians pole to pole (half rings), each ``samples`` + 1
    points (closed rings repeat their first point). Every point satisfies
    ``sum(((x - c) / r)**2) = 1``.
    """
    if n_latitudes < 1 or n_longitudes < 1 or samples < 3:
        raise ValueError(
            f"wireframe n_latitudes = {n_latitudes}, n_longitudes = {n_longitudes} must be "
            f">= 1 and samples = {samples} >= 3"
        )
    c = np.asarray(center_mm, dtype=np.float64).reshape(3)
    r = np.asarray(radii_mm, dtype=np.float64).reshape(3)
    rings: list[FloatArray] = []
    phi = np.linspace(0.0, 2.0 * np.pi, samples + 1)
    for theta in np.linspace(0.0, np.pi, n_latitudes + 2)[1:-1]:
        unit = np.stack(
            [
                np.sin(theta) * np.cos(phi),
                np.sin(theta) * np.sin(phi),
                np.full_like(phi, np.cos(theta)),
            ],
            axis=1,
        )
        rings.append(c + unit * r)
    theta = np.linspace(0.0, np.pi, samples + 1)
    for lon in np.linspace(0.0, 2.0 * np.pi, n_longitudes, endpoint=False):
        unit = np.stack(
            [np.sin(theta) * np.cos(lon), np.sin(theta) * np.sin(lon), np.cos(theta)], axis=1
        )
        rings.append(c + unit * r)
    return rings
