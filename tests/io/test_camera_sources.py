"""Camera sources: simulator stream over real loopback sockets, video file, image folder, OAK absent,
health (stall, frozen, drops), reconnection and the calibration file."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from netutil import wait_until

from companion.errors import CameraError
from companion.io import framestream as fs
from companion.io.calibration import load_calibration, write_calibration
from companion.io.camera import (
    EndOfStream,
    FolderSource,
    OpenCVSource,
    SimStreamSource,
    SourceUnusable,
    describe_opencv_uri,
    folder_index,
    open_camera,
)
from companion.io.config import CameraConfig
from companion.types import CameraIntrinsics
from sitl.camera.server import FrameServer

K = CameraIntrinsics.from_fov(64, 48, 90.0)
T_BODY_CAM = CameraConfig().T_body_cam()


def _img(i: int) -> np.ndarray:
    return np.random.default_rng(i).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def _wait(pred, timeout_s: float = 5.0) -> bool:
    return wait_until(pred, timeout_s)


@pytest.fixture
def server():
    srv = FrameServer("127.0.0.1", 0).start()
    yield srv
    srv.close()


def _sim_source(srv: FrameServer, **kw) -> SimStreamSource:
    kw.setdefault("stall_timeout_s", 0.3)
    kw.setdefault("reconnect_initial_s", 0.05)
    kw.setdefault("reconnect_max_s", 0.2)
    return SimStreamSource(srv.uri, T_BODY_CAM, **kw)


def test_sim_stream_delivers_frames_with_intrinsics_attachments_and_mapped_stamps(server) -> None:
    offset = time.monotonic() - 2.0  # the vehicle booted 2 s ago
    src = _sim_source(server, boot_to_local=lambda boot_s: boot_s + offset)
    src.open()
    try:
        assert server.wait_for_clients(1)
        inv = np.full((48, 64), 0.5, np.float32)
        frames = []
        for i in range(5):
            server.broadcast(fs.encode_frame(i, 2_000_000 + 66_667 * i, _img(i), K, {fs.ATTACH_EMULATOR_INV_DEPTH: inv}))
            frames.append(src.read(timeout_s=5.0))
        assert all(f is not None for f in frames)
        assert [f.frame_no for f in frames] == list(range(5))
        f = frames[3]
        np.testing.assert_array_equal(f.image, _img(3))
        assert f.intrinsics.fx == pytest.approx(K.fx, rel=1e-6) and f.intrinsics.width == 64
        assert f.capture_boot_s == pytest.approx(2.2)
        assert f.stamp_s == pytest.approx(offset + 2.2)  # the daemon clock via the time-sync mapping
        np.testing.assert_array_equal(f.attachments[fs.ATTACH_EMULATOR_INV_DEPTH], inv)
        assert f.source == f"sim:{server.uri}"
        np.testing.assert_array_equal(f.T_body_cam, T_BODY_CAM)
        h = src.health()
        assert h.connected and h.frames == 5 and h.dropped == 0 and not h.frozen
    finally:
        src.close()


def _one_frame_stamped_on_arrival(server, src, capture_boot_us: int):
    """Open ``src``, send it one frame captured at ``capture_boot_us``, and return the frame after
    asserting it was stamped with its arrival time."""
    src.open()
    try:
        assert server.wait_for_clients(1)
        before = time.monotonic()
        server.broadcast(fs.encode_frame(0, capture_boot_us, _img(0), K))
        f = src.read(timeout_s=5.0)
        assert f is not None and before <= f.stamp_s <= time.monotonic()
        return f
    finally:
        src.close()


def test_sim_stream_without_time_sync_stamps_on_arrival(server) -> None:
    _one_frame_stamped_on_arrival(server, _sim_source(server), 123)


def test_sim_stream_stamps_on_arrival_where_the_mapping_is_seconds_off(server) -> None:
    """The vehicle's clock stepped and the time sync's offset is not re-estimated yet: a capture
    time it maps 5 s from the frame's arrival is not taken; the arrival time is, and counted."""
    offset = time.monotonic() - 2.0
    src = _sim_source(server, boot_to_local=lambda boot_s: boot_s + offset - 5.0)
    f = _one_frame_stamped_on_arrival(server, src, 2_000_000)
    assert f.capture_boot_s == pytest.approx(2.0) and src.stamps_on_arrival == 1


def test_sim_stream_before_time_sync_stamps_on_arrival(server) -> None:
    src = _sim_source(server, boot_to_local=lambda boot_s: None)  # a time sync without an offset yet
    f = _one_frame_stamped_on_arrival(server, src, 123)
    assert f.capture_boot_s == pytest.approx(123e-6)


