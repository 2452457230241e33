"""Planning as the command line and the service call it: parse, plan, report.

This is the edge between people (degrees, "X,Y,Z" strings, JSON) and the pure core. It
measures wall-clock planning time, which the core never does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planning.kinematics import SaroaKinematics
from planning.mesh import load_scene
from planning.metrics import path_metrics
from planning.planner import Planner, PlannerParams, PlanResult, make_planner
from planning.robot import RobotDescription, load_robot
from planning.scene import Scene, SceneError

FloatArray = NDArray[np.float64]


class BadInput(ValueError):
    """A request that cannot be planned; the message is one line naming the quantity."""


def parse_point_mm(text: str, label: str) -> FloatArray:
    """``"X,Y,Z"`` in mm -> (3,); rejects anything but three finite numbers."""
    parts = text.split(",")
    if len(parts) != 3:
        raise BadInput(f"{label}: expected X,Y,Z in mm, got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise BadInput(f"{label}: expected three numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise BadInput(f"{label}: coordinates must be finite, got {text!r}")
    return np.asarray(vals)


@dataclass
class PlanningContext:
    """A scene with its kinematics and built planners, cached by (scene, planner, seed)."""

    robot: RobotDescription
    scene: Scene
    kin: SaroaKinematics
    planners: dict[tuple[str, int], Planner]

    @classmethod
    def open(cls, scene_arg: str, robot: RobotDescription | None = None) -> PlanningContext:
        """Load a scene by name or path; raises :class:`BadInput` for an unknown scene."""
        try:
            scene = load_scene(scene_arg)
        except SceneError as exc:
            raise BadInput(str(exc)) from exc
        rb = robot or load_robot()
        return cls(rb, scene, SaroaKinematics(rb, scene.setup), {})

    def planner(self, kind: str, seed: int = 0) -> Planner:
        """The built planner of this kind and seed (built once, then cached)."""
        key = (kind, seed)
        if key not in self.planners:
            try:
                p = make_planner(kind, self.kin, self.scene, PlannerParams(seed=seed))
            except ValueError as exc:
                raise BadInput(str(exc)) from exc
            p.build()
            self.planners[key] = p
        return self.planners[key]


@dataclass(frozen=True)
class PlanReport:
    """A plan with its wall-clock time, as reported to people and clients."""

    result: PlanResult
    planning_time_s: float
    build_time_s: float

    def to_json(self, ctx: PlanningContext) -> dict[str, Any]:
        """The ``saroa plan --json`` object."""
        res = self.result
        out: dict[str, Any] = {
            "status": res.status.value,
            "reason": res.reason,
            "planner": res.planner,
            "scene": ctx.scene.name,
            "planning_time_s": self.planning_time_s,
            "roadmap_build_time_s": self.build_time_s,
            "port_mm": [float(v) for v in ctx.scene.port_mm],
            "forceps_length_mm": ctx.robot.forceps_length_mm,
            "path": [
                {
                    "joints_rad": [float(v) for v in q],
                    "tip_mm": [float(v) for v in x],
                    "wrist_mm": [float(v) for v in w],
                }
                for q, x, w in zip(res.q_rad, res.tip_mm, res.wrist_mm, strict=True)
            ],
            "metrics": None,
        }
        if res.ok:
            out["metrics"] = path_metrics(ctx.scene, res.q_rad, res.tip_mm).as_dict()
        return out


def plan_between(
    ctx: PlanningContext, start_mm: FloatArray, goal_mm: FloatArray, kind: str, seed: int
) -> PlanReport:
    """Build (if needed) and query; times both."""
    t0 = time.perf_counter()
    planner = ctx.planner(kind, seed)
    t1 = time.perf_counter()
    res = planner.plan(start_mm, goal_mm)
    t2 = time.perf_counter()
    return PlanReport(res, t2 - t1, t1 - t0)
