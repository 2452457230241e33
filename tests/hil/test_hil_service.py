"""Hardware-in-loop: the whole service over a real SocketCAN vcan0, as a test rig runs it.

Three processes in one user-mode Linux boot: ``saroa sim-arm`` (five CiA 402 drives on
vcan0), ``saroa serve`` with ``[bus] interface = "socketcan"`` (SYNC from the kernel's
broadcast manager, zenoh on the guest's loopback with multicast scouting off), and a Python
client (``service.client.SaroaClient``) that enables, resets, plans and executes a move,
waits for the final result, and asks for the state. Then SIGTERM: the service stops in a
controlled way and exits 0. The sim's own report says where the arm ended.

UML cannot keep 250 Hz here, so the service runs at 50 Hz (as the streaming HIL tests do),
with the driver's feedback watchdog at 0.15 s (``[bus] feedback_timeout_s``; 50 ms is 2.5
cycles there, and the guest's scheduler alone misses that while the planner runs);
a run that the service stops for timing (a late cycle, stale feedback) on UML is tried once
more in the same boot, as an operator would (reset, or ``recover`` when the quick stop left
the pivot, then execute again); if that one stops for timing too, the test xfails with the
reason. Any other outcome, of either attempt, is judged.
"""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np
import pytest

from planning.kinematics import SaroaKinematics
from planning.robot import load_robot
from planning.scene import load_builtin_scene
from tests.hil.uml import BoundRunner

pytestmark = pytest.mark.hil

RATE_HZ = 50
PORT = 7461
HOME_TIP_MM = (810.0, 0.0, -360.0)  # service.server.HOME_TIP_MM: where the arm rests
GOAL_TIP_MM = (795.0, 20.0, -365.0)  # a short move near it
SIM_READY = "sim arm: nodes"
# exactly the stops this slow guest causes: the driver's feedback watchdog (0.15 s on this
# rig, as CONFIG sets it), a late cycle, stale feedback at the monitor, the drives' SYNC loss
# (EMCY 0x8100), no valid measured state for a whole second (``state_stale``), and a drive's
# heartbeat late past the monitor's 200 ms while the arm holds (no drive is silenced here:
# the sim process was not scheduled; it answers queued SYNCs before its heartbeat timer runs,
# so the host can see fresh feedback beside a 200 ms old heartbeat)
TIMING_STOPS = re.compile(
    r"feedback age [\d.]+ s > 0\.150 s|control cycle [\d.]+ ms late|feedback [\d.]+ ms old"
    r"|feedback stale \(|last 0x8100|no valid measured state within 1\.0 s"
    r"|heartbeat lost \(last \d+ ms ago, limit 200 ms\)"
    # the drives' host-heartbeat consumer (250 ms) fired while the arm held: the guest did
    # not run the service's heartbeat (seen with the suite running beside the guest)
    r"|while holding: node \d EMCY active \(last 0x8130\)"
)

CONFIG = f"""
listen = "tcp/127.0.0.1:{PORT}"
rate_hz = {RATE_HZ}.0
recordings_dir = "rec"
journal_path = "journal.jsonl"
record = false
# one CPU: a SCHED_FIFO control process would starve the simulated drives beside it (real
# drives have processors of their own); the control process runs at serve's nice -5
realtime = false

[bus]
interface = "socketcan"
channel = "vcan0"
simulated_arm = false
enable_timeout_s = 10.0
feedback_timeout_s = 0.15  # 7.5 cycles at 50 Hz: the guest's scheduling, not the arm
"""

