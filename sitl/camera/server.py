"""The simulated camera: renders from the vehicle's true pose and serves frames over loopback TCP.

:class:`CameraSensor` implements :class:`sitl.truth.SimSensor`: the simulator calls ``step(truth)``
after each physics step; at the configured rate the sensor renders the view from
``T_world_cam = T_world_body @ T_body_cam``, runs the depth-network *emulator* on the rendered truth
depth, and sends the frame (stamped with the truth's boot time) to every connected client through
:class:`FrameServer` in the :mod:`companion.io.framestream` format.

Attachments: ``emulator_inv_depth`` always when an emulator is given; ``oracle_depth_m`` (truth depth)
only when ``attach_oracle`` is set, for explicitly named upper-bound benchmarks.

Lockstep: with ``lockstep`` the sensor renders inside ``step`` and then waits (up to
``ack_timeout_s``) until every client that declared lockstep acknowledged the frame, so simulator
time does not run ahead of the daemon. Otherwise rendering runs on a worker thread; if it is still
busy when the next frame is due, that frame is skipped (counted). While no client is connected
nothing is rendered (frame numbers still advance).

Fault injection (:class:`CameraFaults`), switchable at run time with :meth:`CameraSensor.set_faults`
or the line-based JSON control socket :class:`CameraControlServer`:

- ``frozen``: the last image is sent again with new stamps and frame numbers;
- ``drop_prob``: each frame is skipped with this probability (its number is used, so the receiver
  sees a gap);
- ``stream_loss``: every client is disconnected and new connections are closed at once;
- ``exposure_gain``: exposure multiplier passed to the renderer (e.g. 8 = blown out).
"""

from __future__ import annotations

import json
import logging
import queue
import socket
import threading
import time
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.errors import CameraError, ContractError
from companion.io import framestream as fs
from companion.types import CameraIntrinsics
from sitl.emulator import DepthNetworkEmulator, EmulatedNetworkError
from sitl.truth import VehicleTruth

log = logging.getLogger(__name__)


class RenderResult(Protocol):
    @property
    def bgr(self) -> NDArray[np.uint8]: ...

    @property
    def depth_m(self) -> NDArray[np.float32]: ...


class RendererLike(Protocol):
    """What the sensor needs from ``sitl.camera.render.Renderer``."""

    def render(self, T_world_cam: NDArray[Any], *, exposure: float = 1.0, noise_sigma: float = ...,
               rng: np.random.Generator | None = None) -> RenderResult: ...


# ---------------------------------------------------------------------------------------- server


class _Client:
    def __init__(self, sock: socket.socket, addr: Any):
        self.sock = sock
        self.addr = addr
        self.hello = False  # the client's hello arrived (its lockstep flag is known)
        self.lockstep = False
        self.last_ack = -1
        self.alive = True


