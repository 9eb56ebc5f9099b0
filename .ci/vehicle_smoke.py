"""The vehicle install's smoke run, with the interpreter of a bare ``pip install .`` (run from
outside the checkout, so it imports the installed package; standard library only here):

1. the simulated rover serves MAVLink on a pseudo-terminal, as an autopilot on a UART;
2. ``companion inspect --mavlink PTY,921600`` identifies it;
3. ``companion run`` with the simulated camera, a goal 5 m ahead and a NOTIFY_SOCKET: READY=1
   (link up, streams, stages running), the vehicle taken (GUIDED, armed), then SIGTERM:
   STOPPING=1, exit 0, the vehicle left in HOLD.

Exit 0 when all of it holds; 1 with the reason (and the daemon's log tail) otherwise.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from netutil import free_port  # noqa: E402
from simproc import control, start_camera, start_vehicle, stop  # noqa: E402


def fail(why: str, log: Path | None = None) -> int:
    print(f"vehicle smoke: FAIL: {why}", file=sys.stderr)
    if log is not None and log.exists():  # its log records, without the configuration dump
        records = [line for line in log.read_text(errors="replace").splitlines() if line[:2].isdigit() or "Error" in line]
        print("--- daemon log (last records) ---\n" + "\n".join(records[-40:]), file=sys.stderr)
    return 1


def main() -> int:
    python = sys.executable
    bindir = Path(python).parent
    work = Path(tempfile.mkdtemp(prefix="companion-smoke-"))
    os.chdir(work)  # never the checkout: the installed package is what runs
    dev, follow = work / "ttyAP", free_port()
    t0 = time.monotonic()
    sim, ctl = start_vehicle("rover", [f"pty:{dev}", f"tcpin:127.0.0.1:{follow}"], python=python, cwd=work)
    cam = daemon = None
    try:
        r = subprocess.run([str(bindir / "companion"), "inspect", "--mavlink", f"{dev},921600", "--duration", "3", "--json"],
                           capture_output=True, text=True, timeout=60)
        if r.returncode != 0:
            return fail(f"companion inspect exited {r.returncode}: {r.stderr[-2000:]}")
        info = json.loads(r.stdout)
        if info.get("vehicle_type") != "rover" or info.get("autopilot") != "ardupilot":
            return fail(f"companion inspect did not identify the rover: {info}")
        print(f"vehicle smoke: inspect over {dev} -> {info['vehicle_type']} / {info['autopilot']}, "
              f"IMU {info.get('imu_message')} {info.get('imu_rate_hz')} Hz ({time.monotonic() - t0:.0f} s)")

        cam, cam_port = start_camera(f"tcp:127.0.0.1:{follow}", python=python, cwd=work, timeout_s=600.0)
        cfg = work / "config.yaml"
        cfg.write_text(f"vehicle:\n  kind: rover\nmavlink:\n  connection: {dev},921600\n"
                       f"camera:\n  source: sim\n  uri: tcp:127.0.0.1:{cam_port}\n"
                       "depth:\n  backend: emulator\nvio:\n  source: ekf\n")
        notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        notify.bind(str(work / "notify"))
        log = work / "daemon.log"
        env = {**os.environ, "NOTIFY_SOCKET": str(work / "notify"), "NUMBA_CACHE_DIR": str(work / "numba"),
               "PYTHONUNBUFFERED": "1"}
        with open(log, "wb") as out:
            daemon = subprocess.Popen([str(bindir / "companion"), "run", "--config", str(cfg), "--goal", "5,0"],
                                      stdout=out, stderr=subprocess.STDOUT, env=env)

        def wait_notify(what: str, timeout_s: float) -> bool:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if daemon.poll() is not None:
                    return False
                notify.settimeout(min(1.0, max(0.01, deadline - time.monotonic())))
                try:
                    if what in notify.recv(4096).decode().splitlines():
                        return True
                except socket.timeout:
                    pass
            return False

        if not wait_notify("READY=1", 600.0):  # a cold kernel cache: minutes on a busy machine
            return fail(f"no READY=1 from companion run (exit {daemon.poll()})", log)
        print(f"vehicle smoke: companion run READY=1 ({time.monotonic() - t0:.0f} s)")
        deadline = time.monotonic() + 30.0
        while True:
            st = control(ctl, {"query": "status"})["status"]
            if st["mode"] == "GUIDED" and st["armed"]:
                break
            if time.monotonic() > deadline or daemon.poll() is not None:
                return fail(f"the daemon did not take the vehicle (GUIDED, armed): {st}", log)
            time.sleep(0.5)
        text = log.read_text(errors="replace")
        if "streams:" not in text:
            return fail("the daemon logged no stream report", log)
        t_term = time.monotonic()
        daemon.send_signal(signal.SIGTERM)
        if not wait_notify("STOPPING=1", 15.0):
            return fail("no STOPPING=1 after SIGTERM", log)
        try:
            rc = daemon.wait(30.0)
        except subprocess.TimeoutExpired:
            return fail("companion run still running 30 s after SIGTERM", log)
        stop_s = time.monotonic() - t_term
        mode = control(ctl, {"query": "status"})["status"]["mode"]
        if rc != 0 or mode != "HOLD":
            return fail(f"after SIGTERM: exit {rc}, vehicle mode {mode} (want 0 and HOLD)", log)
        print(f"vehicle smoke: SIGTERM -> STOPPING=1, exit 0 after {stop_s:.1f} s, vehicle in {mode} "
              f"({time.monotonic() - t0:.0f} s)")
        return 0
    finally:
        if daemon is not None and daemon.poll() is None:
            daemon.kill()
            daemon.wait()
        for p in (cam, sim):
            if p is not None:
                stop(p)


if __name__ == "__main__":
    sys.exit(main())
