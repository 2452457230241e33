"""HIL: ``saroa run`` streams to ``saroa sim-arm`` over a real SocketCAN vcan0, two processes.

Each test boots once: the simulated arm (five CiA 402 drives) as one process, the run job as
another, and in tests 2 and 3 a small watcher (``WATCH_PY``) that records SYNC, EMCY, the
RPDO1s and node 4's TPDO1 with kernel timestamps and, the moment node 4's target starts to
move along the
trajectory, signals the run process: SIGKILL (the streamer dies) or SIGSTOP for 1 s, then
SIGCONT (the host stalls). The sim's ``--report-json`` gives each drive's final CiA 402 and NMT
state, the EMCYs it sent and its motion; the assertions are made here, on the host.

The watcher acts at the first moving setpoint, not later: under UML the run often stops itself
after a fraction of a second (a late cycle, stale feedback), and the tests need it streaming.
When a run stops itself like that on UML, the tests xfail with its reason (``_too_slow``);
anything else, and anything on the host backend, is a failure.

The rate is 50 Hz, not the default 250 Hz: under user-mode Linux every guest syscall costs
~40 us (a clock read too: no vDSO) and one CAN frame received in Python ~0.3 ms, so two Python
processes handling every frame saturate the guest CPU well below 250 Hz; the drives' and the
driver's timeouts (feedback 50 ms, heartbeat 200/250 ms, SYNC 50 ms) are absolute, so 50 Hz
keeps the most headroom. Timing tolerances are loose; the assertions are about function.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from typing import Any, NoReturn

import numpy as np
import pytest

from drivers import cia402
from drivers.canopen_driver import CanopenConfig
from drivers.cia402 import Cia402State
from service.cli import EXIT_STOPPED_BY_SAFETY
from tests.hil.uml import REPO_ROOT, BoundRunner, HilResult

pytestmark = pytest.mark.hil

RATE_HZ = 50
NODES = (1, 2, 3, 4, 5)
HOST_HEARTBEAT_COB_ID = cia402.heartbeat_cob_id(CanopenConfig.host_node_id)
HOST_HEARTBEAT_CONSUMER_S = CanopenConfig.host_heartbeat_consumer_ms / 1000.0
#: How much earlier than the sender the guest's bus sniffer may stamp a frame pair, s
SNIFFER_JITTER_S = 0.05
SIM_READY = "sim arm: nodes"  # drivers.sim_arm.main logs this once the drives are on the bus
STALL_S = 1.0
EMCY_SYNC_LOSS = f"0x{cia402.EMCY_COMMUNICATION:04X}"  # 0x8100
EMCY_HEARTBEAT = f"0x{cia402.EMCY_HEARTBEAT:04X}"  # 0x8130
TIMING_CHECKS = (
    "control cycle",
    "feedback",
    "heartbeat lost",
    "did not reach OPERATION ENABLED",
    # the drives' host-heartbeat consumer (0x8130, 250 ms) while the arm was still being
    # enabled and reset: the guest did not run the host's heartbeat (no motion yet)
    "(last 0x8130)",
    # the reset's wait for rest timed out in the starved guest before any motion
    "arm not at rest within",
    # the spawned control process's first command (hello) went unanswered within the link's
    # command timeout: the guest ran the FIFO 30 drives and nothing else (CI, once)
    "control process started, but no control process: timed out",
)
"""Stop and rejection reasons that mean "this machine was too slow", not "the stream was bad";
so does a run whose own cycle was ever late by more than half a period (natively: < 4 ms)."""

WATCH_PY = r"""
import json, os, signal, socket, struct, sys, time

out, mode, hold_s = os.environ["OUT"], sys.argv[1], float(sys.argv[2])
SO_TIMESTAMP = 29
sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
# kernel filters, to keep this process cheap: 0x080-0x0FF (SYNC, EMCY), 0x200-0x27F (RPDO1),
# node 4's TPDO1 (0x184), the host's heartbeat (0x77F)
sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                struct.pack("=8I", 0x080, 0x780, 0x200, 0x780, 0x184, 0x7FF, 0x77F, 0x7FF))
sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMP, 1)  # kernel receive time, CLOCK_REALTIME
try:
    sock.setsockopt(socket.SOL_SOCKET, 33, 4 << 20)  # SO_RCVBUFFORCE
