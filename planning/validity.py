"""Configuration and tip validity: the one test both planners and the spline check use.

A configuration ``q = (q1, q2, q3)`` is valid when all five joints (with ``q4 = f(q)``,
``q5 = g(q)``) are inside their limits, the tip is below the port and inserted by at least
``min_insertion_mm`` (and less than the forceps length), and tip and shaft are free:
``depth < r(direction)`` in the scene inflated by the planning margin (``Scene.inflated``;
the scene is star-shaped around the port, so the test is exact for the inflated scene).
"""

from __future__ import annotations

import enum

import numpy as np
from numpy.typing import NDArray

from planning.kinematics import IKResult, IKStatus, SaroaKinematics
from planning.scene import Scene

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]


class Invalid(enum.IntEnum):
    """Why a sample is not valid; 0 means valid."""

    VALID = 0
    JOINT_LIMIT = 1
    ABOVE_PORT = 2
    INSERTION = 3
    COLLISION = 4
    UNREACHABLE = 5


INVALID_REASONS = {
    Invalid.VALID: "valid",
    Invalid.JOINT_LIMIT: "a joint position limit",
    Invalid.ABOVE_PORT: "tip pulled back above the port",
    Invalid.INSERTION: "insertion depth outside [min_insertion, forceps length)",
    Invalid.COLLISION: "tip or shaft inside an organ or the cavity wall (with margin)",
    Invalid.UNREACHABLE: "no arm configuration reaches the tip",
}


def _tip_codes(kin: SaroaKinematics, scene: Scene, tip_mm: FloatArray) -> IntArray:
    v = tip_mm - kin.port_mm
    depth = np.linalg.norm(v, axis=1)
    code = np.zeros(tip_mm.shape[0], dtype=np.int_)
    code[v[:, 2] >= 0.0] = Invalid.ABOVE_PORT
    ins = (depth < kin.robot.min_insertion_mm) | (depth >= kin.forceps_mm)
    code[(code == 0) & ins] = Invalid.INSERTION
    free = scene.is_free(tip_mm)
    code[(code == 0) & ~free] = Invalid.COLLISION
    return code


def config_codes(kin: SaroaKinematics, scene: Scene, q_rad: FloatArray) -> IntArray:
    """:class:`Invalid` code per configuration (N, 3) under the pivot constraint, (N,)."""
    q = np.atleast_2d(q_rad)
    q5d = kin.full_config(q)
    code = np.where(kin.within_limits(q5d), 0, int(Invalid.JOINT_LIMIT)).astype(np.int_)
    tips = kin.tip_mm(q)
    tip_code = _tip_codes(kin, scene, tips)
    return np.where(code == 0, tip_code, code)


def tip_codes(kin: SaroaKinematics, scene: Scene, tip_mm: FloatArray) -> IntArray:
    """:class:`Invalid` code per tip point (N, 3) mm, including reachability, (N,)."""
    return tip_codes_and_ik(kin, scene, tip_mm)[0]


def tip_codes_and_ik(
    kin: SaroaKinematics, scene: Scene, tip_mm: FloatArray
) -> tuple[IntArray, IKResult]:
    """:func:`tip_codes` and the ``K^-1`` it was computed from (one IK for both)."""
    x = np.atleast_2d(tip_mm)
    code = _tip_codes(kin, scene, x)
    res = kin.ik(x)
    unreach = ~res.ok & (code == 0)
    limit = res.status == IKStatus.JOINT_LIMIT
    code[unreach & limit] = Invalid.JOINT_LIMIT
    code[unreach & ~limit] = Invalid.UNREACHABLE
    return code, res
