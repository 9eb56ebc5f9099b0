"""The recorder the daemon calls: what it consumed and decided, into numbered MCAP files.

The daemon's threads call one method per event (:meth:`Recorder.frame`, :meth:`perception`,
:meth:`mapping`, :meth:`gate_tick`, :meth:`setpoint`, :meth:`mavlink`); each only queues the data
(bounded: ``record.queue_mb``, beyond which messages are dropped and counted) and returns, so a
slow disk never slows a stage. One writer thread encodes (JPEG/PNG, base64, JSON), writes and:

- closes the MCAP chunk and flushes the file every ``record.flush_period_s`` (1 s): a SIGKILL or a
  power cut loses at most that much (the file then has no summary section; MCAP readers fall back
  to reading it front to back);
- rotates into the next numbered file past ``record.max_file_mb`` or ``record.max_file_s``, each
  file complete in itself (schemas, channels and the configuration in a metadata record), and
  deletes the oldest recordings of the directory beyond ``record.max_files``;
- stops recording, with a warning, when the disk's free space falls under ``record.min_free_mb``,
  when a write fails, or on an internal error: the daemon goes on, unrecorded.

Message times (MCAP ``log_time``) are the daemon's clock when the event happened, shifted to the
Unix epoch by the offset the metadata records; the messages carry the daemon clock's own stamps
(``stamp_s``), which replay uses.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from companion import clock
from companion.record.config import RecordConfig
from companion.record.schemas import (
    JSON_SCHEMAS,
    LOG_LEVELS,
    METADATA_NAME,
    NUMERIC_FLOAT32,
    NUMERIC_FLOAT64,
    TOPICS,
    b64,
    encode,
    foxglove_pose,
    foxglove_time,
)

log = logging.getLogger(__name__)

FILE_PREFIX = "companion-"
MB = 1024 * 1024
POINT_FIELDS = ("x", "y", "z", "u", "v", "depth", "sigma")  # float64 each, /points/sparse

Payload = Callable[[], dict[str, Any]]


class Recorder:
    """Records a daemon run (``record.enabled``); every method is a no-op while not recording."""

    def __init__(self, rcfg: RecordConfig, config_yaml: str = "", enabled: bool | None = None) -> None:
        self.cfg = rcfg
        self.active = rcfg.enabled if enabled is None else enabled
        self.config_yaml = config_yaml
        self.files: list[Path] = []
        self.dropped: dict[str, int] = {}
        self.messages = 0
        self.bytes_written = 0  # of closed files plus the open one's flushed size
        self.writer_cpu_s = 0.0  # CPU time of the writer thread (encoding, compression, writing)
        self._queue: queue.Queue[tuple[str, float, Any] | None] = queue.Queue()
        self._queued_bytes = 0
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}  # topic -> stamp of the last rate-limited message
        self._offset_s = time.time() - clock.now()  # daemon clock -> Unix epoch
        self._thread: threading.Thread | None = None
        self._writer: Any = None
        self._stream: Any = None
        self._channels: dict[str, int] = {}
        self._file_started_s = 0.0
        self._closed_bytes = 0
        if self.active:
            self._session = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
            self.directory = Path(rcfg.directory)
            try:
                self.directory.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                log.warning("recording off: cannot create %s: %s", self.directory, e)
                self.active = False
                return
            if not self._enough_space():
                self.active = False
                return
            self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
            self._thread.start()

    @classmethod
    def disabled(cls) -> "Recorder":
        return cls(RecordConfig(), enabled=False)

    # -- the daemon's calls (any thread; queue only) -------------------------------------------------
    def frame(self, frame: Any) -> None:
        if not (self.active and self.cfg.camera):
            return
        fmt, q = self.cfg.image_format, self.cfg.jpeg_quality
        img, stamp, no = frame.image, frame.stamp_s, frame.frame_no

        def payload() -> dict[str, Any]:
            import cv2

            params = [int(cv2.IMWRITE_JPEG_QUALITY), q] if fmt == "jpeg" else [int(cv2.IMWRITE_PNG_COMPRESSION), 3]
            ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", img, params)
            if not ok:
                raise ValueError(f"OpenCV could not encode frame {no} as {fmt}")
            return {"timestamp": foxglove_time(stamp + self._offset_s), "frame_id": "camera", "format": fmt,
                    "data": b64(buf.tobytes()), "stamp_s": stamp, "frame_no": no,
                    "width": int(img.shape[1]), "height": int(img.shape[0])}

        self._put("/camera/image", payload, img.nbytes)

    def perception(self, inp: Any, res: Any, points_in_time: bool, costmap_stamp_s: float | None, status: Any) -> None:
        """One processed frame: its inputs (the relative depth, pose, points, vehicle state) and the
        depth and scale verdict perception made of them."""
        if not self.active:
            return
        frame = inp.frame
        stamp = frame.stamp_s
        t_unix = stamp + self._offset_s
        K = frame.intrinsics
        step = {
            "stamp_s": stamp, "frame_no": frame.frame_no,
            "T_world_body": encode(inp.T_world_body), "T_body_cam": encode(frame.T_body_cam),
            "intrinsics": encode(K),
            "camera_height_on_ground_m": inp.camera_height_on_ground_m, "ekf_ok": bool(inp.ekf_ok),
            "rangefinder": encode(inp.rangefinder), "home_ned_m": encode(inp.home_ned_m),
            "vio_baseline_m": None if inp.vio_baseline is None else [encode(d) for d in inp.vio_baseline],
            "costmap_stamp_s": costmap_stamp_s, "points_in_time": points_in_time,
            "points_source": inp.points.source, "points_n": len(inp.points),
            "input_depth": "oracle" if inp.rel is None else inp.rel.source,
            "consensus": encode(res.consensus),
            "scale_used": encode(getattr(status, "scale_used", math.nan)),
            "shift_used": encode(getattr(status, "shift_used", math.nan)),
            "valid_fraction": encode(getattr(status, "valid_fraction", math.nan)),
        }
        self._put("/perception", lambda: step, 2048)
        self._put("/pose/body", lambda: {"timestamp": foxglove_time(t_unix), "frame_id": "ned",
                                         "pose": foxglove_pose(inp.T_world_body), "stamp_s": stamp}, 256)
        pts = inp.points
        self._put("/points/sparse", lambda: _point_cloud(pts, K, t_unix, stamp), 64 * len(pts) + 256)
        if self.cfg.input_depth != "off":
            if inp.rel is not None:
                arr, kind = inp.rel.inv_depth, "relative_inverse"
            else:
                from companion.stages import ORACLE_ATTACHMENT

                arr, kind = frame.attachments[ORACLE_ATTACHMENT], "oracle_m"
            dtype = np.float16 if self.cfg.input_depth == "float16" else np.float32
            self._put("/depth/input", lambda: _raw_image(arr, dtype, t_unix, stamp, kind), arr.nbytes)
        dm = res.depth
        if self._due("/depth/metric", stamp, self.cfg.depth_map_hz):
            self._put("/depth/metric", lambda: _raw_image(dm.depth_m, np.float32, t_unix, stamp, "metric_m"),
                      dm.depth_m.nbytes)

    def mapping(self, inp: Any, res: Any, map_restarted: bool = False) -> None:
        """One depth map mapped (or refused), and the plan made from it; ``map_restarted``: the map was
        started anew just before (the first depth map after a jump of the EKF's estimate)."""
        if not self.active:
            return
        stamp = inp.depth.stamp_s
        p = res.path
        step = {
            "stamp_s": stamp, "position_ned_m": encode(inp.position_ned_m),
            "scale_stamp_s": inp.scale.stamp_s if inp.scale is not None else None,
            "goal_ne_m": encode(inp.goal_ne_m), "camera_height_on_ground_m": inp.camera_height_on_ground_m,
            "fence": encode(inp.fence), "map_restarted": bool(map_restarted),
            "mapped": res.costmap is not None, "trusted_range_m": encode(res.trusted_range_m),
            "path": None if p is None else {"stamp_s": p.stamp_s, "waypoints_ne_m": encode(p.waypoints_ne_m),
                                            "down_m": encode(p.down_m), "cost": encode(p.cost)},
            "plan_error": res.plan_error,
        }
        self._put("/mapping", lambda: step, 4096)
        cm = res.costmap
        if cm is not None and self._due("/costmap", stamp, self.cfg.costmap_hz):
            self._put("/costmap", lambda: _grid(cm, stamp + self._offset_s, stamp), cm.cost.nbytes)

    def gate_tick(self, inputs: Any, ground_query: Any, decision: Any, events: list[Any]) -> None:
        """One control tick: what the gate saw (and where it judged the ground), what it decided."""
        if not self.active:
            return
        stamp = inputs.stamp_s
        tick = {"stamp_s": stamp, "inputs": encode(inputs), "ground_query": encode(ground_query),
                "decision": encode(decision), "events": encode(events)}
        self._put("/gate", lambda: tick, 2048)
        for ev in events:
            self.log_text(stamp, "WARNING" if ev.severity <= 4 else "INFO", ev.text, "gate")

    def setpoint(self, out: Any) -> None:
        """The gate-filtered output of a control tick: a setpoint, or a hold (with its setpoint, if any)."""
        if not self.active:
            return
        from companion.safety.gate import HoldCommand

        hold = isinstance(out, HoldCommand)
        sp = out.setpoint if hold else out
        msg = {"stamp_s": out.stamp_s, "kind": "hold" if hold else "setpoint", "setpoint": encode(sp),
               "mode": out.mode if hold else None, "reasons": list(out.reasons) if hold else []}
        self._put("/setpoint", lambda: msg, 512)

    def mavlink(self, frame: bytes, stamp_s: float) -> None:
        if not (self.active and self.cfg.mavlink):
            return
        self._put("/mavlink", lambda: {"stamp_s": stamp_s, "data": b64(frame)}, len(frame) + 64)

    def log_text(self, stamp_s: float, level: str, text: str, name: str) -> None:
        if not self.active:
            return
        msg = {"timestamp": foxglove_time(stamp_s + self._offset_s), "level": LOG_LEVELS.get(level, 0),
               "message": text, "name": name, "file": "", "line": 0, "stamp_s": stamp_s}
        self._put("/log", lambda: msg, len(text) + 128)

    def log_handler(self, level: int = logging.WARNING) -> logging.Handler:
        """A logging handler that records the daemon's warnings and errors on ``/log``."""
        rec = self

        class _Handler(logging.Handler):
            def emit(self, record: logging.LogRecord) -> None:
                if record.name.startswith(__name__):
                    return  # the recorder's own complaints would feed back into it
                rec.log_text(clock.now(), record.levelname, record.getMessage(), record.name)

        return _Handler(level)

    def close(self) -> None:
        """Write what is queued, finish the file (with its summary) and stop the writer thread."""
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(timeout=30.0)
        self._thread = None
        self.active = False

    def summary(self) -> dict[str, Any]:
        return {"files": [str(p) for p in self.files], "messages": self.messages, "bytes": self.bytes_written,
                "writer_cpu_s": round(self.writer_cpu_s, 3), "dropped": dict(self.dropped)}

    # -- internals ----------------------------------------------------------------------------------
    def _due(self, topic: str, stamp_s: float, hz: float) -> bool:
        if hz <= 0:
            return False
        with self._lock:
            if stamp_s - self._last.get(topic, -math.inf) < 1.0 / hz:
                return False
            self._last[topic] = stamp_s
            return True

    def _put(self, topic: str, payload: Payload, size_bytes: int) -> None:
        with self._lock:
            if not self.active:
                return
            if self._queued_bytes + size_bytes > self.cfg.queue_mb * MB:
                n = self.dropped.get(topic, 0)
                self.dropped[topic] = n + 1
                if n == 0:
                    log.warning("recording falls behind: %s messages dropped (record.queue_mb %.0f full)",
                                topic, self.cfg.queue_mb)
                return
            self._queued_bytes += size_bytes
        self._queue.put((topic, clock.now(), (payload, size_bytes)))

    def _enough_space(self) -> bool:
        try:
            free = shutil.disk_usage(self.directory).free
        except OSError as e:
            log.warning("recording stopped: cannot read the free space of %s: %s", self.directory, e)
            return False
        if free < self.cfg.min_free_mb * MB:
            log.warning("recording stopped: %.0f MB free on %s, under record.min_free_mb %.0f MB",
                        free / MB, self.directory, self.cfg.min_free_mb)
            return False
        return True

    def _open_file(self) -> None:
        from mcap.writer import CompressionType, Writer

        index = len(self.files)
        path = self.directory / f"{FILE_PREFIX}{self._session}-{index:03d}.mcap"
        self._stream = open(path, "wb")
        self._writer = Writer(self._stream, chunk_size=4 * MB, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="companion")
        self._writer.add_metadata(METADATA_NAME, {
            "config_yaml": self.config_yaml, "clock_offset_s": repr(self._offset_s),
            "session": self._session, "file_index": str(index), "format": "1",
        })
        schema_ids = {name: self._writer.register_schema(name, "jsonschema", json.dumps(s).encode())
                      for name, s in JSON_SCHEMAS.items()}
        self._channels = {t: self._writer.register_channel(t, "json", schema_ids[s]) for t, s in TOPICS.items()}
        self.files.append(path)
        self._file_started_s = clock.now()
        log.info("recording to %s", path)
        self._delete_oldest()

    def _delete_oldest(self) -> None:
        files = sorted(self.directory.glob(f"{FILE_PREFIX}*.mcap"))
        for old in files[: max(len(files) - self.cfg.max_files, 0)]:
            try:
                old.unlink()
                log.info("recording: deleted the oldest file %s (record.max_files %d)", old, self.cfg.max_files)
            except OSError as e:
                log.warning("recording: cannot delete %s: %s", old, e)

    def _finish_file(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
        finally:
            self._closed_bytes += self._stream.tell()
            self._stream.close()
            self._writer = self._stream = None
            self.bytes_written = self._closed_bytes

    def _write(self, topic: str, t_s: float, payload: Payload) -> None:
        data = json.dumps(payload(), separators=(",", ":")).encode()
        ns = max(int(round((t_s + self._offset_s) * 1e9)), 0)
        self._writer.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns)
        self.messages += 1

    def _run(self) -> None:
        cpu0 = time.thread_time()
        next_flush = clock.now() + self.cfg.flush_period_s
        try:
            self._open_file()
            while True:
                try:
                    item = self._queue.get(timeout=clock.wall_s(max(next_flush - clock.now(), 0.01)))
                except queue.Empty:
                    item = ()  # type: ignore[assignment]
                if item is None:
                    break
                if item:
                    topic, t_s, (payload, size) = item
                    with self._lock:
                        self._queued_bytes -= size
                    self._write(topic, t_s, payload)
                if clock.now() >= next_flush:
                    next_flush = clock.now() + self.cfg.flush_period_s
                    self._writer.flush()  # the chunk so far reaches the file: what a SIGKILL keeps
                    self.bytes_written = self._closed_bytes + self._stream.tell()
                    self.writer_cpu_s = time.thread_time() - cpu0
                    if not self._enough_space():
                        break
                    if (self._stream.tell() > self.cfg.max_file_mb * MB
                            or clock.now() - self._file_started_s > self.cfg.max_file_s):
                        self._finish_file()
                        self._open_file()
        except Exception as e:  # noqa: BLE001 - recording must never stop the daemon
            log.warning("recording stopped: %s: %s", type(e).__name__, e, exc_info=not isinstance(e, OSError))
        finally:
            with self._lock:
                self.active = False
            try:
                self._finish_file()
            except Exception as e:  # noqa: BLE001
                log.warning("recording: the last file could not be finished (%s); it reads without its summary", e)
            self.writer_cpu_s = time.thread_time() - cpu0
            # whatever is still queued is released (nothing more is accepted)
            while True:
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    break


def _raw_image(arr: Any, dtype: Any, t_unix: float, stamp: float, kind: str) -> dict[str, Any]:
    a = np.ascontiguousarray(arr, dtype=dtype)
    enc = "32FC1" if a.dtype == np.float32 else "16FC1"
    return {"timestamp": foxglove_time(t_unix), "frame_id": "camera", "width": int(a.shape[1]),
            "height": int(a.shape[0]), "encoding": enc, "step": int(a.shape[1] * a.itemsize),
            "data": b64(a.tobytes()), "stamp_s": stamp, "kind": kind}


def _point_cloud(pts: Any, K: Any, t_unix: float, stamp: float) -> dict[str, Any]:
    """The sparse points in the camera frame (x right, y down, z forward) with their pixel, depth and
    sigma (float64: replay reads uv, depth and sigma back exactly)."""
    uv = np.asarray(pts.uv_px, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(pts.depth_m, dtype=np.float64).reshape(-1)
    s = np.asarray(pts.sigma_m, dtype=np.float64).reshape(-1)
    x = (uv[:, 0] - K.cx) / K.fx * d
    y = (uv[:, 1] - K.cy) / K.fy * d
    data = np.stack([x, y, d, uv[:, 0], uv[:, 1], d, s], axis=1).astype("<f8")
    return {"timestamp": foxglove_time(t_unix), "frame_id": "camera", "pose": foxglove_pose(np.eye(4)),
            "point_stride": 8 * len(POINT_FIELDS),
            "fields": [{"name": n, "offset": 8 * i, "type": NUMERIC_FLOAT64} for i, n in enumerate(POINT_FIELDS)],
            "data": b64(data.tobytes()), "stamp_s": stamp, "source": pts.source}


def _grid(cm: Any, t_unix: float, stamp: float) -> dict[str, Any]:
    """The costmap as a foxglove.Grid in the local NED frame: columns along north (x), rows along east
    (y), cost per metre (inf: blocked)."""
    g = cm.grid
    cost = np.ascontiguousarray(np.asarray(cm.cost, dtype="<f4").T)  # row = east index, column = north index
    pose = np.eye(4)
    pose[:3, 3] = (g.origin_i * g.resolution_m, g.origin_j * g.resolution_m, 0.0)
    return {"timestamp": foxglove_time(t_unix), "frame_id": "ned", "pose": foxglove_pose(pose),
            "column_count": int(cost.shape[1]), "cell_size": {"x": g.resolution_m, "y": g.resolution_m},
            "row_stride": int(cost.shape[1] * 4), "cell_stride": 4,
            "fields": [{"name": "cost", "offset": 0, "type": NUMERIC_FLOAT32}],
            "data": b64(cost.tobytes()), "stamp_s": stamp}