def _listen(host: str, port: int, backlog: int, what: str) -> socket.socket:
    """A listening TCP socket with a short accept timeout (port 0 picks a free one)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind((host, port))
    except OSError as e:
        s.close()
        raise CameraError(f"{what} cannot listen on {host}:{port}: {e}") from e
    s.listen(backlog)
    s.settimeout(0.2)
    return s


class FrameServer:
    """TCP frame server for one or more clients on ``host:port`` (port 0 = pick a free one).

    ``broadcast`` sends one encoded frame to every client; a client whose send fails or blocks for
    more than ``send_timeout_s`` is dropped. ``wait_acks`` blocks until every lockstep client has
    acknowledged a frame number. Thread-safe.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 5600, send_timeout_s: float = 2.0):
        self.host = host
        self.port = port
        self.send_timeout_s = send_timeout_s
        self._listener: socket.socket | None = None
        self._clients: list[_Client] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._refuse = False
        self._thread: threading.Thread | None = None

    def start(self) -> "FrameServer":
        """Listen (port 0 picks a free port, kept for later restarts). Raises :class:`CameraError`."""
        s = _listen(self.host, self.port, 8, "frame server")
        self.port = int(s.getsockname()[1])
        self._listener = s
        self._thread = threading.Thread(target=self._accept_loop, args=(s,), name="frame-server", daemon=True)
        self._thread.start()
        log.info("frame server listening on %s:%d", self.host, self.port)
        return self

    @property
    def uri(self) -> str:
        return f"tcp:{self.host}:{self.port}"

    @property
    def n_clients(self) -> int:
        with self._cond:
            return sum(c.alive for c in self._clients)

    def wait_for_clients(self, n: int = 1, timeout_s: float = 5.0) -> bool:
        """Block until at least ``n`` clients are connected and said hello (True), or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while sum(c.alive and c.hello for c in self._clients) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def set_refuse(self, refuse: bool) -> None:
        """Stream loss on/off: on drops every client and stops listening (connections are refused);
        off listens again on the same port."""
        with self._cond:
            if refuse == self._refuse:
                return
            self._refuse = refuse
        if refuse:
            listener, self._listener = self._listener, None
            if listener is not None:
                listener.close()
            if self._thread is not None:
                self._thread.join(timeout=2.0)
            with self._cond:
                for c in list(self._clients):
                    self._drop(c, "stream loss injected")
        elif not self._stop.is_set():
            self.start()

    def _accept_loop(self, listener: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = listener.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(self.send_timeout_s)
            c = _Client(sock, addr)
            with self._cond:
                self._clients.append(c)
                self._cond.notify_all()
            threading.Thread(target=self._reader, args=(c,), name="frame-server-client", daemon=True).start()
            log.info("frame server: client %s connected", addr)

    def _reader(self, c: _Client) -> None:
        buf = b""
        while c.alive and not self._stop.is_set():
            try:
                chunk = c.sock.recv(256)
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
            while len(buf) >= fs.CLIENT_MSG_SIZE:
                msg, buf = buf[: fs.CLIENT_MSG_SIZE], buf[fs.CLIENT_MSG_SIZE:]
                try:
                    kind, value = fs.decode_client_msg(msg)
                except CameraError as e:
                    log.warning("frame server: client %s sent a malformed message (%s); dropping it", c.addr, e)
                    with self._cond:
                        self._drop(c, "malformed client message")
                    return
                with self._cond:
                    if kind == fs.ClientMsgKind.HELLO:
                        c.hello = True
                        c.lockstep = bool(value & fs.HELLO_FLAG_LOCKSTEP)
                    else:
                        c.last_ack = max(c.last_ack, value)
                    self._cond.notify_all()
        with self._cond:
            self._drop(c, "client closed")

    def _drop(self, c: _Client, why: str) -> None:
        # caller holds self._cond
        if c.alive:
            c.alive = False
            log.info("frame server: client %s dropped (%s)", c.addr, why)
        try:
            c.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        c.sock.close()
        if c in self._clients:
            self._clients.remove(c)
        self._cond.notify_all()

    def broadcast(self, data: bytes) -> int:
        """Send one encoded frame to every client; returns how many received it."""
        with self._cond:
            clients = [c for c in self._clients if c.alive]
        sent = 0
        for c in clients:
            try:
                c.sock.sendall(data)
                sent += 1
            except OSError as e:
                with self._cond:
                    self._drop(c, f"send failed: {e}")
        return sent

    def wait_acks(self, frame_no: int, timeout_s: float) -> bool:
        """Wait until every connected lockstep client acknowledged ``frame_no``; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while any(c.alive and c.lockstep and c.last_ack < frame_no for c in self._clients):
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return False
                self._cond.wait(left)
        return True

    def close(self) -> None:
        self._stop.set()
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
        with self._cond:
            for c in list(self._clients):
                self._drop(c, "server closing")
        if self._thread is not None:
            self._thread.join(timeout=2.0)


# ---------------------------------------------------------------------------------------- sensor


@dataclass
class CameraFaults:
    """Injected camera faults; see the module docstring."""

    frozen: bool = False  # resend the last image with new stamps
    drop_prob: float = 0.0  # probability of skipping each frame (0..1)
    stream_loss: bool = False  # disconnect every client and refuse new ones
    exposure_gain: float = 1.0  # exposure multiplier for the renderer (1 = normal, >4 = blown out)

    def validate(self) -> None:
        if not 0.0 <= self.drop_prob <= 1.0:
            raise ContractError(f"drop_prob must be in [0, 1], got {self.drop_prob}")
        if not self.exposure_gain > 0:
            raise ContractError(f"exposure_gain must be > 0, got {self.exposure_gain}")


@dataclass
class CameraStats:
    frames_due: int = 0  # frames the rate asked for
    frames_rendered: int = 0
    frames_without_depth: int = 0  # the emulated network failed on them (its ``raises`` failure)
    frames_sent: int = 0  # frames that reached at least one client
    frames_dropped_fault: int = 0  # skipped by drop_prob
    frames_skipped_busy: int = 0  # renderer still busy when the next frame was due
    frames_frozen: int = 0  # resent by the frozen fault
    frames_no_client: int = 0  # not rendered: nobody connected
    ack_timeouts: int = 0  # lockstep waits that gave up


