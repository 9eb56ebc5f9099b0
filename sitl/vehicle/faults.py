"""Fault injection: what is currently broken, and a line-based JSON control socket to break it.

Faults are timed on the simulator's monotonic clock (``sim_s``, which keeps running across an
autopilot reboot). Requests arrive from any thread and are applied by the simulator loop at its
next step, so in lockstep they land at a defined simulation time.

Control protocol (TCP, one JSON object per line, one JSON reply per line)::

    {"fault": "imu_dropout", "duration_s": 2.0}          no IMU messages for 2 s
    {"fault": "imu_rate", "factor": 0.25, "duration_s": 5} IMU messages at a quarter of the rate
    {"fault": "link_loss", "duration_s": 3.0}            nothing sent or received on any link
    {"fault": "gps_glitch", "offset_m": [20, 0, 0], "duration_s": 5}  GPS off by 20 m north
    {"fault": "ekf_reset", "offset_m": [5, 0, 0]}        estimate jumps 5 m north of the truth
    {"fault": "reboot"}                                  the autopilot reboots (boot clock from 0)
    {"fault": "clock_jump", "offset_s": 5.0}             the boot clock it reports steps 5 s (no reboot)
    {"fault": "imu_bias", "accel_m_s2": [0.5, 0, 0], "gyro_rad_s": [0, 0, 0.05], "duration_s": 10}
                                                         the IMU it streams gets a bias step
    {"fault": "link_flood", "rate_hz": 500, "duration_s": 3}  malformed MAVLink frames on every link
    {"fault": "clear"}                                   end every timed fault now
    {"query": "status"}                                  sim time, mode, armed, faults, truth
"""

from __future__ import annotations

import json
import logging
import math
import queue
import socket
import threading
from dataclasses import dataclass, field
from typing import Any, Callable

from companion.errors import ContractError

log = logging.getLogger(__name__)

FAULTS = ("imu_dropout", "imu_rate", "link_loss", "gps_glitch", "ekf_reset", "reboot", "clock_jump", "imu_bias",
          "link_flood", "clear")
TIMED = ("imu_dropout", "imu_rate", "link_loss", "gps_glitch", "imu_bias", "link_flood")
MAX_FLOOD_HZ = 5000.0  # link_flood: frames per second, at most
REBOOT_SILENCE_S = 1.5  # links are silent this long while the autopilot restarts [s]


@dataclass
class FaultState:
    """Active faults, as end times on the simulator clock [s] (``-1`` = inactive)."""

    imu_dropout_until_s: float = -1.0
    imu_rate_factor: float = 1.0
    imu_rate_until_s: float = -1.0
    link_loss_until_s: float = -1.0
    gps_glitch_until_s: float = -1.0
    gps_glitch_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rebooting_until_s: float = -1.0
    imu_bias_until_s: float = -1.0
    imu_accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    flood_until_s: float = -1.0
    flood_rate_hz: float = 0.0
    pending: "queue.Queue[dict[str, Any]]" = field(default_factory=queue.Queue)

    def imu_dropped(self, sim_s: float) -> bool:
        return sim_s < self.imu_dropout_until_s

    def imu_factor(self, sim_s: float) -> float:
        return self.imu_rate_factor if sim_s < self.imu_rate_until_s else 1.0

    def link_down(self, sim_s: float) -> bool:
        return sim_s < self.link_loss_until_s or sim_s < self.rebooting_until_s

    def gps_glitching(self, sim_s: float) -> bool:
        return sim_s < self.gps_glitch_until_s

    def imu_biased(self, sim_s: float) -> bool:
        return sim_s < self.imu_bias_until_s

    def flooding(self, sim_s: float) -> bool:
        return sim_s < self.flood_until_s

    def summary(self, sim_s: float) -> dict[str, Any]:
        return {
            "imu_dropout": self.imu_dropped(sim_s),
            "imu_rate_factor": self.imu_factor(sim_s),
            "link_loss": sim_s < self.link_loss_until_s,
            "gps_glitch": self.gps_glitching(sim_s),
            "rebooting": sim_s < self.rebooting_until_s,
            "imu_bias": self.imu_biased(sim_s),
            "link_flood": self.flooding(sim_s),
        }


