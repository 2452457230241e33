"""Planning as the command line and the service call it: parse, plan, report.

This is the edge between people (degrees, "X,Y,Z" strings, JSON) and the pure core. It
measures wall-clock planning time, which the core never does.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planning.kinematics import SaroaKinematics
from planning.mesh import load_scene
from planning.metrics import path_metrics
from planning.planner import Planner, PlannerParams, PlanResult, make_planner
from planning.robot import RobotDescription, load_robot
from planning.scene import Scene, SceneError
from service.api import SEED_MAX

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


ROADMAP_CACHE_SIZE = 8
"""Built planners (each with its roadmap, about 0.5 MB) one :class:`PlanningContext` keeps:
the least recently used (planner, seed) is dropped beyond this. The service's common case
is two (both planners on the default seed); a client cycling seeds costs a roadmap build
per plan (0.1-0.5 s, in the planning process) but no memory beyond this bound."""


def check_seed(seed: int) -> int:
    """``seed`` if it is in the documented range ``0..api.SEED_MAX``; else :class:`BadInput`
    naming the value and the range."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise BadInput(f"seed {seed!r} outside [0, {SEED_MAX}]")
    return seed


@dataclass
class PlanningContext:
    """A scene with its kinematics and built planners, cached by (planner, seed): an LRU of
    at most :data:`ROADMAP_CACHE_SIZE` (``cache_size``; None: unbounded, for benchmarks that
    measure what the bound saves)."""

    robot: RobotDescription
    scene: Scene
    kin: SaroaKinematics
    planners: OrderedDict[tuple[str, int], Planner] = field(default_factory=OrderedDict)
    cache_size: int | None = ROADMAP_CACHE_SIZE
    builds: int = 0
    """Planners built so far (a cache miss each)."""

    @classmethod
    def open(cls, scene_arg: str, robot: RobotDescription | None = None) -> PlanningContext:
        """Load a scene by name or path; raises :class:`BadInput` for an unknown scene."""
        try:
            scene = load_scene(scene_arg)
        except SceneError as exc:
            raise BadInput(str(exc)) from exc
        rb = robot or load_robot()
        return cls(rb, scene, SaroaKinematics(rb, scene.setup))

    def planner(self, kind: str, seed: int = 0) -> Planner:
        """The built planner of this kind and seed (built on a miss, then cached; the least
        recently used beyond :attr:`cache_size` is dropped). Raises :class:`BadInput` for a
        seed outside ``0..SEED_MAX`` or an unknown kind."""
        key = (kind, check_seed(seed))
        found = self.planners.get(key)
        if found is not None:
            self.planners.move_to_end(key)
            return found
        try:
            p = make_planner(kind, self.kin, self.scene, PlannerParams(seed=seed))
        except ValueError as exc:
            raise BadInput(str(exc)) from exc
        p.build()
        self.builds += 1
        self.planners[key] = p
        while self.cache_size is not None and len(self.planners) > self.cache_size:
            self.planners.popitem(last=False)
        return p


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
