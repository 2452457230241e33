#!/usr/bin/env python3
"""Render an operation's recording in headless Chromium through rerun's web viewer, and write
a screenshot at each of a few instants of the operation.

    .venv/bin/python scripts/render_replay.py FILE.rrd --out docs/replay [--at 2.0,6.3,8.0]

How (rerun-sdk 0.41, Debian's ``chromium``):

1. ``rerun --serve-web`` serves the file on 127.0.0.1 (ports the OS picks:
   :func:`service.recording.serve_web`).
2. Chromium runs ``--headless=new --no-sandbox --use-angle=swiftshader`` (software WebGL;
   ``--use-gl=swiftshader`` does not work here) on the viewer's page with
   ``&renderer=webgl``. It is driven over ``--remote-debugging-pipe`` (the DevTools protocol on
   two file descriptors): no debugging port is opened, so no other local process can take
   the browser over.
3. After the page has loaded the recording (polled through the viewer's own control API,
   ``window._handle.viewer_control``, as the Python ``ViewerClient`` drives a native
   viewer), each instant is set as the time cursor on ``op_time`` (paused), and the page is
   captured once it has settled. A screenshot taken at once shows the loading screen; the
   first load takes 25-35 s on a 2-core machine.

The viewer-control messages are protobuf (``rerun.viewer_control.v1alpha1``); the few fields
used here are encoded by hand. Their numbers were read from the descriptor that rerun-sdk
0.41 embeds (``rerun/v1alpha1/viewer_control.proto``); the proto carries no compatibility
promise, which is one more reason the SDK is pinned to 0.41.

Default instants: a third of the way into the motion, just after the first safety event (or
at two thirds), and the end of the recording. Exits 0 with the PNG paths on stdout, 1 with
the reason on stderr.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from service.recording import (  # noqa: E402
    TIMELINE,
    check_recording,
    read_events,
    read_series,
    serve_web,
)

LOAD_TIMEOUT_S = 2400.0
"""Upper bound on the first load of the recording in the page (under load, software
rendering on two shared cores is slow: a busy viewer paints no frames and answers late)."""
SETTLE_S = 6.0
"""Wait after moving the time cursor before the capture (software rendering is slow)."""
GRACE_S = 30.0
"""Wait after the viewer starts before its control API is first called."""


# --------------------------------------------------------------------------- protobuf
def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _read_varint(b: bytes, off: int) -> tuple[int, int]:
    r = s = 0
    while True:
        x = b[off]
        off += 1
        r |= (x & 0x7F) << s
        s += 7
        if x < 0x80:
            return r, off


def decode(b: bytes) -> dict[int, list[Any]]:
    """Protobuf wire format -> {field number: [values]}: varints as int, length-delimited
    fields as bytes (decode nested messages with another call)."""
    out: dict[int, list[Any]] = {}
    off = 0
    while off < len(b):
        tag, off = _read_varint(b, off)
        number, wire = tag >> 3, tag & 7
        value: Any
        if wire == 0:
            value, off = _read_varint(b, off)
        elif wire == 2:
            n, off = _read_varint(b, off)
            value, off = b[off : off + n], off + n
        elif wire == 1:
            value, off = b[off : off + 8], off + 8
        elif wire == 5:
            value, off = b[off : off + 4], off + 4
        else:
            raise ValueError(f"protobuf wire type {wire} unsupported")
        out.setdefault(number, []).append(value)
    return out


# rerun 0.41: ViewerControlRequest oneof kind: get_state = 3, set_time_cursor = 6.
# SetTimeCursorRequest: timeline = 2 (Timeline: name = 1), time = 3 (TimelineTime: time = 1,
# int64 ns), play_state = 5 (PLAY_STATE_PAUSED = 1). GetStateResponse: recordings = 3
# (ViewerRecording: store_id = 1, timelines = 2 (ViewerTimeline: timeline = 1, time_range = 3
# (TimeRange: start = 1, end = 2))), loading = 7. SetTimeCursorResponse: timeline = 2,
# time = 4.


def set_time_cursor(timeline: str, t_ns: int) -> bytes:
    req = _field(2, _field(1, timeline.encode()))
    req += _field(3, _varint(1 << 3) + _varint(t_ns))
    req += _varint(5 << 3) + _varint(1)
    return _field(6, req)


# --------------------------------------------------------------------------- chromium
class Chromium:
    """Headless Chromium driven over ``--remote-debugging-pipe`` (fds 3 and 4)."""

    def __init__(self, exe: str, width: int, height: int) -> None:
        self.profile = tempfile.mkdtemp(prefix="saroa-chromium-")
        to_child_r, self._w = os.pipe()
        self._r, from_child_w = os.pipe()

        def fds() -> None:  # in the child: the pipe's ends on fds 3 and 4
            a, b = os.dup(to_child_r), os.dup(from_child_w)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [
                exe,
                "--headless=new",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--remote-debugging-pipe",
                f"--window-size={width},{height}",
                f"--user-data-dir={self.profile}",
                "--no-first-run",
                "--no-default-browser-check",
                "--hide-scrollbars",
                "--mute-audio",
                "about:blank",
            ],
            preexec_fn=fds,  # noqa: PLW1509 (single-threaded here)
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            close_fds=False,
        )
        os.close(to_child_r)
        os.close(from_child_w)
        self._buf = b""
        self._id = 0

    def call(
        self,
        method: str,
        params: dict[str, Any] | None = None,
        *,
        session: str | None = None,
        timeout_s: float = 60.0,
    ) -> dict[str, Any]:
        """One DevTools command; its result (events in between are dropped)."""
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    result: dict[str, Any] = reply.get("result", {})
                    return result
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"chromium did not answer {method} within {timeout_s:.0f} s")
            ready, _, _ = select.select([self._r], [], [], min(left, 1.0))
            if ready:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"chromium exited (code {self.proc.poll()}) during {method}")
                self._buf += chunk

    def close(self) -> None:
        with contextlib.suppress(RuntimeError, TimeoutError, OSError):
            self.call("Browser.close", timeout_s=5.0)
        try:
            self.proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10.0)
        for fd in (self._r, self._w):
            with contextlib.suppress(OSError):
                os.close(fd)
        shutil.rmtree(self.profile, ignore_errors=True)


class ViewerPage:
    """The web viewer's page in a Chromium tab."""

    def __init__(self, chrome: Chromium, url: str, width: int, height: int) -> None:
        self.chrome = chrome
        # the browser's own first tab: a tab created in the background is hidden, and a
        # hidden page paints no frames (the viewer answers its control API on a frame)
        pages = [t for t in chrome.call("Target.getTargets")["targetInfos"] if t["type"] == "page"]
        target = (
            pages[0]["targetId"]
            if pages
            else chrome.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        )
        self.session = chrome.call("Target.attachToTarget", {"targetId": target, "flatten": True})[
            "sessionId"
        ]
        chrome.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
            session=self.session,
        )
        chrome.call("Emulation.setFocusEmulationEnabled", {"enabled": True}, session=self.session)
        chrome.call("Page.enable", session=self.session)
        chrome.call("Page.bringToFront", session=self.session)
        chrome.call("Page.navigate", {"url": url}, session=self.session)

    def viewer_control(self, request: bytes, timeout_s: float = 120.0) -> bytes:
        """One viewer-control request; the encoded response. Raises ``RuntimeError`` with
        the viewer's error, ``LookupError`` before the page's viewer has started."""
        expr = (
            "window._handle === undefined ? 'nohandle' : window._handle.viewer_control("
            f"new Uint8Array({list(request)})).then("
            "r => 'ok:' + btoa(String.fromCharCode.apply(null, Array.from(r))),"
            "e => 'err:' + e.name + ': ' + e.message)"
        )
        res = self.chrome.call(
            "Runtime.evaluate",
            {"expression": expr, "awaitPromise": True, "returnByValue": True},
            session=self.session,
            timeout_s=timeout_s,
        )
        value = str(res.get("result", {}).get("value", ""))
        if value == "nohandle":
            raise LookupError("the viewer has not started yet")
        if value.startswith("err:"):
            raise RuntimeError(f"viewer control: {value[4:]}")
        return base64.b64decode(value[3:])

    def state(self, timeout_s: float = 120.0) -> dict[int, list[Any]]:
        """The viewer's ``GetStateResponse``, decoded one level. ``viewer_state()`` answers
        at once; ``viewer_control`` waits for a frame, which a busy software-rendered viewer
        may not paint for minutes."""
        value = self._eval(
            "window._handle === undefined ? 'nohandle' : (() => { const b = "
            "window._handle.viewer_state(); let s = ''; for (let i = 0; i < b.length; i += "
            "8192) { s += String.fromCharCode.apply(null, Array.from(b.subarray(i, i + 8192))); }"
            " return btoa(s); })()",
            timeout_s,
        )
        if value == "nohandle":
            raise LookupError("the viewer has not started yet")
        return decode(base64.b64decode(str(value)))

    def _eval(self, expr: str, timeout_s: float = 60.0) -> Any:
        res = self.chrome.call(
            "Runtime.evaluate",
            {"expression": expr, "returnByValue": True},
            session=self.session,
            timeout_s=timeout_s,
        )
        return res.get("result", {}).get("value")

    def wait_loaded(self, last_log_time_ns: int, timeout_s: float, grace_s: float = GRACE_S) -> str:
        """Wait until the recording is open with all its data (its ``log_time`` reaches
        ``last_log_time_ns``, the file's last row: the web viewer streams the file from the
        server, and a served stream never counts as "loading"); its store id.

        The viewer's control API is not called until the viewer has started and
        ``grace_s`` more have passed: a control request during start-up left the viewer on
        its welcome page, the recording never opened.
        """
        deadline = time.monotonic() + timeout_s
        while self._eval("window._handle !== undefined") is not True:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the web viewer did not start within {timeout_s:.0f} s")
            time.sleep(2.0)
        _note(f"the viewer started; waiting {grace_s:.0f} s before driving it")
        time.sleep(grace_s)
        last = "no answer yet"
        next_note = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            if time.monotonic() > next_note:
                _note(f"still loading: {last}")
                next_note = time.monotonic() + 60.0
            try:
                state = self.state(timeout_s=300.0)
            except (LookupError, KeyError, TimeoutError, ValueError) as exc:
                last = f"{type(exc).__name__}: {exc}"
                time.sleep(5.0)
                continue
            for rec in state.get(3, []):
                r = decode(rec)
                store = r.get(1, [b""])[0].decode()
                if not store.startswith("Recording:"):
                    continue
                for tl in r.get(2, []):
                    t = decode(tl)
                    name = decode(t.get(1, [b""])[0]).get(1, [b""])[0].decode()
                    end = decode(t[3][0]).get(2, [0])[0] if 3 in t else 0
                    if name == "log_time":
                        if end >= last_log_time_ns:
                            return str(store)
                        last = f"{(last_log_time_ns - end) * 1e-9:.1f} s of log_time to come"
            time.sleep(5.0)
        raise TimeoutError(f"the recording did not load within {timeout_s:.0f} s ({last})")

    def set_time(self, timeline: str, t_s: float) -> float:
        """Move the time cursor (paused); the time the viewer reports, s."""
        resp = decode(
            self.viewer_control(set_time_cursor(timeline, round(t_s * 1e9)), timeout_s=300.0)
        )
        body = decode(resp[6][0])
        t_ns = decode(body[4][0])[1][0] if 4 in body else round(t_s * 1e9)
        return float(t_ns) * 1e-9

    def screenshot(self) -> bytes:
        res = self.chrome.call(
            "Page.captureScreenshot", {"format": "png"}, session=self.session, timeout_s=180.0
        )
        return base64.b64decode(res["data"])