except OSError:
    pass
sock.bind((os.environ["CAN_CHANNEL"],))
sock.settimeout(0.1)
frames, events = [], {}
held = None
target_pid = None


def on_term(signum, frame):
    raise SystemExit(0)


def streaming_pid():
    # the loop runs in the control process that `saroa run` started (python -m service.control)
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    if b"-m\0service.control\0" in f.read():
                        return int(d)
            except OSError:
                pass
    with open(os.path.join(out, "run.pid")) as f:
        return int(f.read())


def signal_run(sig, name):
    global target_pid
    if name not in ("cont",):
        target_pid = streaming_pid()
    os.kill(target_pid, sig)
    events[name] = time.time()
    events[name + "_pid"] = target_pid


signal.signal(signal.SIGTERM, on_term)
open(os.path.join(out, "watch.ready"), "w").close()
try:
    while True:
        if "stop" in events and "cont" not in events and time.time() >= events["stop"] + hold_s:
            signal_run(signal.SIGCONT, "cont")
        try:
            frame, anc, _, _ = sock.recvmsg(16, 64)
        except socket.timeout:
            continue
        ts = time.time()
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMP:
                sec, usec = struct.unpack("@ll", data[:16])
                ts = sec + usec * 1e-6
        can_id, dlc, data = struct.unpack("=IB3x8s", frame)
        frames.append([ts, can_id, data[:dlc].hex()])
        if can_id == 0x204 and dlc >= 6 and "motion" not in events:
            target = int.from_bytes(data[:4], "little", signed=True)
            if int.from_bytes(data[4:6], "little") == 0x000F:  # enable operation
                held = target if held is None else held
                if target != held:  # node 4 leaves the held position: the trajectory has begun
                    events["motion"] = ts
                    if mode == "kill":
                        signal_run(signal.SIGKILL, "kill")
                    elif mode == "stop":
                        signal_run(signal.SIGSTOP, "stop")
finally:
    with open(os.path.join(out, "watch.json.tmp"), "w") as f:
        json.dump({"events": events, "frames": frames}, f)
    os.replace(os.path.join(out, "watch.json.tmp"), os.path.join(out, "watch.json"))
"""

SCRIPT = """
hil_bg sim chrt -f 30 "$PY" -m service.cli sim-arm --interface socketcan \\
    --channel "$CAN_CHANNEL" --initial-rad "$Q0" --report-json "$OUT/sim.json"
if [ "$MODE" != none ]; then
    hil_bg watch "$PY" "$WORK/watch.py" "$MODE" "$STALL_S"
    hil_wait_file "$OUT/watch.ready" 60 || exit 92
fi
hil_wait_line "$OUT/sim.err" "$SIM_READY" 60 || exit 91
# one CPU: the simulated drives (FIFO 30) stand in for hardware with processors of their
# own; a FIFO control process beside them would starve the watcher and the run's sniffer
hil_bg run "$PY" -m service.cli run --interface socketcan --channel "$CAN_CHANNEL" --json \\
    --rate "$RATE_HZ" --no-realtime
hil_wait run
hil_sleep "$AFTER_S"
hil_kill sim TERM
hil_wait sim
if [ "$MODE" != none ]; then
    hil_kill watch TERM
    hil_wait watch
fi
"""


@dataclass
class Session:
    """One boot's results: the run job's exit code and JSON, the sim's report, the watcher's."""

    result: HilResult
    run_rc: int
    run: dict[str, Any] | None
    sim: dict[str, Any]
    events: dict[str, float]
    frames: list[tuple[float, int, bytes]]

    def sync_times(self) -> np.ndarray:
        return np.array([t for t, cob, _ in self.frames if cob == cia402.SYNC_COB_ID])

    def emcy(self) -> list[tuple[float, int, str]]:
        """(time, node, '0xCODE') of every EMCY on the bus."""
        return [
            (t, cob - 0x80, f"0x{int.from_bytes(d[:2], 'little'):04X}")
            for t, cob, d in self.frames
            if 0x81 <= cob <= 0xFF and len(d) >= 2
        ]

    def tpdo4(self) -> list[tuple[float, int, cia402.Cia402State]]:
        """(time, position counts, CiA 402 state) of node 4's TPDO1 frames."""
        return self.tpdo(4)

    def tpdo(self, node: int) -> list[tuple[float, int, cia402.Cia402State]]:
        """(time, position counts, CiA 402 state) of a node's TPDO1 frames."""
        out = []
        for t, cob, d in self.frames:
            if cob == cia402.tpdo1_cob_id(node) and len(d) == 6:
                tpdo = cia402.decode_tpdo1(d)
                state = cia402.decode_statusword(tpdo.statusword)
                out.append((t, tpdo.position_actual_counts, state))
        return out

    def rpdo(self, node: int) -> list[tuple[float, int, int]]:
        """(time, target counts, controlword) of the node's RPDO1 frames."""
        return [
            (t, int.from_bytes(d[:4], "little", signed=True), int.from_bytes(d[4:6], "little"))
            for t, cob, d in self.frames
            if cob == cia402.rpdo1_cob_id(node) and len(d) >= 6
        ]