# the realignment before the second attempt refused for the guest's timing: a timing stop,
# or the drives' host-heartbeat consumer (EMCY 0x8130: no host heartbeat for 250 ms)
RECOVERY_BLOCKED = re.compile(TIMING_STOPS.pattern + r"|last 0x8130")
# the monitor's pivot check judges the joints' latest samples together; when the starved
# guest delays the simulated drives' answers past a period, the host's cycle can read some
# joints one SYNC older than the others, and a moving arm then *looks* off the pivot by
# about |qd| x period x lever (0.01 rad x 0.4 m = 4 mm at 50 Hz). Seen once on CI with 7
# skipped and 3 late cycles in the same run. Only with that evidence of the guest's timing
# is a pivot stop the guest's; without it, it fails.
# an execute refused because the service's reset was: the drives' host-heartbeat consumer
# (EMCY 0x8130) fired again in the starved guest (CI once, on the second attempt)
HEARTBEAT_REFUSAL = re.compile(
    r"reset refused: fault condition persists: node \d EMCY active \(last 0x8130\)"
)
PIVOT_STOP = re.compile(r"measured pivot error [\d.]+ mm > 2\.000 mm")


def guest_timing_stop(reason: str, metrics: dict[str, Any] | None) -> bool:
    """True for a stop this slow guest causes (see TIMING_STOPS and PIVOT_STOP)."""
    if TIMING_STOPS.search(reason) or HEARTBEAT_REFUSAL.search(reason):
        return True
    m = metrics or {}
    starved = (m.get("cycles_skipped") or 0) > 0 or (m.get("late_cycles") or 0) > 0
    return bool(PIVOT_STOP.search(reason)) and starved


ATTEMPTS = 2  # a run the service stops for the guest's timing is tried once more
#: The whole guest run, s: under pytest's 300 s, so a starved guest is reported, not killed.
GUEST_TIMEOUT_S = 240.0
CLIENT_PY = f"""
import json, os, re, sys, time
from service import api
from service.client import SaroaClient, ServiceError

ATTEMPTS = {ATTEMPTS}
out = {{}}
t_end = time.monotonic() + 120
while True:
    try:
        c = SaroaClient("tcp/127.0.0.1:{PORT}", timeout_s=150.0)
        if c.alive():
            break
        c.close()
    except Exception as exc:
        out["connect_error"] = repr(exc)
    if time.monotonic() > t_end:
        print(json.dumps(out)); sys.exit(3)
    time.sleep(1.0)
out["state0"] = c.state().model_dump()
out["enable"] = c.command("enable").model_dump()
out["reset"] = c.command("reset").model_dump()
req = api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm={GOAL_TIP_MM!r})))
timing = re.compile({TIMING_STOPS.pattern!r})
# as an operator plans before executing: the first plan builds the scene's roadmap, which
# takes minutes in this guest at the planning process's nice 5; the execute's plan is cached
for _ in range(2):
    try:
        p0 = c.plan(req.plan)
    except ServiceError as exc:
        out["plan0"] = {{"status": exc.error, "reason": exc.message}}
        continue
    out["plan0"] = p0.model_dump(exclude={{"metrics"}})
    if p0.status != "planning_timeout":
        break
out["attempts"] = []
for attempt in range(ATTEMPTS):
    try:
        resp, final = c.execute_and_wait(req, timeout_s=60.0)
        ex, fin = resp.model_dump(), (final.model_dump() if final else None)
    except ServiceError as exc:  # refused: the test judges the reason
        ex, fin = {{"accepted": False, "reason": f"{{exc.error}}: {{exc.message}}"}}, None
    out["attempts"].append({{"execute": ex, "final": fin}})
    done = ex["accepted"] and fin is not None and fin["result"] == "succeeded"
    why = (fin or {{}}).get("reason") or ex["reason"] or ""
    if done or not timing.search(why) or attempt == ATTEMPTS - 1:
        break
    # the guest stalled and the service stopped the arm, as it must: bring it back as an
    # operator would (reset; realign first if the quick stop left the pivot), then again
    time.sleep(1.0)  # as an operator would: after the stop has settled
    try:
        reset = c.command("reset").model_dump()  # refused while more than 2 mm off the pivot
    except ServiceError as exc:  # state_stale while the guest starves: judged by the test
        reset = {{"ok": False, "reason": f"{{exc.error}}: {{exc.message}}"}}
    # realign when the stop left the axis off the pivot (a plan from the measured state
    # needs it within 0.05 mm, and a reset passes under 2 mm); refused when aligned
    try:
        rec, rec_final = c.recover_and_wait(timeout_s=40.0)
        recd = rec.model_dump(exclude={{"plan"}})
        recf = rec_final.model_dump() if rec_final else None
    except ServiceError as exc:  # CI once: "state_stale: recover: no valid measured state"
        recd, recf = {{"accepted": False, "reason": f"{{exc.error}}: {{exc.message}}"}}, None
    out["attempts"][-1]["recovery"] = {{"reset": reset, "recover": recd, "final": recf}}
out["execute"], out["final"] = out["attempts"][-1]["execute"], out["attempts"][-1]["final"]
out["state1"] = c.state().model_dump()
c.close()
print(json.dumps(out))
"""

