"""Path metrics of the paper's evaluation (Sec. "Evaluation of the proposed method").

* ``psi(x) = -arctan(sqrt((x - p_x)^2 + (y - p_y)^2) / (z - p_z))`` (Eq. ang): the angle
  between the forceps and the vertical, in [0, pi/2) for tips below the port;
* ``psi_ave = (1/s_C) int psi ds`` and ``psi_max = max psi`` over tip arc length;
* ``psi'_RMS = sqrt((1/s_C) int (dpsi/ds)^2 ds)`` and ``max |dpsi/ds|`` (Table 1, third
  column, deg/mm);
* the range of motion of each of the five joints, and the minimum clearance of tip and
  shaft to every organ (and of the tip to the cavity wall);
* ``retraction_mm`` (issue 11 §2): how far the tip rises above the shallower endpoint
  (``max z - max(z_start, z_goal)``, patient frame z up, 0 if it never does). A path that
  pulls the forceps back toward the port to pivot there lowers psi; a surgeon asks how much.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from planning.scene import Scene

FloatArray = NDArray[np.float64]


def psi_rad(tip_mm: FloatArray, port_mm: FloatArray) -> FloatArray:
    """Paper Eq. ang for tips (N, 3) mm below the port, (N,) rad."""
    v = np.atleast_2d(tip_mm) - port_mm
    return np.asarray(np.arctan2(np.hypot(v[:, 0], v[:, 1]), -v[:, 2]))


@dataclass(frozen=True)
class PathMetrics:
    """Evaluation of one path; angles in degrees (an edge where people read them)."""

    psi_ave_deg: float
    psi_max_deg: float
    psi_rate_max_deg_per_mm: float
    psi_rate_rms_deg_per_mm: float
    joint_range_deg: list[float]
    min_clearance_mm: dict[str, float]
    tip_path_length_mm: float
    retraction_mm: float

    def as_dict(self) -> dict[str, object]:
        """Plain data for JSON."""
        return asdict(self)


def resample_by_arc_length(points: FloatArray, step_mm: float) -> tuple[FloatArray, FloatArray]:
    """Resample a polyline (N, 3) at uniform arc length; returns points and their ``s``."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    n = max(int(np.ceil(total / step_mm)), 1)
    su = np.linspace(0.0, total, n + 1)
    out = np.column_stack([np.interp(su, s, points[:, i]) for i in range(points.shape[1])])
    return out, su


def retraction_mm(tip_mm_patient: FloatArray) -> float:
    """How far the tip rises above the shallower endpoint, mm (>= 0), tips (N, 3) in order."""
    z = np.atleast_2d(np.asarray(tip_mm_patient, dtype=np.float64))[:, 2]
    return float(max(0.0, float(np.max(z)) - max(float(z[0]), float(z[-1]))))


def distance_to_polyline(point: FloatArray, polyline: FloatArray) -> float:
    """Distance from ``point`` (d,) to the polyline through the rows of ``polyline`` (N, d),
    N >= 2, in their units (rad for joint paths): the nearest point of its segments."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    w = np.clip(
        np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30),
        0,
        1,
    )
    return float(np.min(np.linalg.norm(a + w[:, None] * ab - point, axis=1)))


def path_metrics(
    scene: Scene, q5d_rad: FloatArray, tip_mm: FloatArray, step_mm: float = 0.5
) -> PathMetrics:
    """Metrics of a dense path: ``q5d_rad`` (N, 5) and its tips (N, 3) mm.

    ``psi`` and its arc-length derivative are evaluated on the tip path resampled every
    ``step_mm``; the derivative is a central difference of ``psi`` over that grid.
    """
    tips_u, s = resample_by_arc_length(np.asarray(tip_mm), step_mm)
    psi = np.degrees(psi_rad(tips_u, scene.port_mm))
    total = float(s[-1])
    if total > 0 and psi.size > 2:
        ave = float(np.trapezoid(psi, s) / total)
        rate = np.gradient(psi, s)
        rms = float(np.sqrt(np.trapezoid(rate**2, s) / total))
        rate_max = float(np.max(np.abs(rate)))
    else:
        ave, rms, rate_max = float(psi[0]), 0.0, 0.0
    q = np.degrees(np.asarray(q5d_rad))
    clear = {k: v[0] for k, v in scene.min_clearance_mm(tip_mm).items()}
    return PathMetrics(
        psi_ave_deg=ave,
        psi_max_deg=float(np.max(psi)),
        psi_rate_max_deg_per_mm=rate_max,
        psi_rate_rms_deg_per_mm=rms,
        joint_range_deg=[float(v) for v in np.ptp(q, axis=0)],
        min_clearance_mm=clear,
        tip_path_length_mm=total,
        retraction_mm=retraction_mm(tip_mm),
    )
