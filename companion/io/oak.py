"""OAK camera (Luxonis) through depthai 2.x: RGB, stereo depth aligned to RGB, and the IMU where present.

depthai is an optional dependency (``pip install companion-nav[oak]``) imported only when the source
is opened. Intrinsics and distortion come from the device's factory calibration (a calibration file
overrides them). depthai stamps messages on the host's steady clock, which on Linux is the clock of
``time.monotonic``, the daemon's clock at speedup 1; with another clock frames are stamped on arrival.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.clock import now as daemon_now, speedup
from companion.errors import CameraError
from companion.io.camera import CameraSource, Grab, SourceUnusable
from companion.types import CameraIntrinsics

log = logging.getLogger(__name__)

ATTACH_OAK_STEREO_DEPTH = "oak_stereo_depth_m"
INSTALL_HINT = "depthai is not installed: pip install companion-nav[oak]"


def import_depthai() -> Any:
    """Import depthai or raise :class:`SourceUnusable` with the install command."""
    try:
        import depthai  # noqa: PLC0415 - optional hardware dependency, imported on use
    except ImportError as e:
        raise SourceUnusable(f"{INSTALL_HINT} ({e})") from None
    return depthai


class OakSource(CameraSource):
    """An OAK-D family camera. ``uri``: "" = first device found, or a device MX id / IP address.

    Frames are BGR ``[height, width, 3]`` previews of the colour camera (default 640x400 at 15 Hz).
    With ``stereo_depth`` each frame carries ``oak_stereo_depth_m`` (float32 [H, W] z-depth [m],
    NaN = no measurement) from the depth frame nearest in time (within 50 ms). With ``imu``, raw IMU
    samples in the OAK IMU's own axes are collected for :meth:`drain_imu`.
    """

    kind = "oak"

    def __init__(self, uri: str, T_body_cam: NDArray[np.float64], width: int = 0, height: int = 0,
                 fps: float = 0.0, stereo_depth: bool = True, imu: bool = True, **kw: object):
        super().__init__(uri, T_body_cam, **kw)  # type: ignore[arg-type]
        self.width = width or 640
        self.height = height or 400
        self.fps = fps or 15.0
        self.stereo_depth = stereo_depth
        self.imu = imu
        self._device: Any = None
        self._queues: dict[str, Any] = {}
        self._intr: CameraIntrinsics | None = None
        self._imu_lock = threading.Lock()
        self._imu: collections.deque[tuple[float, tuple[float, float, float], tuple[float, float, float]]] = (
            collections.deque(maxlen=4000)
        )
        self._depth_cache: list[tuple[float, NDArray[np.float32]]] = []

    def drain_imu(self) -> list[tuple[float, tuple[float, float, float], tuple[float, float, float]]]:
        """(stamp_s, gyro_rad_s, accel_m_s2) samples since the last call, in the OAK IMU's axes."""
        with self._imu_lock:
            out = list(self._imu)
            self._imu.clear()
        return out

    def _stamp(self, msg: Any) -> float:
        if self.clock is daemon_now and speedup() == 1.0:  # the device stamps on the host's time.monotonic
            return float(msg.getTimestamp().total_seconds())
        return self.clock()

    def _connect(self) -> None:
        dai = import_depthai()
        devices = dai.Device.getAllAvailableDevices()
        if not devices:
            raise CameraError("no OAK device found (depthai sees no device on USB or the network)")
        pipeline = dai.Pipeline()
        cam = pipeline.create(dai.node.ColorCamera)
        cam.setBoardSocket(dai.CameraBoardSocket.CAM_A)
        cam.setResolution(dai.ColorCameraProperties.SensorResolution.THE_1080_P)
        cam.setPreviewSize(self.width, self.height)
        cam.setPreviewKeepAspectRatio(False)
        cam.setInterleaved(True)
        cam.setColorOrder(dai.ColorCameraProperties.ColorOrder.BGR)
        cam.setFps(float(self.fps))
        xrgb = pipeline.create(dai.node.XLinkOut)
        xrgb.setStreamName("rgb")
        cam.preview.link(xrgb.input)
        if self.stereo_depth:
            left = pipeline.create(dai.node.MonoCamera)
            right = pipeline.create(dai.node.MonoCamera)
            left.setBoardSocket(dai.CameraBoardSocket.CAM_B)
            right.setBoardSocket(dai.CameraBoardSocket.CAM_C)
            for m in (left, right):
                m.setResolution(dai.MonoCameraProperties.SensorResolution.THE_400_P)
                m.setFps(float(self.fps))
            stereo = pipeline.create(dai.node.StereoDepth)
            stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
            stereo.setOutputSize(self.width, self.height)
            stereo.setLeftRightCheck(True)
            left.out.link(stereo.left)
            right.out.link(stereo.right)
            xdepth = pipeline.create(dai.node.XLinkOut)
            xdepth.setStreamName("depth")
            stereo.depth.link(xdepth.input)
        if self.imu:
            imu = pipeline.create(dai.node.IMU)
            imu.enableIMUSensor([dai.IMUSensor.ACCELEROMETER_RAW, dai.IMUSensor.GYROSCOPE_RAW], 200)
            imu.setBatchReportThreshold(1)
            imu.setMaxBatchReports(10)
            ximu = pipeline.create(dai.node.XLinkOut)
            ximu.setStreamName("imu")
            imu.out.link(ximu.input)
        try:
            if self.uri:
                self._device = dai.Device(pipeline, dai.DeviceInfo(self.uri))
            else:
                self._device = dai.Device(pipeline)
        except RuntimeError as e:
            raise CameraError(f"cannot open OAK device {self.uri or '(first found)'}: {e}") from e
        names = self._device.getOutputQueueNames()
        if self.imu and "imu" in names and not self._device.getConnectedIMU():
            log.info("camera %s: the device has no IMU", self.name)
        self._queues = {n: self._device.getOutputQueue(n, maxSize=4, blocking=False) for n in names}
        calib = self._device.readCalibration()
        M = np.array(calib.getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, self.width, self.height))
        D = list(calib.getDistortionCoefficients(dai.CameraBoardSocket.CAM_A))[:5]
        self._intr = CameraIntrinsics(float(M[0, 0]), float(M[1, 1]), float(M[0, 2]), float(M[1, 2]),
                                      self.width, self.height, tuple(float(v) for v in D))

    def _disconnect(self) -> None:
        dev, self._device = self._device, None
        self._queues = {}
        if dev is not None:
            dev.close()

    def _poll_side_streams(self) -> None:
        q = self._queues.get("imu")
        if q is not None:
            while (msg := q.tryGet()) is not None:
                with self._imu_lock:
                    for pkt in msg.packets:
                        a, g = pkt.acceleroMeter, pkt.gyroscope
                        self._imu.append((self._stamp(g), (g.x, g.y, g.z), (a.x, a.y, a.z)))
        q = self._queues.get("depth")
        if q is not None:
            while (msg := q.tryGet()) is not None:
                mm = msg.getFrame().astype(np.float32)
                depth = np.where(mm > 0, mm * 1e-3, np.nan).astype(np.float32)
                self._depth_cache = (self._depth_cache + [(self._stamp(msg), depth)])[-4:]

    def _grab(self, timeout_s: float) -> Grab | None:
        if self._device is None or self._device.isClosed():
            raise CameraError("OAK device disconnected")
        deadline = time.monotonic() + timeout_s
        q = self._queues["rgb"]
        while True:
            try:
                self._poll_side_streams()
                msg = q.tryGet()
            except RuntimeError as e:  # depthai raises RuntimeError when the device goes away
                raise CameraError(f"OAK device lost: {e}") from e
            if msg is not None:
                break
            if time.monotonic() > deadline:
                return None
            time.sleep(0.002)
        stamp = self._stamp(msg)
        atts: dict[str, NDArray[np.generic]] = {}
        if self._depth_cache:
            t, d = min(self._depth_cache, key=lambda td: abs(td[0] - stamp))
            if abs(t - stamp) <= 0.05:
                atts[ATTACH_OAK_STEREO_DEPTH] = d
        return Grab(np.ascontiguousarray(msg.getCvFrame(), dtype=np.uint8), stamp_s=stamp,
                    frame_no=int(msg.getSequenceNum()), intrinsics=self._intr, attachments=atts)
