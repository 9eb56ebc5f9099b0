"""The simulated vehicle and camera as their own processes (``python -m sitl vehicle``, ``python -m
sitl camera --follow``) for tests and CI checks (importable as ``simproc``: pytest puts ``tests/``
on the path; standard library only, so a bare install's interpreter can use it): start the vehicle
on given MAVLink endpoints with a fault-control socket and the camera following it, wait until
they serve, and query or fault the vehicle through its socket."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from netutil import free_port

ROOT = Path(__file__).resolve().parents[1]


def _check_alive(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        err = proc.stderr.read().decode(errors="replace")[-2000:] if proc.stderr else ""
        raise RuntimeError(f"simulator exited with {proc.returncode}: {err}")


def wait_port(port: int, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """Until ``proc`` listens on loopback TCP ``port``; raises if it exits or the time runs out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _check_alive(proc)
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            threading.Event().wait(0.05)
    raise TimeoutError(f"simulator did not listen on {port} within {timeout_s} s")


def wait_path(path: Path, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """Until ``path`` exists (a ``pty:PATH`` endpoint's link); raises if ``proc`` exits first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _check_alive(proc)
        if path.exists():
            return
        threading.Event().wait(0.05)
    raise TimeoutError(f"simulator did not create {path} within {timeout_s} s")


def start_vehicle(vehicle: str, endpoints: list[str], *extra: str, python: str = sys.executable,
                  cwd: Path = ROOT, log_level: str = "WARNING") -> tuple[subprocess.Popen, int]:
    """Start the simulator serving every endpoint (``tcpin:...``, ``pty:PATH``, ...) with a control
    socket; returns (process, control port) once all of them are up. stderr is piped (read it on
    failure); the caller terminates the process. ``python`` and ``cwd`` choose which install runs
    (a directory outside the checkout imports the installed package)."""
    ctl = free_port()
    args = [python, "-m", "sitl", "vehicle", "--vehicle", vehicle, "--ekf-delay-s", "1.0",
            "--control", str(ctl), "--log-level", log_level, *extra]
    for ep in endpoints:
        args += ["--mavlink", ep]
    proc = subprocess.Popen(args, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        for ep in endpoints:
            if ep.startswith("pty:"):
                wait_path(Path(ep[len("pty:"):]), proc)
            elif ep.startswith("tcpin:"):
                wait_port(int(ep.rsplit(":", 1)[1]), proc)
        wait_port(ctl, proc)
    except Exception:
        proc.kill()
        proc.wait()
        raise
    return proc, ctl


def start_camera(follow: str, *extra: str, python: str = sys.executable, cwd: Path = ROOT,
                 timeout_s: float = 120.0) -> tuple[subprocess.Popen, int]:
    """Start the simulated camera following the vehicle on the pymavlink connection ``follow``
    (a small, easy forest at 320x240, 10 Hz); returns (process, frame server port) once it
    listens (its ray caster compiles first: up to a minute on a cold cache)."""
    port = free_port()
    args = [python, "-m", "sitl", "camera", "--follow", follow, "--port", str(port), "--width", "320",
            "--height", "240", "--rate-hz", "10", "--scenario", "forest", "--difficulty", "easy", "--seed", "1", *extra]
    proc = subprocess.Popen(args, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        wait_port(port, proc, timeout_s)
    except Exception:
        proc.kill()
        proc.wait()
        raise
    return proc, port


def stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def control(ctl: int, req: dict) -> dict:
    """One request on the simulator's control socket (``{"query": "status"}``, ``{"fault": ...}``)."""
    with socket.create_connection(("127.0.0.1", ctl), timeout=5.0) as s:
        s.sendall((json.dumps(req) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(4096)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)



async def arm_when_ready(action: "object", timeout_s: float = 20.0, refused_as: str = "FAILED") -> None:
    """Arm through MAVSDK's action plugin as a GCS does, retrying while the autopilot refuses with
    ``refused_as`` (MAVSDK's result name; ArduPilot: FAILED until its EKF is ready; PX4:
    TEMPORARILY_REJECTED, COMMAND_DENIED to MAVSDK, until its estimate is good); any other refusal, or one after ``timeout_s``, is raised."""
    import asyncio

    from mavsdk.asyncio.plugins.action.action import ActionError

    end = time.monotonic() + timeout_s
    while True:
        try:
            await action.arm()  # type: ignore[attr-defined]
            return
        except ActionError as exc:
            if time.monotonic() > end:
                raise
            assert exc.result.name == refused_as, exc
            await asyncio.sleep(0.1)
