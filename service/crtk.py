"""CRTK motion commands over zenoh (the dVRK's Collaborative Robotics Toolkit names).

Each request is a pydantic model (strict: extra fields forbidden, no NaN, no strings for
numbers) and each resolves, against the arm's measured configuration, into what the service
already knows how to run:

* ``move_jp`` (``joints_rad``: q1..q3, or all five already on the pivot constraint),
  ``move_jr`` (``delta_rad``: q1..q3 relative), ``move_cp`` (``tip_mm``: the tip in the
  patient frame), ``move_cr`` (``delta_mm``: relative), ``home`` (a named pose of the scene):
  a plan around the organs to a goal, from the measured state (:func:`goal_for`);
* ``insert`` (``depth_mm``, negative retracts): a straight move of the tip along the forceps
  axis (:mod:`planning.insertion`);
* ``servo_cr`` (``delta_mm``, at most :data:`SERVO_STEP_MAX_MM` per message, up to 50 Hz):
  executed at once under the pivot constraint and the same per-cycle monitor; no message for
  :data:`SERVO_DEADMAN_S` is a controlled stop (:func:`servo_target`);
* ``hold``: stop any motion along its path (controlled) and hold.

Joint vectors in rad, tip positions in mm, patient frame (z up, the cavity below the port).
Pure: the resolution functions take the measured configuration and the kinematics.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt

from planning.kinematics import SaroaKinematics, UnreachableError
from planning.scene import Scene

FloatArray = NDArray[np.float64]

SERVO_STEP_MAX_MM = 2.0
"""The largest tip increment one ``servo_cr`` may carry, mm (50 Hz x 2 mm = 100 mm/s is far
above the tip-speed limit: the control process's rate limiting is what bounds the motion)."""

SERVO_DEADMAN_S = 0.1
"""No ``servo_cr`` for this long: a controlled stop, and the servo operation ends."""

SERVO_MARGIN_MM = 3.0
"""A servo target must keep this clearance from every forbidden surface (the planner's
validity margin)."""

RELATIVE_MAX_RAD = 1.0
RELATIVE_MAX_MM = 200.0
INSERT_MAX_MM = 200.0

Number = StrictFloat | StrictInt
Finite = Annotated[Number, Field(allow_inf_nan=False)]
Point3 = tuple[Finite, Finite, Finite]
Scaling = Annotated[Number, Field(gt=0.0, le=1.0, allow_inf_nan=False)]
SceneName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]


class _Motion(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)

    scene: SceneName | None = Field(
        None, description="the scene the arm is docked for (default: the service's)"
    )
    velocity_scaling: Scaling = Field(1.0, description="of the joint velocity limits, (0, 1]")
    acceleration_scaling: Scaling = Field(1.0, description="of the joint acceleration limits")
    preempt: StrictBool = Field(
        False, description="stop a running operation (controlled) and start this one"
    )


class MoveJpRequest(_Motion):
    """``move_jp``: to a joint configuration. Three values (q1..q3, rad): q4, q5 follow from
    the pivot constraint; five: q4, q5 must already satisfy it (within 0.01 rad)."""

    joints_rad: Annotated[list[Finite], Field(min_length=3, max_length=5)]


class MoveJrRequest(_Motion):
    """``move_jr``: q1..q3 by ``delta_rad`` (rad) from the measured configuration."""

    delta_rad: tuple[Finite, Finite, Finite]


class MoveCpRequest(_Motion):
    """``move_cp``: the tip to ``tip_mm`` (mm, patient frame)."""

    tip_mm: Point3


class MoveCrRequest(_Motion):
    """``move_cr``: the tip by ``delta_mm`` (mm, patient frame) from where it is."""

    delta_mm: Point3


class InsertRequest(_Motion):
    """``insert``: the tip ``depth_mm`` along the forceps axis (negative: retract)."""

    depth_mm: Annotated[Number, Field(ge=-INSERT_MAX_MM, le=INSERT_MAX_MM, allow_inf_nan=False)]


class HomeRequest(_Motion):
    """``home``: to a named pose of the scene (``start``: its default start; ``goal``: its
    default goal)."""

    pose: Literal["start", "goal"] = "start"


