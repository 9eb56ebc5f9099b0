"""systemd's notify and watchdog protocol, end to end: the real ``companion run`` process against the
real simulator (MAVLink over a pseudo-terminal, as on the autopilot's UART, and the simulated
camera), with a NOTIFY_SOCKET this test owns in systemd's place. The daemon runs under the
sandboxing settings of ``systemd/companion.service`` (``sandbox.py``: the same kernel mechanisms,
as user ``nobody`` in groups dialout and video) where this test runs as root, so it also shows the
daemon survives its unit; elsewhere it runs unconfined and says so.

A hung control loop is made the honest way: the daemon logs to stderr (a pipe here, the journal's
stream under systemd), and a log consumer that stops reading fills the pipe, so the daemon's next
log line blocks the thread that writes it; the control loop logs its progress every 5 s. That is
what a stalled journald does to a service.
"""

from __future__ import annotations

import fcntl
import grp
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import pytest
import sandbox
from netutil import free_port
from simproc import ROOT, control, start_camera, start_vehicle, stop

WATCHDOG_S = 2.0  # WatchdogSec= as systemd passes it (WATCHDOG_USEC)
UNIT = ROOT / "systemd" / "companion.service"
# numba's kernels compiled under the sandbox, kept with this environment (the first run compiles)
SANDBOX_CACHE = Path(sys.prefix) / "sandbox-cache"


def _sandbox_unavailable() -> str:
    if os.geteuid() != 0:
        return "not root"
    if shutil.which("systemd-analyze") is None:
        return "no systemd-analyze (the system call groups)"
    import ctypes.util

    if ctypes.util.find_library("seccomp") is None:
        return "no libseccomp"
    return ""


def _daemon_argv(run_dir: Path, config: Path) -> tuple[list[str], dict[str, str], Path, bool]:
    """The daemon's command line (under the unit's sandbox where possible), its environment from
    the unit, its working directory, and whether it is sandboxed."""
    companion = [str(Path(sys.executable).parent / "companion"), "run", "--config", str(config), "--goal", "30,0"]
    # the unit's PrivateTmp hides /tmp from the daemon: a checkout (or its environment) there could
    # not start under it, as a service installed there could not
    hidden = sorted(p for p in {os.path.realpath(sys.prefix), str(ROOT)} if p == "/tmp" or p.startswith("/tmp/"))
    why = _sandbox_unavailable() or (f"{hidden[0]} lies under /tmp, which the unit's PrivateTmp hides" if hidden else "")
    if why:
        warnings.warn(f"the daemon runs without its unit's sandbox: {why}")
        return companion, {}, ROOT, False
    state, cache = run_dir / "state", SANDBOX_CACHE
    # an interpreter installed under a home (pyenv) is bound back read-only; on a vehicle it is /usr
    keep = [p for p in {os.path.realpath(sys.base_prefix)} if p.startswith(("/root/", "/home/"))]
    args, env = sandbox.unit_args(UNIT, state, cache, "nobody", keep)
    return [sys.executable, str(Path(sandbox.__file__)), *args, "--", *companion], env, state, True


class NotifySocket:
    """An AF_UNIX datagram socket in systemd's place: every message with its arrival time."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.messages: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except OSError:
                return
            with self._cond:
                for line in data.decode().splitlines():
                    self.messages.append((time.monotonic(), line))
                self._cond.notify_all()

    def wait(self, message: str, timeout_s: float, after_s: float = 0.0) -> float:
        """Arrival time of the first ``message`` after ``after_s``; raises on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for t, m in self.messages:
                    if m == message and t > after_s:
                        return t
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no {message} within {timeout_s} s; got {[m for _, m in self.messages][-10:]}")
                self._cond.wait(left)

    def times(self, message: str, since_s: float, until_s: float = float("inf")) -> list[float]:
        with self._cond:
            return [t for t, m in self.messages if m == message and since_s <= t <= until_s]

    def close(self) -> None:
        self.sock.close()


class StderrPipe:
    """The daemon's stderr: a one-page pipe that this test drains (a working journal) or stops
    draining and fills (a stalled one)."""

    def __init__(self) -> None:
        self.read_fd, self.write_fd = os.pipe()
        fcntl.fcntl(self.read_fd, fcntl.F_SETPIPE_SZ, 4096)
        self.text = bytearray()
        self.draining = threading.Event()
        self.draining.set()
        self._parked = threading.Event()
        self._closed = False
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while not self._closed:
            if not self.draining.is_set():
                self._parked.set()
                self.draining.wait(0.1)
                continue
            self._parked.clear()
            r, _, _ = select.select([self.read_fd], [], [], 0.1)
            if r and self.draining.is_set():
                try:
                    self.text += os.read(self.read_fd, 65536)
                except OSError:
                    return

    def stall(self) -> int:
        """Stop draining and fill what is left of the pipe; returns the bytes written to fill it."""
        self.draining.clear()
        assert self._parked.wait(2.0)
        # a description of its own, non-blocking (the daemon's stays blocking)
        fd = os.open(f"/proc/self/fd/{self.write_fd}", os.O_WRONLY | os.O_NONBLOCK)
        n = 0
        try:
            while True:
                n += os.write(fd, b"#" * 512)
        except BlockingIOError:
            pass
        finally:
            os.close(fd)
        return n

    def resume(self) -> None:
        self.draining.set()

    def close(self) -> None:
        self._closed = True
        for fd in (self.read_fd, self.write_fd):
            try:
                os.close(fd)
            except OSError:
                pass


