"""PNG figures in the style of the paper's: scenes in both spaces and the movement profile."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

from planning import cspace
from planning.planner import PlanResult
from service.planning_job import BadInput, PlanningContext

FloatArray = NDArray[np.float64]
COLOURS = ("#9aa5b1", "#c0392b", "#e98fb0", "#2e86de", "#27ae60")


def write_figures(
    ctx: PlanningContext, start_mm: FloatArray, goal_mm: FloatArray, out_dir: Path, seed: int
) -> list[Path]:
    """Plan with both planners and write ``<scene>_spaces.png`` and ``<scene>_profile.png``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, PlanResult] = {}
    for kind in ("joint", "position"):
        res = ctx.planner(kind, seed).plan(start_mm, goal_mm)
        if res.status.value in (
            "start_invalid",
            "goal_invalid",
            "start_unreachable",
            "goal_unreachable",
            "invalid_input",
        ):
            raise BadInput(res.reason)
        results[kind] = res
    mesh = cspace.map_boundary(ctx.scene, ctx.kin, 5000)
    names = ctx.scene.surface_names
    port = ctx.scene.port_mm

    fig = plt.figure(figsize=(13, 6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    for i, name in enumerate(names):
        sel = mesh.primitive == i
        ax.scatter(*mesh.x_mm[sel].T, s=1, c=COLOURS[i % len(COLOURS)], alpha=0.35, label=name)
    for kind, style in (("joint", "-"), ("position", "--")):
        r = results[kind]
        if r.ok:
            ax.plot(
                *r.tip_mm.T,
                style,
                lw=2.5,
                c="k" if kind == "joint" else "#2e86de",
                label=f"{kind}-space path",
            )
    ax.scatter(*port, c="k", marker="^", s=60, label="port")
    ax.set(xlabel="x mm", ylabel="y mm", zlabel="z mm", title=f"{ctx.scene.name}: position space")
    ax.legend(loc="upper left", fontsize=7)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    qd = np.degrees(mesh.q_rad)
    for i, name in enumerate(names):
        sel = mesh.primitive == i
        ax2.scatter(*qd[sel].T, s=1, c=COLOURS[i % len(COLOURS)], alpha=0.35, label=name)
    for kind, style in (("joint", "-"), ("position", "--")):
        r = results[kind]
        if r.ok:
            ax2.plot(
                *np.degrees(r.q_rad[:, :3]).T,
                style,
                lw=2.5,
                c="k" if kind == "joint" else "#2e86de",
                label=f"{kind}-space path",
            )
    ax2.set(xlabel="q1 deg", ylabel="q2 deg", zlabel="q3 deg", title="joint space (dQ_a)")
    ax2.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    spaces = out_dir / f"{ctx.scene.name}_spaces.png"
    fig.savefig(spaces, dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax_p, kind in zip(axes, ("position", "joint"), strict=True):
        r = results[kind]
        if r.ok:
            s = np.linspace(0.0, 1.0, r.q_rad.shape[0])
            for j in range(5):
                ax_p.plot(s, np.degrees(r.q_rad[:, j]), label=f"q{j + 1}")
        title = "position space" if kind == "position" else "joint space (proposed)"
        ax_p.set(
            title=f"{title}: {r.status.value}", xlabel="path parameter", ylabel="joint angle deg"
        )
        ax_p.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    profile = out_dir / f"{ctx.scene.name}_profile.png"
    fig.savefig(profile, dpi=110)
    plt.close(fig)
    return [spaces, profile]
