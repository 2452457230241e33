"""The command line: JSON contract, exit codes and one-line reasons for bad input."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from planning.metrics import psi_rad
from service.cli import EXIT_STOPPED_BY_SAFETY, app, human, status_line

runner = CliRunner()


def _run(*args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, list(args))
    return res.exit_code, res.stdout, res.stderr


def test_plan_json_contract() -> None:
    code, out, _ = _run("plan", "--scene", "bladder", "--json")
    assert code == 0
    d = json.loads(out)
    for key in (
        "status",
        "reason",
        "planner",
        "planning_time_s",
        "path",
        "metrics",
        "port_mm",
        "forceps_length_mm",
    ):
        assert key in d
    assert d["status"] == "success" and d["planner"] == "joint"
    wp = d["path"][0]
    assert len(wp["joints_rad"]) == 5 and len(wp["tip_mm"]) == 3 and len(wp["wrist_mm"]) == 3
    m = d["metrics"]
    for key in (
        "psi_ave_deg",
        "psi_max_deg",
        "psi_rate_max_deg_per_mm",
        "psi_rate_rms_deg_per_mm",
        "joint_range_deg",
        "min_clearance_mm",
    ):
        assert key in m
    # an independent check of the reported psi_max from the reported tips
    tips = np.array([p["tip_mm"] for p in d["path"]])
    psi = np.degrees(psi_rad(tips, np.array(d["port_mm"])))
    assert math.isclose(m["psi_max_deg"], psi.max(), abs_tol=0.05)
    # the forceps axis passes through the port: port lies on the wrist-tip segment
    w, x, p = np.array(wp["wrist_mm"]), np.array(wp["tip_mm"]), np.array(d["port_mm"])
    assert math.isclose(np.linalg.norm(x - w), d["forceps_length_mm"], rel_tol=1e-9)
    assert np.linalg.norm(np.cross(x - w, p - w)) / np.linalg.norm(x - w) < 1e-6


def test_plan_position_planner_and_explicit_points() -> None:
    code, out, _ = _run(
        "plan",
        "--scene",
        "cholecystectomy",
        "--planner",
        "position",
        "--start",
        "700,20,-330",
        "--goal",
        "560,-40,-400",
        "--json",
    )
    assert code == 0
    d = json.loads(out)
    assert d["planner"] == "position" and d["status"] == "success"
    assert np.allclose(d["path"][0]["tip_mm"], [700, 20, -330], atol=1e-6)
    assert np.allclose(d["path"][-1]["tip_mm"], [560, -40, -400], atol=1e-6)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--start", "1,2"), "--start: expected X,Y,Z in mm"),
        (("--start", "a,b,c"), "--start: expected three numbers"),
        (("--goal", "nan,0,-400"), "--goal: coordinates must be finite"),
        (("--scene", "kidney"), "unknown scene 'kidney'"),
        (("--start", "750,0,-450"), "inside an organ"),
        (("--start", "750,0,-200"), "above the port"),
        (("--start", "705,-26,-330"), "out of the arm's reach"),
        (("--planner", "rrt"), "--planner must be joint or position"),
    ],
)
def test_bad_input_exits_2_with_one_line(args: tuple[str, ...], message: str) -> None:
    code, out, err = _run("plan", *args, "--json")
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err


def test_scene_export_lists_primitives() -> None:
    code, out, _ = _run("scene", "export", "bladder", "--json")
    assert code == 0
    d = json.loads(out)
    assert d["port_mm"] == [750.0, 0.0, -300.0]
    names = [p["name"] for p in d["primitives"]]
    assert names == ["cavity", "bladder"]
    assert d["primitives"][1]["radii_mm"] == [75.0, 75.0, 75.0]
    code, _, err = _run("scene", "export", "nowhere")
    assert code == 2 and "unknown scene" in err


def test_plot_writes_pngs(tmp_path) -> None:
    code, _, _ = _run("plot", "--scene", "bladder", "--out", str(tmp_path))
    assert code == 0
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["bladder_profile.png", "bladder_spaces.png"]
    for f in tmp_path.iterdir():
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 10_000


# ------------------------------------------------------------------ issue 12 §4

#: A generous bound on SIGTERM-to-exit for tests on this shared machine (the goal is 2 s).
EXIT_BOUND_S = 5.0


def _all_commands() -> list[tuple[str, Any]]:
    root = typer.main.get_command(app)
    out: list[tuple[str, Any]] = []

    def walk(cmd: Any, path: str) -> None:
        out.append((path, cmd))
        for name, sub in (getattr(cmd, "commands", None) or {}).items():
            walk(sub, f"{path} {name}")

    walk(root, "saroa")
    return out


def test_every_option_has_help_and_flags_show_as_flags() -> None:
    missing = []
    for path, cmd in _all_commands():
        for p in cmd.params:
            if not getattr(p, "help", None) and not getattr(p, "hidden", False):
                missing.append(f"{path} {p.opts[0] if p.opts else p.name}")
    assert missing == []
    for args in (("plan",), ("client", "execute"), ("client", "state"), ("scene", "export")):
        code, out, _ = _run(*args, "--help")
        assert code == 0 and "<bool>" not in out, out
    code, out, _ = _run("plan", "--help")
    assert "--json " in out
    code, out, _ = _run("client", "execute", "--help")
    assert "--wait " in out and "--zenoh-config" in out


def test_every_client_command_takes_zenoh_config() -> None:
    for path, cmd in _all_commands():
        if path.startswith("saroa client "):
            opts = {o for p in cmd.params for o in getattr(p, "opts", [])}
            assert "--zenoh-config" in opts, path


def test_version() -> None:
    code, out, _ = _run("--version")
    assert code == 0 and out.startswith("saroa ") and out.split()[1][0].isdigit()


def test_scene_export_json_can_be_turned_off() -> None:
    code, out, _ = _run("scene", "export", "bladder", "--no-json")
    assert code == 0
    assert not out.lstrip().startswith("{")
    assert "bladder" in out and "750.0, 0.0, -300.0" in out


def test_human_output_helpers() -> None:
    assert human(10.136000000000001) == "10.14"
    assert human(None) == "-"
    assert human([1.0, 2.25]) == "1.00, 2.25"
    assert status_line("accepted", "accepted", "(operation ab)") == "accepted (operation ab)"
    assert status_line("error", "error: Timeout") == "error: Timeout"
    assert status_line("ok", None) == "ok"


def test_a_client_without_server_names_the_endpoint(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code, out, err = _run("client", "state", "--connect", f"tcp/127.0.0.1:{port}")
    assert code == 1 and out == ""
    assert err.strip() == f"error: unreachable: no saroa serve answering at tcp/127.0.0.1:{port}"


@pytest.mark.parametrize(
    ("args", "env", "needles"),
    [
        (("--listen", "tcp/0.0.0.0:7447"), {}, ("listen tcp/0.0.0.0:7447", "beyond loopback")),
        (("--listen", "tls/localhost:7447"), {}, ("listen tls/localhost:7447", "zenoh_config")),
        ((), {"SAROA_RATE_HZ": "-5"}, ("rate_hz", "greater than 0", "-5")),
        ((), {"SAROA_KEY_PREFIX": "saroa/*"}, ("key_prefix", "saroa/*")),
    ],
)
def test_settings_errors_name_the_field_and_the_reason(
    args: tuple[str, ...], env: dict[str, str], needles: tuple[str, ...], monkeypatch
) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    code, out, err = _run("serve", *args, "--print-config")
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], lines[0]


def test_run_exits_nonzero_when_stopped_by_safety() -> None:
    """Today ``saroa run`` exited 0 when the safety monitor stopped the motion."""
    code, out, _ = _run("run", "--inject", "pivot-drift", "--inject-at", "0.5", "--json")
    d = json.loads(out)
    assert code == (
        0 if d["status"] == "succeeded" else 3 if d["status"] == "stopped_by_safety" else 1
    )
    assert d["status"] == "stopped_by_safety", d
    assert code == EXIT_STOPPED_BY_SAFETY


# ------------------------------------------------------------------ saroa serve, a process
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Serve:
    """``saroa serve`` as its own process, in ``cwd``, with the environment given."""

    def __init__(self, cwd: Path, *args: str, env: dict[str, str] | None = None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.err_path = cwd / f"serve-{self.endpoint.rsplit(':', 1)[1]}.err"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--listen", self.endpoint, *args],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=self.err_path.open("w"),
            text=True,
            env=os.environ | {"PYTHONUNBUFFERED": "1"} | (env or {}),
        )

    def wait_serving(self, timeout_s: float = 120.0) -> dict[str, str]:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()  # the one stdout line, once serving
        assert line, f"serve ended: {self.err_path.read_text()}"
        return dict(json.loads(line))

    def terminate_timed(self) -> float:
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(60.0)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        return time.monotonic() - t0

    def stderr(self) -> str:
        return self.err_path.read_text()


def test_serve_is_quiet_and_writes_only_into_its_data_folder(tmp_path: Path) -> None:
    """Today ``serve`` wrote ./journal and ./recordings and logged ~115 lines of canopen
    SDO INFO while starting. The default data folder is $XDG_STATE_HOME/saroa."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    state = tmp_path / "state"
    s = Serve(cwd, env={"XDG_STATE_HOME": str(state)})
    try:
        info = s.wait_serving()
        assert Path(info["data_dir"]) == state / "saroa"
        assert (state / "saroa" / "journal" / "saroa.jsonl").exists()
        assert (state / "saroa" / "serve.lock").read_text().strip() == str(s.proc.pid)
    finally:
        s.terminate_timed()
    assert sorted(p.name for p in cwd.iterdir()) == [s.err_path.name]
    lines = s.stderr().splitlines()
    assert not [ln for ln in lines if "canopen" in ln or " INFO can" in ln], lines
    assert len(lines) <= 6, lines


