"""PNG figures: in the style of the paper's (scenes in both spaces, the movement profile) and
an operation's execution report, read back from its recording."""

from __future__ import annotations

from pathlib import Path
from typing import Any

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


# --------------------------------------------------------------------------- execution report
def write_execution_report(
    recording: Path,
    ctx: PlanningContext,
    start_mm: FloatArray,
    goal_mm: FloatArray,
    out_dir: Path,
) -> Path:
    """The execution report of one operation, read back from its recording:
    ``<out_dir>/<scene>_execution.png``.

    Top: the tip path seen from above (x-y) and from the side (x-z), planned and measured
    (from the planned and measured joints' forward kinematics), with the organs' outlines,
    the port, the start and the goal, axes to scale (equal aspect, mm). Beside them: the
    pivot error over time with its warning and hard limits. Below: per joint the planned
    trajectory, the setpoints sent and the measured joint over time (deg), the start and
    goal values marked, and the exact clearance per surface with the monitor's limits.
    Safety events are vertical lines on every time axis. Raises ``ValueError`` if the
    recording cannot be read or holds no cycles.
    """
    from service.recording import JOINT_NAMES, read_events, read_series

    names = [f"joints/{q}" for q in JOINT_NAMES] + [f"joints/{q}/planned" for q in JOINT_NAMES]
    surfaces = [str(n) for n in ctx.scene.surface_names]
    clear = [f"cycle/clearance_mm/{n}" for n in surfaces]
    limits = ["cycle/pivot_error_mm/limits", "cycle/clearance_mm/limits"]
    series = read_series(recording, [*names, "cycle/pivot_error_mm", *clear, *limits])
    if f"joints/{JOINT_NAMES[0]}" not in series:
        raise ValueError(f"{recording}: no measured joints recorded (no cycles)")
    events = read_events(recording, "events/safety")

    def joints(key: str, col: int) -> tuple[FloatArray, FloatArray]:
        """(t (N,), q (N, 5)) of ``joints/<q><key>`` column ``col`` (rows on one time base)."""
        cols = [series.get(f"joints/{q}{key}") for q in JOINT_NAMES]
        if any(c is None for c in cols):
            return np.zeros(0), np.zeros((0, 5))
        return cols[0].t_s, np.column_stack([c.values[:, col] for c in cols])  # type: ignore[union-attr]

    t_plan, q_plan = joints("/planned", 0)
    t_sp, q_sp = joints("", 0)
    t_meas, q_meas = joints("", 1)
    tip_plan = ctx.kin.forward5(q_plan)[0] if q_plan.shape[0] else np.zeros((0, 3))
    ok = np.all(np.isfinite(q_meas), axis=1)
    tip_meas = ctx.kin.forward5(q_meas[ok])[0]

    fig = plt.figure(figsize=(15, 11))
    grid = fig.add_gridspec(3, 3, height_ratios=[1.25, 1, 1])
    port = np.asarray(ctx.scene.port_mm, dtype=np.float64)
    for col, (a, b, label) in enumerate(((0, 1, "top view (x-y)"), (0, 2, "side view (x-z)"))):
        ax = fig.add_subplot(grid[0, col])
        for i, prim in enumerate(getattr(ctx.scene, "primitives", ())):
            c = np.asarray(prim.center_mm, dtype=np.float64)
            r = np.asarray(prim.radii_mm, dtype=np.float64)
            th = np.linspace(0.0, 2.0 * np.pi, 181)
            ax.plot(
                c[a] + r[a] * np.cos(th),
                c[b] + r[b] * np.sin(th),
                color=COLOURS[i % len(COLOURS)],
                lw=1.2,
                label=str(prim.name),
            )
        ax.plot(tip_plan[:, a], tip_plan[:, b], "-", c="0.55", lw=4, label="planned tip path")
        ax.plot(tip_meas[:, a], tip_meas[:, b], "-", c="#1f5fd6", lw=1.3, label="measured tip")
        ax.plot(*port[[a, b]], "k^", ms=8, label="port")
        ax.plot(start_mm[a], start_mm[b], "o", c="#27ae60", ms=9, label="start")
        ax.plot(goal_mm[a], goal_mm[b], "X", c="#c0392b", ms=10, label="goal")
        span = np.concatenate([tip_plan, tip_meas, start_mm[None], goal_mm[None]])
        lo, hi = span.min(axis=0) - 40.0, span.max(axis=0) + 40.0
        ax.set_xlim(lo[a], hi[a])
        ax.set_ylim(lo[b], hi[b])
        ax.set_aspect("equal", adjustable="box")
        ax.set(xlabel="xyz"[a] + " mm", ylabel="xyz"[b] + " mm", title=f"tip path, {label}")
        ax.grid(alpha=0.3)
        if col == 0:
            ax.legend(loc="best", fontsize=7)

    def limit_lines(ax: Any, s: Any, labels: tuple[str, str]) -> None:
        if s is None:
            return
        for col, (text, colour) in enumerate(zip(labels, ("#d62728", "#ff9f1c"), strict=True)):
            value = float(s.values[0, col])
            ax.axhline(value, color=colour, lw=1.2, label=f"{text} {value:g} mm")

    def mark_events(ax: Any) -> None:
        for t, _ in events:
            ax.axvline(t, color="#c0392b", ls="--", lw=1)
        if events:
            ax.text(
                events[0][0],
                0.97,
                " " + events[0][1][:40],
                transform=ax.get_xaxis_transform(),
                fontsize=7,
                color="#c0392b",
                va="top",
            )

    ax = fig.add_subplot(grid[0, 2])
    pe = series.get("cycle/pivot_error_mm")
    if pe is not None:
        ax.plot(pe.t_s, pe.values[:, 0], c="#b0108c", lw=1.3, label="pivot error")
    limit_lines(ax, series.get("cycle/pivot_error_mm/limits"), ("hard limit", "warning"))
    mark_events(ax)
    ax.set(xlabel="operation time s", ylabel="mm", title="pivot error (measured)")
    ax.set_ylim(bottom=0.0)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)

    for j, q in enumerate(JOINT_NAMES):
        ax = fig.add_subplot(grid[1 + j // 3, j % 3])
        if t_plan.shape[0]:
            ax.plot(t_plan, np.degrees(q_plan[:, j]), c="0.6", lw=4, label="planned")
            ax.plot(t_plan[0], np.degrees(q_plan[0, j]), "o", c="#27ae60", ms=7, label="start")
            ax.plot(t_plan[-1], np.degrees(q_plan[-1, j]), "X", c="#c0392b", ms=8, label="goal")
        ax.plot(t_sp, np.degrees(q_sp[:, j]), c="#f08c14", lw=1.2, label="setpoint sent")
        ax.plot(t_meas, np.degrees(q_meas[:, j]), c="#1f5fd6", lw=1.0, ls="--", label="measured")
        mark_events(ax)
        ax.set(xlabel="operation time s", ylabel="deg", title=f"{q}: planned / sent / measured")
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=7)

    ax = fig.add_subplot(grid[2, 2])
    for i, (name, key) in enumerate(zip(surfaces, clear, strict=True)):
        s = series.get(key)
        if s is not None:
            ax.plot(s.t_s, s.values[:, 0], c=COLOURS[i % len(COLOURS)], lw=1.3, label=name)
    limit_lines(ax, series.get("cycle/clearance_mm/limits"), ("hard limit", "warning band"))
    mark_events(ax)
    ax.set(
        xlabel="operation time s",
        ylabel="mm (log scale)",
        title="clearance of tip and shaft (exact)",
        yscale="log",
    )
    ax.set_ylim(bottom=1.0)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)

    fig.suptitle(f"{ctx.scene.name}: execution report ({recording.name})", fontsize=11)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"{ctx.scene.name}_execution.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
