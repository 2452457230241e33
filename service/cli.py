"""The ``saroa`` command line. Exit code 2 and a one-line reason for bad input."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import numpy as np
import typer

from safety.config import CONTROL_RATE_HZ, TIP_SPEED_MAX_MM_S
from service.planning_job import BadInput, PlanningContext, parse_point_mm, plan_between

# rich_markup_mode=None: click's help, where a flag shows as a flag (``--json``), not as
# ``--json <bool>`` (typer's rich help prints a metavar for every option)
app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="Saroa trajectory service: plan, time, stream and guard the holder arm.",
)
scene_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Inspect scenes.")
app.add_typer(scene_app, name="scene")

#: ``saroa run``'s exit code when the safety monitor stopped the motion (2: bad input).
EXIT_STOPPED_BY_SAFETY = 3


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"saroa {version('saroa-trajectory')}")
        raise typer.Exit(0)


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="print the version and exit"
        ),
    ] = False,
) -> None:
    """Saroa trajectory service: plan, time, stream and guard the holder arm."""
    del version


def human(value: object, digits: int = 2) -> str:
    """A value for people: floats rounded (``10.14``), None as ``-``."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}" if math.isfinite(value) else str(value)
    if isinstance(value, list | tuple):
        return ", ".join(human(v, digits) for v in value)
    return str(value)


def status_line(status: str, reason: str | None, extra: str = "") -> str:
    """``status: reason extra``, without repeating the status word (``accepted: accepted``)
    or printing a missing reason."""
    r = (reason or "").strip()
    if r.lower() == status.lower():
        r = ""
    elif r.lower().startswith(status.lower() + ":"):
        r = r[len(status) + 1 :].strip()
    text = f"{status}: {r}" if r else status
    return f"{text} {extra}".strip()


def fail(message: str, code: int = 2) -> NoReturn:
    """Print a one-line reason to stderr and exit."""
    text = "; ".join(line.strip() for line in message.splitlines() if line.strip())
    typer.echo(f"error: {text.removeprefix('error: ')}", err=True)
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
    from planning.timing import time_parameterize, trajectory_json

    traj = time_parameterize(report.result.q_rad, ctx.robot, ctx.kin) if report.result.ok else None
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
    out["trajectory"] = None if traj is None else trajectory_json(traj)
    if as_json:
        emit_json(out)
    else:
        typer.echo(f"{res.status.value}: {res.reason}")
        if traj is not None:
            typer.echo(f"trajectory {traj.status.value}: {traj.reason}")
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
    if not res.ok or (traj is not None and not traj.ok):
        raise typer.Exit(1)


