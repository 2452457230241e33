"""Hardware-in-loop harness: run a bash script body against a real SocketCAN ``vcan0``.

Two backends sit behind one API (:class:`HilRunner`), chosen by :func:`select_runner`:

* ``host``: the host kernel has AF_CAN (CAN_RAW and CAN_BCM) and a ``vcan0`` (created with
  ``modprobe vcan`` / ``ip link add`` when running as root). The script runs directly on the host.
* ``uml``: Debian's ``user-mode-linux`` package. Each run boots ``linux.uml`` with the host
  filesystem as its root (hostfs), loads the CAN modules shipped with it, brings up ``vcan0`` and
  ``lo``, runs the script, and halts. One boot takes about 3 s.

``SAROA_HIL_BACKEND=uml|host|auto`` (default ``auto``: host if it has SocketCAN, else UML) forces a
choice. The script body is bash and sees these variables (see ``hil_lib.sh`` for the helpers
``hil_bg``, ``hil_kill``, ``hil_wait``, ``hil_wait_file``)::

    PY           the interpreter running pytest (sys.executable, i.e. the venv's python)
    REPO         repository root, derived from this file (also first on PYTHONPATH)
    WORK         per-run scratch directory on the host filesystem; the script's cwd
    OUT          output directory; its files come back in HilResult.outputs
    CAN_CHANNEL  vcan0
    HIL_BACKEND  uml | host

Paths are shared: under UML the guest's ``/`` is the host's ``/``, except ``/proc``, ``/sys``,
``/dev`` (devtmpfs), ``/dev/shm`` and ``/run`` (fresh tmpfs mounts), so ``WORK`` must not live
under those.

Example::

    runner = select_runner()
    result = runner.run('hil_bg rx "$PY" rx.py; "$PY" tx.py; hil_wait rx; exit "$HIL_RC"',
                        files={"rx.py": RX, "tx.py": TX}, timeout_s=30)
    assert result.exit_code == 0, result.describe()
"""

from __future__ import annotations

import contextlib
import functools
import gzip
import hashlib
import json
import lzma
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

HIL_DIR = Path(__file__).resolve().parent
REPO_ROOT = HIL_DIR.parents[1]
HIL_LIB = HIL_DIR / "hil_lib.sh"
XSTATE_SHIM_SRC = HIL_DIR / "xstate_shim.c"

CAN_CHANNEL = "vcan0"
GUEST_PATH = "/usr/sbin:/usr/bin:/sbin:/bin"
SBIN_DIRS = ("/usr/sbin", "/sbin", "/usr/bin", "/bin")
APT_PACKAGES = ("user-mode-linux", "kmod", "iproute2")
SHIM_APT_PACKAGES = ("gcc", "libc6-dev")
UML_MODULE_ROOTS = (Path("/usr/lib/uml/modules"),)
# The CAN modules the harness needs; dependencies are resolved from modules.dep.
CAN_MODULES = ("can-raw", "can-bcm", "vcan")
# Used when modules.dep is missing: relative paths in load order.
CAN_MODULES_FALLBACK = (
    "kernel/net/can/can.ko",
    "kernel/net/can/can-raw.ko",
    "kernel/net/can/can-bcm.ko",
    "kernel/drivers/net/can/dev/can-dev.ko",
    "kernel/drivers/net/can/vcan.ko",
)
MODULE_SUFFIXES = (".ko", ".ko.xz", ".ko.gz", ".ko.zst")
# Directories the UML guest mounts over; a work directory below them is invisible to the guest.
GUEST_PRIVATE_DIRS = ("/proc", "/sys", "/dev", "/run")
OUTPUT_LIMIT_BYTES = 4 * 1024 * 1024
XSTATE_ERROR = "ptrace set fp regs failed"

Backend = Literal["uml", "host"]


class HilError(RuntimeError):
    """The harness itself failed (boot, module load, vcan0 set-up), not the script."""


class HilUnavailable(HilError):
    """The prerequisites for a backend are missing on this machine."""


