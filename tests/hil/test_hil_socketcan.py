"""Smoke tests of the HIL harness: python-can on a real SocketCAN vcan0, one UML boot per test.

The Python snippets below run inside the guest (or on the host backend) and write JSON to $OUT;
the assertions are made here, on the host, about behaviour. Timing tolerances are loose on
purpose: under user-mode Linux every syscall is slow and timers are coarse.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from tests.hil.uml import REPO_ROOT, BoundRunner, HilResult, HostRunner

pytestmark = pytest.mark.hil

ENVIRONMENT_PY = """
import json, os, socket, sys
from multiprocessing import shared_memory

out = os.environ["OUT"]
info = {"executable": sys.executable, "prefix": sys.prefix, "cwd": os.getcwd()}
for name, kind, proto in (("raw", socket.SOCK_RAW, socket.CAN_RAW),
                          ("bcm", socket.SOCK_DGRAM, socket.CAN_BCM)):
    try:
        socket.socket(socket.AF_CAN, kind, proto).close()
        info["af_can_" + name] = True
    except OSError as exc:
        info["af_can_" + name] = str(exc)
channel = os.environ["CAN_CHANNEL"]
with open(f"/sys/class/net/{channel}/type") as f:
    info["link_type"] = int(f.read())
shm = shared_memory.SharedMemory(create=True, size=4096)  # what zenoh needs in /dev/shm
shm.buf[:5] = b"hello"
peer = shared_memory.SharedMemory(name=shm.name)
info["shm"] = bytes(peer.buf[:5]).decode()
peer.close()
shm.close()
shm.unlink()
import drivers  # the project's packages are importable from $REPO
info["drivers_file"] = drivers.__file__
with open(os.path.join(out, "env.json"), "w") as f:
    json.dump(info, f)
"""

FRAMES_PY = """
import json, os
import can

N = 200
channel = os.environ["CAN_CHANNEL"]


def frame(i):
    extended = i % 3 == 0
    arb = (0x1000000 + i * 7919) & 0x1FFFFFFF if extended else 0x100 + i
    data = bytes((i * 31 + k * 7) & 0xFF for k in range(i % 9))
    return can.Message(arbitration_id=arb, is_extended_id=extended, data=data)


def key(m):
    return [m.arbitration_id, m.is_extended_id, m.dlc, m.data.hex()]


tx = can.Bus(interface="socketcan", channel=channel)
rx = can.Bus(interface="socketcan", channel=channel)
only_123 = can.Bus(interface="socketcan", channel=channel,
                   can_filters=[{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}])
sent = [frame(i) for i in range(N)]
for m in sent:
    tx.send(m, timeout=1.0)
received = []
while len(received) < N:
    m = rx.recv(timeout=2.0)
    if m is None:
        break
    received.append(m)
extra = rx.recv(timeout=0.2)
own_echo = tx.recv(timeout=0.2)
filtered = []
while (m := only_123.recv(timeout=0.2)) is not None:
    filtered.append(m)
result = {
    "bus_class": type(rx).__module__ + "." + type(rx).__qualname__,
    "sent": [key(m) for m in sent],
    "received": [key(m) for m in received],
    "extra": extra is not None,
    "own_echo": own_echo is not None,
    "filtered": [key(m) for m in filtered],
    "timestamps_ordered": all(a.timestamp <= b.timestamp for a, b in zip(received, received[1:])),
}
for bus in (tx, rx, only_123):
    bus.shutdown()
with open(os.path.join(os.environ["OUT"], "frames.json"), "w") as f:
    json.dump(result, f)
"""

PERIODIC_PY = """
import json, os, socket, statistics, time
import can

channel = os.environ["CAN_CHANNEL"]
tx = can.Bus(interface="socketcan", channel=channel)
rx = can.Bus(interface="socketcan", channel=channel)
try:  # room for every frame queued while this process sleeps (root: SO_RCVBUFFORCE)
    rx.socket.setsockopt(socket.SOL_SOCKET, 33, 8 << 20)
except OSError:
    rx.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
first = can.Message(arbitration_id=0x80, is_extended_id=False, data=b"\\x01\\x02\\x03")
second = can.Message(arbitration_id=0x80, is_extended_id=False, data=b"\\x04\\x05\\x06")
task = tx.send_periodic(first, 0.004)
time.sleep(1.0)  # this process does nothing; the kernel's broadcast manager sends
task.modify_data(second)
time.sleep(0.3)
task.stop()
time.sleep(0.05)


def drain():
    frames = []
    while (m := rx.recv(timeout=0.0)) is not None:
        frames.append(m)
    return frames


