"""Frame stream wire format: round trips, the strict decoder, and the TCP client over loopback."""

from __future__ import annotations

import socket
import struct
import threading
import zlib

import numpy as np
import pytest

from companion.errors import CameraError
from companion.io import framestream as fs
from companion.types import CameraIntrinsics

K = CameraIntrinsics(100.5, 101.25, 31.5, 23.75, 64, 48)


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def _reheader(buf: bytes, offset: int, fmt: str, value: object) -> bytes:
    """Patch one header field and recompute the header CRC (to test checks behind the CRC)."""
    b = bytearray(buf)
    struct.pack_into(fmt, b, offset, value)
    struct.pack_into("<I", b, 60, zlib.crc32(bytes(b[:60])))
    return bytes(b)


def test_round_trip_bgr8_with_attachments() -> None:
    img = _image()
    inv = np.linspace(0, 1, 48 * 64, dtype=np.float32).reshape(48, 64)
    depth = np.full((48, 64), np.nan, np.float32)
    depth[10:20] = 7.25
    buf = fs.encode_frame(42, 1_234_567_890, img, K, {"emulator_inv_depth": inv, "oracle_depth_m": depth})
    f = fs.decode_frame(buf)
    assert f.frame_no == 42 and f.capture_boot_us == 1_234_567_890
    assert f.capture_boot_s == pytest.approx(1234.56789)
    np.testing.assert_array_equal(f.image, img)
    np.testing.assert_array_equal(f.attachments["emulator_inv_depth"], inv)
    np.testing.assert_array_equal(f.attachments["oracle_depth_m"], depth)  # NaN survives
    assert f.attachments["oracle_depth_m"].dtype == np.float32
    Kd = f.intrinsics()
    assert (Kd.width, Kd.height) == (64, 48)
    # intrinsics travel as float32: exact for these values
    assert (Kd.fx, Kd.fy, Kd.cx, Kd.cy) == (100.5, 101.25, 31.5, 23.75)
    assert len(buf) == fs.HEADER_SIZE + 48 * 64 * 3 + 2 * (16 + 48 * 64 * 4) + len("emulator_inv_depth") + len("oracle_depth_m")


def test_round_trip_mono8_and_jpeg() -> None:
    grey = _image()[..., 0].copy()
    f = fs.decode_frame(fs.encode_frame(1, 0, grey, K, encoding=fs.Encoding.MONO8))
    np.testing.assert_array_equal(f.image, grey)
    smooth = np.zeros((48, 64, 3), np.uint8)
    smooth[:, :, 1] = np.arange(64, dtype=np.uint8)[None, :] * 3
    f = fs.decode_frame(fs.encode_frame(2, 5, smooth, K, encoding=fs.Encoding.JPEG, jpeg_quality=95))
    assert f.image.shape == (48, 64, 3)
    assert np.abs(f.image.astype(int) - smooth.astype(int)).mean() < 3.0


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda b: b"XXXX" + b[4:], "bad frame magic"),
        (lambda b: _reheader(b, 4, "<H", 2), "unsupported frame stream version 2"),
        (lambda b: b[:20] + bytes([b[20] ^ 0xFF]) + b[21:], "CRC mismatch"),
        (lambda b: _reheader(b, 32, "<B", 9), "unknown frame encoding 9"),
        (lambda b: _reheader(b, 24, "<I", 0), "frame size must be"),
        (lambda b: _reheader(b, 24, "<I", 100000), "frame size must be"),
        (lambda b: _reheader(b, 36, "<I", 10), "bgr8 payload must be 64x48x3"),
        (lambda b: _reheader(b, 40, "<f", -1.0), "fx, fy > 0"),
        (lambda b: _reheader(b, 40, "<f", float("nan")), "finite"),
        (lambda b: _reheader(b, 33, "<B", 9), "at most 8 attachments"),
        (lambda b: b[:-1], "frame body must be"),
        (lambda b: b + b"\0", "frame body must be"),
        (lambda b: b[:30], "at least 64 bytes"),
    ],
)
def test_strict_decoder_names_the_problem(mutate, message: str) -> None:
    buf = fs.encode_frame(7, 99, _image(), K, {"emulator_inv_depth": np.zeros((48, 64), np.float32)})
    with pytest.raises(CameraError, match=message):
        fs.decode_frame(mutate(buf))


