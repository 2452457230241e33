"""Reproduction of the paper's evaluation: start/goal pairs, both planners, Table 1 rows.

Pairs come in two strata (:class:`Stratum`): ``uniform`` (valid tips drawn uniformly in
the free, reachable cavity) and ``paper`` (the paper's regime: both endpoints at a tilt
``psi`` of 10-55 deg, on opposite sides of the port axis, i.e. their horizontal offsets
from the port point more than 90 deg apart). Each pair goes to both planners; a metric is
compared per pair as a win, a tie (equal within :data:`TIE_TOLERANCE`) or a loss, and the
shares carry 95 % percentile-bootstrap confidence intervals over the pairs.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from planning.kinematics import SaroaKinematics
from planning.metrics import PathMetrics, path_metrics, psi_rad
from planning.planner import Planner, PlanResult
from planning.reach import sample_free_tips
from planning.scene import Scene
from planning.validity import tip_codes

FloatArray = NDArray[np.float64]

PAPER_PSI_DEG = (10.0, 55.0)
"""The paper's regime: endpoint tilts (Table 1 reports psi_ave 31.8-39.5, psi_max <= 48)."""

TIE_TOLERANCE = {
    "psi_ave_deg": 0.01,
    "psi_max_deg": 0.01,
    "psi_rate_max_deg_per_mm": 1e-4,
    "psi_rate_rms_deg_per_mm": 1e-4,
    "joint_range_sum_deg": 0.01,
    "tip_path_length_mm": 0.01,
    "retraction_mm": 0.01,
}
"""Two paths tie on a metric when they differ by at most this (its unit). psi_max ties
exactly when both paths peak at the same endpoint."""


class Stratum(enum.StrEnum):
    """How start/goal pairs are drawn."""

    UNIFORM = "uniform"
    PAPER = "paper"


def sample_valid_tips(
    kin: SaroaKinematics,
    scene: Scene,
    n: int,
    rng: np.random.Generator,
    margin_mm: float,
    psi_deg: tuple[float, float] = (0.0, 90.0),
) -> FloatArray:
    """``n`` tip points (n, 3) mm, free with margin, inserted, reachable in all limits and
    tilted ``psi_deg[0] <= psi <= psi_deg[1]``; uniform in the cavity's volume."""
    check = scene.inflated(margin_mm)
    lo = math.radians(psi_deg[0])
    out: list[FloatArray] = []
    have = 0
    for _ in range(500):
        x = sample_free_tips(
            scene, 4 * n, rng, min_insertion_mm=kin.robot.min_insertion_mm, psi_max_deg=psi_deg[1]
        )
        x = x[(tip_codes(kin, check, x) == 0) & (psi_rad(x, scene.port_mm) >= lo)]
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
    """Fraction of the free cavity (uniform in volume, past the minimum insertion) whose
    tip position the arm reaches within all five joint limits."""
    pts = sample_free_tips(scene, n, rng, min_insertion_mm=kin.robot.min_insertion_mm)
    return float(np.mean(kin.ik(pts).ok))


def opposite_sides(a_mm: FloatArray, b_mm: FloatArray, port_mm: FloatArray) -> bool:
    """The horizontal offsets of two tips from the port point more than 90 deg apart."""
    da, db = (np.asarray(a_mm) - port_mm)[:2], (np.asarray(b_mm) - port_mm)[:2]
    return bool(float(np.dot(da, db)) < 0.0)


