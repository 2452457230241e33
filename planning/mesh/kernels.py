"""Mesh scenes: distance kernels (closest points on triangles, point-segment distance,
segmented minima) shared by the ray casting, the offset and the clearance."""

from __future__ import annotations

import numpy as np

from planning.mesh.validation import FloatArray, IntArray


# --------------------------------------------------------------------------- geometry helpers
def _unit(x: FloatArray) -> tuple[FloatArray, FloatArray]:
    n = np.linalg.norm(x, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = x / n[..., None]
    return np.where(n[..., None] > 0.0, u, 0.0), n


def _angle(u: FloatArray, w: FloatArray) -> FloatArray:
    """Angle between unit vectors (..., 3), accurate near 0."""
    return np.asarray(
        np.arctan2(np.linalg.norm(np.cross(u, w), axis=-1), np.einsum("...i,...i->...", u, w))
    )


def closest_on_triangles(
    x: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray
) -> tuple[FloatArray, IntArray]:
    """Closest point on triangles (a, b, c) to points x, all (N, 3) -> (N, 3), region (N,).

    Region: 0, 1, 2 = vertex a, b, c; 3, 4, 5 = edge ab, bc, ca; 6 = face interior
    (Ericson, "Real-Time Collision Detection", 5.1.5).
    """
    ab, ac, ap = b - a, c - a, x - a
    d1, d2 = np.einsum("ni,ni->n", ab, ap), np.einsum("ni,ni->n", ac, ap)
    bp = x - b
    d3, d4 = np.einsum("ni,ni->n", ab, bp), np.einsum("ni,ni->n", ac, bp)
    cp = x - c
    d5, d6 = np.einsum("ni,ni->n", ab, cp), np.einsum("ni,ni->n", ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(invalid="ignore", divide="ignore"):
        s = 1.0 / (va + vb + vc)
        q = a + ab * (vb * s)[:, None] + ac * (vc * s)[:, None]
        region = np.full(x.shape[0], 6, dtype=np.int_)
        cond_bc = (va <= 0.0) & (d4 - d3 >= 0.0) & (d5 - d6 >= 0.0)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        q = np.where(cond_bc[:, None], b + (c - b) * w_bc[:, None], q)
        region[cond_bc] = 4
        cond_ac = (vb <= 0.0) & (d2 >= 0.0) & (d6 <= 0.0)
        w_ac = d2 / (d2 - d6)
        q = np.where(cond_ac[:, None], a + ac * w_ac[:, None], q)
        region[cond_ac] = 5
        cond_c = (d6 >= 0.0) & (d5 <= d6)
        q = np.where(cond_c[:, None], c, q)
        region[cond_c] = 2
        cond_ab = (vc <= 0.0) & (d1 >= 0.0) & (d3 <= 0.0)
        v_ab = d1 / (d1 - d3)
        q = np.where(cond_ab[:, None], a + ab * v_ab[:, None], q)
        region[cond_ab] = 3
        cond_b = (d3 >= 0.0) & (d4 <= d3)
        q = np.where(cond_b[:, None], b, q)
        region[cond_b] = 1
        cond_a = (d1 <= 0.0) & (d2 <= 0.0)
        q = np.where(cond_a[:, None], a, q)
        region[cond_a] = 0
    return np.asarray(q), region


def _segment_distance(x: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance from points x to segments a-b, all (N, 3) -> (N,)."""
    ab = b - a
    t = np.clip(
        np.einsum("ni,ni->n", x - a, ab) / np.maximum(np.einsum("ni,ni->n", ab, ab), 1e-300),
        0.0,
        1.0,
    )
    return np.asarray(np.linalg.norm(a + t[:, None] * ab - x, axis=1))


def _segmented_min(index: IntArray, values: FloatArray, n: int) -> FloatArray:
    out = np.full(n, np.inf)
    np.minimum.at(out, index, values)
    return out
