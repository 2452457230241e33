"""``saroa demo``: the service on the embedded default, driven over zenoh like a client would.

It starts the service in this process (simulated arm on the virtual bus, zenoh peer on a
loopback endpoint, multicast off), connects a client, enables and resets the arm, sends one
plan-and-execute for the bladder scene, follows it to the end, writes the paper-style figures
and the execution report (planned vs measured, read back from the operation's recording) and
prints a summary with the recording's path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from planning.timing import preload
from service import api
from service.client import SaroaClient
from service.server import RECORD_AFTER_STOP_S, SaroaService
from service.settings import load_settings


@dataclass
class DemoSummary:
    """What the demo prints."""

    ok: bool
    data: dict[str, Any] = field(default_factory=dict)

    def lines(self) -> list[str]:
        d = self.data
        out = [f"result: {d.get('result')} ({d.get('reason')})"]
        for key, fmt in (
            ("planning_time_s", "planning time: {:.3f} s"),
            ("duration_s", "trajectory duration: {:.2f} s"),
            ("achieved_duration_s", "executed in: {:.2f} s"),
            ("max_pivot_error_mm", "max pivot error: {:.4f} mm"),
            ("min_clearance_mm", "min organ clearance: {:.1f} mm"),
            ("psi_ave_deg", "psi_ave: {:.1f} deg"),
            ("psi_max_deg", "psi_max: {:.1f} deg"),
            ("psi_rate_max_deg_per_mm", "max dpsi/ds: {:.3f} deg/mm"),
        ):
            if d.get(key) is not None:
                out.append(fmt.format(d[key]))
        out.append(f"safety verdict: {d.get('safety_verdict')}")
        out.append(f"recording: {d.get('recording')}")
        out.append(f"journal: {d.get('journal')}")
        for p in d.get("figures", []):
            out.append(f"figure: {p}")
        for key in ("figures_error", "execution_report_error"):
            if d.get(key):
                out.append(f"{key.replace('_', ' ')}: {d[key]}")
        out.append(f"demo took {d.get('demo_s', 0.0):.1f} s")
        return out


def _wait_closed(recording: Path) -> None:
    """Until the service has closed the operation's recording: it goes on for
    ``RECORD_AFTER_STOP_S`` after the final (the arm at rest), and stopping the service
    first would close it at once, without those rows."""
    from service.recording import footer_state

    t_end = time.monotonic() + RECORD_AFTER_STOP_S + 10.0
    while footer_state(recording)[0] != "complete" and time.monotonic() < t_end:
        time.sleep(0.1)


def run_demo(out_dir: Path, listen: str = "tcp/127.0.0.1:7447") -> DemoSummary:
    """Run the demo; raises ``RuntimeError`` with a reason if a step fails."""
    t0 = time.monotonic()
    out_dir.mkdir(parents=True, exist_ok=True)
    preload()
    settings = load_settings(
        listen=listen,
        data_dir=out_dir,  # the control process's lock and socket too: nothing outside out
        recordings_dir=out_dir / "recordings",
        journal_path=out_dir / "journal" / "saroa.jsonl",
    )
    svc = SaroaService(settings)
    svc.start()
    try:
        assert svc.worker is not None
        svc.worker.wait_ready()
        with SaroaClient(listen, key_prefix=settings.key_prefix) as client:
            for cmd in ("enable", "reset"):
                r = client.command(cmd)
                if not r.ok:
                    raise RuntimeError(f"{cmd} refused: {r.reason}")
            scene = svc._context("bladder").scene
            goal = np.asarray(scene.export()["default_goal_mm"], dtype=float)
            req = api.ExecuteRequest(
                plan=api.PlanRequest(
                    scene="bladder",
                    goal=api.TipTarget(tip_mm=(float(goal[0]), float(goal[1]), float(goal[2]))),
                )
            )
            resp, final = client.execute_and_wait(req, timeout_s=120.0)
        if not resp.accepted or final is None:
            raise RuntimeError(f"execute rejected: {resp.reason}")
        plan = resp.plan
        m = final.metrics or {}
        pm = (plan.metrics if plan is not None else None) or {}
        clear = pm.get("min_clearance_mm", {})
        data: dict[str, Any] = {
            "result": final.result,
            "reason": final.reason,
            "planning_time_s": plan.planning_time_s if plan else None,
            "duration_s": plan.duration_s if plan else None,
            "achieved_duration_s": m.get("achieved_duration_s"),
            "max_pivot_error_mm": m.get("max_pivot_error_mm"),
            "min_clearance_mm": m.get("min_clearance_mm"),
            "planned_min_organ_clearance_mm": clear,
            "psi_ave_deg": pm.get("psi_ave_deg"),
            "psi_max_deg": pm.get("psi_max_deg"),
            "psi_rate_max_deg_per_mm": pm.get("psi_rate_max_deg_per_mm"),
            "safety_verdict": "no trip"
            if final.safety_event is None
            else f"tripped: {final.safety_event.reason}",
            "recording": m.get("recording"),
            "journal": str(settings.journal_path),
        }
        if data["recording"]:
            _wait_closed(Path(data["recording"]))
    finally:
        svc.stop("demo finished")
    from service.planning_job import PlanningContext
    from service.plots import write_execution_report, write_figures

    ctx = PlanningContext.open("bladder")
    d = ctx.scene.export()
    start = np.asarray(d["default_start_mm"], float)
    figures: list[str] = []
    try:
        figures += [str(p) for p in write_figures(ctx, start, goal, out_dir, 0)]
    except Exception as exc:  # the figures are a bonus; the demo's result stands
        data["figures_error"] = repr(exc)
    recording = data.get("recording")
    if recording:
        try:
            report = write_execution_report(Path(recording), ctx, start, goal, out_dir)
            figures.append(str(report))
        except Exception as exc:
            data["execution_report_error"] = repr(exc)
    else:
        data["execution_report_error"] = "the operation has no recording"
    data["figures"] = figures
    data["demo_s"] = time.monotonic() - t0
    return DemoSummary(final.result == "succeeded", data)