frames = drain()
time.sleep(0.3)
late = drain()
a = [m.timestamp for m in frames if m.data == first.data]
b = [m.timestamp for m in frames if m.data == second.data]
gaps = [(y - x) * 1e3 for x, y in zip(a, a[1:])]
result = {
    "task_class": type(task).__module__ + "." + type(task).__qualname__,
    "n_first": len(a),
    "n_second": len(b),
    "n_other": len(frames) - len(a) - len(b),
    "ids": sorted({m.arbitration_id for m in frames}),
    "first_before_second": bool(a and b and max(a) < min(b)),
    "mean_ms": statistics.fmean(gaps) if gaps else None,
    "sd_ms": statistics.pstdev(gaps) if gaps else None,
    "max_ms": max(gaps) if gaps else None,
    "n_late": len(late),
}
tx.shutdown()
rx.shutdown()
with open(os.path.join(os.environ["OUT"], "periodic.json"), "w") as f:
    json.dump(result, f)
"""

RESPONDER_PY = """
import os
import can

out = os.environ["OUT"]
bus = can.Bus(interface="socketcan", channel=os.environ["CAN_CHANNEL"],
              can_filters=[{"can_id": 0x601, "can_mask": 0x7FF, "extended": False}])
open(os.path.join(out, "responder.ready"), "w").close()
n = 0
while (m := bus.recv(timeout=10.0)) is not None:
    bus.send(can.Message(arbitration_id=0x581, is_extended_id=False, data=m.data))
    n += 1
    print(n, flush=True)
"""

REQUESTER_PY = """
import json, os, time
import can

out = os.environ["OUT"]
bus = can.Bus(interface="socketcan", channel=os.environ["CAN_CHANNEL"],
              can_filters=[{"can_id": 0x581, "can_mask": 0x7FF, "extended": False}])


def ask(i, timeout):
    payload = i.to_bytes(4, "little") + b"\\xaa\\x55"
    bus.send(can.Message(arbitration_id=0x601, is_extended_id=False, data=payload))
    reply = bus.recv(timeout=timeout)
    return None if reply is None else bytes(reply.data) == payload


before = [ask(i, 2.0) for i in range(50)]
open(os.path.join(out, "requester.half"), "w").close()  # the script now kill -9s the responder
t_half = time.monotonic()
after, i = [], 50
while time.monotonic() - t_half < 10.0:  # keep asking until a reply is missing
    ok = ask(i, 0.2)
    i += 1
    if ok is None:
        break
    after.append(ok)
detect_s = time.monotonic() - t_half
probes = [ask(i + k, 0.1) for k in range(10)]
with open(os.path.join(out, "requester.json"), "w") as f:
    json.dump({"before": before, "after": after, "detect_s": detect_s, "probes": probes}, f)
"""

KILL_SCRIPT = """
hil_bg responder "$PY" responder.py
hil_wait_file "$OUT/responder.ready" 30 || exit 90
( hil_wait_file "$OUT/requester.half" 60 && hil_kill responder KILL ) &
killer=$!
"$PY" requester.py
requester_rc=$?
wait "$killer"
hil_wait responder
echo "requester=$requester_rc responder=$HIL_RC"
exit "$requester_rc"
"""


def _report(name: str, result: HilResult) -> None:
    print(
        f"[{name}] backend={result.backend} boot={result.boot_s:.2f}s "
        f"script={result.script_s:.2f}s total={result.duration_s:.2f}s"
    )


def _processes_in(directory: Path) -> list[int]:
    """Pids of live processes whose cwd is directory (UML and script processes run there)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if Path(os.readlink(entry / "cwd")) == directory:
                found.append(int(entry.name))
        except OSError:
            continue
    return found


def test_guest_environment_and_exit_code(uml: BoundRunner) -> None:
    result = uml.run(
        [
            'echo "to stdout"',
            'echo "to stderr" >&2',
            '"$PY" env.py || exit 99',
            'echo "$REPO|$PY|$CAN_CHANNEL|$HIL_BACKEND" > "$OUT/vars.txt"',
            "exit 7",
        ],
        files={"env.py": ENVIRONMENT_PY},
        timeout_s=60,
    )
    _report("environment", result)
    assert result.exit_code == 7, result.describe()
    assert result.stdout == "to stdout\n"
    assert result.stderr == "to stderr\n"
    repo, py, channel, backend = result.output("vars.txt").strip().split("|")
    assert (Path(repo), py, channel, backend) == (REPO_ROOT, sys.executable, "vcan0", uml.backend)
    info = result.json("env.json")
    assert info["executable"] == sys.executable
    assert info["prefix"] == sys.prefix
    assert Path(info["cwd"]) == result.workdir
    assert info["af_can_raw"] is True
    assert info["af_can_bcm"] is True
    assert info["link_type"] == 280  # ARPHRD_CAN
    assert info["shm"] == "hello"
    assert Path(info["drivers_file"]).is_relative_to(REPO_ROOT)


