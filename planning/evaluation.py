"""Reproduction of the paper's evaluation: start/goal pairs, both planners, Table 1 rows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planning.kinematics import SaroaKinematics
from planning.metrics import PathMetrics, path_metrics
from planning.planner import Planner, PlanResult
from planning.scene import Scene
from planning.validity import tip_codes

FloatArray = NDArray[np.float64]


def sample_valid_tips(
    kin: SaroaKinematics,
    scene: Scene,
    n: int,
    rng: np.random.Generator,
    margin_mm: float,
) -> FloatArray:
    """``n`` tip points (n, 3) mm, free with margin, inserted and reachable in all limits."""
    check = scene.inflated(margin_mm)
    p = scene.port_mm
    out: list[FloatArray] = []
    have = 0
    for _ in range(500):
        x = p + rng.uniform([-260.0, -260.0, -300.0], [260.0, 260.0, 0.0], size=(20 * n, 3))
        x = x[tip_codes(kin, check, x) == 0]
        out.append(x)
        have += x.shape[0]
        if have >= n:
            break
    pts = np.concatenate(out)
    if pts.shape[0] < n:
        raise ValueError(f"scene {scene.name}: found {pts.shape[0]} valid tips, wanted {n}")
    return pts[:n]


def reachable_fraction(
    kin: SaroaKinematics, scene: Scene, n: int, rng: np.random.Generator
) -> float:
    """Fraction of the free cavity (uniform samples, below the port, past the minimum
    insertion) whose tip position the arm reaches within all five joint limits."""
    p = scene.port_mm
    got: list[FloatArray] = []
    have = 0
    while have < n:
        x = p + rng.uniform([-260.0, -260.0, -300.0], [260.0, 260.0, 0.0], size=(20 * n, 3))
        depth = np.linalg.norm(x - p, axis=1)
        x = x[scene.is_free(x) & (depth >= kin.robot.min_insertion_mm)]
        got.append(x)
        have += x.shape[0]
    pts = np.concatenate(got)[:n]
    return float(np.mean(kin.ik(pts).ok))


def sample_pairs(
    kin: SaroaKinematics,
    scene: Scene,
    n_pairs: int,
    rng: np.random.Generator,
    margin_mm: float,
    min_separation_mm: float = 60.0,
) -> FloatArray:
    """``n_pairs`` start/goal pairs (n, 2, 3) mm at least ``min_separation_mm`` apart."""
    tips = sample_valid_tips(kin, scene, 8 * n_pairs, rng, margin_mm)
    pairs: list[tuple[FloatArray, FloatArray]] = []
    i = 0
    while len(pairs) < n_pairs and i + 1 < tips.shape[0]:
        a, b = tips[i], tips[i + 1]
        i += 2
        if np.linalg.norm(a - b) >= min_separation_mm:
            pairs.append((a, b))
    return np.asarray(pairs)


@dataclass(frozen=True)
class Trial:
    """One planner on one start/goal pair."""

    planner: str
    result: PlanResult
    metrics: PathMetrics | None


def run_trial(planner: Planner, scene: Scene, start: FloatArray, goal: FloatArray) -> Trial:
    """Plan and evaluate; metrics are None when planning failed."""
    res = planner.plan(start, goal)
    m = path_metrics(scene, res.q_rad, res.tip_mm) if res.ok else None
    return Trial(planner.name, res, m)
