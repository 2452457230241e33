"""The ``saroa`` command line. Exit code 2 and a one-line reason for bad input."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import numpy as np
import typer

from service.planning_job import BadInput, PlanningContext, parse_point_mm, plan_between

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Saroa trajectory service: plan, time, stream and guard the holder arm.",
)
scene_app = typer.Typer(no_args_is_help=True, help="Inspect scenes.")
app.add_typer(scene_app, name="scene")


def fail(message: str, code: int = 2) -> NoReturn:
    """Print a one-line reason to stderr and exit."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def emit_json(obj: Any) -> None:
    """One JSON object on stdout; NaN is never emitted (it is not JSON)."""
    typer.echo(json.dumps(obj, allow_nan=False, default=_default))


def _default(o: object) -> object:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


SceneOpt = Annotated[
    str, typer.Option("--scene", help="bladder, cholecystectomy, or a scene/mesh file")
]


@app.command()
def plan(
    scene: SceneOpt = "bladder",
    start: Annotated[str | None, typer.Option(help="start tip X,Y,Z mm (patient)")] = None,
    goal: Annotated[str | None, typer.Option(help="goal tip X,Y,Z mm (patient)")] = None,
    planner: Annotated[str, typer.Option(help="joint (the paper's) or position")] = "joint",
    seed: Annotated[int, typer.Option(help="roadmap sampling seed")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Plan a tip path between two points in a scene."""
    try:
        if planner not in ("joint", "position"):
            raise BadInput(f"--planner must be joint or position, got {planner!r}")
        ctx = PlanningContext.open(scene)
        spec_defaults = ctx.scene.export()
        start_mm = (
            parse_point_mm(start, "--start")
            if start is not None
            else np.asarray(spec_defaults["default_start_mm"], dtype=float)
        )
        goal_mm = (
            parse_point_mm(goal, "--goal")
            if goal is not None
            else np.asarray(spec_defaults["default_goal_mm"], dtype=float)
        )
        report = plan_between(ctx, start_mm, goal_mm, planner, seed)
    except BadInput as exc:
        fail(str(exc))
    res = report.result
    if res.status.value in (
        "invalid_input",
        "start_invalid",
        "goal_invalid",
        "start_unreachable",
        "goal_unreachable",
    ):
        fail(res.reason)
    out = report.to_json(ctx)
    if as_json:
        emit_json(out)
    else:
        typer.echo(f"{res.status.value}: {res.reason}")
        typer.echo(
            f"planner {res.planner}, scene {ctx.scene.name}, "
            f"build {report.build_time_s * 1e3:.0f} ms, query {report.planning_time_s * 1e3:.1f} ms"
        )
        if out["metrics"]:
            m = out["metrics"]
            typer.echo(
                f"psi_ave {m['psi_ave_deg']:.1f} deg, psi_max {m['psi_max_deg']:.1f} deg, "
                f"max dpsi/ds {m['psi_rate_max_deg_per_mm']:.3f} deg/mm"
            )
            rng = ", ".join(f"{v:.1f}" for v in m["joint_range_deg"])
            typer.echo(f"joint range (deg): {rng}")
            clear = ", ".join(f"{k} {v:.1f}" for k, v in m["min_clearance_mm"].items())
            typer.echo(f"min clearance (mm): {clear}")
    if not res.ok:
        raise typer.Exit(1)


@scene_app.command("export")
def scene_export(
    name: Annotated[str, typer.Argument(help="scene name or file")],
    as_json: Annotated[bool, typer.Option("--json", help="print JSON (the default)")] = True,
) -> None:
    """Print a scene's primitives, port and base pose as JSON."""
    try:
        ctx = PlanningContext.open(name)
    except BadInput as exc:
        fail(str(exc))
    del as_json
    emit_json(ctx.scene.export())


@app.command()
def plot(
    scene: SceneOpt = "bladder",
    start: Annotated[str | None, typer.Option(help="start tip X,Y,Z mm")] = None,
    goal: Annotated[str | None, typer.Option(help="goal tip X,Y,Z mm")] = None,
    out: Annotated[Path, typer.Option(help="output folder for the PNGs")] = Path("out"),
    seed: Annotated[int, typer.Option(help="roadmap sampling seed")] = 0,
) -> None:
    """Write the paper's figures: the scene in both spaces with a path, and the joint profile."""
    from service.plots import write_figures

    try:
        ctx = PlanningContext.open(scene)
        d = ctx.scene.export()
        s = parse_point_mm(start, "--start") if start else np.asarray(d["default_start_mm"], float)
        g = parse_point_mm(goal, "--goal") if goal else np.asarray(d["default_goal_mm"], float)
        paths = write_figures(ctx, s, g, out, seed)
    except BadInput as exc:
        fail(str(exc))
    for p in paths:
        typer.echo(str(p))


@app.command()
def run(
    scene: SceneOpt = "bladder",
    start: Annotated[str | None, typer.Option(help="start tip X,Y,Z mm")] = None,
    goal: Annotated[str | None, typer.Option(help="goal tip X,Y,Z mm")] = None,
    rate: Annotated[float, typer.Option("--rate", help="control rate, Hz")] = 250.0,
    planner: Annotated[str, typer.Option(help="joint or position")] = "joint",
    inject: Annotated[
        str | None,
        typer.Option(help="fault to inject: " + ", ".join(f.value for f in _faults())),
    ] = None,
    inject_at: Annotated[float, typer.Option("--inject-at", help="seconds into the motion")] = 1.0,
    interface: Annotated[str, typer.Option(help="python-can interface")] = "virtual",
    channel: Annotated[str | None, typer.Option(help="CAN channel (socketcan: vcan0)")] = None,
    tip_speed: Annotated[float, typer.Option(help="tip speed limit, mm/s")] = 20.0,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Plan, time and stream to the arm (the in-process simulated arm by default)."""
    from service.run_job import Fault
    from service.run_job import run as run_job

    try:
        if planner not in ("joint", "position"):
            raise BadInput(f"--planner must be joint or position, got {planner!r}")
        if not (0.0 < rate <= 1000.0):
            raise BadInput(f"--rate {rate} Hz must be in (0, 1000]")
        fault = None
        if inject is not None:
            try:
                fault = Fault(inject)
            except ValueError:
                raise BadInput(
                    f"--inject {inject!r} is not one of {', '.join(f.value for f in Fault)}"
                ) from None
        if not (inject_at >= 0.0 and math.isfinite(inject_at)):
            raise BadInput(f"--inject-at {inject_at} s must be >= 0")
        ctx = PlanningContext.open(scene)
        d = ctx.scene.export()
        s = parse_point_mm(start, "--start") if start else np.asarray(d["default_start_mm"], float)
        g = parse_point_mm(goal, "--goal") if goal else np.asarray(d["default_goal_mm"], float)
        report = run_job(
            ctx,
            s,
            g,
            planner=planner,
            rate_hz=rate,
            inject=fault,
            inject_at_s=inject_at,
            interface=interface,
            channel=channel,
            tip_speed_max_mm_s=tip_speed,
        )
    except BadInput as exc:
        fail(str(exc))
    except Exception as exc:  # bus unavailable, drive not enabling, ...: one line, exit 1
        fail(f"{type(exc).__name__}: {exc}", code=1)
    data = report.data
    if as_json:
        emit_json(data)
    else:
        typer.echo(f"{data['status']}: {data.get('reason', '')}")
        for key in (
            "planned_duration_s",
            "achieved_duration_s",
            "late_cycles",
            "trajectory_setpoints_after_trip",
            "stop_ramp_setpoints",
        ):
            if key in data:
                typer.echo(f"  {key}: {data[key]}")
        if data.get("safety_event"):
            typer.echo(f"  safety event: {data['safety_event']['reason']}")
    if data["status"] not in ("succeeded", "stopped_by_safety"):
        raise typer.Exit(1)


def _faults() -> list[Any]:
    from service.run_job import Fault

    return list(Fault)


@app.command(
    "sim-arm",
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
    add_help_option=False,
)
def sim_arm(ctx: typer.Context) -> None:
    """Run the simulated Saroa arm (five CiA 402 drives) on a CAN bus, as its own process.

    Options: --interface socketcan --channel vcan0 [--nodes 1,2,3,4,5] [--duration-s S]
    [--initial-rad a,b,c,d,e] [--robot FILE] (``saroa sim-arm --help`` lists them).
    """
    from drivers.sim_arm import main as sim_main

    raise typer.Exit(sim_main(list(ctx.args)))


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="output folder")] = Path("out"),
) -> None:
    """The main job on the embedded default: plan the bladder scene and draw it."""
    from service.plots import write_figures

    ctx = PlanningContext.open("bladder")
    d = ctx.scene.export()
    start = np.asarray(d["default_start_mm"], float)
    goal = np.asarray(d["default_goal_mm"], float)
    for kind in ("joint", "position"):
        report = plan_between(ctx, start, goal, kind, 0)
        res = report.result
        typer.echo(
            f"{kind}-space planner: {res.status.value}: {res.reason} "
            f"(build {report.build_time_s * 1e3:.0f} ms, "
            f"query {report.planning_time_s * 1e3:.1f} ms)"
        )
        if res.ok:
            m = report.to_json(ctx)["metrics"]
            typer.echo(
                f"  psi_ave {m['psi_ave_deg']:.1f} deg, psi_max {m['psi_max_deg']:.1f} deg, "
                f"max dpsi/ds {m['psi_rate_max_deg_per_mm']:.3f} deg/mm, joint range "
                + ", ".join(f"{v:.1f}" for v in m["joint_range_deg"])
                + " deg"
            )
    for p in write_figures(ctx, start, goal, out, 0):
        typer.echo(f"wrote {p}")


def main() -> None:
    """Console entry point."""
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover - interactive
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