def test_stall_is_reported_and_clears(server) -> None:
    src = _sim_source(server, stall_timeout_s=0.2, reconnect_after_stall_s=0.0)
    src.open()
    try:
        assert server.wait_for_clients(1)
        server.broadcast(fs.encode_frame(0, 0, _img(0), K))
        assert src.read(timeout_s=5.0) is not None
        assert not src.health().stalled
        assert _wait(lambda: src.health().stalled)
        h = src.health()
        assert h.connected and h.last_frame_age_s > 0.2 and any("no frame for" in r for r in h.reasons)
        server.broadcast(fs.encode_frame(1, 1, _img(1), K))
        assert src.read(timeout_s=5.0) is not None
        assert not src.health().stalled
    finally:
        src.close()


def test_stream_loss_is_reported_and_the_source_reconnects(server) -> None:
    src = _sim_source(server)
    src.open()
    try:
        assert server.wait_for_clients(1)
        server.broadcast(fs.encode_frame(0, 0, _img(0), K))
        assert src.read(timeout_s=5.0) is not None
        server.set_refuse(True)  # drop the client and refuse new ones
        assert _wait(lambda: not src.health().connected)
        assert any("disconnected" in r for r in src.health().reasons)
        # reopening attempts are refused while the stream is lost
        assert _wait(lambda: any("refused" in r for r in src.health().reasons))
        assert not src.health().connected and src.health().reconnects == 0
        server.set_refuse(False)
        assert server.wait_for_clients(1)
        assert _wait(lambda: src.health().reconnects == 1)
        server.broadcast(fs.encode_frame(0, 5, _img(2), K))  # a restarted simulator counts from 0 again
        f = src.read(timeout_s=5.0)
        assert f is not None
        np.testing.assert_array_equal(f.image, _img(2))
        h = src.health()
        assert h.connected and h.dropped == 0
    finally:
        src.close()


def test_frame_number_gaps_count_as_dropped_and_repeats_as_frozen(server) -> None:
    src = _sim_source(server, frozen_after_frames=3, queue_size=16)
    src.open()
    try:
        assert server.wait_for_clients(1)
        for no in (0, 1, 4, 5, 6):  # frames 2 and 3 lost
            server.broadcast(fs.encode_frame(no, no, _img(7), K))
        for _ in range(5):
            assert src.read(timeout_s=5.0) is not None
        h = src.health()
        assert h.dropped == 2
        assert h.frozen and any("identical" in r for r in h.reasons)
        server.broadcast(fs.encode_frame(7, 7, _img(8), K))
        assert src.read(timeout_s=5.0) is not None
        assert not src.health().frozen
    finally:
        src.close()


def test_lockstep_source_acknowledges_what_it_hands_out(server) -> None:
    src = _sim_source(server, lockstep=True)
    src.open()
    try:
        assert server.wait_for_clients(1)
        server.broadcast(fs.encode_frame(0, 0, _img(0), K))
        assert not server.wait_acks(0, timeout_s=0.2)  # nothing read yet: no ack
        assert src.read(timeout_s=5.0) is not None
        assert server.wait_acks(0, timeout_s=5.0)
    finally:
        src.close()


def test_malformed_stream_disconnects_then_reconnects() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    good = fs.encode_frame(3, 3, _img(3), K)
    done = threading.Event()

    def drain_until_closed(conn: socket.socket) -> None:
        try:
            while conn.recv(4096):
                pass
        except ConnectionResetError:  # the client closed with our garbage unread
            pass

    def serve() -> None:
        conn, _ = listener.accept()  # first connection: garbage
        with conn:
            conn.sendall(b"GARBAGE!" * 20)
            drain_until_closed(conn)  # the client hangs up on the bad magic
        conn, _ = listener.accept()  # the reconnection: a good frame
        with conn:
            conn.sendall(good)
            done.wait(5)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    src = SimStreamSource(f"tcp:127.0.0.1:{port}", T_BODY_CAM, reconnect_initial_s=0.05)
    src.open()
    try:
        f = src.read(timeout_s=5.0)
        assert f is not None and f.frame_no == 3
        assert src.health().reconnects == 1
    finally:
        done.set()
        src.close()
        t.join(5)
        listener.close()


def test_sim_source_open_fails_clearly_without_a_server() -> None:
    from netutil import free_port

    with pytest.raises(CameraError, match="cannot connect to frame server"):
        open_camera(CameraConfig(source="sim", uri=f"tcp:127.0.0.1:{free_port()}"))
    with pytest.raises(CameraError, match="tcp:127.0.0.1:5600"):
        SimStreamSource("127.0.0.1:5600", T_BODY_CAM)


