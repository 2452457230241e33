"""Kinematics of the Saroa holder arm with the pivot (trocar) constraint.

Frames: everything is in the patient frame, mm, z up; the cavity lies below the port.

Our reading of the arm (paper Fig. 2 is not in the source; see README "Robot model"):

* ``q1``: base yaw about the vertical axis through the shoulder ``s`` (the base pose).
* ``q2``: shoulder pitch; the upper arm ``l2`` rises at ``q2`` above the horizontal.
* ``q3``: elbow yaw about a vertical axis at the elbow ``j3``; the forearm points along
  ``u(a)``, ``a = yaw_base + q1 + q3``, and carries the wrist ``j5`` at ``(l3 + dx)``
  along it and ``dz`` below it:
  ``j5 = s + l2 (cos q2 u(yaw_base + q1) + sin q2 z) + (l3 + dx) u(a) - dz z``.
* ``q4``: wrist roll about the forearm axis ``u(a)``; ``q5``: wrist pitch, 0 = forceps
  horizontal along the forearm, 90 deg = pointing straight down. In the forearm frame
  ``(u(a), z x u(a), z)`` the forceps direction is
  ``d = (cos q5, sin q5 sin q4, -sin q5 cos q4)``. The roll-pitch singularity
  (``sin q5 = 0``, forceps horizontal) lies outside the working region.

The forceps axis passes through ``j5``; the pivot constraint fixes ``d = (p - j5)/|p - j5|``
so ``q4 = f(q)``, ``q5 = g(q)`` and the tip is ``x = K(q) = j5 + L d`` (paper Sec.
"Riemann metric"). ``K^-1`` is closed form: ``j5 = x - L e`` with ``e = (x - p)/|x - p|``,
``q2`` from the height of ``j5``, then a planar two-link solve for ``q1, q3`` whose elbow
branch is explicit.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, field_validator

from planning import jet
from planning.jet import Jet
from planning.robot import RobotDescription

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class ArmSetup(BaseModel):
    """Operating-room set-up: where the port is and where the arm's base stands.

    ``port_mm_patient``: the trocar port ``p``, shape (3,), mm, patient frame.
    ``base_mm_patient``: the shoulder pivot ``s`` (q1 and q2 axes meet there), mm.
    ``base_yaw_deg``: the heading of the arm at ``q1 = 0``, degrees about z.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    port_mm_patient: tuple[float, float, float]
    base_mm_patient: tuple[float, float, float]
    base_yaw_deg: float = 0.0

    @field_validator("port_mm_patient", "base_mm_patient")
    @classmethod
    def _finite(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not np.all(np.isfinite(v)):
            raise ValueError(f"coordinates must be finite, got {v}")
        return v


class Branch(enum.IntEnum):
    """Elbow branch of the planar q1/q3 solve: the sign of q3."""

    NEGATIVE = -1  # q3 <= 0, the one the joint limits (-90..0 deg) allow
    POSITIVE = 1


class IKStatus(enum.IntEnum):
    """Why a point has (or has not) a configuration; one code per sample."""

    OK = 0
    ABOVE_PORT = 1  # tip not below the port plane
    TOO_SHALLOW = 2  # insertion depth below min_insertion_mm
    TOO_DEEP = 3  # insertion deeper than the forceps length
    WRIST_OUT_OF_REACH = 4  # j5 not reachable by l2, l3 + dx
    JOINT_LIMIT = 5  # a solution exists but breaks a position limit


IK_REASONS = {
    IKStatus.OK: "reachable",
    IKStatus.ABOVE_PORT: "tip is not below the port",
    IKStatus.TOO_SHALLOW: "insertion depth below the minimum",
    IKStatus.TOO_DEEP: "insertion deeper than the forceps length",
    IKStatus.WRIST_OUT_OF_REACH: "wrist point j5 out of the arm's reach",
    IKStatus.JOINT_LIMIT: "solution breaks a joint position limit",
}


@dataclass(frozen=True)
class IKResult:
    """Batch inverse kinematics: ``q5d`` (N, 5) rad and a status code per row."""

    q5d_rad: FloatArray
    status: NDArray[np.int_]

    @property
    def ok(self) -> BoolArray:
        """Rows that are reachable within all limits, shape (N,)."""
        return np.asarray(self.status == IKStatus.OK)


class UnreachableError(ValueError):
    """A single point has no configuration; the message names the quantity and limit."""


def _wrap(a: FloatArray) -> FloatArray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class SaroaKinematics:
    """Closed-form kinematics of one arm in one set-up. Pure: no state beyond parameters."""

    def __init__(self, robot: RobotDescription, setup: ArmSetup) -> None:
        self.robot = robot
        self.setup = setup
        g = robot.geometry
        self.l2_mm = g.l2_mm
        self.r2_mm = g.l3_mm + g.dx_mm
        self.dz_mm = g.dz_mm
        self.forceps_mm = robot.forceps_length_mm
        self.port_mm = np.asarray(setup.port_mm_patient, dtype=np.float64)
        self.shoulder_mm = np.asarray(setup.base_mm_patient, dtype=np.float64)
        self.base_yaw_rad = float(np.radians(setup.base_yaw_deg))
        self.q_min_rad = robot.q_min_rad
        self.q_max_rad = robot.q_max_rad

    # ----------------------------------------------------------------- forward
    def wrist_mm(self, q_rad: FloatArray) -> FloatArray:
        """Wrist point ``j5`` for ``q = (q1, q2, q3)``, shape (N, 3) -> (N, 3), mm."""
        q = np.atleast_2d(q_rad)
        a1 = self.base_yaw_rad + q[:, 0]
        a = a1 + q[:, 2]
        c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
        x = self.shoulder_mm[0] + self.l2_mm * c2 * np.cos(a1) + self.r2_mm * np.cos(a)
        y = self.shoulder_mm[1] + self.l2_mm * c2 * np.sin(a1) + self.r2_mm * np.sin(a)
        z = self.shoulder_mm[2] + self.l2_mm * s2 - self.dz_mm + 0.0 * a
        return np.stack([x, y, z], axis=1)

    def forceps_direction(self, q5d_rad: FloatArray) -> FloatArray:
        """Unit forceps axis (from j5 toward the tip) from all five joints, (N, 5) -> (N, 3)."""
        q = np.atleast_2d(q5d_rad)
        a = self.base_yaw_rad + q[:, 0] + q[:, 2]
        q4, q5 = q[:, 3], q[:, 4]
        dfx, dfy, dfz = np.cos(q5), np.sin(q5) * np.sin(q4), -np.sin(q5) * np.cos(q4)
        ca, sa = np.cos(a), np.sin(a)
        return np.stack([ca * dfx - sa * dfy, sa * dfx + ca * dfy, dfz], axis=1)

    def forward5(self, q5d_rad: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Full five-joint forward kinematics (measured states, q4/q5 free).

        Returns ``(tip_mm_patient, wrist_mm_patient, direction)``, each (N, 3).
        """
        q = np.atleast_2d(q5d_rad)
        j5 = self.wrist_mm(q[:, :3])
        d = self.forceps_direction(q)
        return j5 + self.forceps_mm * d, j5, d

    def pivot_error_mm(self, q5d_rad: FloatArray) -> FloatArray:
        """Distance from the port to the forceps axis line, (N, 5) -> (N,), mm."""
        _, j5, d = self.forward5(q5d_rad)
        v = self.port_mm - j5
        along = np.einsum("ni,ni->n", v, d)
        return np.asarray(np.linalg.norm(v - along[:, None] * d, axis=1))

    def wrist_angles_rad(self, q_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``q4 = f(q)`` and ``q5 = g(q)`` under the pivot constraint, (N, 3) -> 2 x (N,)."""
        q = np.atleast_2d(q_rad)
        v = self.port_mm - self.wrist_mm(q)
        a = self.base_yaw_rad + q[:, 0] + q[:, 2]
        ca, sa = np.cos(a), np.sin(a)
        vx = ca * v[:, 0] + sa * v[:, 1]
        vy = -sa * v[:, 0] + ca * v[:, 1]
        vz = v[:, 2]
        q4 = np.arctan2(vy, -vz)
        q5 = np.arctan2(np.hypot(vy, vz), vx)
        return q4, q5

    def full_config(self, q_rad: FloatArray) -> FloatArray:
        """``q5d = (q, f(q), g(q))``, (N, 3) -> (N, 5), rad."""
        q = np.atleast_2d(q_rad)
        q4, q5 = self.wrist_angles_rad(q)
        return np.column_stack([q, q4, q5])

    def tip_mm(self, q_rad: FloatArray) -> FloatArray:
        """``x = K(q)``: the tip under the pivot constraint, (N, 3) -> (N, 3), mm."""
        j5 = self.wrist_mm(q_rad)
        v = self.port_mm - j5
        return np.asarray(j5 + self.forceps_mm * v / np.linalg.norm(v, axis=1, keepdims=True))

    # ----------------------------------------------------------------- jets
    def _wrist_jets(self, q: tuple[Jet, Jet, Jet]) -> tuple[Jet, Jet, Jet]:
        q1, q2, q3 = q
        a1 = q1 + self.base_yaw_rad
        a = a1 + q3
        c2 = jet.cos(q2)
        x = self.l2_mm * c2 * jet.cos(a1) + self.r2_mm * jet.cos(a) + self.shoulder_mm[0]
        y = self.l2_mm * c2 * jet.sin(a1) + self.r2_mm * jet.sin(a) + self.shoulder_mm[1]
        z = self.l2_mm * jet.sin(q2) + (self.shoulder_mm[2] - self.dz_mm)
        return x, y, z

    def wrist_angle_jets(self, q_rad: FloatArray) -> tuple[Jet, Jet]:
        """``f`` and ``g`` with analytic gradients (N, 3) and Hessians (N, 3, 3)."""
        qs = Jet.variables(np.atleast_2d(q_rad))
        q = (qs[0], qs[1], qs[2])
        x, y, z = self._wrist_jets(q)
        vx0, vy0, vz = self.port_mm[0] - x, self.port_mm[1] - y, self.port_mm[2] - z
        a = q[0] + q[2] + self.base_yaw_rad
        ca, sa = jet.cos(a), jet.sin(a)
        vx = ca * vx0 + sa * vy0
        vy = ca * vy0 - sa * vx0
        f = jet.atan2(vy, -vz)
        g = jet.atan2(jet.sqrt(vy.square() + vz.square()), vx)
        return f, g

    def tip_jets(self, q_rad: FloatArray) -> tuple[Jet, Jet, Jet]:
        """``K(q)`` per coordinate with gradients (the Jacobian ``J``) and Hessians."""
        qs = Jet.variables(np.atleast_2d(q_rad))
        x, y, z = self._wrist_jets((qs[0], qs[1], qs[2]))
        vx, vy, vz = self.port_mm[0] - x, self.port_mm[1] - y, self.port_mm[2] - z
        inv_n = self.forceps_mm / jet.sqrt(vx.square() + vy.square() + vz.square())
        return x + vx * inv_n, y + vy * inv_n, z + vz * inv_n

    def wrist_angle_gradients(self, q_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``grad f`` and ``grad g`` (N, 3) by the first-order chain rule (no Hessians).

        ``v = p - j5(q)`` is turned into the forearm frame, ``w = R(a) v`` with
        ``a = yaw + q1 + q3``; then ``f = atan2(w_y, -w_z)`` and
        ``g = atan2(sqrt(w_y^2 + w_z^2), w_x)``. Equal to the jets' gradients.
        """
        q = np.atleast_2d(q_rad)
        a1 = self.base_yaw_rad + q[:, 0]
        a = a1 + q[:, 2]
        c1, s1, ca, sa = np.cos(a1), np.sin(a1), np.cos(a), np.sin(a)
        c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
        n = q.shape[0]
        dj5 = np.zeros((n, 3, 3))  # d j5 / d q, rows x, y, z
        dj5[:, 0, 0] = -self.l2_mm * c2 * s1 - self.r2_mm * sa
        dj5[:, 1, 0] = self.l2_mm * c2 * c1 + self.r2_mm * ca
        dj5[:, 0, 1] = -self.l2_mm * s2 * c1
        dj5[:, 1, 1] = -self.l2_mm * s2 * s1
        dj5[:, 2, 1] = self.l2_mm * c2
        dj5[:, 0, 2] = -self.r2_mm * sa
        dj5[:, 1, 2] = self.r2_mm * ca
        v = self.port_mm - self.wrist_mm(q)
        dv = -dj5
        wx = ca * v[:, 0] + sa * v[:, 1]
        wy = -sa * v[:, 0] + ca * v[:, 1]
        wz = v[:, 2]
        da = np.array([1.0, 0.0, 1.0])
        gwx = ca[:, None] * dv[:, 0] + sa[:, None] * dv[:, 1] + wy[:, None] * da
        gwy = -sa[:, None] * dv[:, 0] + ca[:, None] * dv[:, 1] - wx[:, None] * da
        gwz = dv[:, 2]
        r2 = wy**2 + wz**2
        grad_f = (-wz[:, None] * gwy + wy[:, None] * gwz) / r2[:, None]
        rho = np.sqrt(r2)
        grho = (wy[:, None] * gwy + wz[:, None] * gwz) / rho[:, None]
        grad_g = (wx[:, None] * grho - rho[:, None] * gwx) / (r2 + wx**2)[:, None]
        return grad_f, grad_g

    def metric_q(self, q_rad: FloatArray) -> FloatArray:
        """Paper Eq. metric: ``G_q = I + grad f grad f^T + grad g grad g^T``, (N, 3, 3)."""
        gf, gg = self.wrist_angle_gradients(q_rad)
        outer = np.einsum("ni,nj->nij", gf, gf) + np.einsum("ni,nj->nij", gg, gg)
        return np.asarray(np.eye(3)[None] + outer)

    # ----------------------------------------------------------------- inverse
    def q_from_wrist(
        self, wrist_mm: FloatArray, branch: Branch = Branch.NEGATIVE
    ) -> tuple[FloatArray, BoolArray]:
        """Closed-form ``q = (q1, q2, q3)`` placing ``j5``; (N, 3) -> (N, 3), reachable mask.

        Unreachable rows hold NaN. Joint limits are not applied here.
        """
        w = np.atleast_2d(wrist_mm) - self.shoulder_mm
        s2 = (w[:, 2] + self.dz_mm) / self.l2_mm
        with np.errstate(invalid="ignore"):
            q2 = np.arcsin(s2)
            r1 = self.l2_mm * np.cos(q2)
            rho2 = w[:, 0] ** 2 + w[:, 1] ** 2
            c3 = (rho2 - r1**2 - self.r2_mm**2) / (2.0 * r1 * self.r2_mm)
            q3 = float(branch) * np.arccos(c3)
            q1 = _wrap(
                np.arctan2(w[:, 1], w[:, 0])
                - self.base_yaw_rad
                - np.arctan2(self.r2_mm * np.sin(q3), r1 + self.r2_mm * np.cos(q3))
            )
        ok = (np.abs(s2) <= 1.0) & (np.abs(c3) <= 1.0) & np.isfinite(c3)
        q = np.column_stack([q1, q2, q3])
        q[~ok] = np.nan
        return q, ok

    def ik(self, tip_mm_patient: FloatArray, branch: Branch = Branch.NEGATIVE) -> IKResult:
        """``K^-1``: five-joint configurations for tip points (N, 3) mm; never raises.

        Each row gets an :class:`IKStatus`; rows that are not ``OK`` hold NaN joints,
        except ``JOINT_LIMIT`` rows, which hold the out-of-limit solution.
        """
        x = np.atleast_2d(np.asarray(tip_mm_patient, dtype=np.float64))
        n = x.shape[0]
        status = np.full(n, IKStatus.OK, dtype=np.int_)
        e = x - self.port_mm
        depth = np.linalg.norm(e, axis=1)
        status[~(e[:, 2] < 0.0)] = IKStatus.ABOVE_PORT
        live = status == IKStatus.OK
        status[live & (depth < max(self.robot.min_insertion_mm, 1e-6))] = IKStatus.TOO_SHALLOW
        live = status == IKStatus.OK
        status[live & (depth >= self.forceps_mm)] = IKStatus.TOO_DEEP
        live = status == IKStatus.OK
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = e / depth[:, None]
        j5 = x - self.forceps_mm * unit
        q = np.full((n, 3), np.nan)
        if live.any():
            ql, ok = self.q_from_wrist(j5[live], branch)
            q[live] = ql
            idx = np.flatnonzero(live)
            status[idx[~ok]] = IKStatus.WRIST_OUT_OF_REACH
        q5d = np.full((n, 5), np.nan)
        live = status == IKStatus.OK
        if live.any():
            q5d[live] = self.full_config(q[live])
            inside = self.within_limits(q5d[live])
            idx = np.flatnonzero(live)
            status[idx[~inside]] = IKStatus.JOINT_LIMIT
        return IKResult(q5d, status)

    def ik_one(self, tip_mm_patient: FloatArray, branch: Branch = Branch.NEGATIVE) -> FloatArray:
        """``K^-1`` for one point, shape (3,) -> (5,) rad; raises :class:`UnreachableError`."""
        res = self.ik(np.asarray(tip_mm_patient, dtype=np.float64).reshape(1, 3), branch)
        code = IKStatus(int(res.status[0]))
        if code != IKStatus.OK:
            detail = ""
            if code == IKStatus.JOINT_LIMIT:
                detail = "; " + self.limit_violation(res.q5d_rad[0])
            x = np.asarray(tip_mm_patient, dtype=np.float64).ravel()
            raise UnreachableError(
                f"tip ({x[0]:.1f}, {x[1]:.1f}, {x[2]:.1f}) mm: {IK_REASONS[code]}{detail}"
            )
        return np.asarray(res.q5d_rad[0])

    def within_limits(self, q5d_rad: FloatArray, tol_rad: float = 0.0) -> BoolArray:
        """Rows of (N, 5) inside all five position limits (widened by ``tol_rad``)."""
        q = np.atleast_2d(q5d_rad)
        inside = np.all((q >= self.q_min_rad - tol_rad) & (q <= self.q_max_rad + tol_rad), axis=1)
        return np.asarray(inside & np.all(np.isfinite(q), axis=1))

    def limit_violation(self, q5d_rad: FloatArray) -> str:
        """Names the first joint out of its limit, with value and limit in degrees."""
        q = np.asarray(q5d_rad, dtype=np.float64).ravel()
        for i, name in enumerate(("q1", "q2", "q3", "q4", "q5")):
            lo, hi = np.degrees(self.q_min_rad[i]), np.degrees(self.q_max_rad[i])
            v = np.degrees(q[i])
            if not lo <= v <= hi:
                return f"{name} = {v:.1f} deg outside [{lo:.0f}, {hi:.0f}] deg"
        return "all joints within limits"