@scene_app.command("export")
def scene_export(
    name: Annotated[str, typer.Argument(help="scene name or file")],
    as_json: Annotated[
        bool, typer.Option("--json/--no-json", help="print JSON (the default), or a summary")
    ] = True,
) -> None:
    """Print a scene's primitives, port and base pose (JSON, or a summary for people)."""
    try:
        ctx = PlanningContext.open(name)
    except BadInput as exc:
        fail(str(exc))
    d: dict[str, Any] = dict(ctx.scene.export())
    if as_json:
        emit_json(d)
        return
    typer.echo(f"scene {ctx.scene.name}: port at ({human(d.get('port_mm'), 1)}) mm")
    for prim in d.get("primitives", []):
        kind = prim.get("kind") or prim.get("type") or "primitive"
        size = prim.get("radii_mm")
        typer.echo(
            f"  {prim.get('name', '?')}: {kind}"
            + (f", radii ({human(size, 1)}) mm" if size is not None else "")
        )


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
    rate: Annotated[float, typer.Option("--rate", help="control rate, Hz")] = CONTROL_RATE_HZ,
    planner: Annotated[str, typer.Option(help="joint or position")] = "joint",
    inject: Annotated[
        str | None,
        typer.Option(help="fault to inject: " + ", ".join(f.value for f in _faults())),
    ] = None,
    inject_at: Annotated[float, typer.Option("--inject-at", help="seconds into the motion")] = 1.0,
    interface: Annotated[str, typer.Option(help="python-can interface")] = "virtual",
    channel: Annotated[str | None, typer.Option(help="CAN channel (socketcan: vcan0)")] = None,
    tip_speed: Annotated[float, typer.Option(help="tip speed limit, mm/s")] = TIP_SPEED_MAX_MM_S,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    realtime: Annotated[
        bool,
        typer.Option(
            "--realtime/--no-realtime",
            help="the control process at SCHED_FIFO with mlockall where allowed; "
            "--no-realtime: at this process's priority (a one-CPU test guest)",
        ),
    ] = True,
) -> None:
    """Plan, time and stream through the control process (by default to the simulated arm,
    in a process of its own).

    Exit code 0 when the motion succeeded, 3 when the safety monitor stopped it, 2 for bad
    input, 1 for any other failure."""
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
            scene_arg=scene,
            realtime=realtime,
        )
    except BadInput as exc:
        fail(str(exc))
    except Exception as exc:  # bus unavailable, drive not enabling, ...: one line, exit 1
        fail(f"{type(exc).__name__}: {exc}", code=1)
    data = report.data
    if as_json:
        emit_json(data)
    else:
        typer.echo(status_line(str(data["status"]), data.get("reason")))
        for key in (
            "planned_duration_s",
            "achieved_duration_s",
            "late_cycles",
            "cycles_skipped",
            "trajectory_setpoints_after_trip",
            "stop_ramp_setpoints",
        ):
            if data.get(key) is not None:
                typer.echo(f"  {key}: {human(data[key])}")
        if data.get("safety_event"):
            typer.echo(f"  safety event: {data['safety_event']['reason']}")
    if data["status"] == "stopped_by_safety":
        raise typer.Exit(EXIT_STOPPED_BY_SAFETY)
    if data["status"] != "succeeded":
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


client_app = typer.Typer(
    no_args_is_help=True, rich_markup_mode=None, help="Talk to a running saroa serve."
)
app.add_typer(client_app, name="client")
ConnectOpt = Annotated[
    str | None,
    typer.Option(
        "--connect",
        help="service (or router) endpoint; default: the --zenoh-config's, else tcp/127.0.0.1:7447",
    ),
]
PrefixOpt = Annotated[str, typer.Option("--key-prefix", help="the service's key prefix")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print the reply as one JSON object")]
ZenohConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--zenoh-config",
        help="a client zenoh config (json5): TLS keys and endpoints, e.g. operator.json5 "
        "from saroa security init",
    ),
]
VelOpt = Annotated[float, typer.Option(help="fraction of the joints' velocity limits (0, 1]")]
AccOpt = Annotated[float, typer.Option(help="fraction of the joints' acceleration limits (0, 1]")]


@app.command()
def serve(
    config: Annotated[
        list[Path] | None,
        typer.Option("--config", help="TOML settings file; repeat to layer (later wins)"),
    ] = None,
    listen: Annotated[str | None, typer.Option("--listen", help="zenoh endpoint")] = None,
    data_dir: Annotated[
        Path | None,
        typer.Option(
            "--data-dir",
            help="the folder for the journal, recordings and lock "
            "(default $XDG_STATE_HOME/saroa, i.e. ~/.local/state/saroa)",
        ),
    ] = None,
    print_config: Annotated[
        bool, typer.Option("--print-config", help="print the settings and exit")
    ] = False,
) -> None:
    """Run the plan-and-execute service until SIGTERM/SIGINT (then a controlled stop).

    Logs one line per request and per operation outcome on stderr; exits within 2 s of
    SIGTERM. A second serve on the same data folder exits 1 at once."""
    from service.serve_main import serve as serve_main
    from service.serve_main import setup_logging
    from service.settings import load_settings

    setup_logging()
    try:
        settings = load_settings(config, listen=listen, data_dir=data_dir)
    except ValueError as exc:
        fail(str(exc) or repr(exc))
    if print_config:
        typer.echo(settings.model_dump_json(indent=2))
        return
    raise typer.Exit(serve_main(settings))