def _session(uml: BoundRunner, q0: list[float], mode: str, after_s: float) -> Session:
    env = {
        "Q0": ",".join(repr(float(v)) for v in q0),
        "MODE": mode,
        "STALL_S": f"{STALL_S:g}",
        "RATE_HZ": str(RATE_HZ),
        "AFTER_S": f"{after_s:g}",
        "SIM_READY": SIM_READY,
    }
    result = uml.run(SCRIPT, env=env, files={"watch.py": WATCH_PY}, timeout_s=150)
    print(
        f"[{mode}] backend={result.backend} boot={result.boot_s:.2f}s "
        f"script={result.script_s:.2f}s total={result.duration_s:.2f}s"
    )
    assert result.exit_code == 0, result.describe()
    assert result.output("sim.rc").strip() == "0", result.describe()
    run_out = result.output("run.out").strip()
    watch = result.json("watch.json") if mode != "none" else {"events": {}, "frames": []}
    return Session(
        result=result,
        run_rc=int(result.output("run.rc")),
        run=json.loads(run_out) if run_out else None,
        sim=result.json("sim.json"),
        events=watch["events"],
        frames=[(t, cob, bytes.fromhex(d)) for t, cob, d in watch["frames"]],
    )


@pytest.fixture(scope="module")
def plan_path() -> list[list[float]]:
    """Joint path of ``saroa plan --scene bladder --json``, computed on the host before any
    boot. ``saroa run`` plans the same move (same planner, seed 0) and its timed trajectory
    starts at path[0] and ends at path[-1]; the run's own preflight checks the start."""
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "plan", "--scene", "bladder", "--json"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return [p["joints_rad"] for p in json.loads(proc.stdout)["path"]]


def _too_slow(s: Session, what: str) -> NoReturn:
    """xfail when the run stopped itself because user-mode Linux could not keep its timing:
    a timing check tripped or the run's own cycle was late by more than half a period. Any
    other cause, or any such stop on the host backend, fails."""
    run = s.run or {}
    errors = s.result.output("run.err").strip().splitlines()
    reason = run.get("reason") or (errors[-1] if errors else "no reason given")
    jitter_s = run.get("period_jitter_s", {}).get("max", 0.0)
    assert s.result.backend == "uml", f"{what}: {reason}"
    assert any(k in reason for k in TIMING_CHECKS) or jitter_s > 0.5 / RATE_HZ, f"{what}: {reason}"
    pytest.xfail(
        f"user-mode Linux was too slow for {RATE_HZ} Hz here: {what}: "
        f"{run.get('status', 'no report')} after {run.get('achieved_duration_s', 0.0):.2f} s "
        f"of motion, cycle up to {jitter_s * 1e3:.0f} ms late: {reason}"
    )


def _assert_at_rest(sim: dict[str, Any]) -> None:
    for n in sim["nodes"]:
        assert n["velocity_rad_s"] == 0.0 and abs(n["lag_rad"]) < 1e-5, n
        assert n["state"] != "OPERATION ENABLED", n