def test_second_serve_on_the_same_data_folder_exits_1_at_once(tmp_path: Path) -> None:
    data = tmp_path / "data"
    first = Serve(tmp_path, "--data-dir", str(data))
    try:
        first.wait_serving()
        t0 = time.monotonic()
        second = subprocess.run(
            [
                sys.executable,
                "-m",
                "service.cli",
                "serve",
                "--listen",
                f"tcp/127.0.0.1:{_free_port()}",
                "--data-dir",
                str(data),
            ],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        took = time.monotonic() - t0
        assert second.returncode == 1, second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "another saroa serve" in lines[0], second.stderr
        assert f"pid {first.proc.pid}" in lines[0] and str(data) in lines[0]
        assert took < 30.0  # at once: no start-up, no hang (today 60-80 s)
    finally:
        first.terminate_timed()
    assert first.proc.returncode in (0, 1)  # 1: the stop outran its deadline (see serve_main)


@pytest.mark.parametrize("phase", ["start-up", "first roadmap build", "idle", "moving"])
def test_sigterm_exits_within_bound_in_every_phase(tmp_path: Path, phase: str) -> None:
    """Today SIGTERM took up to 47 s (start-up and a first roadmap build ignored it)."""
    data = tmp_path / "data"
    s = Serve(tmp_path, "--data-dir", str(data))
    try:
        if phase == "start-up":
            lock = data / "serve.lock"
            deadline = time.monotonic() + 120.0
            while time.monotonic() < deadline and not (lock.exists() and lock.read_text()):
                time.sleep(0.01)
        else:
            s.wait_serving()  # the planning process starts its first roadmap build now
        if phase in ("idle", "moving"):
            from service import api
            from service.client import SaroaClient

            with SaroaClient(s.endpoint, timeout_s=120.0) as c:
                c.state()
                if phase == "moving":
                    assert c.command("enable").ok and c.command("reset").ok
                    req = api.ExecuteRequest(
                        plan=api.PlanRequest(goal=api.TipTarget(tip_mm=(700.0, 87.0, -400.0)))
                    )
                    assert c.execute(req).accepted
                    time.sleep(1.0)
    finally:
        took = s.terminate_timed()
    assert took < EXIT_BOUND_S, f"{phase}: exit {took:.1f} s after SIGTERM; {s.stderr()}"