SCRIPT = """
# the simulated drives stand in for hardware with processors of their own: in the one-CPU
# guest they get priority over the host's processes (the planner would starve them of SYNC)
# (and their SYNC-loss watchdog, like the host's feedback watchdog, allows 0.15 s here)
hil_bg sim nice -n -10 "$PY" -m service.cli sim-arm --interface socketcan \\
    --channel "$CAN_CHANNEL" --initial-rad "$Q0" --report-json "$OUT/sim.json" \\
    --sync-loss-timeout-s 0.15
hil_wait_line "$OUT/sim.err" "$SIM_READY" 60 || exit 91
# the control process before clients and its own planner (nice 5), as a
# deployment would run it (ros2_control gives its loop real-time priority)
hil_bg serve nice -n -5 "$PY" -m service.cli serve --config "$WORK/saroa.toml"
hil_bg client "$PY" "$WORK/client.py"
hil_wait client
hil_kill serve TERM
hil_wait serve
cp "$WORK/journal.jsonl" "$OUT/journal.jsonl" 2>/dev/null || true
cat /dev/shm/saroa-ctl-*/control.log > "$OUT/control.log" 2>/dev/null || true
hil_kill sim TERM
hil_wait sim
"""


def _kin() -> SaroaKinematics:
    scene = load_builtin_scene("bladder")
    return SaroaKinematics(load_robot(), scene.setup)