class CameraSensor:
    """Renders, degrades and serves camera frames following the vehicle's true pose (a SimSensor).

    Args:
        renderer: ``sitl.camera.render.Renderer`` (or anything with the same ``render``).
        intrinsics: the renderer's camera; sent with every frame.
        T_body_cam: camera mounting, optical frame -> body FRD (4x4).
        server: the :class:`FrameServer` to send through (started by the caller).
        rate_hz: frame rate in simulator time [Hz].
        emulator: depth-network emulator whose output travels as ``emulator_inv_depth`` (None = none).
        attach_oracle: also attach the truth depth ``oracle_depth_m`` (upper-bound benchmarks only).
        lockstep: render in ``step`` and wait for the lockstep clients' acks.
        ack_timeout_s: longest lockstep wait per frame [s] (wall clock).
        noise_sigma: image noise 1-sigma [grey levels] passed to the renderer (None = its default).
        encoding: wire encoding of the image.
        seed: seeds the image noise and the drop decisions.
    """

    def __init__(self, renderer: RendererLike, intrinsics: CameraIntrinsics, T_body_cam: NDArray[np.float64],
                 server: FrameServer, rate_hz: float = 15.0, emulator: DepthNetworkEmulator | None = None,
                 attach_oracle: bool = False, lockstep: bool = False, ack_timeout_s: float = 2.0,
                 noise_sigma: float | None = None, encoding: fs.Encoding = fs.Encoding.BGR8, seed: int = 0):
        if rate_hz <= 0:
            raise ContractError(f"camera rate must be > 0 Hz, got {rate_hz}")
        T = np.asarray(T_body_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise ContractError(f"T_body_cam must be 4x4, got {T.shape}")
        self.renderer = renderer
        self.intrinsics = intrinsics
        self.T_body_cam = T
        self.server = server
        self.period_s = 1.0 / rate_hz
        self.emulator = emulator
        self.attach_oracle = attach_oracle
        self.lockstep = lockstep
        self.ack_timeout_s = ack_timeout_s
        self.noise_sigma = noise_sigma
        self.encoding = encoding
        self.stats = CameraStats()
        self._faults = CameraFaults()
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(seed)
        self._drop_rng = np.random.default_rng(seed + 1)
        self._next_due_s: float | None = None
        self._frame_no = 0
        self._last: tuple[NDArray[np.uint8], dict[str, NDArray]] | None = None
        self._jobs: queue.Queue[VehicleTruth | None] = queue.Queue(maxsize=1)
        self._worker: threading.Thread | None = None
        self._closed = False
        self.last_truth: VehicleTruth | None = None

    # ------------------------------------------------------------------ faults
    @property
    def faults(self) -> CameraFaults:
        with self._lock:
            return CameraFaults(**asdict(self._faults))

    def set_faults(self, **changes: Any) -> CameraFaults:
        """Change fault settings at run time (keys of :class:`CameraFaults`); returns the new state."""
        known = {f.name for f in fields(CameraFaults)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ContractError(f"unknown camera fault(s) {unknown}; known: {sorted(known)}")
        with self._lock:
            new = CameraFaults(**{**asdict(self._faults), **changes})
            new.validate()
            self._faults = new
        self.server.set_refuse(new.stream_loss)
        log.info("camera faults now %s", new)
        return new

    # ------------------------------------------------------------------ SimSensor
    def step(self, truth: VehicleTruth) -> None:
        """Called after each physics step; renders and sends when a frame is due."""
        if self._closed:
            return
        self.last_truth = truth
        t = float(truth.boot_s)
        if self._next_due_s is None:
            self._next_due_s = t
        if t + 1e-9 < self._next_due_s:
            return
        # schedule on the rate grid; after a long gap, restart the grid instead of bursting
        self._next_due_s += self.period_s
        if self._next_due_s <= t:
            self._next_due_s = t + self.period_s
        self.stats.frames_due += 1
        if self.lockstep:
            self._produce(truth)
            return
        if self._worker is None:
            self._worker = threading.Thread(target=self._work, name="camera-render", daemon=True)
            self._worker.start()
        try:
            self._jobs.put_nowait(truth)
        except queue.Full:
            self.stats.frames_skipped_busy += 1

    def _work(self) -> None:
        while True:
            truth = self._jobs.get()
            if truth is None:
                return
            try:
                self._produce(truth)
            except Exception:  # keep the camera alive; the error is in the log with its trace
                log.exception("camera frame at boot %.3f s failed", truth.boot_s)

    def _produce(self, truth: VehicleTruth) -> None:
        faults = self.faults
        frame_no = self._frame_no
        self._frame_no += 1
        if self.server.n_clients == 0:
            self.stats.frames_no_client += 1
            return
        if faults.drop_prob > 0 and self._drop_rng.random() < faults.drop_prob:
            self.stats.frames_dropped_fault += 1
            return
        if faults.frozen and self._last is not None:
            image, atts = self._last
            self.stats.frames_frozen += 1
        else:
            T_world_cam = truth.T_world_body @ self.T_body_cam
            kw: dict[str, Any] = {"exposure": faults.exposure_gain, "rng": self._rng}
            if self.noise_sigma is not None:
                kw["noise_sigma"] = self.noise_sigma
            out = self.renderer.render(T_world_cam, **kw)
            self.stats.frames_rendered += 1
            image = out.bgr
            atts = {}
            if self.emulator is not None:
                try:
                    atts[fs.ATTACH_EMULATOR_INV_DEPTH] = self.emulator.process(out.depth_m)
                except EmulatedNetworkError:  # the frame goes out without its network output
                    self.stats.frames_without_depth += 1
            if self.attach_oracle:
                atts[fs.ATTACH_ORACLE_DEPTH] = np.asarray(out.depth_m, dtype=np.float32)
            self._last = (image, atts)
        # on the autopilot's boot clock as it reports it (a clock jump moves the camera's stamps too)
        stamp_us = int(round((float(truth.boot_s) + truth.clock_offset_s) * 1e6))
        data = fs.encode_frame(frame_no, stamp_us, image, self.intrinsics, atts, encoding=self.encoding)
        if self.server.broadcast(data) > 0:
            self.stats.frames_sent += 1
        if self.lockstep and not self.server.wait_acks(frame_no, self.ack_timeout_s):
            self.stats.ack_timeouts += 1
            log.warning("camera lockstep: frame %d not acknowledged within %.1f s; going on", frame_no,
                        self.ack_timeout_s)

    def close(self) -> None:
        self._closed = True
        if self._worker is not None:
            while True:
                try:
                    self._jobs.put(None, timeout=0.1)
                    break
                except queue.Full:
                    try:
                        self._jobs.get_nowait()
                    except queue.Empty:
                        pass
            self._worker.join(timeout=5.0)
        self.server.close()


# ---------------------------------------------------------------------------------------- control


class CameraControlServer:
    """Line-based JSON control socket for run-time fault injection (loopback TCP).

    Each request is one JSON object per line; each reply is one JSON line. Requests:

    - ``{"faults": {"frozen": true, "drop_prob": 0.2, "stream_loss": false, "exposure_gain": 8}}``
      (any subset) -> ``{"ok": true, "faults": {...}}``
    - ``{"emulator_jump": {"scale_factor": 2.0, "shift_rel": 0.05}}`` -> affine jump at the next frame
    - ``{"emulator_textureless": [[row0, col0, height, width], ...]}`` (fractions) -> patches
    - ``{"status": true}`` -> ``{"ok": true, "faults": {...}, "stats": {...}, "clients": N}``

    Errors get ``{"ok": false, "error": "..."}``.
    """

    def __init__(self, sensor: CameraSensor, host: str = "127.0.0.1", port: int = 0):
        self.sensor = sensor
        self.host = host
        self.port = port
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "CameraControlServer":
        s = _listen(self.host, self.port, 4, "camera control")
        self.port = int(s.getsockname()[1])
        self._sock = s
        self._thread = threading.Thread(target=self._accept, name="camera-control", daemon=True)
        self._thread.start()
        return self

    def _accept(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def handle(self, req: Any) -> dict[str, Any]:
        """Apply one request (a parsed JSON object) and return the reply object."""
        if not isinstance(req, dict) or not req:
            return {"ok": False, "error": f"request must be a non-empty JSON object, got {req!r}"}
        known = {"faults", "emulator_jump", "emulator_textureless", "status"}
        unknown = sorted(set(req) - known)
        if unknown:
            return {"ok": False, "error": f"unknown request key(s) {unknown}; known: {sorted(known)}"}
        try:
            if "faults" in req:
                if not isinstance(req["faults"], dict):
                    raise ContractError("faults must be an object")
                self.sensor.set_faults(**req["faults"])
            em = self.sensor.emulator
            if "emulator_jump" in req or "emulator_textureless" in req:
                if em is None:
                    raise ContractError("this camera runs no depth-network emulator")
                if "emulator_jump" in req:
                    j = req["emulator_jump"] or {}
                    em.trigger_affine_jump(j.get("scale_factor"), j.get("shift_rel"))
                if "emulator_textureless" in req:
                    em.set_textureless_patches([tuple(p) for p in req["emulator_textureless"]])
        except (ContractError, TypeError, ValueError) as e:
            return {"ok": False, "error": str(e)}
        return {"ok": True, "faults": asdict(self.sensor.faults), "stats": asdict(self.sensor.stats),
                "clients": self.sensor.server.n_clients}

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            f = conn.makefile("rwb")
            for line in f:
                try:
                    req = json.loads(line)
                except json.JSONDecodeError as e:
                    reply: dict[str, Any] = {"ok": False, "error": f"not JSON: {e}"}
                else:
                    reply = self.handle(req)
                try:
                    f.write((json.dumps(reply) + "\n").encode())
                    f.flush()
                except OSError:
                    return

    def close(self) -> None:
        self._stop.set()
        if self._sock is not None:
            self._sock.close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