security_app = typer.Typer(
    no_args_is_help=True,
    rich_markup_mode=None,
    help="A deployment's certificates, access rules and zenoh configs.",
)
app.add_typer(security_app, name="security")


@security_app.command("init")
def security_init(
    folder: Annotated[Path, typer.Argument(help="the folder to write (created, mode 0700)")],
    key_prefix: Annotated[
        list[str] | None,
        typer.Option(
            "--key-prefix",
            help="a service's key prefix; repeat for several arms (needs --router)",
        ),
    ] = None,
    router: Annotated[
        str | None,
        typer.Option(
            help="services and clients meet at a zenoh router at this endpoint "
            "(e.g. tls/localhost:7447), which enforces the rules; writes router.json5",
        ),
    ] = None,
    listen: Annotated[
        str | None,
        typer.Option(help="without a router: the service's listener (tls/localhost:7447)"),
    ] = None,
    host: Annotated[
        list[str] | None,
        typer.Option(
            "--host",
            help="a name or address the service/router is reached at (certificate SAN); "
            "repeat; default localhost and 127.0.0.1",
        ),
    ] = None,
    days: Annotated[int, typer.Option(help="certificate lifetime, days")] = 365,
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing CA")] = False,
) -> None:
    """Write a CA, certificates for the service, an operator and an observer, and the
    matching configs: serve.toml (saroa serve --config), operator.json5 and observer.json5
    (saroa client --zenoh-config)."""
    from service.security import init_security

    try:
        res = init_security(
            folder,
            key_prefixes=key_prefix or ["saroa/arm1"],
            router=router,
            listen=listen,
            hosts=host or ["localhost", "127.0.0.1"],
            days=days,
            force=force,
        )
    except (ValueError, FileExistsError) as exc:
        fail(str(exc))
    for p in res.files:
        if p.suffix in (".toml", ".json5"):
            typer.echo(str(p))
    typer.echo(f"keys are owner-only; keep {folder / 'ca.key'} offline once done")


@app.command()
def schema() -> None:
    """Print the JSON Schemas of every zenoh payload."""
    from service.api import json_schemas

    emit_json(json_schemas())