def _gaps(ts: list[float]) -> list[float]:
    return [b - a for a, b in zip(ts, ts[1:])]


@pytest.mark.timeout(420)
def test_ready_watchdog_hang_and_stop_over_the_notify_socket(tmp_path):
    # outside /tmp: the unit's PrivateTmp hides it from the daemon (systemd's socket is in /run)
    run_dir = Path(tempfile.mkdtemp(prefix="companion-notify-", dir="/run" if os.access("/run", os.W_OK) else None))
    run_dir.chmod(0o755)
    dev, follow_port = run_dir / "ttyAP", free_port()
    sim, ctl = start_vehicle("rover", [f"pty:{dev}", f"tcpin:127.0.0.1:{follow_port}"])
    cam = notify = err = proc = None
    try:
        # the serial port as udev leaves it on a vehicle: group dialout, rw for the group
        os.chown(os.path.realpath(dev), -1, grp.getgrnam("dialout").gr_gid)
        os.chmod(os.path.realpath(dev), 0o660)
        cam, cam_port = start_camera(f"tcp:127.0.0.1:{follow_port}")
        cfg = run_dir / "config.yaml"
        cfg.write_text(f"vehicle:\n  kind: rover\nmavlink:\n  connection: {dev},921600\n"
                       f"camera:\n  source: sim\n  uri: tcp:127.0.0.1:{cam_port}\n"
                       "depth:\n  backend: emulator\nvio:\n  source: ekf\n")
        cfg.chmod(0o644)
        notify = NotifySocket(run_dir / "notify")
        os.chmod(notify.path, 0o666)
        err = StderrPipe()
        argv, unit_env, cwd, sandboxed = _daemon_argv(run_dir, cfg)
        env = {**os.environ, **unit_env, "NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6)),
               "PYTHONUNBUFFERED": "1"}
        env.pop("WATCHDOG_PID", None)
        cwd.mkdir(exist_ok=True)
        proc = subprocess.Popen(argv, cwd=cwd, stdin=subprocess.DEVNULL, stdout=err.write_fd, stderr=err.write_fd,
                                env=env)

        def log_text() -> str:
            return err.text.decode(errors="replace")[-6000:]

        # READY=1 once the link is up and the stages run (the first start compiles the kernels)
        t_ready = notify.wait("READY=1", 300.0)
        assert proc.poll() is None, log_text()
        time.sleep(0.5)
        assert "autopilot: ardupilot" in log_text(), log_text()
        assert "streams:" in log_text()
        assert not notify.times("WATCHDOG=1", 0.0, t_ready), "watchdog petted before READY=1"
        if sandboxed:  # the daemon that answered is the confined one
            status = dict(line.split(":\t", 1) for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines())
            assert status["Uid"].split()[0] == "65534" and status["NoNewPrivs"] == "1", status
            assert status["CapBnd"] == "0000000000000000" and status["CapEff"] == "0000000000000000"
            assert status["Seccomp"] == "2"  # a filter is loaded
            mounts = Path(f"/proc/{proc.pid}/mountinfo").read_text().splitlines()
            root = next(m.split() for m in mounts if m.split()[4] == "/")
            assert "ro" in root[5].split(","), root

        # the executor takes the vehicle: GUIDED and armed over the serial link
        deadline = time.monotonic() + 60.0
        while True:
            st = control(ctl, {"query": "status"})["status"]
            if st["mode"] == "GUIDED" and st["armed"]:
                break
            assert time.monotonic() < deadline, f"vehicle not taken in GUIDED: {st}\n{log_text()}"
            time.sleep(0.5)

        # WATCHDOG=1 at half of WATCHDOG_USEC (not every 10 Hz tick), never a gap systemd would kill on
        t0 = time.monotonic()
        time.sleep(4.5 * WATCHDOG_S)
        pets = notify.times("WATCHDOG=1", t0)
        gaps = _gaps(pets)
        assert len(pets) >= 6, pets
        assert min(gaps) > 0.4 * WATCHDOG_S, gaps
        assert max(gaps) < WATCHDOG_S, gaps

        # a stalled log consumer hangs the control loop: the pets stop while the process lives
        t_stall = time.monotonic()
        assert err.stall() > 0
        time.sleep(5.0 + 3.0 * WATCHDOG_S)  # the control loop logs its progress every 5 s
        assert proc.poll() is None
        last = notify.times("WATCHDOG=1", t_stall)
        t_last = last[-1] if last else t_stall
        silent = time.monotonic() - t_last
        assert silent > 2.0 * WATCHDOG_S, f"still petting {silent:.1f} s after the stall: {last}"
        # the loop was blocked, not dead: reading again releases it and the pets come back
        err.resume()
        notify.wait("WATCHDOG=1", 3.0 * WATCHDOG_S, after_s=time.monotonic())

        # SIGTERM: STOPPING=1, the vehicle left holding, a clean exit
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        notify.wait("STOPPING=1", 10.0, after_s=t_term)
        assert proc.wait(15.0) == 0, log_text()
        print(f"companion run: exit 0 {time.monotonic() - t_term:.1f} s after SIGTERM")
        st = control(ctl, {"query": "status"})["status"]
        assert st["mode"] == "HOLD", (st, log_text())
        assert "left the vehicle holding (HOLD)" in log_text()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in (cam, sim):
            if p is not None:
                stop(p)
        for x in (notify, err):
            if x is not None:
                x.close()
        shutil.rmtree(run_dir, ignore_errors=True)