def test_two_buses_exchange_200_frames_exactly(uml: BoundRunner) -> None:
    result = uml.run_python(FRAMES_PY, timeout_s=90)
    _report("frames", result)
    assert result.exit_code == 0, result.describe()
    r = result.json("frames.json")
    assert r["bus_class"] == "can.interfaces.socketcan.socketcan.SocketcanBus"
    assert len(r["sent"]) == 200
    assert r["received"] == r["sent"]  # ids, extended flags, lengths, bytes, in order
    assert not r["extra"]
    assert not r["own_echo"]  # receive_own_messages defaults to False
    assert r["filtered"] == [r["sent"][0x23]]  # kernel filter: only standard id 0x123
    assert r["timestamps_ordered"]


def test_send_periodic_runs_in_the_kernel_broadcast_manager(uml: BoundRunner) -> None:
    result = uml.run_python(PERIODIC_PY, timeout_s=90)
    _report("periodic", result)
    assert result.exit_code == 0, result.describe()
    r = result.json("periodic.json")
    print(
        f"[periodic] 4 ms task: {r['n_first']} frames in 1.0 s, mean {r['mean_ms']:.2f} ms, "
        f"sd {r['sd_ms']:.2f} ms, max {r['max_ms']:.2f} ms"
    )
    assert r["task_class"] == "can.interfaces.socketcan.socketcan.CyclicSendTask"
    assert r["ids"] == [0x80]
    assert r["n_other"] == 0
    # 1.0 s at 4 ms is 250 frames; frames kept flowing while the process slept.
    assert 100 <= r["n_first"] <= 500, r
    assert 2.0 <= r["mean_ms"] <= 8.0, r
    assert r["n_second"] >= 20, r  # modify_data took effect in the running task
    assert r["first_before_second"]
    assert r["n_late"] == 0  # stop() removed the kernel task


def test_background_process_killed_with_sigkill_is_observable(uml: BoundRunner) -> None:
    result = uml.run(
        KILL_SCRIPT,
        files={"responder.py": RESPONDER_PY, "requester.py": REQUESTER_PY},
        timeout_s=90,
    )
    _report("kill -9", result)
    assert result.exit_code == 0, result.describe()
    assert result.output("responder.rc").strip() == "137", result.describe()  # 128 + SIGKILL
    r = result.json("requester.json")
    print(f"[kill -9] requester saw the responder die {r['detect_s']:.3f} s after the kill cue")
    assert r["before"] == [True] * 50  # every request answered with the exact payload
    assert all(r["after"])  # replies that raced the kill are still exact
    assert r["probes"] == [None] * 10  # nobody answers any more
    assert r["detect_s"] < 5.0
    # The killed process's output up to its death came back.
    replies = int(result.output("responder.out").split()[-1])
    assert replies in (50 + len(r["after"]), 50 + len(r["after"]) - 1)


def test_script_timeout_kills_everything(uml: BoundRunner) -> None:
    result = uml.run(
        ["hil_bg sleeper sleep 300", 'echo started; sleep 300; echo "not reached"'],
        timeout_s=1.5,
    )
    _report("timeout", result)
    assert result.timed_out, result.describe()
    assert result.exit_code is None
    assert result.stdout == "started\n"
    assert result.script_s < 15.0
    assert _processes_in(result.workdir) == []


def test_host_runner_helpers_and_reaping(tmp_path: Path) -> None:
    """The shell helpers and the process clean-up, on the host without CAN (no boot needed)."""
    runner = HostRunner(check=False)
    result = runner.run(
        [
            "hil_bg quick sh -c 'echo out; echo err >&2; exit 3'",
            "hil_bg victim sleep 300",
            "hil_bg orphan sleep 300",  # still running when the script ends
            "hil_wait quick",
            "quick_rc=$HIL_RC",
            "hil_kill victim KILL",
            "hil_wait victim",
            'echo "$quick_rc $HIL_RC" > "$OUT/rcs"',
            'hil_wait_file "$OUT/never" 1 || echo "wait_file timed out"',
        ],
        timeout_s=30,
        workdir=tmp_path / "run",
    )
    assert result.exit_code == 0, result.describe()
    assert result.output("rcs").split() == ["3", "137"]
    assert result.output("quick.out") == "out\n"
    assert result.output("quick.err") == "err\n"
    assert result.stdout == "wait_file timed out\n"
    orphan = int(result.output("orphan.pid"))
    assert not Path(f"/proc/{orphan}").exists() or _is_zombie(orphan)
    assert _processes_in(result.workdir) == []

    slow = runner.run("sleep 300", timeout_s=0.5, workdir=tmp_path / "slow")
    assert slow.timed_out
    assert slow.exit_code is None
    assert _processes_in(slow.workdir) == []


def _is_zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True
