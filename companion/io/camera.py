"""Camera sources of the daemon: one interface, several sources, chosen by :class:`CameraConfig`.

Every source delivers :class:`~companion.types.Frame` objects stamped on the daemon's monotonic clock
(:func:`companion.clock.now` unless another clock is given), reports its health (frame rate, age of the last
frame, stalled / disconnected / frozen / ended) and reopens a lost connection with a doubling backoff.

Sources:

- :class:`SimStreamSource` -- the simulator's frame server (``companion.io.framestream``); intrinsics
  and attachments travel with each frame; optional lockstep acknowledgements.
- :class:`OpenCVSource` -- ``cv2.VideoCapture``: V4L2 device index or path, GStreamer pipeline,
  RTSP/HTTP URL or a video file.
- :class:`FolderSource` -- a folder of images with timestamps (``timestamps.csv`` or file names that
  are integer nanoseconds).
- :class:`~companion.io.oak.OakSource` -- an OAK camera through depthai (imported lazily).

Threading: each source runs one grabber thread that connects, reads and reconnects; :meth:`read`
takes frames from a short queue. Live sources keep only the newest frames (older ones are counted as
dropped); replays (video file, folder) and lockstep streams never drop.

Intrinsics come from the calibration file when one is configured (its size must equal the delivered
image size), else from the source (simulator stream, OAK). Images with non-zero distortion are
undistorted here, so every Frame is a pinhole image with zero distortion.
"""

from __future__ import annotations

import collections
import csv
import logging
import re
import threading
import zlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.clock import now as daemon_now, wall_s
from companion.errors import CameraError
from companion.io.calibration import load_calibration
from companion.io.config import CameraConfig
from companion.io.framestream import FrameStreamClient, parse_tcp_uri
from companion.io.timesync import MAX_STAMP_SKEW_S
from companion.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

Clock = Callable[[], float]


class SourceUnusable(CameraError):
    """The source cannot work as configured (missing hardware, library, file, calibration); reopening will not help."""


class EndOfStream(CameraError):
    """A finite source (video file, image folder) has delivered its last frame."""


@dataclass(frozen=True)
class CameraHealth:
    """What the safety gate needs to know about a camera source, at ``stamp_s`` (daemon clock)."""

    stamp_s: float
    source: str
    connected: bool  # a connection to the device / stream is open
    stalled: bool  # no frame for longer than the stall timeout (or never since opening)
    frozen: bool  # the last frozen_after_frames images were identical (frozen sensor or stream)
    ended: bool  # a finite source delivered its last frame
    fps: float  # frame rate over the last few seconds [Hz]
    last_frame_age_s: float  # time since the last frame arrived [s]; inf before the first
    frames: int  # frames delivered into the queue since opening
    dropped: int  # frames lost: gaps in source frame numbers, queue overflow, unreadable images
    reconnects: int  # successful reopenings after a loss
    reasons: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.connected and not (self.stalled or self.frozen or self.ended)


@dataclass
class Grab:
    """What a source's ``_grab`` returns: one image and what the source knows about it."""

    image: NDArray[np.uint8]
    stamp_s: float | None = None  # capture time on the daemon clock, if the source knows it
    frame_no: int | None = None  # the source's own frame counter, if any (gaps count as dropped)
    intrinsics: CameraIntrinsics | None = None  # from the stream / device, if any
    attachments: dict[str, NDArray[np.generic]] = field(default_factory=dict)
    capture_boot_s: float | None = None


def image_signature(image: NDArray[np.uint8]) -> int:
    """Cheap fingerprint for frozen-image detection: CRC-32 of a 1-in-16 pixel subsample."""
    return zlib.crc32(np.ascontiguousarray(image[::4, ::4]).tobytes())