@app.command("journal")
def journal_cmd(
    journal: Annotated[
        Path | None,
        typer.Option("--journal", help="the journal file (default: the settings' journal_path)"),
    ] = None,
    config: Annotated[Path | None, typer.Option("--config", help="TOML settings file")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """List the journal's operations: start, end, result and reason (interrupted included)."""
    from service.journal import JournalError, journal_report

    if journal is None:
        from service.settings import load_settings

        try:
            journal = load_settings(config).journal_path
        except ValueError as exc:
            fail(str(exc).splitlines()[0] if str(exc) else repr(exc))
    try:
        report = journal_report(journal)
    except JournalError as exc:
        fail(str(exc))
    if as_json:
        emit_json(report.to_json())
    else:
        for line in report.lines():
            typer.echo(line)


@app.command()
def replay(
    file: Annotated[Path, typer.Argument(help="an operation's .rrd recording")],
    check: Annotated[bool, typer.Option("--check", help="verify and summarise only")] = False,
    web: Annotated[
        bool,
        typer.Option(
            "--web",
            help="serve rerun's web viewer on 127.0.0.1 (headless hosts) and print its URL; "
            "Ctrl-C or SIGTERM stops it",
        ),
    ] = False,
) -> None:
    """Open a recording in the rerun viewer, serve it to a browser, or check that it loads."""
    from service.recording import CYCLE_ENTITY, check_recording, open_viewer, serve_web

    if not file.exists():
        fail(f"recording {file} does not exist")
    if check:
        summary = check_recording(file)
        typer.echo(f"{summary.status.value}: {summary.reason}")
        typer.echo(
            f"chunks {summary.n_chunks}, rows {summary.n_rows}, "
            f"entities {len(summary.entity_paths)}, "
            f"cycles {summary.rows_per_entity.get(CYCLE_ENTITY, 0)}"
        )
        typer.echo(
            "blueprint: "
            + (", ".join(summary.blueprint_views) if summary.has_blueprint else "none")
        )
        for path in summary.entity_paths:
            typer.echo(f"  {path}")
        if not summary.ok:
            raise typer.Exit(1)
        return
    if web:
        _serve_replay(file, serve_web)
        return
    proc = open_viewer(file)
    raise typer.Exit(proc.wait())


def _serve_replay(file: Path, serve_web: Any) -> None:
    """``replay --web``: serve until SIGINT/SIGTERM (exit 0) or until rerun exits (its code)."""
    import signal
    import threading

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        server = serve_web(file)
    except (OSError, RuntimeError) as exc:
        fail(str(exc), 1)
    with server:
        http_port = server.http_addr.rsplit(":", 1)[-1]
        grpc_port = server.grpc_addr.rsplit(":", 1)[-1]
        typer.echo(f"rerun web viewer on {server.http_addr} (loopback only): open")
        typer.echo(f"  {server.url}")
        typer.echo(
            f"  from another machine: ssh -L {http_port}:127.0.0.1:{http_port} "
            f"-L {grpc_port}:127.0.0.1:{grpc_port} THIS_HOST, then open the URL there"
        )
        typer.echo("  (add &renderer=webgl for a browser without WebGPU; Ctrl-C stops)")
        while not stop.wait(0.2):
            if server.process.poll() is not None:
                fail(f"rerun --serve-web exited with code {server.process.returncode}", 1)


def _client(connect: str | None, prefix: str, zenoh_config: Path | None = None) -> Any:
    from service.client import SaroaClient
    from service.zenoh_edge import ZenohConfigError

    try:
        return SaroaClient(connect, key_prefix=prefix, zenoh_config=zenoh_config)
    except ZenohConfigError as exc:
        fail(str(exc))
    except RuntimeError as exc:
        fail(str(exc), code=1)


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
    include_trajectory: bool = False,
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
            include_trajectory=include_trajectory,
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
    velocity_scaling: VelOpt = 1.0,
    acceleration_scaling: AccOpt = 1.0,
    connect: ConnectOpt = None,
    key_prefix: PrefixOpt = "saroa/arm1",
    zenoh_config: ZenohConfigOpt = None,
    as_json: JsonOpt = False,
    trajectory: Annotated[
        bool, typer.Option("--trajectory", help="the reply carries the timed trajectory")
    ] = False,
) -> None:
    """Plan (and time) a move; prints the plan id."""
    from service.client import ServiceError

    try:
        req = _plan_request(
            scene,
            start,
            goal,
            goal_joints,
            planner,
            velocity_scaling,
            acceleration_scaling,
            include_trajectory=trajectory,
        )
    except BadInput as exc:
        fail(str(exc))
    with _client(connect, key_prefix, zenoh_config) as c:
        try:
            resp = c.plan(req)
        except ServiceError as exc:
            fail(str(exc), code=1)
    if as_json:
        typer.echo(resp.model_dump_json())
    else:
        extra = [f"planning {resp.planning_time_s * 1e3:.0f} ms"]
        if resp.plan_id:
            extra.insert(0, f"plan_id {resp.plan_id}")
        if resp.duration_s is not None:
            extra.insert(1, f"duration {human(resp.duration_s)} s")
        typer.echo(status_line(resp.status, resp.reason) + "; " + "; ".join(extra))
        if resp.trajectory is not None:
            typer.echo(f"trajectory {resp.trajectory['status']}: {resp.trajectory['reason']}")
    if resp.status != "success":
        raise typer.Exit(1)


def _echo_accepted(resp: Any, as_json: bool) -> NoReturn:
    """Print an ``ExecuteResponse`` (JSON, or one line) and exit 0 if it was accepted."""
    status = "accepted" if resp.accepted else "rejected"
    op = f"(operation {resp.operation_id})" if resp.operation_id else ""
    typer.echo(resp.model_dump_json() if as_json else status_line(status, resp.reason, op))
    raise typer.Exit(0 if resp.accepted else 1)


def _follow_display(bar: Any, task: Any, label: str) -> Any:
    """A progress callback: the bar's fraction, and PAUSED while the operation is paused."""

    def on_update(u: Any) -> None:
        if u.phase == "paused":
            bar.update(task, description="PAUSED", completed=u.progress)
        elif u.phase == "resumed":
            bar.update(task, description=label, completed=u.progress)
        else:
            bar.update(task, completed=u.progress)

    return on_update


def _echo_final(final: Any, fallback_reason: str, suffix: str = "") -> None:
    """The final result, its main metrics rounded for people, and the recording's path."""
    if final is None:
        typer.echo(status_line("rejected", fallback_reason))
        return
    typer.echo(status_line(final.result or "finished", final.reason) + suffix)
    m = final.metrics or {}
    shown = [
        f"{k}: {human(m[k])}"
        for k in sorted(m)
        if k.endswith(("_s", "_mm", "_deg", "_rad")) and isinstance(m[k], int | float)
    ]
    if shown:
        typer.echo("  " + "; ".join(shown))
    if m.get("recording"):
        typer.echo(f"  recording: {m['recording']}")


@client_app.command("execute")
def client_execute(
    plan_id: Annotated[str | None, typer.Option(help="a stored plan's id")] = None,
    goal: Annotated[str | None, typer.Option(help="or plan inline: goal tip X,Y,Z mm")] = None,
    goal_joints: Annotated[str | None, typer.Option(help="goal joints, 5 rad")] = None,
    scene: Annotated[str, typer.Option(help="scene name")] = "bladder",
    planner: Annotated[str, typer.Option(help="joint or position")] = "joint",
    velocity_scaling: VelOpt = 1.0,
    acceleration_scaling: AccOpt = 1.0,
    preempt: Annotated[
        bool, typer.Option("--preempt", help="stop a running operation first")
    ] = False,
    wait: Annotated[bool, typer.Option("--wait", help="follow to the end")] = False,
    connect: ConnectOpt = None,
    key_prefix: PrefixOpt = "saroa/arm1",
    zenoh_config: ZenohConfigOpt = None,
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
    with _client(connect, key_prefix, zenoh_config) as c:
        try:
            if not wait:
                _echo_accepted(c.execute(req), as_json)
            with Progress(disable=as_json, transient=True) as bar:
                task = bar.add_task("executing", total=1.0)
                resp, final = c.execute_and_wait(
                    req, on_progress=_follow_display(bar, task, "executing")
                )
        except ServiceError as exc:
            fail(str(exc), code=1)
    out = {"execute": resp.model_dump(), "final": final.model_dump() if final else None}
    if as_json:
        emit_json(out)
    else:
        _echo_final(final, resp.reason)
    raise typer.Exit(0 if final is not None and final.result == "succeeded" else 1)


@client_app.command("recover")
def client_recover(
    wait: Annotated[bool, typer.Option("--wait", help="follow to the end")] = False,
    connect: ConnectOpt = None,
    key_prefix: PrefixOpt = "saroa/arm1",
    zenoh_config: ZenohConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """After a stop left the forceps axis off the port (reset refused with the pivot error):
    realign it with a short monitored move, then reset."""
    from rich.progress import Progress

    from service.client import ServiceError

    with _client(connect, key_prefix, zenoh_config) as c:
        try:
            if not wait:
                _echo_accepted(c.recover(), as_json)
            with Progress(disable=as_json, transient=True) as bar:
                task = bar.add_task("realigning", total=1.0)
                resp, final = c.recover_and_wait(
                    on_progress=_follow_display(bar, task, "realigning")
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
        _echo_final(final, resp.reason, f" ({status_line(state.operating_state, state.reason)})")
    aligned = final is not None and final.result == "succeeded"
    raise typer.Exit(0 if aligned and state.operating_state == "ENABLED" else 1)


def _command(
    name: str, connect: str | None, key_prefix: str, as_json: bool, zenoh_config: Path | None
) -> None:
    from service.client import ServiceError

    with _client(connect, key_prefix, zenoh_config) as c:
        try:
            resp = c.state() if name == "state" else c.command(name)
        except ServiceError as exc:
            fail(str(exc), code=1)
    if as_json:
        typer.echo(resp.model_dump_json())
    elif name == "state":
        typer.echo(status_line(resp.operating_state, resp.reason))
    else:
        typer.echo(
            status_line("ok" if resp.ok else "refused", resp.reason, f"({resp.operating_state})")
        )
    if name != "state" and not resp.ok:
        raise typer.Exit(1)


def _register(name: str, doc: str) -> None:
    def cmd(
        connect: ConnectOpt = None,
        key_prefix: PrefixOpt = "saroa/arm1",
        zenoh_config: ZenohConfigOpt = None,
        as_json: JsonOpt = False,
    ) -> None:
        _command(name, connect, key_prefix, as_json, zenoh_config)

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
    ("hold", "Stop any motion along its path (controlled) and hold (CRTK hold)."),
):
    _register(_name, _doc)


def _floats(text: str, label: str, n: tuple[int, ...]) -> tuple[float, ...]:
    """Comma-separated finite numbers, ``n`` of them (one of the allowed counts)."""
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise BadInput(f"{label}: expected comma-separated numbers, got {text!r}") from None
    if len(vals) not in n or not all(math.isfinite(v) for v in vals):
        counts = " or ".join(str(k) for k in n)
        raise BadInput(f"{label}: expected {counts} finite numbers, got {text!r}")
    return vals


def _run_motion(
    name: str,
    req: Any,
    wait: bool,
    connect: str | None,
    key_prefix: str,
    zenoh_config: Path | None,
    as_json: bool,
) -> None:
    """Send a CRTK motion; with ``wait``, follow it to its final (PAUSED shown)."""
    from rich.progress import Progress

    from service.client import ServiceError

    with _client(connect, key_prefix, zenoh_config) as c:
        try:
            if not wait:
                _echo_accepted(c.motion(name, req), as_json)
            with Progress(disable=as_json, transient=True) as bar:
                task = bar.add_task(name, total=1.0)
                resp, final = c.motion_and_wait(
                    name, req, on_progress=_follow_display(bar, task, name)
                )
        except ServiceError as exc:
            fail(str(exc), code=1)
    if as_json:
        emit_json({name: resp.model_dump(), "final": final.model_dump() if final else None})
    else:
        _echo_final(final, resp.reason)
    raise typer.Exit(0 if final is not None and final.result == "succeeded" else 1)


WaitOpt = Annotated[bool, typer.Option("--wait", help="follow the operation to its end")]
PreemptOpt = Annotated[bool, typer.Option("--preempt", help="stop a running operation first")]


@client_app.command("move")
def client_move(
    tip: Annotated[
        str | None, typer.Option(help="tip goal X,Y,Z, mm, patient frame (move_cp)")
    ] = None,
    joints: Annotated[
        str | None,
        typer.Option(help="joint goal q1,q2,q3 (or all five on the pivot), rad (move_jp)"),
    ] = None,
    relative: Annotated[
        bool,
        typer.Option(
            "--relative",
            help="the goal is an increment from where the arm is "
            "(move_cr: tip mm; move_jr: q1,q2,q3 rad)",
        ),
    ] = False,
    velocity_scaling: VelOpt = 1.0,
    acceleration_scaling: AccOpt = 1.0,
    preempt: PreemptOpt = False,
    wait: WaitOpt = False,
    connect: ConnectOpt = None,
    key_prefix: PrefixOpt = "saroa/arm1",
    zenoh_config: ZenohConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Move the forceps (CRTK move_cp / move_cr / move_jp / move_jr), planned around the
    organs from the measured state."""
    from service import crtk

    common: dict[str, Any] = dict(
        velocity_scaling=velocity_scaling,
        acceleration_scaling=acceleration_scaling,
        preempt=preempt,
    )
    try:
        if (tip is None) == (joints is None):
            raise BadInput("give exactly one of --tip and --joints")
        req: Any
        if tip is not None:
            p = _floats(tip, "--tip", (3,))
            name = "move_cr" if relative else "move_cp"
            req = (
                crtk.MoveCrRequest.model_validate({"delta_mm": p, **common})
                if relative
                else crtk.MoveCpRequest.model_validate({"tip_mm": p, **common})
            )
        else:
            assert joints is not None
            if relative:
                q = _floats(joints, "--joints", (3,))
                name, req = "move_jr", crtk.MoveJrRequest.model_validate({"delta_rad": q, **common})
            else:
                q = _floats(joints, "--joints", (3, 5))
                name = "move_jp"
                req = crtk.MoveJpRequest.model_validate({"joints_rad": list(q), **common})
    except (BadInput, ValueError) as exc:
        fail(str(exc).splitlines()[0])
    _run_motion(name, req, wait, connect, key_prefix, zenoh_config, as_json)


@client_app.command("insert")
def client_insert(
    mm: Annotated[
        float, typer.Option("--mm", help="along the forceps axis, mm (negative retracts)")
    ],
    velocity_scaling: VelOpt = 1.0,
    preempt: PreemptOpt = False,
    wait: WaitOpt = False,
    connect: ConnectOpt = None,
    key_prefix: PrefixOpt = "saroa/arm1",
    zenoh_config: ZenohConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Insert (or retract) the forceps along its axis: a straight move of the tip along the
    shaft, checked like any trajectory."""
    from service import crtk

    try:
        req = crtk.InsertRequest(depth_mm=mm, velocity_scaling=velocity_scaling, preempt=preempt)
    except ValueError as exc:
        fail(str(exc).splitlines()[0])
    _run_motion("insert", req, wait, connect, key_prefix, zenoh_config, as_json)


@client_app.command("home")
def client_home(
    pose: Annotated[str, typer.Option(help="the scene's named pose: start or goal")] = "start",
    velocity_scaling: VelOpt = 1.0,
    preempt: PreemptOpt = False,
    wait: WaitOpt = False,
    connect: ConnectOpt = None,
    key_prefix: PrefixOpt = "saroa/arm1",
    zenoh_config: ZenohConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Move to a named pose of the scene the arm is docked for (planned, as any move)."""
    from service import crtk

    try:
        req = crtk.HomeRequest(pose=pose, velocity_scaling=velocity_scaling, preempt=preempt)
    except ValueError as exc:
        fail(str(exc).splitlines()[0])
    _run_motion("home", req, wait, connect, key_prefix, zenoh_config, as_json)


@client_app.command("jog")
def client_jog(
    connect: ConnectOpt = None,
    key_prefix: PrefixOpt = "saroa/arm1",
    zenoh_config: ZenohConfigOpt = None,
) -> None:
    """Drive the tip from the keyboard (servo_cr at 50 Hz while a key is held): arrows move
    it, i/o insert/retract, +/- speed, space holds, ! is an emergency stop, q quits."""
    import numpy as np

    from service.client import ServiceError
    from service.jog import run_jog

    with _client(connect, key_prefix, zenoh_config) as c:

        def send(inc: Any) -> str:
            try:
                return str(c.servo_cr((float(inc[0]), float(inc[1]), float(inc[2]))).reason)
            except ServiceError as exc:
                return str(exc)

        def command(name: str) -> str:
            try:
                return str(c.command(name).reason)
            except ServiceError as exc:
                return str(exc)

        def axis() -> Any:
            try:
                st = c.state()
            except ServiceError:
                return None
            if st.tip_mm is None or st.port_mm is None:
                return None
            d = np.asarray(st.tip_mm) - np.asarray(st.port_mm)
            n = float(np.linalg.norm(d))
            return d / n if n > 0 else None

        code = run_jog(send, command, axis)
    raise typer.Exit(code)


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