def _assert_streamed_before(s: Session, t_action: float) -> None:
    """Up to the action the host was streaming: SYNC running, every drive commanded to stay
    enabled, node 4 moving. (Not "SYNC at the rate": a starved UML guest's timers skip.)"""
    syncs = s.sync_times()
    assert len(syncs[(syncs > t_action - 0.5) & (syncs < t_action)]) >= 3, syncs[-5:] - t_action
    for node in NODES:
        rpdo = [r for r in s.rpdo(node) if r[0] < t_action]
        assert rpdo and rpdo[-1][2] == cia402.CW_ENABLE_OPERATION, rpdo[-5:]  # no stop yet
    moving = [r for r in s.rpdo(4) if r[0] < t_action][-3:]
    assert len({target for _, target, _ in moving}) >= 2, moving
    early = [e for e in s.emcy() if e[0] < t_action]
    if early and s.result.backend == "uml" and {c for _, _, c in early} == {EMCY_HEARTBEAT}:
        # the drives missed the host's heartbeat for 250 ms before the action: the one-CPU
        # guest ran the FIFO 30 drives, not the host (CI: every 1-2 s while streaming)
        pytest.xfail(f"user-mode Linux starved the host heartbeat before the action: {early[:3]}")
    assert early == []  # no drive complained before


def test_stream_over_vcan0_follows_the_trajectory(
    uml: BoundRunner, plan_path: list[list[float]]
) -> None:
    """The bladder move from one process to the simulated arm in another, SYNC from the
    kernel's broadcast manager; the arm follows it and ends at the goal, at rest."""
    s = _session(uml, plan_path[0], "none", after_s=0.3)
    run, sim = s.run, s.sim
    _assert_at_rest(sim)
    if run is None or run["status"] != "succeeded":
        if run is not None and "final_joint_velocities_rad_s" in run:  # it stopped: at rest?
            assert np.allclose(run["final_joint_velocities_rad_s"], 0.0, atol=1e-3), run
        _too_slow(s, "the trajectory did not complete")
    assert s.run_rc == 0
    assert run["sync_source"] == f"kernel BCM SYNC every {1e3 / RATE_HZ:g} ms", run
    assert run["preflight"]["ok"], run["preflight"]
    start_error = run["preflight"]["worst"]["start_state"]
    assert float(start_error.split(": ")[1].split(" rad")[0]) < 1e-4, start_error
    assert max(run["tracking_error_max_rad"]) < 0.05, run["tracking_error_max_rad"]
    assert run["trajectory_setpoints_after_trip"] == 0
    # one control cycle per SYNC, counted by the control process itself (its telemetry):
    # saroa run's own bus sniffer is an ordinary process beside two SCHED_FIFO ones on this
    # one-CPU guest, and its socket's queue overflows (it saw 295 of ~640 SYNCs), so its
    # frame counts are printed, not judged
    print(f"[stream] run's sniffer frames: {run['frames']}")
    assert run["telemetry"]["cycles"] >= 0.9 * run["planned_duration_s"] * RATE_HZ, run
    assert np.allclose(run["final_joint_velocities_rad_s"], 0.0, atol=1e-3), run
    np.testing.assert_allclose(run["final_joint_positions_rad"], plan_path[-1], atol=0.01)
    # the arm's own account: at the goal, and no drive raised anything while the host lived
    np.testing.assert_allclose([n["position_rad"] for n in sim["nodes"]], plan_path[-1], atol=0.01)
    for n in sim["nodes"]:
        assert set(n["emcy_codes"]) <= {EMCY_SYNC_LOSS, EMCY_HEARTBEAT}, n  # after the exit