def _note(text: str) -> None:
    print(f"render_replay: {text}", file=sys.stderr, flush=True)


def _small_png(png: bytes, colors: int) -> bytes:
    """The screenshot quantised to ``colors`` colours (a UI: a few kB instead of hundreds)."""
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    out = io.BytesIO()
    img.quantize(colors=colors, method=Image.Quantize.MEDIANCUT).save(out, "PNG", optimize=True)
    return out.getvalue()


def default_instants(path: Path) -> list[float]:
    """A third of the way into the motion, just after the first safety event (else two
    thirds of the cycles), and the last cycle recorded (``op_time`` seconds)."""
    summary = check_recording(path)
    if not summary.readable:
        raise ValueError(summary.reason)
    cycles = read_series(path, ["cycle/pivot_error_mm"]).get("cycle/pivot_error_mm")
    if cycles is None:
        raise ValueError(f"{path}: no control cycles recorded")
    lo, hi = float(cycles.t_s[0]), float(cycles.t_s[-1])
    events = read_events(path, "events/safety")
    stop = events[0][0] if events else None
    end_motion = stop if stop is not None else hi
    first = lo + (end_motion - lo) / 3.0
    second = min(stop + 0.3, hi) if stop is not None else lo + 2.0 * (hi - lo) / 3.0
    return [first, second, hi]


