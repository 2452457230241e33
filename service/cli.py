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


MAX_POINTS_BYTES = 16 * 1024 * 1024


@app.command()
def reach(
    points: Annotated[str, typer.Option("--points", help="JSON list of [x, y, z] mm; - = stdin")],
    scene: SceneOpt = "bladder",
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Per tip point: reachable with the pivot constraint, or the reason (docking check)."""
    from planning import reach as rc

    try:
        ctx = PlanningContext.open(scene)
        try:
            raw = sys.stdin.buffer.read(MAX_POINTS_BYTES + 1) if points == "-" else b""
            if points != "-":
                with Path(points).open("rb") as fh:
                    raw = fh.read(MAX_POINTS_BYTES + 1)
        except OSError as exc:
            raise BadInput(f"--points {points}: {exc.strerror or exc}") from None
        if len(raw) > MAX_POINTS_BYTES:
            raise BadInput(f"--points: more than {MAX_POINTS_BYTES} bytes")
        try:
            tips = rc.parse_tip_list(json.loads(raw))
        except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError too
            raise BadInput(f"--points: {str(exc).splitlines()[0]}") from None
    except BadInput as exc:
        fail(str(exc))
    verdicts = rc.classify_tips(ctx.kin, ctx.scene, tips)
    n_ok = sum(v.reachable for v in verdicts)
    if as_json:
        emit_json(
            {"scene": ctx.scene.name, "reachable": n_ok, "points": [v.as_dict() for v in verdicts]}
        )
        return
    for v in verdicts:
        x, y, z = v.tip_mm_patient
        typer.echo(f"({x:.1f}, {y:.1f}, {z:.1f}) mm: {v.reason}")
    typer.echo(f"{n_ok} of {len(verdicts)} reachable in {ctx.scene.name}")


@app.command()
def dock(
    scene: SceneOpt = "bladder",
    keep: Annotated[
        list[str] | None, typer.Option("--keep", help="X,Y,Z mm that must stay reachable")
    ] = None,
    seed: Annotated[int, typer.Option(help="search seed")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Search the cart placement with the best worst-sector coverage (tilt <= 45 deg)."""
    from planning import reach as rc

    try:
        ctx = PlanningContext.open(scene)
        kept = [parse_point_mm(k, "--keep").tolist() for k in keep or []]
    except BadInput as exc:
        fail(str(exc))
    res = rc.dock(ctx.robot, ctx.scene, keep_mm=kept, seed=seed)
    if as_json:
        emit_json(res.as_dict())
        return
    typer.echo(res.coverage.table())
    for p, ok in zip(res.keep_mm, res.keep_reachable, strict=True):
        state = "reachable" if ok else "NOT reachable"
        typer.echo(f"keeps ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm: {state}")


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
            "cycles_skipped",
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


client_app = typer.Typer(no_args_is_help=True, help="Talk to a running saroa serve.")
app.add_typer(client_app, name="client")
ConnectOpt = Annotated[str, typer.Option("--connect", help="service endpoint")]
PrefixOpt = Annotated[str, typer.Option("--key-prefix", help="key prefix")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print the reply as one JSON object")]


@app.command()
def serve(
    config: Annotated[Path | None, typer.Option("--config", help="TOML settings file")] = None,
    listen: Annotated[str | None, typer.Option("--listen", help="zenoh endpoint")] = None,
    print_config: Annotated[bool, typer.Option(help="print the settings and exit")] = False,
) -> None:
    """Run the plan-and-execute service until SIGTERM/SIGINT (then a controlled stop)."""
    import logging

    from service.server import serve_forever
    from service.settings import load_settings

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        settings = load_settings(config, listen=listen)
    except ValueError as exc:
        fail(str(exc).splitlines()[0] if str(exc) else repr(exc))
    if print_config:
        typer.echo(settings.model_dump_json(indent=2))
        return
    raise typer.Exit(serve_forever(settings))


@app.command()
def schema() -> None:
    """Print the JSON Schemas of every zenoh payload."""
    from service.api import json_schemas

    emit_json(json_schemas())


@app.command()
def replay(
    file: Annotated[Path, typer.Argument(help="an operation's .rrd recording")],
    check: Annotated[bool, typer.Option("--check", help="verify and summarise only")] = False,
) -> None:
    """Open a recording in the rerun viewer, or check that it loads."""
    from service.recording import check_recording, open_viewer

    if not file.exists():
        fail(f"recording {file} does not exist")
    if check:
        summary = check_recording(file)
        typer.echo(f"{summary.status.value}: {summary.reason}")
        typer.echo(
            f"chunks {summary.n_chunks}, rows {summary.n_rows}, "
            f"entities {len(summary.entity_paths)}"
        )
        for path in summary.entity_paths:
            typer.echo(f"  {path}")
        if not summary.ok:
            raise typer.Exit(1)
        return
    proc = open_viewer(file)
    raise typer.Exit(proc.wait())


def _client(connect: str, prefix: str) -> Any:
    from service.client import SaroaClient

    try:
        return SaroaClient(connect, key_prefix=prefix)
    except RuntimeError as exc:
        fail(str(exc))


def _target(tip: str | None, joints: str | None, label: str) -> Any:
    from service import api

    if tip and joints:
        raise BadInput(f"{label}: give a tip or joints, not both")
    if tip:
        p = parse_point_mm(tip, f"--{label}")
        return api.TipTarget(tip_mm=(float(p[0]), float(p[1]), float(p[2])))
    if joints:
        parts = joints.split(",")
        if len(parts) != 5:
            raise BadInput(f"--{label}-joints: expected 5 comma-separated angles in rad")
        vals = tuple(float(v) for v in parts)
        if not all(math.isfinite(v) for v in vals):
            raise BadInput(f"--{label}-joints: angles must be finite")
        return api.JointTarget(joints_rad=vals)
    return None


def _plan_request(
    scene: str,
    start: str | None,
    goal: str | None,
    goal_joints: str | None,
    planner: str,
    vel: float,
    acc: float,
    plan_only: bool = False,
) -> Any:
    from pydantic import ValidationError

    from service import api

    target = _target(goal, goal_joints, "goal")
    if target is None:
        raise BadInput("--goal X,Y,Z or --goal-joints is required")
    try:
        return api.PlanRequest(
            scene=scene,
            start=_target(start, None, "start"),
            goal=target,
            planner=planner,
            velocity_scaling=vel,
            acceleration_scaling=acc,
            plan_only=plan_only,
        )
    except ValidationError as exc:
        e = exc.errors()[0]
        raise BadInput(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}") from None


@client_app.command("plan")
def client_plan(
    goal: Annotated[str | None, typer.Option(help="goal tip X,Y,Z mm")] = None,
    goal_joints: Annotated[str | None, typer.Option(help="goal joints, 5 rad")] = None,
    start: Annotated[str | None, typer.Option(help="start tip (default: measured)")] = None,
    scene: Annotated[str, typer.Option(help="scene name")] = "bladder",
    planner: Annotated[str, typer.Option(help="joint or position")] = "joint",
    velocity_scaling: Annotated[float, typer.Option()] = 1.0,
    acceleration_scaling: Annotated[float, typer.Option()] = 1.0,
    connect: ConnectOpt = "tcp/127.0.0.1:7447",
    key_prefix: PrefixOpt = "saroa/arm1",
    as_json: JsonOpt = False,
) -> None:
    """Plan (and time) a move; prints the plan id."""
    from service.client import ServiceError

    try:
        req = _plan_request(
            scene, start, goal, goal_joints, planner, velocity_scaling, acceleration_scaling
        )
    except BadInput as exc:
        fail(str(exc))
    with _client(connect, key_prefix) as c:
        try:
            resp = c.plan(req)
        except ServiceError as exc:
            fail(str(exc), code=1)
    if as_json:
        typer.echo(resp.model_dump_json())
    else:
        typer.echo(
            f"{resp.status}: {resp.reason}; plan_id {resp.plan_id}; "
            f"duration {resp.duration_s} s; planning {resp.planning_time_s * 1e3:.0f} ms"
        )
    if resp.status != "success":
        raise typer.Exit(1)


def _echo_accepted(resp: Any, as_json: bool) -> NoReturn:
    """Print an ``ExecuteResponse`` (JSON, or one line) and exit 0 if it was accepted."""
    typer.echo(
        resp.model_dump_json()
        if as_json
        else f"{'accepted' if resp.accepted else 'rejected'}: {resp.reason} "
        f"{resp.operation_id or ''}"
    )
    raise typer.Exit(0 if resp.accepted else 1)


@client_app.command("execute")
def client_execute(
    plan_id: Annotated[str | None, typer.Option(help="a stored plan's id")] = None,
    goal: Annotated[str | None, typer.Option(help="or plan inline: goal tip X,Y,Z mm")] = None,
    goal_joints: Annotated[str | None, typer.Option(help="goal joints, 5 rad")] = None,
    scene: Annotated[str, typer.Option(help="scene name")] = "bladder",
    planner: Annotated[str, typer.Option(help="joint or position")] = "joint",
    velocity_scaling: Annotated[float, typer.Option()] = 1.0,
    acceleration_scaling: Annotated[float, typer.Option()] = 1.0,
    preempt: Annotated[bool, typer.Option(help="stop a running operation first")] = False,
    wait: Annotated[bool, typer.Option("--wait", help="follow to the end")] = False,
    connect: ConnectOpt = "tcp/127.0.0.1:7447",
    key_prefix: PrefixOpt = "saroa/arm1",
    as_json: JsonOpt = False,
) -> None:
    """Execute a stored plan or an inline plan request."""
    from rich.progress import Progress

    from service import api
    from service.client import ServiceError

    try:
        plan = None
        if plan_id is None:
            plan = _plan_request(
                scene, None, goal, goal_joints, planner, velocity_scaling, acceleration_scaling
            )
        req = api.ExecuteRequest(plan_id=plan_id, plan=plan, preempt=preempt)
    except (BadInput, ValueError) as exc:
        fail(str(exc).splitlines()[0])
    with _client(connect, key_prefix) as c:
        try:
            if not wait:
                _echo_accepted(c.execute(req), as_json)
            with Progress(disable=as_json, transient=True) as bar:
                task = bar.add_task("executing", total=1.0)
                resp, final = c.execute_and_wait(
                    req, on_progress=lambda u: bar.update(task, completed=u.progress)
                )
        except ServiceError as exc:
            fail(str(exc), code=1)
    out = {"execute": resp.model_dump(), "final": final.model_dump() if final else None}
    if as_json:
        emit_json(out)
    else:
        typer.echo(
            f"{final.result if final else 'rejected'}: {final.reason if final else resp.reason}"
        )
    raise typer.Exit(0 if final is not None and final.result == "succeeded" else 1)


@client_app.command("recover")
def client_recover(
    wait: Annotated[bool, typer.Option("--wait", help="follow to the end")] = False,
    connect: ConnectOpt = "tcp/127.0.0.1:7447",
    key_prefix: PrefixOpt = "saroa/arm1",
    as_json: JsonOpt = False,
) -> None:
    """After a stop left the forceps axis off the port (reset refused with the pivot error):
    realign it with a short monitored move, then reset."""
    from rich.progress import Progress

    from service.client import ServiceError

    with _client(connect, key_prefix) as c:
        try:
            if not wait:
                _echo_accepted(c.recover(), as_json)
            with Progress(disable=as_json, transient=True) as bar:
                task = bar.add_task("realigning", total=1.0)
                resp, final = c.recover_and_wait(
                    on_progress=lambda u: bar.update(task, completed=u.progress)
                )
            state = c.state()
        except ServiceError as exc:
            fail(str(exc), code=1)
    out = {
        "recover": resp.model_dump(),
        "final": final.model_dump() if final else None,
        "state": state.model_dump(),
    }
    if as_json:
        emit_json(out)
    else:
        typer.echo(
            f"{final.result if final else 'rejected'}: {final.reason if final else resp.reason}"
            f" ({state.operating_state}: {state.reason})"
        )
    aligned = final is not None and final.result == "succeeded"
    raise typer.Exit(0 if aligned and state.operating_state == "ENABLED" else 1)


def _command(name: str, connect: str, key_prefix: str, as_json: bool) -> None:
    from service.client import ServiceError

    with _client(connect, key_prefix) as c:
        try:
            resp = c.state() if name == "state" else c.command(name)
        except ServiceError as exc:
            fail(str(exc), code=1)
    if as_json:
        typer.echo(resp.model_dump_json())
    elif name == "state":
        typer.echo(f"{resp.operating_state}: {resp.reason}")
    else:
        typer.echo(f"{'ok' if resp.ok else 'refused'}: {resp.reason} ({resp.operating_state})")
    if name != "state" and not resp.ok:
        raise typer.Exit(1)


def _register(name: str, doc: str) -> None:
    def cmd(
        connect: ConnectOpt = "tcp/127.0.0.1:7447",
        key_prefix: PrefixOpt = "saroa/arm1",
        as_json: JsonOpt = False,
    ) -> None:
        _command(name, connect, key_prefix, as_json)

    cmd.__doc__ = doc
    client_app.command(name)(cmd)


for _name, _doc in (
    ("cancel", "Controlled stop of the running operation (or end a paused one)."),
    ("pause", "Controlled stop along the path; the operation stays open (PAUSED)."),
    ("resume", "Continue the paused operation along the rest of its path."),
    ("estop", "Quick stop (CiA 402) now."),
    ("enable", "Enable the drives (holding position)."),
    ("disable", "Disable the drives."),
    ("reset", "Clear a latched safety fault (only if the arm is clean and at rest)."),
    ("state", "Print the service's state snapshot."),
):
    _register(_name, _doc)


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="output folder")] = Path("out"),
    listen: Annotated[str, typer.Option(help="zenoh endpoint")] = "tcp/127.0.0.1:7447",
) -> None:
    """The main job on the embedded default: the service in-process with the simulated arm on
    the virtual bus; one plan-and-execute over zenoh for the bladder scene; a summary."""
    from service.demo import run_demo

    try:
        summary = run_demo(out, listen)
    except RuntimeError as exc:
        fail(str(exc), code=1)
    for line in summary.lines():
        typer.echo(line)
    if not summary.ok:
        raise typer.Exit(1)


def main() -> None:
    """Console entry point."""
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover - interactive
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