class CameraSource(ABC):
    """Base of every camera source: grabber thread, queue, health, reconnection.

    Subclasses implement ``_connect()`` (raise :class:`CameraError` on failure, :class:`SourceUnusable`
    when retrying cannot help), ``_grab(timeout_s) -> Grab | None`` (None on timeout; raise
    :class:`CameraError` on loss, :class:`EndOfStream` at the end) and ``_disconnect()``.
    """

    kind = "camera"

    def __init__(self, uri: str, T_body_cam: NDArray[np.float64], calibration: CameraIntrinsics | None = None,
                 stall_timeout_s: float = 1.0, reconnect_after_stall_s: float = 5.0,
                 reconnect_initial_s: float = 0.5, reconnect_max_s: float = 5.0, frozen_after_frames: int = 5,
                 replay: bool = False, queue_size: int = 2, clock: Clock = daemon_now):
        self.uri = uri
        self.name = f"{self.kind}:{uri}"
        self.T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
        if self.T_body_cam.shape != (4, 4):
            raise CameraError(f"T_body_cam must be 4x4, got {self.T_body_cam.shape}")
        self.calibration = calibration
        self.stall_timeout_s = stall_timeout_s
        self.reconnect_after_stall_s = reconnect_after_stall_s
        self.reconnect_initial_s = reconnect_initial_s
        self.reconnect_max_s = reconnect_max_s
        self.frozen_after_frames = frozen_after_frames
        self.replay = replay
        self.clock = clock
        self._queue: collections.deque[Frame] = collections.deque()
        self._queue_size = max(1, queue_size)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connected = False
        self._ended = False
        self._fatal: CameraError | None = None
        self._last_error = ""
        self._opened_s = 0.0
        self._last_frame_s = -np.inf
        self._last_connect_s = 0.0
        self._arrivals: collections.deque[float] = collections.deque(maxlen=60)
        self._frames = 0
        self._dropped = 0
        self._reconnects = 0
        self._last_src_no: int | None = None
        self._frame_counter = 0
        self._same_count = 0
        self._last_sig: int | None = None
        # (map1, map2, source intrinsics, rectified intrinsics) for undistortion
        self._undistort: tuple[NDArray, NDArray, CameraIntrinsics, CameraIntrinsics] | None = None

    # --------------------------------------------------------------------------------- interface
    def open(self) -> None:
        """Connect (once, synchronously, so a missing device fails here) and start the grabber.

        Raises :class:`CameraError` naming what is missing when the first connection fails.
        """
        if self._thread is not None:
            return
        self._opened_s = self.clock()
        self._connect()
        self._connected = True
        self._last_connect_s = self.clock()
        log.info("camera %s opened", self.name)
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.kind}", daemon=True)
        self._thread.start()

    def read(self, timeout_s: float = 1.0) -> Frame | None:
        """The next frame, or None when none arrives within ``timeout_s``.

        Raises :class:`SourceUnusable` once the source has failed for good and :class:`EndOfStream`
        after the last frame of a finite source.
        """
        deadline = daemon_now() + timeout_s
        with self._cond:
            while not self._queue:
                if self._fatal is not None:
                    raise self._fatal
                if self._ended:
                    raise EndOfStream(f"camera {self.name}: end of stream after {self._frames} frames")
                left = deadline - daemon_now()
                if left <= 0:
                    return None
                self._cond.wait(wall_s(left))
            frame = self._queue.popleft()
            self._cond.notify_all()
        self._on_consumed(frame)
        return frame

    def health(self) -> CameraHealth:
        now = self.clock()
        with self._cond:
            age = now - self._last_frame_s
            since = now - max(self._last_frame_s, self._opened_s)
            stalled = since > self.stall_timeout_s and not self._ended
            frozen = self._same_count + 1 >= self.frozen_after_frames
            arr = [t for t in self._arrivals if now - t <= max(3.0, 3 * self.stall_timeout_s)]
            fps = (len(arr) - 1) / (arr[-1] - arr[0]) if len(arr) >= 2 and arr[-1] > arr[0] else 0.0
            reasons = []
            if self._fatal is not None:
                reasons.append(str(self._fatal))
            if not self._connected and not self._ended:
                reasons.append(f"disconnected: {self._last_error}" if self._last_error else "disconnected")
            if stalled:
                reasons.append(f"no frame for {since:.2f} s > {self.stall_timeout_s:.2f} s")
            if frozen:
                reasons.append(f"last {self._same_count + 1} images identical (frozen)")
            if self._ended:
                reasons.append("end of stream")
            return CameraHealth(now, self.name, self._connected, stalled, frozen, self._ended, float(fps),
                                float(age), self._frames, self._dropped, self._reconnects, tuple(reasons))

    def close(self) -> None:
        self._stop.set()
        t, self._thread = self._thread, None
        with self._cond:
            self._cond.notify_all()
        if t is not None:
            t.join(timeout=5.0)
        self._safe_disconnect()

    def __enter__(self) -> "CameraSource":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --------------------------------------------------------------------------------- for subclasses
    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _grab(self, timeout_s: float) -> Grab | None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...

    def _on_consumed(self, frame: Frame) -> None:
        """Called by :meth:`read` with each frame handed to the daemon (lockstep acks)."""

    # --------------------------------------------------------------------------------- machinery
    def _safe_disconnect(self) -> None:
        try:
            self._disconnect()
        except Exception as e:  # a failing close must not hide the original loss
            log.debug("camera %s: error while closing: %s", self.name, e)
        self._connected = False

    def _run(self) -> None:
        backoff = self.reconnect_initial_s
        while not self._stop.is_set():
            if not self._connected:
                try:
                    self._connect()
                except SourceUnusable as e:
                    self._set_fatal(e)
                    return
                except CameraError as e:
                    self._last_error = str(e)
                    log.debug("camera %s: reopening failed (%s); next try in %.2f s", self.name, e, backoff)
                    self._stop.wait(wall_s(backoff))
                    backoff = min(2.0 * backoff, self.reconnect_max_s)
                    continue
                with self._cond:
                    self._connected = True
                    self._reconnects += 1
                    self._last_connect_s = self.clock()
                backoff = self.reconnect_initial_s
                log.warning("camera %s: reconnected (reconnect #%d)", self.name, self._reconnects)
            try:
                g = self._grab(min(0.2, self.stall_timeout_s))
            except EndOfStream:
                with self._cond:
                    self._ended = True
                    self._cond.notify_all()
                log.info("camera %s: end of stream after %d frames", self.name, self._frames)
                self._safe_disconnect()
                return
            except SourceUnusable as e:
                self._set_fatal(e)
                return
            except CameraError as e:
                self._lost(str(e))
                continue
            if g is None:
                quiet = self.clock() - max(self._last_frame_s, self._last_connect_s)
                if self.reconnect_after_stall_s > 0 and quiet > self.reconnect_after_stall_s:
                    self._lost(f"no frame for {quiet:.1f} s; reopening")
                continue
            try:
                frame = self._make_frame(g)
            except SourceUnusable as e:
                self._set_fatal(e)
                return
            self._push(frame)

    def _lost(self, why: str) -> None:
        log.warning("camera %s: connection lost: %s", self.name, why)
        self._last_error = why
        self._safe_disconnect()
        with self._cond:
            self._cond.notify_all()

    def _set_fatal(self, e: CameraError) -> None:
        log.error("camera %s: unusable: %s", self.name, e)
        self._safe_disconnect()
        with self._cond:
            self._fatal = e if isinstance(e, SourceUnusable) else SourceUnusable(str(e))
            self._cond.notify_all()

    def _intrinsics_for(self, g: Grab) -> CameraIntrinsics:
        h, w = g.image.shape[:2]
        K = self.calibration if self.calibration is not None else g.intrinsics
        if K is None:
            raise SourceUnusable(
                f"camera {self.name} delivers no intrinsics: set camera.calibration to a file written by "
                "`companion calibrate`"
            )
        if (K.width, K.height) != (w, h):
            raise SourceUnusable(
                f"camera {self.name} delivers {w}x{h} images but the calibration is for {K.width}x{K.height}"
            )
        return K

    def _rectify(self, image: NDArray[np.uint8], K: CameraIntrinsics) -> tuple[NDArray[np.uint8], CameraIntrinsics]:
        if not any(K.distortion):
            return image, K
        if self._undistort is None or self._undistort[2] is not K:
            size = (K.width, K.height)
            D = np.asarray(K.distortion, dtype=np.float64)
            # alpha = 0: the rectified image holds only valid pixels
            newK, _ = cv2.getOptimalNewCameraMatrix(K.K, D, size, 0.0, size)
            m1, m2 = cv2.initUndistortRectifyMap(K.K, D, None, newK, size, cv2.CV_16SC2)
            rect = CameraIntrinsics(float(newK[0, 0]), float(newK[1, 1]), float(newK[0, 2]), float(newK[1, 2]),
                                    K.width, K.height)
            self._undistort = (m1, m2, K, rect)
        m1, m2, _, rect = self._undistort
        return np.asarray(cv2.remap(image, m1, m2, cv2.INTER_LINEAR), dtype=np.uint8), rect

    def _make_frame(self, g: Grab) -> Frame:
        stamp = g.stamp_s if g.stamp_s is not None else self.clock()
        K = self._intrinsics_for(g)
        image, K = self._rectify(g.image, K)
        if g.frame_no is not None:
            if self._last_src_no is not None and g.frame_no > self._last_src_no + 1:
                self._dropped += g.frame_no - self._last_src_no - 1
            self._last_src_no = g.frame_no
            frame_no = g.frame_no
        else:
            frame_no = self._frame_counter
        self._frame_counter += 1
        sig = image_signature(image)
        self._same_count = self._same_count + 1 if sig == self._last_sig else 0
        self._last_sig = sig
        return Frame(stamp_s=stamp, frame_no=frame_no, image=image, intrinsics=K, T_body_cam=self.T_body_cam,
                     source=self.name, attachments=g.attachments, capture_boot_s=g.capture_boot_s)

    def _push(self, frame: Frame) -> None:
        with self._cond:
            if self.replay:
                # replays never drop: wait for the consumer
                while len(self._queue) >= self._queue_size and not self._stop.is_set():
                    self._cond.wait(0.1)
            elif len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self._dropped += 1
            self._queue.append(frame)
            now = self.clock()
            self._last_frame_s = now
            self._arrivals.append(now)
            self._frames += 1
            self._cond.notify_all()