def test_malformed_attachments_are_rejected() -> None:
    base = fs.encode_frame(7, 99, _image(), K, {"abc": np.zeros((2, 3), np.float32)})
    att = fs.HEADER_SIZE + 48 * 64 * 3
    b = bytearray(base)
    b[att + 1] = 7  # dtype code
    with pytest.raises(CameraError, match="unknown dtype code 7"):
        fs.decode_frame(bytes(b))
    b = bytearray(base)
    struct.pack_into("<I", b, att + 12, 10)  # data length disagrees with 2x3 float32
    with pytest.raises(CameraError, match="must be 2x3x4 = 24 bytes"):
        fs.decode_frame(bytes(b))
    b = bytearray(base)
    b[att + 16] = ord("A")  # name must be lower-case
    with pytest.raises(CameraError, match="name must match"):
        fs.decode_frame(bytes(b))
    with pytest.raises(CameraError, match="must be 2-D"):
        fs.encode_frame(1, 0, _image(), K, {"x": np.zeros(3, np.float32)})
    with pytest.raises(CameraError, match="float32, uint8 or uint16"):
        fs.encode_frame(1, 0, _image(), K, {"x": np.zeros((2, 2), np.float64)})
    with pytest.raises(CameraError, match="intrinsics are 64x48 but the image is 32x48"):
        fs.encode_frame(1, 0, _image()[:, :32], K)


def test_client_messages() -> None:
    kind, value = fs.decode_client_msg(fs.encode_client_msg(fs.ClientMsgKind.ACK, 2**40 + 3))
    assert kind == fs.ClientMsgKind.ACK and value == 2**40 + 3
    with pytest.raises(CameraError, match="unknown client message kind 9"):
        fs.decode_client_msg(fs.CLIENT_MAGIC + struct.pack("<HHQ", 1, 9, 0))
    with pytest.raises(CameraError, match="bad client message magic"):
        fs.decode_client_msg(b"ABCD" + bytes(12))


def test_tcp_client_receives_frames_split_across_writes_and_sends_hello_and_acks() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    frames = [fs.encode_frame(i, 1000 * i, _image(i), K) for i in range(3)]
    got_from_client: list[bytes] = []
    done = threading.Event()

    def serve() -> None:
        conn, _ = listener.accept()
        with conn:
            got_from_client.append(fs.recv_exact(conn, fs.CLIENT_MSG_SIZE))
            blob = b"".join(frames)
            # dribble the bytes in odd-sized pieces: framing must not depend on write boundaries
            for k in range(0, len(blob), 1777):
                conn.sendall(blob[k : k + 1777])
            for _ in range(3):
                got_from_client.append(fs.recv_exact(conn, fs.CLIENT_MSG_SIZE))
            done.wait(5)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    c = fs.FrameStreamClient(f"tcp:127.0.0.1:{port}", lockstep=True)
    c.connect()
    for i in range(3):
        f = c.receive(timeout_s=5.0)
        assert f is not None and f.frame_no == i and f.capture_boot_us == 1000 * i
        np.testing.assert_array_equal(f.image, _image(i))
        c.ack(f.frame_no)
    done.set()
    t.join(5)
    assert fs.decode_client_msg(got_from_client[0]) == (fs.ClientMsgKind.HELLO, fs.HELLO_FLAG_LOCKSTEP)
    assert [fs.decode_client_msg(m) for m in got_from_client[1:]] == [(fs.ClientMsgKind.ACK, i) for i in range(3)]
    with pytest.raises(CameraError, match="closed"):
        c.receive(timeout_s=2.0)
    assert not c.connected
    listener.close()


def test_tcp_client_poll_timeout_keeps_stream_in_sync_and_garbage_closes() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    frame = fs.encode_frame(5, 77, _image(), K)
    step = threading.Event()

    def serve() -> None:
        conn, _ = listener.accept()
        with conn:
            fs.recv_exact(conn, fs.CLIENT_MSG_SIZE)
            conn.sendall(frame[:10])  # part of a header, then a pause longer than the poll timeout
            step.wait(5)
            conn.sendall(frame[10:])
            conn.sendall(b"NOPE" + bytes(200))
            step.wait(5)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    c = fs.FrameStreamClient(f"tcp:127.0.0.1:{port}")
    c.connect()
    assert c.receive(timeout_s=0.05) is None
    step.set()
    f = c.receive(timeout_s=5.0)
    assert f is not None and f.frame_no == 5
    with pytest.raises(CameraError, match="bad frame magic"):
        c.receive(timeout_s=5.0)
    assert not c.connected
    t.join(5)
    listener.close()


def test_bad_addresses_and_refused_connection() -> None:
    with pytest.raises(CameraError, match="tcp:127.0.0.1:5600"):
        fs.parse_tcp_uri("udp:1.2.3.4:5")
    assert fs.parse_tcp_uri("tcp://localhost:5601") == ("localhost", 5601)
    from netutil import free_port

    c = fs.FrameStreamClient(f"tcp:127.0.0.1:{free_port()}")
    with pytest.raises(CameraError, match="cannot connect to frame server"):
        c.connect()