class ServoCrRequest(BaseModel):
    """``servo_cr``: a small tip increment (mm, patient frame), executed at once."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)

    delta_mm: tuple[
        Annotated[Number, Field(ge=-SERVO_STEP_MAX_MM, le=SERVO_STEP_MAX_MM, allow_inf_nan=False)],
        Annotated[Number, Field(ge=-SERVO_STEP_MAX_MM, le=SERVO_STEP_MAX_MM, allow_inf_nan=False)],
        Annotated[Number, Field(ge=-SERVO_STEP_MAX_MM, le=SERVO_STEP_MAX_MM, allow_inf_nan=False)],
    ]
    speed_scaling: Scaling = Field(1.0, description="of the servo's rate limits, (0, 1]")


MOTIONS: dict[str, type[BaseModel]] = {
    "move_jp": MoveJpRequest,
    "move_jr": MoveJrRequest,
    "move_cp": MoveCpRequest,
    "move_cr": MoveCrRequest,
    "insert": InsertRequest,
    "home": HomeRequest,
}
"""The planned CRTK motions, by queryable name (each becomes an operation)."""


class MotionError(ValueError):
    """A motion request that cannot be resolved; the message names the value and the limit."""


def tip_of(q5d_rad: ArrayLike, kin: SaroaKinematics) -> FloatArray:
    """The tip (3,) mm of a measured configuration (q4, q5 as measured)."""
    tip, _, _ = kin.forward5(np.asarray(q5d_rad, dtype=np.float64)[None, :])
    return np.asarray(tip[0])


def goal_for(
    req: BaseModel, q_measured_rad: ArrayLike, kin: SaroaKinematics, scene_export: dict[str, Any]
) -> tuple[Literal["joints", "tip"], FloatArray]:
    """The goal a planned motion asks for: ``("joints", (5,) rad)`` on the pivot constraint
    or ``("tip", (3,) mm)``. Raises :class:`MotionError` naming what is wrong."""
    q = np.asarray(q_measured_rad, dtype=np.float64).reshape(-1)
    if isinstance(req, MoveJpRequest):
        v = np.asarray(req.joints_rad, dtype=np.float64)
        if v.size == 4:
            raise MotionError("joints_rad: give q1..q3 (3 values) or all five, not 4")
        q3 = v[:3]
        full = kin.full_config(q3[None, :])[0]
        if v.size == 5 and (abs(full[3] - v[3]) > 0.01 or abs(full[4] - v[4]) > 0.01):
            raise MotionError(
                f"joints_rad breaks the pivot constraint: q4, q5 should be {full[3]:.4f}, "
                f"{full[4]:.4f} rad, got {v[3]:.4f}, {v[4]:.4f}"
            )
        return "joints", _in_limits(full, kin)
    if isinstance(req, MoveJrRequest):
        d = np.asarray(req.delta_rad, dtype=np.float64)
        big = float(np.max(np.abs(d)))
        if big > RELATIVE_MAX_RAD:
            raise MotionError(f"delta_rad {big:.3f} rad > {RELATIVE_MAX_RAD} rad per move")
        full = kin.full_config((q[:3] + d)[None, :])[0]
        return "joints", _in_limits(full, kin)
    if isinstance(req, MoveCpRequest):
        return "tip", np.asarray(req.tip_mm, dtype=np.float64)
    if isinstance(req, MoveCrRequest):
        d = np.asarray(req.delta_mm, dtype=np.float64)
        n = float(np.linalg.norm(d))
        if n > RELATIVE_MAX_MM:
            raise MotionError(f"delta_mm {n:.1f} mm > {RELATIVE_MAX_MM} mm per move")
        return "tip", tip_of(q, kin) + d
    if isinstance(req, HomeRequest):
        key = f"default_{req.pose}_mm"
        pose = scene_export.get(key)
        if pose is None:
            raise MotionError(f"the scene has no pose {req.pose!r}")
        return "tip", np.asarray(pose, dtype=np.float64)
    raise MotionError(f"{type(req).__name__} is not a planned motion")


def _in_limits(q5d: FloatArray, kin: SaroaKinematics) -> FloatArray:
    if not bool(kin.within_limits(q5d[None, :])[0]):
        raise MotionError(f"goal {kin.limit_violation(q5d)}")
    return q5d


def servo_target(
    tip_from_mm: ArrayLike,
    delta_mm: ArrayLike,
    kin: SaroaKinematics,
    scene: Scene,
    *,
    margin_mm: float = SERVO_MARGIN_MM,
) -> tuple[FloatArray, FloatArray]:
    """The next servo target: the tip (3,) mm and its configuration (5,) rad on the pivot
    constraint, ``delta_mm`` from ``tip_from_mm``. Raises :class:`MotionError` when the
    target is out of reach or closer than ``margin_mm`` to a forbidden surface."""
    d = np.asarray(delta_mm, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(d)) or float(np.max(np.abs(d))) > SERVO_STEP_MAX_MM:
        raise MotionError(
            f"servo increment {d.tolist()} mm: each axis within +-{SERVO_STEP_MAX_MM} mm"
        )
    tip = np.asarray(tip_from_mm, dtype=np.float64).reshape(3) + d
    if not bool(np.asarray(scene.is_free(tip[None, :], margin_mm)).reshape(-1)[0]):
        raise MotionError(
            f"servo target ({tip[0]:.1f}, {tip[1]:.1f}, {tip[2]:.1f}) mm is within {margin_mm} mm "
            "of an organ or the cavity wall: not moved"
        )
    try:
        q = kin.ik_one(tip)
    except UnreachableError as exc:
        raise MotionError(f"servo target: {exc}") from None
    return tip, np.asarray(q, dtype=np.float64)


def finite(x: float) -> bool:
    return math.isfinite(x)