def test_kill_9_mid_trajectory_drives_quick_stop_themselves(
    uml: BoundRunner, plan_path: list[list[float]]
) -> None:
    """kill -9 of the streaming process (the control process ``saroa run`` started): its
    socket closes, so the kernel's SYNC task ends with it; every drive quick-stops on SYNC
    loss (0x8100), then reports the missing host heartbeat (0x8130), and comes to rest in
    QUICK STOP ACTIVE. ``saroa run`` itself reports the lost control process (exit 1)."""
    s = _session(uml, plan_path[0], "kill", after_s=1.0)
    if "kill" not in s.events:
        _too_slow(s, "the run stopped itself before the trajectory began")
    t_kill = s.events["kill"]
    assert s.events["kill_pid"] != int(s.result.output("run.pid"))  # the loop, not saroa run
    assert s.run_rc == 1 and s.run is None, s.result.describe()  # it reports the loss
    _assert_streamed_before(s, t_kill)
    syncs = s.sync_times()
    assert len(syncs[syncs > t_kill + 0.1]) == 0, syncs[syncs > t_kill] - t_kill  # BCM task gone
    # the drives' host-heartbeat consumer counts from the last host heartbeat on the bus,
    # not from the kill: in a starved guest that one may be 150 ms older than the kill (seen
    # on CI: 0x8130 92.7 ms after the kill, in the same wake-up of the sim as 0x8100)
    beats = np.array([t for t, cob, _ in s.frames if cob == HOST_HEARTBEAT_COB_ID])
    assert np.any(beats <= t_kill), "no host heartbeat on the bus before the kill"
    for node in NODES:
        codes = [(t - t_kill, c) for t, n, c in s.emcy() if n == node]
        assert [c for _, c in codes] == [EMCY_SYNC_LOSS, EMCY_HEARTBEAT], codes
        assert 0.0 < codes[0][0] < 0.5 and codes[1][0] < 1.0, codes
        t_lost = codes[1][0] + t_kill
        since_beat = t_lost - beats[beats <= t_lost].max()
        assert since_beat > HOST_HEARTBEAT_CONSUMER_S - SNIFFER_JITTER_S, (since_beat, codes)
    sim = s.sim
    assert sim["sync_lost"] and sim["last_sync_age_s"] > 0.9, sim
    for n in sim["nodes"]:
        assert n["state"] == "QUICK STOP ACTIVE" and n["nmt_state"] == "OPERATIONAL", n
        assert n["emcy_codes"] == [EMCY_SYNC_LOSS, EMCY_HEARTBEAT], n
        assert n["host_heartbeat_lost"], n
    _assert_at_rest(sim)
    # it stopped where the motion had barely begun: no run-away after the host died
    moved = np.abs(np.array([n["position_rad"] for n in sim["nodes"]]) - plan_path[0])
    assert moved.max() < 0.05, moved


def _xfail_if_the_stop_landed_late(s: Session, t_stop: float, t_cont: float) -> None:
    """A stopped process sends nothing, so RPDOs on the wire well after SIGSTOP mean the
    stop had not taken effect yet: a starved user-mode Linux guest runs the run process's
    backlog of SYNC cycles first (seen: six quick-stop cycles 1 ms apart). That is the
    guest's scheduling, and xfails, but only if those frames are stop commands or hold the
    last target: a frame that moves the arm on along the trajectory fails, on any backend."""
    late_by_node = {n: [r for r in s.rpdo(n) if t_stop + 0.05 < r[0] < t_cont] for n in NODES}
    if not any(late_by_node.values()):
        return
    for node, late in late_by_node.items():
        before = [target for t, target, _ in s.rpdo(node) if t < t_stop + 0.05]
        step = abs(before[-1] - before[-2]) if len(before) > 1 else 0
        for t, target, cw in late:
            holding = abs(target - before[-1]) <= step + 2
            assert cw != cia402.CW_ENABLE_OPERATION or holding, (node, t - t_stop, target)
    first = min(r[0] for late in late_by_node.values() for r in late) - t_stop
    cws = sorted({f"0x{r[2]:04x}" for late in late_by_node.values() for r in late})
    assert s.result.backend == "uml", f"RPDOs {first * 1e3:.0f} ms after SIGSTOP: {cws}"
    pytest.xfail(
        f"user-mode Linux ran the run process {first * 1e3:.0f} ms past SIGSTOP (its RPDOs, "
        f"controlwords {', '.join(cws)}, held the last targets): the stop landed late"
    )


