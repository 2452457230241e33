"""The arm as the recording draws it: links, wrist, forceps axis and pivot error from measured
joints, batched (patient frame, mm). Pure: a function of the kinematics and the joints.

It runs in the service process, on the telemetry the control process hands over; the
control process never computes anything for drawing.

The chain (``planning.kinematics``): the shoulder ``s`` (q1 and q2 axes), the elbow ``j3 = s +
l2 (cos q2 u(a1) + sin q2 z)`` with ``a1 = yaw_base + q1``, the forearm end ``f = j3 + (l3 + dx)
u(a)`` with ``a = a1 + q3``, the wrist ``j5 = f - dz z``, and the forceps from ``j5`` along
``d(q)`` to the tip ``j5 + L d``. The axis point nearest the port is ``j5 + ((p - j5) . d) d``;
its distance from the port is the pivot error.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["ArmLike", "ArmPoses", "arm_poses", "base_column_mm"]


class ArmLike(Protocol):
    """The fields of :class:`planning.kinematics.SaroaKinematics` the drawing reads."""

    l2_mm: float
    r2_mm: float
    dz_mm: float
    forceps_mm: float
    port_mm: FloatArray
    shoulder_mm: FloatArray
    base_yaw_rad: float

    def forceps_direction(self, q5d_rad: FloatArray) -> FloatArray: ...


@dataclass(frozen=True)
class ArmPoses:
    """The arm at N configurations, patient frame, mm.

    ``links_mm`` (N, 4, 3): shoulder, elbow, forearm end, wrist (one polyline per row).
    ``wrist_mm``, ``tip_mm``, ``axis_point_mm`` (N, 3): the wrist ``j5``, the tip, and the
    point of the forceps axis nearest the port. ``direction`` (N, 3) unit forceps axis.
    ``pivot_error_mm`` (N,): the port's distance from the forceps axis (line).
    Rows whose joints are not finite are NaN throughout.
    """

    links_mm: FloatArray
    wrist_mm: FloatArray
    tip_mm: FloatArray
    axis_point_mm: FloatArray
    direction: FloatArray
    pivot_error_mm: FloatArray

    def __len__(self) -> int:
        return int(self.tip_mm.shape[0])

    @property
    def forceps_mm(self) -> FloatArray:
        """(N, 3, 3): wrist -> axis point nearest the port -> tip, one polyline per row
        (collinear: the forceps is straight; the middle point shows where it passes the port).
        """
        return np.stack([self.wrist_mm, self.axis_point_mm, self.tip_mm], axis=1)


def arm_poses(kin: ArmLike, q5d_rad: ArrayLike) -> ArmPoses:
    """Forward kinematics of the whole chain for joints (N, 5) rad (a (5,) row is one)."""
    q = np.atleast_2d(np.asarray(q5d_rad, dtype=np.float64))
    if q.ndim != 2 or q.shape[1] != 5:
        raise ValueError(f"joints shape {np.shape(q5d_rad)}: expected (N, 5) rad")
    n = q.shape[0]
    a1 = kin.base_yaw_rad + q[:, 0]
    a = a1 + q[:, 2]
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    s = np.broadcast_to(np.asarray(kin.shoulder_mm, dtype=np.float64), (n, 3))
    elbow = s + kin.l2_mm * np.stack([c2 * np.cos(a1), c2 * np.sin(a1), s2], axis=1)
    forearm = elbow + kin.r2_mm * np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)
    wrist = forearm - np.array([0.0, 0.0, kin.dz_mm])
    d = np.asarray(kin.forceps_direction(q), dtype=np.float64).reshape(n, 3)
    tip = wrist + kin.forceps_mm * d
    port = np.asarray(kin.port_mm, dtype=np.float64).reshape(1, 3)
    along = np.einsum("ni,ni->n", port - wrist, d)
    axis_point = wrist + along[:, None] * d
    pivot = np.linalg.norm(port - axis_point, axis=1)
    links = np.stack([s, elbow, forearm, wrist], axis=1)
    return ArmPoses(links, wrist, tip, axis_point, d, pivot)


def base_column_mm(kin: ArmLike, floor_below_mm: float = 700.0) -> FloatArray:
    """(2, 3): the arm's column from the shoulder straight down ``floor_below_mm`` (drawn
    only: the paper gives no base geometry)."""
    s = np.asarray(kin.shoulder_mm, dtype=np.float64).reshape(3)
    return np.stack([s, s - np.array([0.0, 0.0, floor_below_mm])])
