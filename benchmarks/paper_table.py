"""Table 1 of the paper, honestly: joint-space vs position-space planner, two strata per scene.

Run: ``nice -n 10 .venv/bin/python -m benchmarks.paper_table [--pairs N] [--seeds S]``.

For each scene, stratum (``uniform``; ``paper``: endpoint tilts 10-55 deg on opposite sides
of the port axis, see :mod:`planning.evaluation`) and roadmap seed, the same start/goal
pairs (free with the planning margin, reachable, >= 60 mm apart) go to both planners. Rows
give mean +- sd over the pairs both planners solved; below them, per metric, the share of
pairs where the joint-space path is lower (win), equal within the tie tolerance (tie) or
higher (loss), each with a 95 % bootstrap interval. psi'_RMS is printed beside max dpsi/ds:
the paper's third column ("psi-dot max", deg/mm) could be either.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from planning.evaluation import (
    TIE_TOLERANCE,
    Shares,
    Stratum,
    bootstrap_shares,
    metric_row,
    paired_outcomes,
    run_trial,
    sample_pairs,
    table_columns,
)
from planning.kinematics import SaroaKinematics
from planning.planner import PlannerParams, make_planner
from planning.robot import load_robot
from planning.scene import BUILTIN_SCENES, load_builtin_scene

PAPER = {"joint": (31.8, 40.3, 0.214), "position": (39.5, 47.7, 0.256)}
LABELS = {
    "psi_ave_deg": "psi_ave deg",
    "psi_max_deg": "psi_max deg",
    "psi_rate_max_deg_per_mm": "max dpsi/ds deg/mm",
    "psi_rate_rms_deg_per_mm": "psi'_RMS deg/mm",
    "joint_range_sum_deg": "sum joint range deg",
    "tip_path_length_mm": "tip path mm",
    "retraction_mm": "retraction mm",
}
TARGET = (0.75, 0.65)  # issue 11 §6: paper regime psi_ave win >= 75 %, CI lower bound >= 65 %


def run_stratum(
    name: str, stratum: Stratum, pairs_per_seed: int, seeds: int
) -> tuple[dict[str, list[dict[str, float]]], dict[str, int], int]:
    """Both planners on ``seeds * pairs_per_seed`` pairs; rows per planner for pairs both
    solved, failures per planner, and the number of pairs."""
    robot = load_robot()
    scene = load_builtin_scene(name)
    kin = SaroaKinematics(robot, scene.setup)
    rows: dict[str, list[dict[str, float]]] = {"joint": [], "position": []}
    failed = {"joint": 0, "position": 0}
    for seed in range(seeds):
        params = PlannerParams(seed=seed)
        planners = [make_planner(k, kin, scene, params) for k in ("joint", "position")]
        for p in planners:
            p.build()
        rng = np.random.default_rng(1000 * (stratum == Stratum.PAPER) + 100 + seed)
        pairs = sample_pairs(kin, scene, pairs_per_seed, rng, params.margin_mm, stratum=stratum)
        for a, b in pairs:
            trials = [run_trial(p, scene, a, b) for p in planners]
            for t in trials:
                if t.metrics is None:
                    failed[t.planner] += 1
            if all(t.metrics is not None for t in trials):
                for t in trials:
                    assert t.metrics is not None
                    rows[t.planner].append(metric_row(t.metrics))
    return rows, failed, seeds * pairs_per_seed


def print_table(
    name: str,
    stratum: Stratum,
    rows: dict[str, list[dict[str, float]]],
    failed: dict[str, int],
    total: int,
    seed: int,
) -> dict[str, Shares]:
    """Print one scene/stratum block; returns the shares per metric."""
    cols = table_columns()
    both = len(rows["joint"])
    print(
        f"\n== {name}, {stratum} pairs: {total}; solved by both {both}; "
        f"failures joint {failed['joint']}, position {failed['position']}"
    )
    print(f"{'planner':10s}" + "".join(f"{LABELS[c]:>24s}" for c in cols))
    for kind in ("joint", "position"):
        v = np.array([[r[c] for c in cols] for r in rows[kind]])
        cells = "".join(
            f"{f'{v[:, i].mean():.3f} +- {v[:, i].std():.3f}':>24s}" for i in range(len(cols))
        )
        print(f"{kind:10s}{cells}")
    rng = np.random.default_rng(seed)
    out: dict[str, Shares] = {}
    print("joint-space path lower than the position baseline (win / tie / loss, 95 % CI):")
    for c in cols:
        o = paired_outcomes(
            np.array([r[c] for r in rows["joint"]]),
            np.array([r[c] for r in rows["position"]]),
            TIE_TOLERANCE[c],
        )
        sh = bootstrap_shares(o, rng)
        out[c] = sh
        print(f"    {LABELS[c]:20s} {sh.text()}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=50, help="pairs per roadmap seed")
    ap.add_argument("--seeds", type=int, default=4, help="roadmap seeds")
    args = ap.parse_args()
    print(
        "paper (bladder, one pair): proposed 31.8 / 40.3 / 0.214, position 39.5 / 47.7 / 0.256"
        " (psi_ave, psi_max deg; third column deg/mm)"
    )
    t0 = time.perf_counter()
    summary: list[tuple[str, Stratum, Shares]] = []
    for name in BUILTIN_SCENES:
        for stratum in Stratum:
            rows, failed, total = run_stratum(name, stratum, args.pairs, args.seeds)
            shares = print_table(name, stratum, rows, failed, total, seed=7)
            summary.append((name, stratum, shares["psi_ave_deg"]))
    print("\nsummary: psi_ave win rate of the joint-space planner (95 % CI)")
    for name, stratum, sh in summary:
        line = f"    {name:16s} {stratum!s:8s} {sh.text()}"
        if stratum == Stratum.PAPER:
            ok = sh.win >= TARGET[0] and sh.win_ci[0] >= TARGET[1]
            line += f"   target win >= 75 %, lower bound >= 65 %: {'met' if ok else 'NOT met'}"
        print(line)
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