# ------------------------------------------------------------------------------------------- sim


class SimStreamSource(CameraSource):
    """Frames from the simulator's frame server over TCP (``tcp:HOST:PORT``).

    ``boot_to_local`` maps a capture time on the vehicle's boot clock [s] to the daemon clock, e.g.
    ``companion.io.timesync.TimeSync.boot_to_local_s``; while it returns None (not synchronised yet),
    or without it, a frame is stamped on arrival. With ``lockstep`` each
    frame handed out by :meth:`read` is acknowledged, so a lockstep simulator waits for the daemon.
    """

    kind = "sim"

    def __init__(self, uri: str, T_body_cam: NDArray[np.float64], lockstep: bool = False,
                 boot_to_local: Callable[[float], float | None] | None = None, **kw: object):
        parse_tcp_uri(uri)
        # lockstep streams must not drop: the simulator holds the next frame until the ack
        kw.setdefault("replay", lockstep)
        super().__init__(uri, T_body_cam, **kw)  # type: ignore[arg-type]
        self.lockstep = lockstep
        self.boot_to_local = boot_to_local
        self.stamps_on_arrival = 0  # frames whose capture time mapped over MAX_STAMP_SKEW_S from their arrival
        self._client = FrameStreamClient(uri, lockstep=lockstep)

    def _connect(self) -> None:
        self._client.connect()
        # frame numbers restart with a new simulator; do not count the jump as drops
        self._last_src_no = None

    def _disconnect(self) -> None:
        self._client.close()

    def _grab(self, timeout_s: float) -> Grab | None:
        wf = self._client.receive(timeout_s)
        if wf is None:
            return None
        stamp = self.boot_to_local(wf.capture_boot_s) if self.boot_to_local is not None else None
        if stamp is not None and abs(stamp - self.clock()) > MAX_STAMP_SKEW_S:
            # the vehicle's clock stepped and the offset is not re-estimated yet: arrival time instead
            self.stamps_on_arrival += 1
            stamp = None
        return Grab(wf.image, stamp_s=stamp, frame_no=wf.frame_no, intrinsics=wf.intrinsics(),
                    attachments=dict(wf.attachments), capture_boot_s=wf.capture_boot_s)

    def _on_consumed(self, frame: Frame) -> None:
        if self.lockstep:
            self._client.ack(frame.frame_no)