def sample_pairs(
    kin: SaroaKinematics,
    scene: Scene,
    n_pairs: int,
    rng: np.random.Generator,
    margin_mm: float,
    min_separation_mm: float = 60.0,
    stratum: Stratum = Stratum.UNIFORM,
) -> FloatArray:
    """``n_pairs`` start/goal pairs (n, 2, 3) mm at least ``min_separation_mm`` apart, drawn
    from ``stratum``. Raises ``ValueError`` when the scene does not give enough."""
    psi = PAPER_PSI_DEG if stratum == Stratum.PAPER else (0.0, 90.0)
    pairs: list[tuple[FloatArray, FloatArray]] = []
    for _ in range(20):
        tips = sample_valid_tips(kin, scene, 8 * n_pairs, rng, margin_mm, psi)
        for i in range(0, tips.shape[0] - 1, 2):
            a, b = tips[i], tips[i + 1]
            if np.linalg.norm(a - b) < min_separation_mm:
                continue
            if stratum == Stratum.PAPER and not opposite_sides(a, b, scene.port_mm):
                continue
            pairs.append((a, b))
            if len(pairs) == n_pairs:
                return np.asarray(pairs)
    raise ValueError(f"scene {scene.name}: {len(pairs)} {stratum} pairs, wanted {n_pairs}")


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


def table_columns() -> tuple[str, ...]:
    """The Table 1 quantities this build reports, in order (``retraction_mm`` when the
    path metrics carry it)."""
    cols = [
        "psi_ave_deg",
        "psi_max_deg",
        "psi_rate_max_deg_per_mm",
        "psi_rate_rms_deg_per_mm",
        "joint_range_sum_deg",
        "tip_path_length_mm",
    ]
    if "retraction_mm" in {f.name for f in fields(PathMetrics)}:
        cols.append("retraction_mm")
    return tuple(cols)


def metric_row(m: PathMetrics) -> dict[str, float]:
    """The Table 1 quantities of one path (:func:`table_columns`)."""
    d = m.as_dict()
    out: dict[str, float] = {}
    for c in table_columns():
        if c == "joint_range_sum_deg":
            out[c] = float(sum(m.joint_range_deg))
        else:
            out[c] = float(d[c])  # type: ignore[arg-type]
    return out


@dataclass(frozen=True)
class Shares:
    """Win, tie and loss shares of paired comparisons, each with a 95 % bootstrap interval."""

    n: int
    win: float
    tie: float
    loss: float
    win_ci: tuple[float, float]
    tie_ci: tuple[float, float]
    loss_ci: tuple[float, float]

    def text(self) -> str:
        """``win 85.0 % [80.0, 89.5], tie 2.0 % [...], loss ...`` for people."""

        def f(name: str, v: float, ci: tuple[float, float]) -> str:
            return f"{name} {100 * v:5.1f} % [{100 * ci[0]:5.1f}, {100 * ci[1]:5.1f}]"

        parts = (
            f("win", self.win, self.win_ci),
            f("tie", self.tie, self.tie_ci),
            f("loss", self.loss, self.loss_ci),
        )
        return ", ".join(parts)


def paired_outcomes(ours: FloatArray, theirs: FloatArray, tol: float) -> NDArray[np.int_]:
    """Per pair: +1 when ``ours`` is lower by more than ``tol``, 0 within ``tol``, -1 else."""
    d = np.asarray(theirs, dtype=np.float64) - np.asarray(ours, dtype=np.float64)
    return np.where(d > tol, 1, np.where(d < -tol, -1, 0)).astype(np.int_)


def bootstrap_shares(
    outcomes: NDArray[np.int_], rng: np.random.Generator, n_boot: int = 4000
) -> Shares:
    """Win/tie/loss shares of ``outcomes`` (+1/0/-1 per pair) with 95 % percentile-bootstrap
    intervals (pairs resampled with replacement, ``n_boot`` times)."""
    o = np.asarray(outcomes)
    n = o.size
    if n == 0:
        raise ValueError("no paired outcomes")
    idx = rng.integers(0, n, size=(n_boot, n))
    res = o[idx]
    out = []
    for v in (1, 0, -1):
        share = float(np.mean(o == v))
        boot = np.mean(res == v, axis=1)
        lo, hi = np.percentile(boot, [2.5, 97.5])
        out.append((share, (float(lo), float(hi))))
    (w, wci), (t, tci), (lo_, lci) = out
    return Shares(n, w, t, lo_, wci, tci, lci)