def test_host_stall_sync_goes_on_drives_quick_stop_on_heartbeat_loss(
    uml: BoundRunner, plan_path: list[list[float]]
) -> None:
    """SIGSTOP of the streaming process for 1 s: the kernel's broadcast manager keeps sending
    SYNC (a SYNC thread in the stopped process could not), so no drive sees SYNC loss; the
    host heartbeat stops with the process and every drive quick-stops on it (0x8130) by
    itself. After SIGCONT the run notices and reports stopped_by_safety; nothing moves."""
    s = _session(uml, plan_path[0], "stop", after_s=0.3)
    if "stop" not in s.events:
        _too_slow(s, "the run stopped itself before the trajectory began")
    assert "cont" in s.events, s.result.describe()
    t_stop, t_cont = s.events["stop"], s.events["cont"]
    assert STALL_S <= t_cont - t_stop < STALL_S + 0.5
    _assert_streamed_before(s, t_stop)
    syncs = s.sync_times()
    stalled = syncs[(syncs > t_stop + 0.1) & (syncs < t_cont - 0.1)]
    expected = (t_cont - t_stop - 0.2) * RATE_HZ
    print(f"[stop] SYNC while the run process was stopped: {len(stalled)} of {expected:.0f}")
    assert len(stalled) >= 0.5 * expected, stalled
    assert np.diff(np.r_[t_stop, stalled, t_cont]).max() < 0.3
    _xfail_if_the_stop_landed_late(s, t_stop, t_cont)
    for node in NODES:  # the host was silent during the stall, and sent no trajectory after it
        rpdo = s.rpdo(node)
        assert [r for r in rpdo if t_stop + 0.05 < r[0] < t_cont] == [], node
        before = [target for t, target, _ in rpdo if t < t_stop + 0.05]
        # setpoints after SIGCONT (controlword enable operation; a quick-stop frame's target
        # is ignored by the drive and may carry the measured position, seen when the stop
        # came before the first step of the trajectory reached a whole count)
        after = {
            target for t, target, cw in rpdo if t > t_cont and cw == cia402.CW_ENABLE_OPERATION
        }
        # or the position the drive reports after its quick stop (a hold there is no move)
        measured_after = [p for t, p, _ in s.tpdo(node) if t > t_cont]
        if after and measured_after and abs(next(iter(after)) - measured_after[-1]) <= 2:
            after = {before[-1]}
        # held: one value, the last setpoint sent or the one that was in flight (SIGSTOP can
        # land between two nodes' frames of a cycle), never a further one
        assert len(after) <= 1, (node, before[-3:], after)
        step = abs(before[-1] - before[-2]) if len(before) > 1 else 0
        if after:
            assert abs(after.pop() - before[-1]) <= step + 2, (node, before[-3:])
    for node in NODES:
        codes = [(t - t_stop, c) for t, n, c in s.emcy() if n == node]
        assert codes and codes[0][1] == EMCY_HEARTBEAT, codes
        assert 0.1 < codes[0][0] < t_cont - t_stop, codes  # during the stall
        assert EMCY_SYNC_LOSS not in [c for _, c in codes], codes  # SYNC never stopped
    # node 4 as it reported itself: enabled up to the stall, then QUICK STOP ACTIVE by itself
    # (while the host was stopped), never enabled again, and still
    tpdo = s.tpdo4()
    states_before = [st for t, _, st in tpdo if t < t_stop]
    assert states_before and states_before[-1] is Cia402State.OPERATION_ENABLED, tpdo[-3:]
    t_hb = next(t for t, n, c in s.emcy() if n == 4 and c == EMCY_HEARTBEAT)
    stalled_states = [st for t, _, st in tpdo if t_hb < t < t_cont]
    assert stalled_states and set(stalled_states) == {Cia402State.QUICK_STOP_ACTIVE}, tpdo
    assert Cia402State.OPERATION_ENABLED not in {st for t, _, st in tpdo if t > t_hb}
    still = [counts for t, counts, _ in tpdo if t > t_hb + 0.3]
    assert still and max(still) - min(still) <= 2, still
    run = s.run
    assert s.run_rc == EXIT_STOPPED_BY_SAFETY and run is not None, s.result.describe()
    assert run["status"] == "stopped_by_safety", run
    assert run["sync_source"] == f"kernel BCM SYNC every {1e3 / RATE_HZ:g} ms", run
    # (run["trajectory_setpoints_after_trip"] is not asserted here: the run's own sniffer
    # stamps frames when its thread handles them, so frames it had not handled when the
    # process stopped count as "after the trip"; the wire check above is the exact one.)
    print(f"[stop] run counted {run['trajectory_setpoints_after_trip']} setpoints after trip")
    assert np.allclose(run["final_joint_velocities_rad_s"], 0.0, atol=1e-3), run
    for n in s.sim["nodes"]:
        assert n["emcy_codes"][0] == EMCY_HEARTBEAT and EMCY_SYNC_LOSS not in n["emcy_codes"], n
    _assert_at_rest(s.sim)
    moved = np.abs(np.array([n["position_rad"] for n in s.sim["nodes"]]) - plan_path[0])
    assert moved.max() < 0.05, moved