# ------------------------------------------------------------------------------------------- opencv


def describe_opencv_uri(uri: str) -> tuple[str, int | str, int]:
    """Classify an OpenCV source address -> (kind, argument for VideoCapture, backend).

    kinds: ``device`` (index or /dev path, V4L2), ``gstreamer`` (a pipeline with ``!``), ``url``
    (``scheme://...``, FFmpeg) and ``file`` (anything else: a video file that must exist).
    """
    u = uri.strip()
    if re.fullmatch(r"\d+", u):
        return "device", int(u), cv2.CAP_V4L2
    if u.startswith("/dev/"):
        return "device", u, cv2.CAP_V4L2
    if "!" in u:
        return "gstreamer", u, cv2.CAP_GSTREAMER
    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*://", u):
        return "url", u, cv2.CAP_FFMPEG
    return "file", u, cv2.CAP_ANY


class OpenCVSource(CameraSource):
    """``cv2.VideoCapture`` source: V4L2 device, GStreamer pipeline, RTSP/HTTP URL or video file.

    Live sources are stamped when ``grab()`` returns. A video file is a replay: frames are stamped
    ``t_open + media time`` and, with ``realtime``, paced at the file's rate; its end is
    :class:`EndOfStream`. Live sources need a calibration file (OpenCV knows no intrinsics).
    """

    kind = "opencv"

    def __init__(self, uri: str, T_body_cam: NDArray[np.float64], width: int = 0, height: int = 0,
                 fps: float = 0.0, realtime: bool = True, **kw: object):
        self.what, self._arg, self._backend = describe_opencv_uri(uri)
        kw.setdefault("replay", self.what == "file")
        super().__init__(uri, T_body_cam, **kw)  # type: ignore[arg-type]
        self.req_width, self.req_height, self.req_fps = width, height, fps
        self.realtime = realtime
        self._cap: cv2.VideoCapture | None = None
        self._t0 = 0.0
        self._file_fps = 0.0
        self._n = 0

    def _connect(self) -> None:
        if self.what == "file" and not Path(self.uri).is_file():
            raise SourceUnusable(f"video file {self.uri!r} does not exist")
        if self.what == "file" and self._n > 0:
            raise SourceUnusable(f"video file {self.uri!r} failed after {self._n} frames")
        cap = cv2.VideoCapture(self._arg, self._backend)
        if not cap.isOpened():
            cap.release()
            label = {"device": "V4L2 camera", "gstreamer": "GStreamer pipeline", "url": "stream URL",
                     "file": "video file"}[self.what]
            hint = " (is OpenCV built with GStreamer?)" if self.what == "gstreamer" else ""
            err = SourceUnusable if self.what == "file" else CameraError
            raise err(f"cannot open {label} {self.uri!r}{hint}")
        if self.req_width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.req_width)
        if self.req_height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.req_height)
        if self.req_fps:
            cap.set(cv2.CAP_PROP_FPS, self.req_fps)
        self._cap = cap
        self._t0 = self.clock()
        self._file_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)

    def _disconnect(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def _grab(self, timeout_s: float) -> Grab | None:
        cap = self._cap
        if cap is None:
            raise CameraError("capture is not open")
        if not cap.grab():
            if self.what == "file":
                raise EndOfStream(f"end of video file {self.uri!r}")
            raise CameraError(f"{self.what} {self.uri!r} delivered no frame")
        stamp = self.clock()
        ok, img = cap.retrieve()
        if not ok or img is None:
            raise CameraError(f"{self.what} {self.uri!r}: frame could not be decoded")
        if img.ndim == 3 and img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        if self.what == "file":
            pos_s = float(cap.get(cv2.CAP_PROP_POS_MSEC)) * 1e-3
            if pos_s <= 0 and self._n > 0 and self._file_fps > 0:
                pos_s = self._n / self._file_fps  # some containers report no position
            stamp = self._t0 + pos_s
            if self.realtime:
                delay = stamp - self.clock()
                if delay > 0:
                    self._stop.wait(wall_s(delay))
        self._n += 1
        return Grab(np.ascontiguousarray(img, dtype=np.uint8), stamp_s=stamp)


# ------------------------------------------------------------------------------------------- folder

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def folder_index(folder: str | Path) -> list[tuple[Path, float]]:
    """(image path, stamp [s]) of a folder of images, in time order.

    Stamps come from ``timestamps.csv`` (a header with ``filename`` and ``stamp_ns`` or ``stamp_s``)
    or else from image names that are integer nanoseconds (``1700000000123456789.png``). Raises
    :class:`SourceUnusable` for a missing or empty folder, missing stamps, unknown files in the CSV
    and repeated stamps.
    """
    d = Path(folder)
    if not d.is_dir():
        raise SourceUnusable(f"image folder {str(d)!r} does not exist or is not a directory")
    csv_path = d / "timestamps.csv"
    out: list[tuple[Path, float]] = []
    if csv_path.is_file():
        with csv_path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            cols = [c.strip() for c in (reader.fieldnames or [])]
            if "filename" not in cols or not ({"stamp_ns", "stamp_s"} & set(cols)):
                raise SourceUnusable(
                    f"{csv_path}: header must name 'filename' and 'stamp_ns' or 'stamp_s', got {cols}"
                )
            for i, row in enumerate(reader, start=2):
                row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
                p = d / row["filename"]
                if not p.is_file():
                    raise SourceUnusable(f"{csv_path} line {i}: image {row['filename']!r} does not exist")
                try:
                    stamp = int(row["stamp_ns"]) * 1e-9 if "stamp_ns" in row else float(row["stamp_s"])
                except ValueError:
                    raise SourceUnusable(f"{csv_path} line {i}: stamp is not a number: {row}") from None
                out.append((p, stamp))
    else:
        images = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise SourceUnusable(f"image folder {str(d)!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
        bad = [p.name for p in images if not re.fullmatch(r"\d+", p.stem)]
        if bad:
            raise SourceUnusable(
                f"image folder {str(d)!r} has no timestamps.csv and image names are not integer nanoseconds "
                f"(e.g. {bad[0]!r})"
            )
        out = sorted(((p, int(p.stem) * 1e-9) for p in images), key=lambda x: x[1])
    if not out:
        raise SourceUnusable(f"{csv_path} lists no images")
    out.sort(key=lambda x: x[1])
    stamps = np.array([s for _, s in out])
    if np.any(np.diff(stamps) <= 0):
        k = int(np.flatnonzero(np.diff(stamps) <= 0)[0])
        raise SourceUnusable(f"image stamps in {str(d)!r} must differ: {out[k][0].name} and {out[k + 1][0].name}")
    return out


class FolderSource(CameraSource):
    """Images from a folder, stamped ``t_open + (stamp - first stamp)`` on the daemon clock.

    With ``realtime`` frames are released at their recorded pace, else as fast as they are read. An
    unreadable image is logged and counted as dropped. Needs a calibration file.
    """

    kind = "folder"

    def __init__(self, uri: str, T_body_cam: NDArray[np.float64], realtime: bool = True, **kw: object):
        kw.setdefault("replay", True)
        super().__init__(uri, T_body_cam, **kw)  # type: ignore[arg-type]
        self.realtime = realtime
        self._index: list[tuple[Path, float]] = []
        self._pos = 0
        self._t0 = 0.0

    def _connect(self) -> None:
        if not self._index:
            self._index = folder_index(self.uri)
            self._t0 = self.clock()

    def _disconnect(self) -> None:
        pass

    def _grab(self, timeout_s: float) -> Grab | None:
        while self._pos < len(self._index):
            path, stamp = self._index[self._pos]
            self._pos += 1
            local = self._t0 + (stamp - self._index[0][1])
            if self.realtime:
                delay = local - self.clock()
                if delay > 0:
                    self._stop.wait(wall_s(delay))
            raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint8 or raw.ndim not in (2, 3):
                log.warning("camera %s: unreadable image %s skipped", self.name, path.name)
                self._dropped += 1
                continue
            if raw.ndim == 3 and raw.shape[2] == 4:
                raw = cv2.cvtColor(raw, cv2.COLOR_BGRA2BGR)
            return Grab(np.asarray(raw, dtype=np.uint8), stamp_s=local, frame_no=self._pos - 1)
        raise EndOfStream(f"image folder {self.uri!r}: all {len(self._index)} images delivered")


# ------------------------------------------------------------------------------------------- factory


def open_camera(cfg: CameraConfig, boot_to_local: Callable[[float], float | None] | None = None,
                clock: Clock = daemon_now, start: bool = True) -> CameraSource:
    """Build the source ``cfg`` names (and open it unless ``start`` is False).

    Raises :class:`CameraError` naming what is missing (device, library, file, calibration).
    """
    calib = load_calibration(cfg.calibration) if cfg.calibration else None
    common = dict(calibration=calib, stall_timeout_s=cfg.stall_timeout_s,
                  reconnect_after_stall_s=cfg.reconnect_after_stall_s, reconnect_initial_s=cfg.reconnect_initial_s,
                  reconnect_max_s=cfg.reconnect_max_s, frozen_after_frames=cfg.frozen_after_frames, clock=clock)
    T = cfg.T_body_cam()
    src: CameraSource
    if cfg.source == "sim":
        src = SimStreamSource(cfg.uri, T, lockstep=cfg.lockstep, boot_to_local=boot_to_local, **common)
    elif cfg.source == "opencv":
        src = OpenCVSource(cfg.uri, T, width=cfg.width, height=cfg.height, fps=cfg.fps, realtime=cfg.realtime,
                           **common)
    elif cfg.source == "folder":
        src = FolderSource(cfg.uri, T, realtime=cfg.realtime, **common)
    elif cfg.source == "oak":
        from companion.io.oak import OakSource

        src = OakSource(cfg.uri, T, width=cfg.width, height=cfg.height, fps=cfg.fps,
                        stereo_depth=cfg.oak_stereo_depth, imu=cfg.oak_imu, **common)
    else:
        raise CameraError(f"unknown camera source {cfg.source!r}; known: sim, opencv, folder, oak")
    if start:
        src.open()
    return src