# ---------------------------------------------------------------------------------------- files


def _write_video(path: Path, n: int, fps: float = 20.0) -> list[np.ndarray]:
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    assert wr.isOpened()
    frames = []
    for i in range(n):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, :, 2] = 20 * i  # distinct, smooth (JPEG-friendly) frames
        cv2.rectangle(img, (4 * i, 10), (4 * i + 10, 30), (255, 255, 255), -1)
        frames.append(img)
        wr.write(img)
    wr.release()
    return frames


def test_video_file_source_replays_every_frame_with_media_time_stamps(tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"
    frames = _write_video(video, 8, fps=20.0)
    calib = tmp_path / "cam.yaml"
    write_calibration(calib, K, rms_reprojection_px=0.3)
    cfg = CameraConfig(source="opencv", uri=str(video), calibration=str(calib), realtime=False)
    src = open_camera(cfg)
    try:
        got = []
        with pytest.raises(EndOfStream):
            while True:
                f = src.read(timeout_s=5.0)
                assert f is not None
                got.append(f)
        assert len(got) == 8
        d = np.diff([f.stamp_s for f in got])
        np.testing.assert_allclose(d, 0.05, atol=1e-3)
        assert np.abs(got[5].image.astype(int) - frames[5].astype(int)).mean() < 4.0
        assert got[0].intrinsics == K
        assert src.health().ended and src.health().dropped == 0
    finally:
        src.close()


def test_opencv_source_errors_name_what_is_missing(tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"
    _write_video(video, 2)
    src = OpenCVSource(str(video), T_BODY_CAM)  # no calibration
    src.open()
    try:
        with pytest.raises(SourceUnusable, match="delivers no intrinsics: set camera.calibration"):
            src.read(timeout_s=5.0)
    finally:
        src.close()
    calib = tmp_path / "cam.yaml"
    write_calibration(calib, CameraIntrinsics.from_fov(640, 480, 90.0))
    src = OpenCVSource(str(video), T_BODY_CAM, calibration=load_calibration(calib))
    src.open()
    try:
        with pytest.raises(SourceUnusable, match="delivers 64x48 images but the calibration is for 640x480"):
            src.read(timeout_s=5.0)
    finally:
        src.close()
    with pytest.raises(SourceUnusable, match="does not exist"):
        OpenCVSource(str(tmp_path / "nope.mp4"), T_BODY_CAM).open()
    with pytest.raises(CameraError, match="cannot open V4L2 camera '/dev/video97'"):
        OpenCVSource("/dev/video97", T_BODY_CAM).open()


def test_opencv_uri_kinds() -> None:
    assert describe_opencv_uri("0")[:2] == ("device", 0)
    assert describe_opencv_uri("/dev/video2")[0] == "device"
    assert describe_opencv_uri("v4l2src ! videoconvert ! appsink")[0] == "gstreamer"
    assert describe_opencv_uri("rtsp://10.0.0.2:8554/cam")[0] == "url"
    assert describe_opencv_uri("flight.mp4")[0] == "file"


def test_distorted_calibration_yields_rectified_frames(tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"
    _write_video(video, 2)
    Kd = CameraIntrinsics(K.fx, K.fy, K.cx, K.cy, 64, 48, (-0.2, 0.05, 0.0, 0.0, 0.0))
    src = OpenCVSource(str(video), T_BODY_CAM, calibration=Kd, realtime=False)
    src.open()
    try:
        f = src.read(timeout_s=5.0)
        assert f is not None and not any(f.intrinsics.distortion)
        assert f.intrinsics.fx != K.fx  # the rectified camera of getOptimalNewCameraMatrix(alpha=0)
    finally:
        src.close()


def _write_images(folder: Path, names: list[str]) -> None:
    folder.mkdir(exist_ok=True)
    for i, n in enumerate(names):
        cv2.imwrite(str(folder / n), _img(i))


def test_folder_source_with_timestamps_csv(tmp_path: Path) -> None:
    d = tmp_path / "seq"
    _write_images(d, ["a.png", "b.png", "c.png"])
    (d / "timestamps.csv").write_text("filename,stamp_ns\nb.png,1100000000\na.png,1000000000\nc.png,1350000000\n")
    calib = tmp_path / "cam.yaml"
    write_calibration(calib, K)
    src = open_camera(CameraConfig(source="folder", uri=str(d), calibration=str(calib), realtime=False))
    try:
        got = [src.read(timeout_s=5.0) for _ in range(3)]
        with pytest.raises(EndOfStream):
            src.read(timeout_s=5.0)
    finally:
        src.close()
    assert all(f is not None for f in got)
    np.testing.assert_array_equal(got[0].image, _img(0))  # a.png first: time order, not file order
    np.testing.assert_array_equal(got[1].image, _img(1))
    np.testing.assert_allclose(np.diff([f.stamp_s for f in got]), [0.1, 0.25], atol=1e-9)


def test_folder_source_with_nanosecond_names_and_realtime_pacing(tmp_path: Path) -> None:
    d = tmp_path / "seq"
    _write_images(d, ["1000000000.png", "1050000000.png", "1100000000.png"])
    src = FolderSource(str(d), T_BODY_CAM, calibration=K, realtime=True)
    src.open()
    try:
        got = [src.read(timeout_s=5.0) for _ in range(3)]
    finally:
        src.close()
    stamps = [f.stamp_s for f in got]
    np.testing.assert_allclose(np.diff(stamps), 0.05, atol=1e-9)
    # paced: a frame is not handed out before its stamp on the daemon clock
    assert all(f.stamp_s <= time.monotonic() for f in got)


def test_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(SourceUnusable, match="does not exist or is not a directory"):
        folder_index(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceUnusable, match="holds no images"):
        folder_index(tmp_path / "empty")
    _write_images(tmp_path / "named", ["img_001.png"])
    with pytest.raises(SourceUnusable, match="not integer nanoseconds"):
        folder_index(tmp_path / "named")
    _write_images(tmp_path / "csv", ["a.png", "b.png"])
    (tmp_path / "csv" / "timestamps.csv").write_text("filename,stamp_s\na.png,1.0\nz.png,2.0\n")
    with pytest.raises(SourceUnusable, match="'z.png' does not exist"):
        folder_index(tmp_path / "csv")
    (tmp_path / "csv" / "timestamps.csv").write_text("filename,stamp_s\na.png,1.0\nb.png,1.0\n")
    with pytest.raises(SourceUnusable, match="must differ"):
        folder_index(tmp_path / "csv")
    (tmp_path / "csv" / "timestamps.csv").write_text("name,time\na.png,1.0\n")
    with pytest.raises(SourceUnusable, match="header must name 'filename'"):
        folder_index(tmp_path / "csv")


def test_oak_without_depthai_names_the_install_command() -> None:
    try:
        import depthai  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("depthai is installed here; the absent-library message cannot be exercised")
    with pytest.raises(CameraError, match=r"depthai is not installed: pip install companion-nav\[oak\]"):
        open_camera(CameraConfig(source="oak", uri=""))


def test_calibration_file_round_trip_and_rejections(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    Kd = CameraIntrinsics(500.0, 501.0, 320.2, 239.7, 640, 480, (0.1, -0.2, 0.001, 0.002, 0.05))
    write_calibration(p, Kd, rms_reprojection_px=0.25, board={"cols": 9, "rows": 6, "square_m": 0.025}, n_images=12)
    assert load_calibration(p) == Kd
    p.write_text(p.read_text().replace("fx: 500.0", "fx: -5.0"))
    with pytest.raises(CameraError, match="focal lengths must be > 0"):
        load_calibration(p)
    p.write_text("format: companion-camera-calibration\nversion: 1\n")
    with pytest.raises(CameraError, match="missing key"):
        load_calibration(p)
    write_calibration(p, Kd)
    p.write_text(p.read_text() + "colour: blue\n")
    with pytest.raises(CameraError, match=r"unknown key\(s\) \['colour'\]"):
        load_calibration(p)


class ManualClock:
    """A daemon clock the test sets by hand, so rates and ages have exact known values."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_health_rate_and_age_on_the_daemon_clock(server) -> None:
    clock = ManualClock()
    src = _sim_source(server, clock=clock, stall_timeout_s=1.0)
    src.open()
    try:
        assert server.wait_for_clients(1)
        h = src.health()
        assert h.fps == 0.0 and h.last_frame_age_s == float("inf") and not h.stalled
        for i in range(6):
            clock.t = 100.0 + 0.125 * i  # frames arrive at 8 Hz on the daemon clock
            server.broadcast(fs.encode_frame(i, i, _img(i), K))
            f = src.read(timeout_s=5.0)
            assert f is not None and f.stamp_s == clock.t
        clock.t += 0.5
        h = src.health()
        assert h.fps == pytest.approx(8.0) and h.last_frame_age_s == pytest.approx(0.5) and not h.stalled
        clock.t += 0.6
        h = src.health()
        assert h.stalled and h.last_frame_age_s == pytest.approx(1.1) and not h.ok
    finally:
        src.close()