@dataclass(frozen=True)
class HilResult:
    """Outcome of one run. ``exit_code`` is the script's exit status (None if it timed out)."""

    backend: Backend
    exit_code: int | None
    stdout: str
    stderr: str
    console: str
    duration_s: float
    boot_s: float
    script_s: float
    timed_out: bool
    workdir: Path
    outputs: Mapping[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.exit_code == 0 and not self.timed_out

    def output(self, name: str) -> str:
        """Text of ``$OUT/name``; KeyError with the diagnostics when the script did not write it."""
        try:
            return self.outputs[name]
        except KeyError:
            raise KeyError(f"$OUT/{name} was not written\n{self.describe()}") from None

    def json(self, name: str) -> Any:
        return json.loads(self.output(name))

    def describe(self, tail_lines: int = 40) -> str:
        """Diagnostics for assertion messages: status, then tails of the outputs and console."""
        lines = [
            f"backend={self.backend} exit_code={self.exit_code} timed_out={self.timed_out} "
            f"duration={self.duration_s:.2f}s (boot {self.boot_s:.2f}s, script "
            f"{self.script_s:.2f}s) workdir={self.workdir}",
        ]
        sections = [("stdout", self.stdout), ("stderr", self.stderr)]
        sections += [
            (f"$OUT/{k}", v) for k, v in sorted(self.outputs.items()) if k.endswith(".err")
        ]
        if self.backend == "uml":
            sections.append(("UML console", self.console))
        for title, text in sections:
            if text.strip():
                tail = "\n".join(text.rstrip().splitlines()[-tail_lines:])
                lines.append(f"--- {title} (tail) ---\n{tail}")
        return "\n".join(lines)


class HilRunner(Protocol):
    """Runs a bash script body with SocketCAN ``vcan0`` available; see the module docstring."""

    @property
    def backend(self) -> Backend: ...

    def run(
        self,
        script: str | Sequence[str],
        *,
        timeout_s: float = 60.0,
        env: Mapping[str, str] | None = None,
        files: Mapping[str, str | bytes] | None = None,
        workdir: Path | None = None,
        keep: bool = False,
    ) -> HilResult: ...


class BoundRunner:
    """A runner whose runs each get a fresh directory under ``base`` (e.g. pytest's tmp_path)."""

    def __init__(self, runner: HilRunner, base: Path) -> None:
        self.runner = runner
        self.base = base
        self._count = 0

    @property
    def backend(self) -> Backend:
        return self.runner.backend

    def run(
        self,
        script: str | Sequence[str],
        *,
        timeout_s: float = 60.0,
        env: Mapping[str, str] | None = None,
        files: Mapping[str, str | bytes] | None = None,
    ) -> HilResult:
        self._count += 1
        workdir = self.base / f"hil-run{self._count}"
        return self.runner.run(script, timeout_s=timeout_s, env=env, files=files, workdir=workdir)

    def run_python(
        self,
        path_or_code: str | Path,
        *args: str,
        timeout_s: float = 60.0,
        env: Mapping[str, str] | None = None,
        files: Mapping[str, str | bytes] | None = None,
    ) -> HilResult:
        """Run a Python file (Path) or source text (str) with $PY; its exit code is the result's."""
        script, extra = python_script(path_or_code, *args)
        return self.run(script, timeout_s=timeout_s, env=env, files={**(files or {}), **extra})


# --------------------------------------------------------------------------------------------
# Shared preparation of a run directory


def ci_mode() -> bool:
    """True when CI is set to a true value (then missing HIL prerequisites are failures)."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no", "off")


def _which(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    for d in SBIN_DIRS:
        candidate = Path(d) / name
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    return None


@dataclass(frozen=True)
class _RunDir:
    work: Path
    out: Path
    run_sh: Path
    owned: bool  # created by the harness (removed after a successful run unless kept)


def _prepare_rundir(
    backend: Backend,
    script: str | Sequence[str],
    env: Mapping[str, str] | None,
    files: Mapping[str, str | bytes] | None,
    workdir: Path | None,
) -> _RunDir:
    if workdir is None:
        work = Path(tempfile.mkdtemp(prefix="saroa-hil-")).resolve()
        owned = True
    else:
        work = workdir.resolve()
        work.mkdir(parents=True, exist_ok=True)
        owned = False
    if backend == "uml":
        for private in GUEST_PRIVATE_DIRS:
            if work == Path(private) or Path(private) in work.parents:
                raise HilError(f"work directory {work} is under {private}, which the guest hides")
        if re.search(r"\s", str(work)):
            raise HilError(f"work directory {work!r} contains whitespace (kernel command line)")
    out = work / "out"
    out.mkdir(exist_ok=True)
    for name, content in (files or {}).items():
        target = work / name
        if work not in target.resolve().parents:
            raise ValueError(f"file name {name!r} escapes the work directory")
        target.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            target.write_bytes(content)
        else:
            target.write_text(content)

    py_dir = str(Path(sys.executable).parent)
    variables: dict[str, str] = {
        "PATH": f"{py_dir}:{GUEST_PATH}",
        "HOME": os.environ.get("HOME", "/root"),
        "LANG": "C.UTF-8",
        "PY": sys.executable,
        "REPO": str(REPO_ROOT),
        "WORK": str(work),
        "OUT": str(out),
        "CAN_CHANNEL": CAN_CHANNEL,
        "HIL_BACKEND": backend,
        "HIL_LIB": str(HIL_LIB),
        "PYTHONPATH": str(REPO_ROOT),
        "PYTHONUNBUFFERED": "1",
        "PYTHONDONTWRITEBYTECODE": "1",
        "TMPDIR": "/tmp",
    }
    variables.update(env or {})
    (work / "env.sh").write_text(
        "".join(f"export {k}={shlex.quote(v)}\n" for k, v in variables.items())
    )
    body = script if isinstance(script, str) else "\n".join(script)
    (work / "script.sh").write_text(body.rstrip("\n") + "\n")
    run_sh = work / "run.sh"
    run_sh.write_text(
        "#!/bin/bash\n"
        "# Generated by tests/hil/uml.py: environment, helpers, then the script body.\n"
        f". {shlex.quote(str(work / 'env.sh'))}\n"
        '. "$HIL_LIB"\n'
        'cd "$WORK" || exit 125\n'
        '. "$WORK/script.sh"\n'
    )
    run_sh.chmod(0o755)
    return _RunDir(work=work, out=out, run_sh=run_sh, owned=owned)


def _read_text(path: Path) -> str:
    try:
        with path.open("rb") as f:
            data = f.read(OUTPUT_LIMIT_BYTES)
    except OSError:
        return ""
    return data.decode("utf-8", errors="replace")


def _collect_outputs(out: Path) -> dict[str, str]:
    return {p.name: _read_text(p) for p in sorted(out.iterdir()) if p.is_file()}


def _finish(rundir: _RunDir, result: HilResult, keep: bool) -> HilResult:
    if rundir.owned and result.ok and not keep and not os.environ.get("SAROA_HIL_KEEP"):
        shutil.rmtree(rundir.work, ignore_errors=True)
    return result


def _live_group_members(pgid: int) -> list[int]:
    """Pids in process group pgid that are not zombies (an orphan's zombie waits for init)."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            members.append(int(entry.name))
    return members


def _kill_group(proc: subprocess.Popen[bytes], settle_s: float = 5.0) -> None:
    """SIGKILL the process group led by proc (started with start_new_session), reap proc, and
    wait until no live member is left (at most settle_s), so nothing of the run outlives us."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + settle_s
    while _live_group_members(proc.pid) and time.monotonic() < deadline:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        time.sleep(0.01)


#: The guest's nice value on the host (root only). The guest stands in for a rig of its own
#: (the drives have processors of their own); `make test` runs the HIL tests beside the rest
#: of the suite, whose planners and test processes would otherwise take its one CPU's time
#: (drives' host-heartbeat consumers, 0x8130, tripped in the guest). Real-time processes of
#: the host (the control processes, at SCHED_FIFO) still come first.
GUEST_NICE = -10


def _guest_priority() -> list[str]:
    nice = shutil.which("nice")
    if nice is None or not hasattr(os, "geteuid") or os.geteuid() != 0:
        return []
    return [nice, "-n", str(GUEST_NICE)]


def _run_reaped(
    argv: Sequence[str], *, env: Mapping[str, str], cwd: Path, log: Path, deadline_s: float
) -> tuple[int | None, bool]:
    """Run argv in its own session with output to log; kill the whole group at the deadline.

    Returns (returncode, hard_killed). The process group is always killed and the child reaped,
    also on KeyboardInterrupt, so no UML instance or background job outlives the call.
    """
    with log.open("wb") as log_f:
        proc = subprocess.Popen(
            list(argv),
            env=dict(env),
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            stdout=log_f,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        hard_killed = False
        try:
            rc: int | None = proc.wait(timeout=deadline_s)
        except subprocess.TimeoutExpired:
            hard_killed = True
            rc = None
        finally:
            _kill_group(proc)
    return rc, hard_killed


# --------------------------------------------------------------------------------------------
# Host backend


@functools.cache
def host_socketcan_status(channel: str = CAN_CHANNEL) -> tuple[bool, str]:
    """Whether the host kernel itself offers CAN_RAW, CAN_BCM and an up ``channel``.

    As root, a missing vcan interface is created (``modprobe vcan``, ``ip link add``).
    """
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return False, "this Python has no socket.AF_CAN"
    for kind, proto, label in (
        (socket.SOCK_RAW, getattr(socket, "CAN_RAW", 1), "CAN_RAW"),
        (socket.SOCK_DGRAM, getattr(socket, "CAN_BCM", 2), "CAN_BCM"),
    ):
        try:
            socket.socket(af_can, kind, proto).close()
        except OSError as exc:
            return False, f"host kernel has no AF_CAN/{label} ({exc})"
    sysfs = Path("/sys/class/net") / channel
    root = os.geteuid() == 0
    ip = _which("ip")
    if not sysfs.exists():
        if not (root and ip):
            return False, f"host has AF_CAN but no {channel} (as root: modprobe vcan; ip link add)"
        modprobe = _which("modprobe")
        if modprobe:
            subprocess.run([modprobe, "vcan"], capture_output=True, check=False, timeout=30)
        subprocess.run(
            [ip, "link", "add", "dev", channel, "type", "vcan"],
            capture_output=True,
            check=False,
            timeout=30,
        )
        if not sysfs.exists():
            return False, f"could not create {channel} on the host (modprobe vcan failed?)"
    flags = int((sysfs / "flags").read_text().strip(), 16)
    if not flags & 0x1:  # IFF_UP
        if root and ip:
            subprocess.run(
                [ip, "link", "set", "up", channel], capture_output=True, check=False, timeout=30
            )
            flags = int((sysfs / "flags").read_text().strip(), 16)
        if not flags & 0x1:
            return False, f"host {channel} exists but is down"
    return True, f"host kernel SocketCAN on {channel}"


class HostRunner:
    """Runs the script directly on the host (needs host AF_CAN and vcan0)."""

    def __init__(self, *, check: bool = True) -> None:
        if check:
            ok, why = host_socketcan_status()
            if not ok:
                raise HilUnavailable(why)

    @property
    def backend(self) -> Backend:
        return "host"

    def run(
        self,
        script: str | Sequence[str],
        *,
        timeout_s: float = 60.0,
        env: Mapping[str, str] | None = None,
        files: Mapping[str, str | bytes] | None = None,
        workdir: Path | None = None,
        keep: bool = False,
    ) -> HilResult:
        rundir = _prepare_rundir("host", script, env, files, workdir)
        bash = _which("bash") or "/bin/bash"
        start = time.monotonic()
        out = rundir.out
        with (out / "stdout").open("wb") as so, (out / "stderr").open("wb") as se:
            proc = subprocess.Popen(
                [bash, str(rundir.run_sh)],
                env={},
                cwd=rundir.work,
                stdin=subprocess.DEVNULL,
                stdout=so,
                stderr=se,
                start_new_session=True,
            )
            timed_out = False
            try:
                rc: int | None = proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                timed_out, rc = True, None
            finally:
                _kill_group(proc)  # also the script's leftover background processes
        duration = time.monotonic() - start
        outputs = _collect_outputs(out)
        result = HilResult(
            backend="host",
            exit_code=rc if rc is None or rc >= 0 else 128 - rc,
            stdout=outputs.pop("stdout", ""),
            stderr=outputs.pop("stderr", ""),
            console="",
            duration_s=duration,
            boot_s=0.0,
            script_s=duration,
            timed_out=timed_out,
            workdir=rundir.work,
            outputs=outputs,
        )
        return _finish(rundir, result, keep)


# --------------------------------------------------------------------------------------------
# UML backend


def find_linux_uml() -> Path | None:
    explicit = os.environ.get("SAROA_LINUX_UML")
    if explicit:
        return Path(explicit) if Path(explicit).is_file() else None
    found = _which("linux.uml")
    return Path(found) if found else None


@functools.cache
def uml_kernel_release(linux_uml: Path) -> str:
    proc = subprocess.run(
        [str(linux_uml), "--version"], capture_output=True, text=True, check=False, timeout=30
    )
    release = proc.stdout.strip().splitlines()[-1].strip() if proc.stdout.strip() else ""
    if not re.fullmatch(r"\d+\.\d+\S*", release):
        raise HilUnavailable(f"{linux_uml} --version gave {proc.stdout!r} {proc.stderr!r}")
    return release


def _module_name(path: str) -> str:
    base = path.rsplit("/", 1)[-1]
    for suffix in MODULE_SUFFIXES:
        if base.endswith(suffix):
            base = base[: -len(suffix)]
            break
    return base.replace("_", "-")


def find_module_dir(release: str) -> Path:
    """The UML kernel's module tree (Debian: /usr/lib/uml/modules/<release>)."""
    explicit = os.environ.get("SAROA_UML_MODULES")
    candidates = [Path(explicit)] if explicit else []
    candidates += [root / release for root in UML_MODULE_ROOTS]
    for candidate in candidates:
        if (candidate / "kernel").is_dir():
            return candidate
    raise HilUnavailable(
        f"no module directory for UML kernel {release} (looked in "
        f"{', '.join(str(c) for c in candidates)}; `dpkg -L user-mode-linux | grep can`)"
    )


def can_module_files(module_dir: Path) -> list[Path]:
    """The module files to insmod, dependencies first; built-in modules are left out."""
    builtin: set[str] = set()
    builtin_file = module_dir / "modules.builtin"
    if builtin_file.is_file():
        builtin = {_module_name(line.strip()) for line in builtin_file.read_text().splitlines()}
    dep_file = module_dir / "modules.dep"
    ordered: list[str] = []
    if dep_file.is_file():
        deps: dict[str, tuple[str, list[str]]] = {}
        for line in dep_file.read_text().splitlines():
            if ":" not in line:
                continue
            mod, rest = line.split(":", 1)
            deps[_module_name(mod)] = (mod.strip(), rest.split())

        def visit(name: str) -> None:
            if name in builtin or any(_module_name(p) == name for p in ordered):
                return
            if name not in deps:
                raise HilUnavailable(f"module {name} not in {dep_file}")
            path, requires = deps[name]
            for dep in reversed(requires):  # modprobe loads the last listed dependency first
                visit(_module_name(dep))
            ordered.append(path)

        for wanted in CAN_MODULES:
            visit(wanted)
    else:
        ordered = [p for p in CAN_MODULES_FALLBACK if _module_name(p) not in builtin]
    files: list[Path] = []
    for rel in ordered:
        stem = rel
        for suffix in MODULE_SUFFIXES:
            if stem.endswith(suffix):
                stem = stem[: -len(suffix)]
                break
        found = [
            module_dir / (stem + s) for s in MODULE_SUFFIXES if (module_dir / (stem + s)).is_file()
        ]
        if not found:
            raise HilUnavailable(f"module file {module_dir / rel} is missing")
        files.append(found[0])
    return files


def _cpu_has_amx() -> bool:
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return bool(re.search(r"^flags\s*:.*\bamx_tile\b", cpuinfo, re.MULTILINE))


def _c_compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc and shutil.which(cc):
        return shutil.which(cc)
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    path = Path(base) / "saroa-hil"
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
        if os.access(path, os.W_OK):
            return path
    except OSError:
        pass
    return Path(tempfile.mkdtemp(prefix="saroa-hil-cache-"))


@functools.cache
def build_xstate_shim() -> Path | None:
    """Compile xstate_shim.c (see there) once per source version; None without a C compiler."""
    cc = _c_compiler()
    if cc is None:
        return None
    source = XSTATE_SHIM_SRC.read_bytes()
    digest = hashlib.sha256(source + cc.encode()).hexdigest()[:16]
    target = _cache_dir() / f"xstate_shim-{digest}.so"
    if target.is_file():
        return target
    tmp = target.with_name(f"{target.name}.{os.getpid()}.tmp")
    proc = subprocess.run(
        [cc, "-O2", "-shared", "-fPIC", "-o", str(tmp), str(XSTATE_SHIM_SRC)],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    if proc.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise HilError(f"building {XSTATE_SHIM_SRC.name} failed:\n{proc.stderr}")
    os.replace(tmp, target)
    return target


@dataclass(frozen=True)
class UmlConfig:
    linux_uml: Path
    release: str
    module_dir: Path
    modules: tuple[Path, ...]
    xstate_shim: Path | None


def _uml_config(linux_uml: Path | None) -> UmlConfig:
    exe = linux_uml or find_linux_uml()
    if exe is None:
        raise HilUnavailable(
            "linux.uml not found (apt-get install -y user-mode-linux kmod iproute2, "
            "or `make hil-deps` as root)"
        )
    missing = [tool for tool in ("insmod", "ip") if _which(tool) is None]
    if missing:
        raise HilUnavailable(f"missing {', '.join(missing)} (apt-get install -y kmod iproute2)")
    release = uml_kernel_release(exe)
    module_dir = find_module_dir(release)
    modules = tuple(can_module_files(module_dir))
    shim_off = os.environ.get("SAROA_HIL_XSTATE_SHIM") == "0"  # for diagnosis only
    shim = None if shim_off else build_xstate_shim()
    if shim is None and not shim_off and _cpu_has_amx():
        raise HilUnavailable(
            "this CPU has AMX, whose XSAVE state is larger than bookworm's UML 6.1 can restore; "
            "the harness needs a C compiler to build tests/hil/xstate_shim.c "
            "(apt-get install -y gcc libc6-dev)"
        )
    return UmlConfig(exe, release, module_dir, modules, shim)


def _shm_usable_for(mem_mb: int) -> bool:
    """Whether host /dev/shm can back UML's memory file: tmpfs, not noexec, with room."""
    try:
        mounts = Path("/proc/mounts").read_text().splitlines()
    except OSError:
        return False
    entries = [m.split() for m in mounts if len(m.split()) >= 4 and m.split()[1] == "/dev/shm"]
    if not entries or entries[-1][2] != "tmpfs" or "noexec" in entries[-1][3].split(","):
        return False
    st = os.statvfs("/dev/shm")
    return st.f_bavail * st.f_frsize >= (mem_mb + 256) * 1024 * 1024


def _init_script(work: Path, modules: Sequence[Path], timeout_s: float) -> str:
    """PID 1 of the guest. Every fork+exec costs about 0.1 s under UML here, so the set-up uses
    few commands (one mount, one modprobe, one ip -batch) and shell builtins elsewhere."""
    w = shlex.quote(str(work))
    fallback = "\n".join(
        f"    insmod {shlex.quote(str(m))} || grep -q '^{_module_name(m.name).replace('-', '_')} '"
        f' /proc/modules || fail "insmod {m.name}"'
        for m in modules
    )
    names = " ".join(CAN_MODULES)
    secs = f"{max(0.1, timeout_s):g}"
    return f"""#!/bin/sh
# Generated by tests/hil/uml.py: PID 1 of a user-mode Linux guest whose root is the host's /.
PATH={GUEST_PATH}
export PATH
W={w}
halt_now() {{
    sync
    echo o > /proc/sysrq-trigger
    halt -f
}}
fail() {{
    echo "HIL_SETUP_FAILED: $*"
    echo "$*" > "$W/setup_error"
    halt_now
}}
mount -T "$W/fstab" -a || fail "mount -T $W/fstab -a (/proc, /sys, /dev/shm, /run)"
ln -s /proc/self/fd /dev/fd || fail "ln -s /proc/self/fd /dev/fd"
if ! modprobe -d "$W/modroot" -a {names} 2> "$W/modprobe.err"; then
    cat "$W/modprobe.err"
{fallback}
fi
ip -batch "$W/ip.batch" || fail "ip -batch: lo up, vcan0 add and up"
read -r up _ < /proc/uptime
echo "$up" > "$W/t_start"
cd "$W"
timeout -k 5 {secs} /bin/bash "$W/run.sh" > "$W/out/stdout" 2> "$W/out/stderr" < /dev/null
rc=$?
read -r up _ < /proc/uptime
echo "$up" > "$W/t_end"
echo "$rc" > "$W/rc"
echo "HIL_EXIT_CODE=$rc"
halt_now
"""


FSTAB = """\
proc /proc proc defaults 0 0
sysfs /sys sysfs defaults 0 0
tmpfs /dev/shm tmpfs mode=1777,X-mount.mkdir 0 0
tmpfs /run tmpfs mode=755 0 0
"""

IP_BATCH = f"""\
link set lo up
link add dev {CAN_CHANNEL} type vcan
link set up {CAN_CHANNEL}
"""


class UmlRunner:
    """Boots user-mode Linux once per :meth:`run`; the guest's root is the host filesystem."""

    def __init__(
        self, *, linux_uml: Path | None = None, mem_mb: int = 1024, boot_grace_s: float = 60.0
    ) -> None:
        self.config = _uml_config(linux_uml)
        self.mem_mb = mem_mb
        self.boot_grace_s = boot_grace_s

    @property
    def backend(self) -> Backend:
        return "uml"

    def run(
        self,
        script: str | Sequence[str],
        *,
        timeout_s: float = 60.0,
        env: Mapping[str, str] | None = None,
        files: Mapping[str, str | bytes] | None = None,
        workdir: Path | None = None,
        keep: bool = False,
    ) -> HilResult:
        """Boot, run the script with a guest-side timeout, halt; the UML is always reaped.

        Raises HilError when the guest did not get as far as running the script.
        """
        rundir = _prepare_rundir("uml", script, env, files, workdir)
        work = rundir.work
        (work / "fstab").write_text(FSTAB)
        (work / "ip.batch").write_text(IP_BATCH)
        modroot = work / "modroot" / "lib" / "modules"
        modroot.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileExistsError):
            (modroot / self.config.release).symlink_to(self.config.module_dir)
        init = work / "init.sh"
        init.write_text(_init_script(work, self._guest_modules(work), timeout_s))
        init.chmod(0o755)
        uml_dir = work / "uml"
        uml_dir.mkdir(exist_ok=True)
        if _shm_usable_for(self.mem_mb):
            mem_dir = Path("/dev/shm")
        else:
            mem_dir = work / "mem"
            mem_dir.mkdir(exist_ok=True)
        host_env = dict(os.environ)
        for var in ("TMP", "TEMP"):
            host_env.pop(var, None)
        host_env["TMPDIR"] = str(mem_dir)  # UML's memory file
        if self.config.xstate_shim is not None:
            preload = host_env.get("LD_PRELOAD", "")
            host_env["LD_PRELOAD"] = f"{self.config.xstate_shim} {preload}".strip()
        argv = [
            *_guest_priority(),
            str(self.config.linux_uml),
            f"mem={self.mem_mb}M",
            "rootfstype=hostfs",
            "rootflags=/",
            "rw",
            f"init={init}",
            "con=null",
            "con0=fd:0,fd:1",
            f"umid=hil{os.getpid()}-{time.monotonic_ns() % 10**9}",
            f"uml_dir={uml_dir}",
            "printk.time=1",
            # Skip the RAID6 algorithm benchmark (0.7 s of every boot); only btrfs RAID56 and
            # md RAID6 use it, and the guest mounts neither.
            "initcall_blacklist=raid6_select_algo",
        ]
        console_log = work / "console.log"
        start = time.monotonic()
        uml_rc, hard_killed = _run_reaped(
            argv,
            env=host_env,
            cwd=work,
            log=console_log,
            deadline_s=timeout_s + self.boot_grace_s,
        )
        duration = time.monotonic() - start
        console = _read_text(console_log)

        setup_error = _read_text(work / "setup_error").strip()
        if setup_error:
            raise HilError(
                f"UML guest set-up failed: {setup_error}; files in {work}\n{_tail(console)}"
            )
        t_start = _read_float(work / "t_start")
        if t_start is None:
            hint = ""
            if XSTATE_ERROR in console:
                shim = "was loaded but did not help" if self.config.xstate_shim else "was not built"
                hint = (
                    "\nhint: the host's XSAVE area is larger than this UML restores; "
                    f"the {XSTATE_SHIM_SRC.name} LD_PRELOAD shim {shim}"
                )
            raise HilError(
                f"UML did not reach the script (linux.uml exit {uml_rc}, "
                f"hard-killed={hard_killed}); files in {work}{hint}\n{_tail(console)}"
            )
        t_end = _read_float(work / "t_end")
        rc_text = _read_text(work / "rc").strip()
        if not rc_text:
            marker = re.findall(r"HIL_EXIT_CODE=(\d+)", console)
            rc_text = marker[-1] if marker else ""
        if not rc_text.isdigit() and not hard_killed:
            raise HilError(
                f"UML guest died while the script ran (linux.uml exit {uml_rc}); "
                f"files in {work}\n{_tail(console)}"
            )
        exit_code = int(rc_text) if rc_text.isdigit() else None
        script_s = (t_end if t_end is not None else duration) - t_start
        # coreutils timeout exits 124 when it had to stop the script.
        timed_out = hard_killed or (exit_code == 124 and script_s >= timeout_s - 0.5)
        outputs = _collect_outputs(rundir.out)
        result = HilResult(
            backend="uml",
            exit_code=None if timed_out else exit_code,
            stdout=outputs.pop("stdout", ""),
            stderr=outputs.pop("stderr", ""),
            console=console,
            duration_s=duration,
            boot_s=t_start,  # guest uptime when the script started
            script_s=script_s,
            timed_out=timed_out,
            workdir=work,
            outputs=outputs,
        )
        return _finish(rundir, result, keep)

    def _guest_modules(self, work: Path) -> list[Path]:
        """Module files for the insmod fallback, dependencies first; .xz/.gz are unpacked into
        the work dir (insmod may lack decompression). modprobe normally loads them all."""
        paths: list[Path] = []
        for module in self.config.modules:
            if module.suffix in (".xz", ".gz"):
                opener = lzma.open if module.suffix == ".xz" else gzip.open
                target = work / "modules" / module.name[: -len(module.suffix)]
                target.parent.mkdir(exist_ok=True)
                with opener(module, "rb") as src:
                    target.write_bytes(src.read())
                paths.append(target)
            else:
                paths.append(module)
        return paths


def _read_float(path: Path) -> float | None:
    try:
        return float(path.read_text().strip())
    except (OSError, ValueError):
        return None


def _tail(text: str, lines: int = 40) -> str:
    return "--- UML console (tail) ---\n" + "\n".join(text.rstrip().splitlines()[-lines:])


def uml_status() -> tuple[bool, str]:
    try:
        cfg = _uml_config(None)
    except HilError as exc:
        return False, str(exc)
    shim = f", xstate shim {cfg.xstate_shim}" if cfg.xstate_shim else ""
    return True, f"user-mode Linux {cfg.release} ({cfg.linux_uml}, modules {cfg.module_dir}{shim})"


# --------------------------------------------------------------------------------------------
# Selection and prerequisites


def _requested_backend() -> str:
    choice = os.environ.get("SAROA_HIL_BACKEND", "auto").strip().lower() or "auto"
    if choice not in ("auto", "uml", "host"):
        raise HilUnavailable(f"SAROA_HIL_BACKEND={choice!r}: expected auto, uml or host")
    return choice


def select_runner() -> HilRunner:
    """Host SocketCAN if the host kernel has it (or SAROA_HIL_BACKEND=host), else UML."""
    choice = _requested_backend()
    reasons: list[str] = []
    if choice in ("auto", "host"):
        try:
            return HostRunner()
        except HilUnavailable as exc:
            reasons.append(f"host: {exc}")
    if choice in ("auto", "uml"):
        try:
            return UmlRunner()
        except HilUnavailable as exc:
            reasons.append(f"uml: {exc}")
    raise HilUnavailable("; ".join(reasons))


def hil_available() -> tuple[bool, str]:
    """(True, which backend) or (False, why not), without booting anything."""
    try:
        choice = _requested_backend()
    except HilUnavailable as exc:
        return False, str(exc)
    reasons: list[str] = []
    if choice in ("auto", "host"):
        ok, why = host_socketcan_status()
        if ok:
            return True, why
        reasons.append(f"host: {why}")
    if choice in ("auto", "uml"):
        ok, why = uml_status()
        if ok:
            return True, why
        reasons.append(f"uml: {why}")
    return False, "; ".join(reasons)


def _missing_packages() -> list[str]:
    missing: list[str] = []
    if find_linux_uml() is None:
        missing.append("user-mode-linux")
    if _which("insmod") is None:
        missing.append("kmod")
    if _which("ip") is None:
        missing.append("iproute2")
    if _c_compiler() is None and _cpu_has_amx():
        missing += SHIM_APT_PACKAGES
    return missing


def ensure_hil_deps(install: bool | None = None) -> tuple[bool, str]:
    """Make sure a backend can run; apt-get install the UML packages if needed and allowed.

    ``install=None`` installs when running as root, unless SAROA_HIL_AUTO_INSTALL=0.
    Returns (ok, explanation).
    """
    ok, why = hil_available()
    if ok or _requested_backend_or_auto() == "host":
        return ok, why
    missing = _missing_packages()
    if not missing:
        return False, why
    command = ["apt-get", "install", "-y", "--no-install-recommends", *missing]
    if install is None:
        install = os.geteuid() == 0 and os.environ.get("SAROA_HIL_AUTO_INSTALL", "1") != "0"
    apt = _which("apt-get")
    if not install or os.geteuid() != 0 or apt is None:
        who = "apt-get not found" if apt is None else "not root" if os.geteuid() else "disabled"
        return False, f"{why} (auto-install {who}; run as root: {' '.join(command)})"
    apt_env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in ([apt, "update", "-qq"], [apt, *command[1:]]):
        proc = subprocess.run(
            cmd, env=apt_env, capture_output=True, text=True, check=False, timeout=900
        )
        if proc.returncode != 0:
            return False, f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr[-2000:]}"
    for cached in (host_socketcan_status, uml_kernel_release, build_xstate_shim):
        cached.cache_clear()
    ok, why = hil_available()
    return ok, why if ok else f"after installing {' '.join(missing)}: {why}"


def _requested_backend_or_auto() -> str:
    try:
        return _requested_backend()
    except HilUnavailable:
        return "auto"


def run_hil(
    script: str | Sequence[str],
    *,
    timeout_s: float = 60.0,
    env: Mapping[str, str] | None = None,
    files: Mapping[str, str | bytes] | None = None,
    workdir: Path | None = None,
) -> HilResult:
    """Run on the automatically selected backend (see :func:`select_runner`)."""
    return select_runner().run(script, timeout_s=timeout_s, env=env, files=files, workdir=workdir)


def run_in_uml(
    script: str | Sequence[str],
    *,
    timeout_s: float = 60.0,
    env: Mapping[str, str] | None = None,
    files: Mapping[str, str | bytes] | None = None,
    workdir: Path | None = None,
) -> HilResult:
    """Run in user-mode Linux regardless of the host's own SocketCAN support."""
    return UmlRunner().run(script, timeout_s=timeout_s, env=env, files=files, workdir=workdir)


def python_script(path_or_code: str | Path, *args: str) -> tuple[str, dict[str, str | bytes]]:
    """(script, files) running a Python file or source text with $PY; pass both to run()."""
    quoted = " ".join(shlex.quote(a) for a in args)
    if isinstance(path_or_code, Path):
        return f'"$PY" {shlex.quote(str(path_or_code.resolve()))} {quoted}'.rstrip(), {}
    return f'"$PY" main.py {quoted}'.rstrip(), {"main.py": path_or_code}