def render(
    path: Path,
    out_dir: Path,
    instants_s: list[float],
    *,
    width: int = 1600,
    height: int = 1000,
    chromium: str = "chromium",
    colors: int = 128,
    settle_s: float = SETTLE_S,
    name: str | None = None,
) -> list[Path]:
    """Screenshots of ``path`` at ``instants_s`` (``op_time`` s) as ``<out_dir>/<name>-<k>.png``
    (``k`` from 1; ``name`` defaults to the file name after its time stamp); returns their
    paths."""
    exe = shutil.which(chromium)
    if exe is None:
        raise FileNotFoundError(f"{chromium}: not found (apt-get install -y chromium)")
    summary = check_recording(path)
    if not summary.readable or "log_time" not in summary.time_range_ns:
        raise ValueError(f"{path}: {summary.reason}")
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    t0 = time.monotonic()
    with serve_web(path) as server:
        _note(f"serving {path.name} on {server.http_addr}")
        chrome = Chromium(exe, width, height)
        try:
            page = ViewerPage(chrome, server.url + "&renderer=webgl", width, height)
            store = page.wait_loaded(summary.time_range_ns["log_time"][1], LOAD_TIMEOUT_S)
            _note(f"{store} loaded after {time.monotonic() - t0:.0f} s")
            for k, t in enumerate(instants_s):
                shown = page.set_time(TIMELINE, t)
                time.sleep(settle_s)
                png = page.screenshot()
                dest = out_dir / f"{name or path.stem.split('-', 1)[-1]}-{k + 1}.png"
                dest.write_bytes(_small_png(png, colors) if colors else png)
                written.append(dest)
                print(f"{dest}  op_time {shown:.3f} s", flush=True)
        finally:
            chrome.close()
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", type=Path, help="an operation's .rrd recording")
    ap.add_argument("--out", type=Path, default=Path("out/replay"), help="folder for the PNGs")
    ap.add_argument("--at", help="op_time instants in s, comma-separated (default: three)")
    ap.add_argument("--width", type=int, default=1600, help="viewport width, px")
    ap.add_argument("--height", type=int, default=1000, help="viewport height, px")
    ap.add_argument("--chromium", default="chromium", help="the Chromium executable")
    ap.add_argument("--colors", type=int, default=128, help="PNG palette size (0: full colour)")
    ap.add_argument("--name", help="file name prefix (default: the recording's, after its stamp)")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # clean up the server and browser
    try:
        instants = (
            [float(x) for x in args.at.split(",")] if args.at else default_instants(args.recording)
        )
        render(
            args.recording,
            args.out,
            instants,
            width=args.width,
            height=args.height,
            chromium=args.chromium,
            colors=args.colors,
            name=args.name,
        )
    except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
        print(f"render_replay: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