def test_service_plans_and_executes_over_vcan0_then_stops_on_sigterm(uml: BoundRunner) -> None:
    kin = _kin()
    q0 = kin.ik_one(np.asarray(HOME_TIP_MM))
    env = {"Q0": ",".join(repr(float(v)) for v in q0), "SIM_READY": SIM_READY}
    files = {"saroa.toml": CONFIG, "client.py": CLIENT_PY}
    result = uml.run(SCRIPT, env=env, files=files, timeout_s=GUEST_TIMEOUT_S)
    print(
        f"[service] backend={result.backend} boot={result.boot_s:.2f}s "
        f"script={result.script_s:.2f}s total={result.duration_s:.2f}s"
    )
    if result.timed_out and result.backend == "uml" and "client.rc" not in result.outputs:
        # the client never finished in the starved guest (a service that does not stop on
        # SIGTERM after the client finished still fails below)
        pytest.xfail(
            f"user-mode Linux: the client did not finish within {GUEST_TIMEOUT_S:g} s; "
            f"its last output: {result.outputs.get('client.err', '')[-300:]!r}"
        )
    assert result.exit_code == 0, result.describe()
    assert result.output("client.rc").strip() == "0", result.describe()
    out: dict[str, Any] = json.loads(result.output("client.out"))
    # it came up as a restarted service must: drives disabled, the monitor latched
    assert out["state0"]["operating_state"] == "DISABLED" and out["state0"]["fault_latched"]
    if not out["enable"]["ok"] and result.backend == "uml":
        # the guest starved the drives' state machine: none reached OPERATION ENABLED in
        # the enable timeout (10 s here); a refusal for any other cause fails
        why = out["enable"]["reason"]
        assert re.search(r"did not reach OPERATION ENABLED within", why), out["enable"]
        pytest.xfail(f"user-mode Linux starved the drives' enable: {why}")
    assert out["enable"]["ok"], out["enable"]
    if not out["reset"]["ok"] and result.backend == "uml":
        # seen on this rig since the loop has its own process: enable takes seconds in the
        # starved one-CPU guest and the drives miss the host's heartbeat (EMCY 0x8130), so
        # the first reset is refused for the guest's timing; anything else fails
        why = out["reset"]["reason"]
        assert RECOVERY_BLOCKED.search(why), out["reset"]
        pytest.xfail(f"user-mode Linux starved the service before its first reset: {why}")
    assert out["reset"]["ok"], out["reset"]
    # SIGTERM: a controlled stop, exit 0, whatever became of the move
    assert result.output("serve.rc").strip() == "0", result.output("serve.err")[-2000:]
    records = [json.loads(line) for line in result.output("journal.jsonl").splitlines()]
    kinds = [r["type"] for r in records]
    assert kinds[0] == "startup" and kinds[-1] == "shutdown", kinds
    ex, final = out["execute"], out["final"]
    attempts = out["attempts"]
    print(f"[service] attempts: {len(attempts)}")
    for a in attempts:
        m = (a["final"] or {}).get("metrics") or {}
        print(
            f"[service] attempt: {(a['final'] or {}).get('result')} late_cycles="
            f"{m.get('late_cycles')} cycles_skipped={m.get('cycles_skipped')} "
            f"tracking_error_max_rad={m.get('tracking_error_max_rad')} "
            f"reason={(a['final'] or {}).get('reason') or a['execute']['reason']}"
        )
    for earlier in attempts[:-1]:  # tried again only after a timing stop of this guest
        why = (earlier["final"] or {}).get("reason") or earlier["execute"]["reason"]
        assert result.backend == "uml" and TIMING_STOPS.search(why), earlier
    if not ex["accepted"] or final is None or final["result"] != "succeeded":
        reason = (final or {}).get("reason") or ex["reason"]
        assert result.backend == "uml", reason
        # the recovery between the attempts may itself have been stopped for timing (the
        # drives' host-heartbeat consumer, EMCY 0x8130, while the guest starved the
        # service): then the second attempt could not start from an aligned, reset arm
        recovery = attempts[-2].get("recovery") if len(attempts) > 1 else None
        blocked = [
            r["reason"]
            for r in ((recovery or {}).get("reset"), (recovery or {}).get("recover"))
            if r is not None and not (r.get("ok") or r.get("accepted"))
        ]
        if not TIMING_STOPS.search(reason) and blocked and RECOVERY_BLOCKED.search(blocked[-1]):
            pytest.xfail(f"the recovery after a timing stop was blocked for timing: {blocked}")
        assert guest_timing_stop(reason, (final or {}).get("metrics")), (ex, final, recovery)
        pytest.xfail(f"user-mode Linux was too slow for {RATE_HZ} Hz here: {reason}")
    assert final["metrics"]["max_pivot_error_mm"] < 1.0, final["metrics"]
    assert out["state1"]["operating_state"] == "ENABLED", out["state1"]
    # the arm's own account: at the plan's goal, at rest
    sim = result.json("sim.json")
    goal_q = ex["plan"]["path"][-1]["joints_rad"]
    np.testing.assert_allclose([n["position_rad"] for n in sim["nodes"]], goal_q, atol=0.01)
    for n in sim["nodes"]:
        assert n["velocity_rad_s"] == 0.0, n
    # and the journal has the whole story
    assert "operation_start" in kinds, kinds
    assert any(r["type"] == "operation_result" and r["result"] == "succeeded" for r in records)