def validate_fault(request: dict[str, Any]) -> dict[str, Any]:
    """Checks a fault request; returns it with defaults filled in, or raises ContractError."""
    kind = request.get("fault")
    if kind not in FAULTS:
        raise ContractError(f"fault must be one of {', '.join(FAULTS)}, got {kind!r}")
    out = dict(request)
    if kind in TIMED:
        d = out.get("duration_s")
        if not isinstance(d, (int, float)) or not math.isfinite(d) or not 0 < d <= 3600:
            raise ContractError(f"{kind} needs duration_s in (0, 3600] seconds, got {d!r}")
    if kind == "imu_rate":
        f = out.get("factor")
        if not isinstance(f, (int, float)) or not 0 < f <= 1:
            raise ContractError(f"imu_rate needs factor in (0, 1], got {f!r}")
    if kind in ("gps_glitch", "ekf_reset"):
        out["offset_m"] = _vector3(out.get("offset_m", [10.0, 0.0, 0.0]), f"{kind} needs offset_m as three finite numbers [north, east, down]")
    if kind == "clock_jump":
        j = out.get("offset_s")
        if not isinstance(j, (int, float)) or not math.isfinite(j) or j == 0 or abs(j) > 3600:
            raise ContractError(f"clock_jump needs offset_s, non-zero and within +-3600 s, got {j!r}")
    if kind == "imu_bias":
        for key, unit in (("accel_m_s2", "m/s^2"), ("gyro_rad_s", "rad/s")):
            out[key] = _vector3(out.get(key, [0.0, 0.0, 0.0]), f"imu_bias needs {key} as three finite numbers [{unit}, body FRD]")
    if kind == "link_flood":
        r = out.get("rate_hz", 500.0)
        if not isinstance(r, (int, float)) or not 0 < r <= MAX_FLOOD_HZ:
            raise ContractError(f"link_flood needs rate_hz in (0, {MAX_FLOOD_HZ:g}] frames per second, got {r!r}")
        out["rate_hz"] = float(r)
    return out


def _vector3(v: Any, message: str) -> list[float]:
    if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
        raise ContractError(f"{message}, got {v!r}")
    return [float(x) for x in v]


class ControlServer:
    """TCP server for the control protocol. ``submit(request)`` queues a fault and ``status()``
    answers queries; both are the simulator's, called from this server's threads."""

    def __init__(self, host: str, port: int, submit: Callable[[dict[str, Any]], None], status: Callable[[], dict[str, Any]]) -> None:
        self._submit = submit
        self._status = status
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, port))
        self._sock.listen(4)
        self._sock.settimeout(0.2)
        self.port = int(self._sock.getsockname()[1])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="sitl-control", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except (socket.timeout, OSError):
                continue
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        conn.settimeout(0.5)
        buf = b""
        with conn:
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except socket.timeout:
                    continue
                except OSError:
                    return
                if not data:
                    return
                buf += data
                if len(buf) > 65536:
                    log.warning("control client sent an over-long line: dropped")
                    return
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    reply = self._handle(line)
                    try:
                        conn.sendall((json.dumps(reply) + "\n").encode())
                    except OSError:
                        return

    def _handle(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line.decode("utf-8"))
            if not isinstance(req, dict):
                raise ContractError(f"control request must be a JSON object, got {type(req).__name__}")
            if req.get("query") == "status":
                return {"ok": True, "status": self._status()}
            self._submit(validate_fault(req))
            return {"ok": True}
        except (ValueError, ContractError) as exc:
            log.warning("control request rejected: %s", exc)
            return {"ok": False, "error": str(exc)}

    def close(self) -> None:
        self._stop.set()
        try:
            self._sock.close()
        except OSError:
            pass
